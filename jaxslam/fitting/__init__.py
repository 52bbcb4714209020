"""Noise-parameter fitting by gradient descent through the estimators."""

from ._fastslam import (
    FastSlamLikelihood as FastSlamLikelihood,
    fastslam_log_likelihood as fastslam_log_likelihood,
    fastslam_nll as fastslam_nll,
)
from ._fit import (
    FitResult as FitResult,
    LocalizationNoise as LocalizationNoise,
    ekfslam_nll as ekfslam_nll,
    gradient_descent as gradient_descent,
    localization_nll as localization_nll,
    localization_state_error as localization_state_error,
    localization_true_state_nll as localization_true_state_nll,
    minimise as minimise,
)
from ._particle import (
    ParticleLikelihood as ParticleLikelihood,
    particle_log_likelihood as particle_log_likelihood,
    particle_nll as particle_nll,
)
from ._posegraph import (
    PoseGraphNoise as PoseGraphNoise,
    SimulatedGraph as SimulatedGraph,
    apply_noise as apply_noise,
    simulate_ring_graph as simulate_ring_graph,
    solve_with_noise as solve_with_noise,
    solved_pose_loss as solved_pose_loss,
    true_pose_nll as true_pose_nll,
)

__all__ = [
    "FitResult",
    "LocalizationNoise",
    "gradient_descent",
    "localization_nll",
    "localization_state_error",
    "localization_true_state_nll",
    "ekfslam_nll",
    "minimise",
    "FastSlamLikelihood",
    "fastslam_log_likelihood",
    "fastslam_nll",
    "ParticleLikelihood",
    "particle_log_likelihood",
    "particle_nll",
    "PoseGraphNoise",
    "SimulatedGraph",
    "apply_noise",
    "simulate_ring_graph",
    "solve_with_noise",
    "solved_pose_loss",
    "true_pose_nll",
]
