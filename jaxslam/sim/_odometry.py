"""Noisy odometry increments from a true trajectory.

(Velocity-command odometry is generated differently, by executing the commands with noise in
:func:`follow_waypoints`, so that a filter with ``velocity_motion`` is consistent; see there.)
"""

import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float

from .._types import PRNGKey
from ._checks import check_cov, float_array


def noisy_increments(
    increments: Float[ArrayLike, "num_steps 3"],
    cov: Float[ArrayLike, "3 3"],
    *,
    key: PRNGKey,
) -> Float[Array, "num_steps 3"]:
    """Odometry increments with additive Gaussian noise: ``ũ_t = u_t + n_t``, ``n_t ~ N(0, Q)``.

    ``u_t = (dx, dy, dtheta)`` is the true increment ``between(x_t, x_{t+1})`` (robot frame, see
    :class:`Trajectory`); ``Q = cov`` is the same for every step (``n_t = chol(Q) ε_t``). The angle
    increment is not wrapped (increments are small).

    Which motion model: use :func:`jaxslam.models.odometry_motion` with ``u = ũ_t`` and process
    noise covariance ``Q``. Since ``x_{t+1} = x_t ⊕ u_t = odometry_motion(x_t, ũ_t, w)`` with
    ``w = -n_t ~ N(0, Q)``, an EKF with that model and that ``Q`` is consistent (up to
    linearisation). These are the edges of a load2D/g2o odometry chain with covariance ``Q``. For
    the velocity model use the commands of a noisy drive instead (:func:`follow_waypoints` with a
    ``key``); do not mix the two.

    Example (a Monte Carlo batch): ``jax.vmap(lambda k: noisy_increments(inc, Q, key=k))(keys)``.

    Static arguments: none.
    """
    increments = float_array("increments", increments, (None, 3), "rows (dx, dy, dtheta)")
    cov = float_array("cov", cov, (3, 3), "a (3, 3) covariance of (dx, dy, dtheta)").astype(
        increments.dtype
    )
    check_cov("cov", cov, 3)
    L = jnp.linalg.cholesky(cov)
    eps = jr.normal(key, increments.shape, increments.dtype)
    return increments + eps @ L.T
