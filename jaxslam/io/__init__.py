"""Dataset readers and writers (NumPy only, never traced).

Every reader raises :class:`DataFormatError` (``FILE:LINE: what was expected``) for bad input and
never returns a partial result.
"""

from ._errors import DataFormatError as DataFormatError

# --- pose-graph formats (g2o 2D/3D, TORO, gtsam load2D; g2o and load2D writers) ---
# (block owned by the pose-graph IO work)
from ._g2o import read_g2o as read_g2o, read_g2o_3d as read_g2o_3d, write_g2o as write_g2o
from ._load2d import read_load2d as read_load2d, write_load2d as write_load2d
from ._posegraph import (
    OBS_RANGE_BEARING as OBS_RANGE_BEARING,
    OBS_XY as OBS_XY,
    PoseGraph2D as PoseGraph2D,
    PoseGraph3D as PoseGraph3D,
)
from ._toro import read_toro as read_toro

# --- sensor logs and trajectories (MRCLAM, CARMEN, relations, TUM, Bailey maps) ---
# (block owned by the sensor IO work)
