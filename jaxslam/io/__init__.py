"""Dataset readers and writers (NumPy only, never traced).

Every reader raises :class:`DataFormatError` (``FILE:LINE: what was expected``) for bad input and
never returns a partial result.
"""

# --- sensor logs and trajectories (MRCLAM, CARMEN, relations, TUM, Bailey maps) ---
# (block owned by the sensor IO work)
from ._bailey import BaileyMap as BaileyMap, read_bailey_map as read_bailey_map
from ._carmen import (
    CarmenLog as CarmenLog,
    CarmenOdometry as CarmenOdometry,
    GfsMatches as GfsMatches,
    LaserScans as LaserScans,
    beam_angles as beam_angles,
    no_return_mask as no_return_mask,
    read_carmen as read_carmen,
    read_gfs_matches as read_gfs_matches,
)
from ._errors import DataFormatError as DataFormatError

# --- pose-graph formats (g2o 2D/3D, TORO, gtsam load2D; g2o and load2D writers) ---
# (block owned by the pose-graph IO work)
from ._g2o import read_g2o as read_g2o, read_g2o_3d as read_g2o_3d, write_g2o as write_g2o
from ._load2d import read_load2d as read_load2d, write_load2d as write_load2d
from ._mrclam import (
    MrclamData as MrclamData,
    read_mrclam as read_mrclam,
    swap_mrclam_landmarks as swap_mrclam_landmarks,
)
from ._posegraph import (
    OBS_RANGE_BEARING as OBS_RANGE_BEARING,
    OBS_XY as OBS_XY,
    PoseGraph2D as PoseGraph2D,
    PoseGraph3D as PoseGraph3D,
)
from ._relations import Relations as Relations, read_relations as read_relations
from ._toro import read_toro as read_toro
from ._tum import TumTrajectory as TumTrajectory, read_tum as read_tum, write_tum as write_tum
