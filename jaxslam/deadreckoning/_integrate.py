"""Dead reckoning from distance-and-turn odometry, with covariance propagation."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import filters, geometry


def turn_drive_motion(x: Float[ArrayLike, "3"], u: Float[ArrayLike, "2"], w: Float[ArrayLike, "2"]):
    """Turn first, then drive: ``θ' = θ + Δθ + w_θ``, ``x' = x + (d + w_d) cos θ'``,
    ``y' = y + (d + w_d) sin θ'`` with ``u = (d, Δθ)`` (m, rad) — the order of the textbook sums
    ``x = Σ dᵢ cos θᵢ``, ``θᵢ = Σ_{k ≤ i} Δθ_k``. (``models.distance_turn_motion`` drives first.)

    Static arguments: none. Jacobians by ``jax.jacfwd`` like every model.
    """
    x, u, w = jnp.asarray(x), jnp.asarray(u), jnp.asarray(w)
    th = x[2] + u[1] + w[1]
    d = u[0] + w[0]
    return jnp.stack([x[0] + d * jnp.cos(th), x[1] + d * jnp.sin(th), geometry.wrap_angle(th)])


def integrate_odometry(
    distances: Float[ArrayLike, " num_steps"],
    turns: Float[ArrayLike, " num_steps"],
    x0: Float[ArrayLike, "3"] | None = None,
) -> Float[Array, "num_steps+1 3"]:
    """Closed-form dead reckoning: ``θᵢ = θ₀ + Σ_{k≤i} Δθ_k``, ``xᵢ = x₀ + Σ_{k≤i} d_k cos θ_k``,
    ``yᵢ = y₀ + Σ_{k≤i} d_k sin θ_k`` (cumulative sums; row 0 is ``x0``, default the origin).

    Static arguments: none (shapes). Batch: ``jax.vmap(integrate_odometry)(ds, dthetas)``.
    """
    d = jnp.asarray(distances)
    dth = jnp.asarray(turns)
    if d.ndim != 1 or dth.shape != d.shape:
        raise ValueError(
            f"distances and turns must be 1-D of equal length, got {d.shape}, {dth.shape}"
        )
    x0 = jnp.zeros(3, d.dtype) if x0 is None else jnp.asarray(x0)
    th = x0[2] + jnp.cumsum(dth)
    xs = x0[0] + jnp.cumsum(d * jnp.cos(th))
    ys = x0[1] + jnp.cumsum(d * jnp.sin(th))
    body = jnp.stack([xs, ys, geometry.wrap_angle(th)], axis=-1)
    return jnp.concatenate([x0[None], body], axis=0)


def dead_reckon_odometry(
    distances: Float[ArrayLike, " num_steps"],
    turns: Float[ArrayLike, " num_steps"],
    sigma_distance: Float[ArrayLike, ""] | float,
    sigma_turn: Float[ArrayLike, ""] | float,
    *,
    distance_proportional: bool = True,
    initial: filters.Gaussian | None = None,
) -> filters.Gaussian:
    """Dead reckoning with error growth: :func:`integrate_odometry`'s mean and the EKF-propagated
    covariance ``Σ' = A Σ Aᵀ + W Q Wᵀ`` of :func:`turn_drive_motion`.

    ``Q = diag(σ_d², σ_θ²)`` per step, scaled by the step's distance ``|dᵢ|`` (per metre, the
    default: errors grow with the distance driven, whatever the step size) or constant per step.
    Returns stacked ``Gaussian`` (mean ``(T + 1, 3)``, cov ``(T + 1, 3, 3)``).
    """
    d = jnp.asarray(distances)
    dth = jnp.asarray(turns).astype(d.dtype)
    q = jnp.diag(
        jnp.stack([jnp.asarray(sigma_distance, d.dtype), jnp.asarray(sigma_turn, d.dtype)]) ** 2
    )
    scale = jnp.abs(d) if distance_proportional else jnp.ones_like(d)
    Q = scale[:, None, None] * q[None]
    if initial is None:
        initial = filters.Gaussian(mean=jnp.zeros(3, d.dtype), cov=jnp.zeros((3, 3), d.dtype))
    return filters.dead_reckon(turn_drive_motion, initial, jnp.stack([d, dth], axis=-1), Q)
