"""Heading from a biased gyro with zero-velocity updates (ZUPT) while the robot stands still."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import filters, geometry


def gyro_motion(x: Float[ArrayLike, "4"], u: Float[ArrayLike, "4"], w: Float[ArrayLike, "3"]):
    """State ``(x, y, θ, b)`` with gyro bias ``b``; ``u = (d, ω_meas, dt, stationary)``; noise
    ``w = (w_d, w_g, w_b)``. Moving (``stationary = 0``): ``θ' = θ + (ω_meas − b − w_g) dt``, then
    drive ``d + w_d`` along ``θ'``. Stationary (``1``): the robot does not turn, so the gyro is
    not integrated (zero velocity) and only the bias random-walks: ``b' = b + w_b``.
    """
    x, u, w = jnp.asarray(x), jnp.asarray(u), jnp.asarray(w)
    moving = 1.0 - u[3]
    th = x[2] + moving * (u[1] - x[3] - w[1]) * u[2]
    d = moving * (u[0] + w[0])
    return jnp.stack(
        [x[0] + d * jnp.cos(th), x[1] + d * jnp.sin(th), geometry.wrap_angle(th), x[3] + w[2]]
    )


def gyro_noise(u: Float[ArrayLike, "4"], sigma_d: float, sigma_g: float, sigma_b: float) -> Array:
    """``Q = diag(σ_d² |d|, σ_g² / dt, σ_b² dt)``: distance noise per metre; gyro white noise of
    density ``σ_g`` (rad/s/√Hz) — an angle error of variance ``σ_g² dt`` per step; bias random walk
    ``σ_b`` (rad/s/√s)."""
    u = jnp.asarray(u)
    dt = jnp.maximum(u[2], 1e-12)
    return jnp.diag(
        jnp.stack([sigma_d**2 * jnp.abs(u[0]) + 1e-12, sigma_g**2 / dt, sigma_b**2 * dt])
    )


def zupt_step(
    belief: filters.Gaussian,
    u: Float[ArrayLike, "4"],
    *,
    sigma_d: float,
    sigma_g: float,
    sigma_b: float,
    zupt: bool = True,
) -> filters.Gaussian:
    """One step of gyro dead reckoning with a zero-velocity update.

    Predict with :func:`gyro_motion`. When ``u[3] = 1`` (stationary) and ``zupt``, the gyro
    reading is a measurement of the bias alone — the true rate is zero: ``ω_meas = b + v``,
    ``v ~ N(0, σ_g² / dt)`` — applied with :func:`jaxslam.filters.update`, so the heading stops
    drifting and the bias is learnt for when the robot moves again. With ``zupt=False`` the
    stationary gyro is integrated like any other reading (``stationary`` is treated as 0).
    """
    u = jnp.asarray(u)
    stationary = u[3] * (1.0 if zupt else 0.0)
    uu = u.at[3].set(stationary)
    Q = gyro_noise(uu, sigma_d, sigma_g, sigma_b)
    b = filters.predict(gyro_motion, belief, uu, Q)
    R = jnp.reshape(sigma_g**2 / jnp.maximum(u[2], 1e-12), (1, 1))
    b, _ = filters.update(lambda x: x[3:4], b, u[1:2], R, valid=stationary > 0.5)
    return b
