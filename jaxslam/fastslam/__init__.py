"""Grid FastSLAM: a Rao-Blackwellised particle filter with one occupancy grid per particle.

:class:`ParticleSet` (poses, log-weights, stacked ``(N, H, W)`` grids, ``(N, T, 3)`` paths),
:func:`init_particles`, :func:`step` / :func:`run` (odometry sampling, scan-matched proposal by
:func:`match_scan` on a local distance map or GMapping's :func:`kernel_score` on the raw grid,
likelihood weights, mapping, systematic resampling when ``N_eff < N/2``; optional GMapping-style
motion-proportional noise and 0.5 m / 0.25 rad update gating), :func:`best_particle`.
"""

from ._kernel import kernel_score as kernel_score
from ._particles import (
    ParticleSet as ParticleSet,
    best_particle as best_particle,
    effective_sample_size as effective_sample_size,
    init_particles as init_particles,
    normalize_log_weights as normalize_log_weights,
)
from ._resample import resample as resample, systematic_resample as systematic_resample
from ._step import (
    FastSlamParams as FastSlamParams,
    FastSlamResult as FastSlamResult,
    StepInfo as StepInfo,
    local_distance_map as local_distance_map,
    match_scan as match_scan,
    run as run,
    step as step,
)

__all__ = [
    "FastSlamParams",
    "FastSlamResult",
    "ParticleSet",
    "StepInfo",
    "best_particle",
    "effective_sample_size",
    "init_particles",
    "kernel_score",
    "local_distance_map",
    "match_scan",
    "normalize_log_weights",
    "resample",
    "run",
    "step",
    "systematic_resample",
]
