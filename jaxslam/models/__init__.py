"""Motion and observation models and Gaussian noise helpers.

Motion models ``x' = f(x, u, w)`` take the noise ``w`` explicitly, so ``A = df/dx`` and
``W = df/dw`` come from :func:`jacobians` (``jax.jacfwd``). Observation models return
range-bearing measurements ordered **[range, bearing]**. Square-root information matrices are
upper triangular with ``Rᵀ R = Σ⁻¹`` (gtsam's ``noiseModel.Gaussian.R()``).
"""

from ._motion import (
    distance_turn_motion as distance_turn_motion,
    jacobians as jacobians,
    odometry_motion as odometry_motion,
    velocity_motion as velocity_motion,
    velocity_noise_cov as velocity_noise_cov,
)
from ._noise import (
    cov_from_sqrt_info as cov_from_sqrt_info,
    cov_to_info as cov_to_info,
    diag_cov as diag_cov,
    info_to_cov as info_to_cov,
    sqrt_info_from_cov as sqrt_info_from_cov,
    sqrt_info_from_info as sqrt_info_from_info,
    validate_cov as validate_cov,
)
from ._observation import (
    bearing_only as bearing_only,
    inverse_range_bearing as inverse_range_bearing,
    range_bearing as range_bearing,
    range_bearing_residual as range_bearing_residual,
    range_only as range_only,
    relative_position as relative_position,
)

__all__ = [
    "bearing_only",
    "cov_from_sqrt_info",
    "cov_to_info",
    "diag_cov",
    "distance_turn_motion",
    "info_to_cov",
    "inverse_range_bearing",
    "jacobians",
    "odometry_motion",
    "range_bearing",
    "range_bearing_residual",
    "range_only",
    "relative_position",
    "sqrt_info_from_cov",
    "sqrt_info_from_info",
    "validate_cov",
    "velocity_motion",
    "velocity_noise_cov",
]
