"""Gaussian filters: EKF predict/update for any model, the linear Kalman filter, EKF localization
on a known map, the RTS smoother, and EKF-SLAM with known or hidden (NN / JCBB) data
association.

Every function handles one belief / one sequence; batch Monte Carlo runs with ``jax.vmap``.
"""

from ._association import (
    AssociationScore as AssociationScore,
    associate_jcbb as associate_jcbb,
    associate_nn as associate_nn,
    association_errors as association_errors,
    jcbb_host as jcbb_host,
)
from ._ekf_slam import (
    DROPPED as DROPPED,
    INITIALISED as INITIALISED,
    PADDED as PADDED,
    REJECTED as REJECTED,
    UPDATED as UPDATED,
    EkfSlamResult as EkfSlamResult,
    EkfSlamState as EkfSlamState,
    add_landmark as add_landmark,
    init_slam_state as init_slam_state,
    run_ekf_slam as run_ekf_slam,
    slam_predict as slam_predict,
    slam_update as slam_update,
)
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
    "DROPPED",
    "INITIALISED",
    "PADDED",
    "REJECTED",
    "UPDATED",
    "AssociationScore",
    "EkfSlamResult",
    "EkfSlamState",
    "FilterResult",
    "Gaussian",
    "UpdateInfo",
    "add_landmark",
    "associate_jcbb",
    "associate_nn",
    "association_errors",
    "dead_reckon",
    "init_slam_state",
    "kalman_filter",
    "kf_predict",
    "jcbb_host",
    "kf_update",
    "localize",
    "predict",
    "range_bearing_update",
    "rts_smooth",
    "run_ekf_slam",
    "slam_predict",
    "slam_update",
    "smooth_localization",
    "update",
]
