"""``python -m jaxslam`` is the ``jaxslam`` command."""

import sys

from .cli import main

sys.exit(main())
