"""Localization in a known grid map: Monte Carlo localization (particles, likelihood field or
beam model, augmented MCL) and the histogram (discrete Bayes) filter in 1D and 2D.

EKF localization on a landmark map lives in :mod:`jaxslam.filters`.
"""

from ._histogram import (
    HistogramRun as HistogramRun,
    histogram_filter as histogram_filter,
    match_likelihood as match_likelihood,
    move as move,
    sense as sense,
)
from ._mcl import (
    MclMap as MclMap,
    MclParams as MclParams,
    MclRun as MclRun,
    MclState as MclState,
    MclStepInfo as MclStepInfo,
    gaussian_particles as gaussian_particles,
    make_mcl_map as make_mcl_map,
    mcl_estimate as mcl_estimate,
    mcl_map_from_logodds as mcl_map_from_logodds,
    mcl_run as mcl_run,
    mcl_step as mcl_step,
    observation_log_likelihood as observation_log_likelihood,
    uniform_particles as uniform_particles,
)

__all__ = [
    "HistogramRun",
    "MclMap",
    "MclParams",
    "MclRun",
    "MclState",
    "MclStepInfo",
    "gaussian_particles",
    "histogram_filter",
    "make_mcl_map",
    "match_likelihood",
    "mcl_estimate",
    "mcl_map_from_logodds",
    "mcl_run",
    "mcl_step",
    "move",
    "observation_log_likelihood",
    "sense",
    "uniform_particles",
]
