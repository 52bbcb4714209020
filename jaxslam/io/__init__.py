"""Dataset readers and writers (NumPy only, never traced).

Every reader raises :class:`DataFormatError` (``FILE:LINE: what was expected``) for bad input and
never returns a partial result.
"""

from ._errors import DataFormatError as DataFormatError

# --- pose-graph formats (g2o 2D/3D, TORO, gtsam load2D; g2o and load2D writers) ---
# (block owned by the pose-graph IO work)

# --- sensor logs and trajectories (MRCLAM, CARMEN, relations, TUM, Bailey maps) ---
# (block owned by the sensor IO work)
