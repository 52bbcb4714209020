"""SE(2) geometry in GTSAM's words: poses are ``(x, y, theta)`` arrays, one pose per call."""

from ._angles import (
    angle_diff as angle_diff,
    rotation_matrix as rotation_matrix,
    wrap_angle as wrap_angle,
)
from ._se2 import (
    between as between,
    compose as compose,
    exp as exp,
    inverse as inverse,
    log as log,
    transform_from as transform_from,
    transform_to as transform_to,
)

__all__ = [
    "angle_diff",
    "between",
    "compose",
    "exp",
    "inverse",
    "log",
    "rotation_matrix",
    "transform_from",
    "transform_to",
    "wrap_angle",
]
