"""The ``jaxslam`` command line (see :func:`main`)."""

from ._main import main as main
