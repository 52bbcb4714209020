"""jaxslam: differentiable, vmap-able estimation for mobile robots, in JAX.

Sub-namespaces: ``geometry``, ``models``, ``filters``, ``fitting``, ``montecarlo``, ``sim``, ``io``,
``metrics``, ``plot`` (imported lazily: it pulls in matplotlib) and ``cli``.

float64: jaxslam never flips ``jax_enable_x64`` on import. Call :func:`enable_x64` (or set
``JAX_ENABLE_X64=1``) before creating arrays when you need double precision; the CLI does so.
"""

from . import (
    filters as filters,
    fitting as fitting,
    geometry as geometry,
    io as io,
    metrics as metrics,
    models as models,
    montecarlo as montecarlo,
    sim as sim,
)
from ._config import enable_x64 as enable_x64

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "plot":
        import importlib

        return importlib.import_module(".plot", __name__)
    raise AttributeError(f"module 'jaxslam' has no attribute {name!r}")
