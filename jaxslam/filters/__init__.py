"""Gaussian filters: EKF predict/update for any model, the linear Kalman filter, EKF localization
on a known map, and the RTS smoother (EKF-SLAM and data association come later).

Every function handles one belief / one sequence; batch Monte Carlo runs with ``jax.vmap``.
"""

from ._gaussian import Gaussian as Gaussian
from ._kalman import (
    FilterResult as FilterResult,
    kalman_filter as kalman_filter,
    kf_predict as kf_predict,
    kf_update as kf_update,
)
from ._localization import localize as localize, smooth_localization as smooth_localization
from ._predict import dead_reckon as dead_reckon, predict as predict
from ._smoother import rts_smooth as rts_smooth
from ._update import (
    UpdateInfo as UpdateInfo,
    range_bearing_update as range_bearing_update,
    update as update,
)

__all__ = [
    "FilterResult",
    "Gaussian",
    "UpdateInfo",
    "dead_reckon",
    "kalman_filter",
    "kf_predict",
    "kf_update",
    "localize",
    "predict",
    "range_bearing_update",
    "rts_smooth",
    "smooth_localization",
    "update",
]
