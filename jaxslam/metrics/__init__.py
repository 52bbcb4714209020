"""Error and consistency metrics shared by every estimator: alignment, ATE, RPE, the relation
error of Kümmerle et al. (2009), landmark RMSE, NEES/NIS and χ² bounds (pure JAX)."""

from ._alignment import (
    Alignment as Alignment,
    align as align,
    apply_to_points as apply_to_points,
    apply_to_poses as apply_to_poses,
)
from ._chi2 import chi2_ppf as chi2_ppf
from ._consistency import (
    Chi2Interval as Chi2Interval,
    chi2_interval as chi2_interval,
    fraction_inside as fraction_inside,
    nees as nees,
    nis as nis,
)
from ._trajectory import (
    AteResult as AteResult,
    LandmarkResult as LandmarkResult,
    RelationError as RelationError,
    RpeResult as RpeResult,
    ate as ate,
    landmark_rmse as landmark_rmse,
    match_timestamps as match_timestamps,
    relation_error as relation_error,
    rmse as rmse,
    rpe as rpe,
)

__all__ = [
    "Alignment",
    "AteResult",
    "Chi2Interval",
    "LandmarkResult",
    "RelationError",
    "RpeResult",
    "align",
    "apply_to_points",
    "apply_to_poses",
    "ate",
    "chi2_interval",
    "chi2_ppf",
    "fraction_inside",
    "landmark_rmse",
    "match_timestamps",
    "nees",
    "nis",
    "relation_error",
    "rmse",
    "rpe",
]
