"""A differentiable particle-filter log-likelihood for fitting a sensor-model parameter.

Particle-filter localization on a known landmark map (odometry-increment motion, range-bearing
sensor with known ids). Its log marginal likelihood estimate ``log Ẑ`` is differentiated with the
estimator of Ścibior & Wood (2021), "Differentiable particle filtering without modifying the
forward pass": resampling draws ancestors from the stop-gradient weights, and each new particle
carries the log-weight ``−log N + ℓ_a − stop_gradient(ℓ_a)`` (``ℓ_a`` the normalised log-weight of
its ancestor). The forward values are exactly those of the ordinary filter (the extra term is
zero); the gradient picks up the score ``∇ℓ_a`` of every ancestor choice, so ``∇ log Ẑ`` is the
Fisher-identity estimate ``Σ_i W_T^i ∇ log p_θ(x^i_{0:T}, z_{1:T})`` along each particle's
ancestral path — consistent for ``∇ log Z`` as ``N → ∞`` (and ``∇Ẑ`` is unbiased for ``∇Z``).
Without the correction (``correction=False``: plain stop-gradient resampling) the dependence of
the resampled cloud on θ is dropped and the gradient is biased.

What is differentiated: the measurement log-likelihoods (the weights) w.r.t. the sensor σ's, and,
through the correction term, the ancestor-selection probabilities. What is not: the particles'
positions (drawn from the motion model, which does not depend on the sensor σ's — nothing to
differentiate), the ancestor indices themselves (discrete; their effect enters only by the score
term) and the decision to resample (``"ess"`` mode: a discrete test on stop-gradient weights).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, Int

from .. import geometry, models, sim
from .._types import PRNGKey


class ParticleLikelihood(eqx.Module):
    """Result of :func:`particle_log_likelihood` (arrays only).

    Fields:
        log_likelihood: ``log Ẑ = Σ_t log Σ_i W_{t−1}^i w_t^i``, the particle estimate of
            ``log p(z_{1:T} | u, θ)`` (nats).
        ess: (num_steps,) effective sample size after each weighting, before resampling.
        num_resamples: how many steps resampled.
        mean: (num_steps, 3) weighted mean pose after each update (θ by the circular mean).
    """

    log_likelihood: Float[Array, ""]
    ess: Float[Array, " num_steps"]
    num_resamples: Int[Array, ""]
    mean: Float[Array, "num_steps 3"]


def _obs_loglik(x, z, ids, valid, landmarks, sigma):
    """``Σ_slots valid · log N(z − h(x, l_id); 0, diag(σ²))``, bearing difference wrapped."""

    def one(zk, idk, vk):
        h = models.range_bearing(x, landmarks[jnp.maximum(idk, 0)])
        d = jnp.stack([zk[0] - h[0], geometry.angle_diff(zk[1], h[1])])
        ll = -0.5 * jnp.sum((d / sigma) ** 2) - jnp.sum(jnp.log(sigma)) - jnp.log(2.0 * jnp.pi)
        return jnp.where(vk & (idk >= 0), ll, jnp.zeros_like(ll))

    return jnp.sum(jax.vmap(one)(z, ids, valid))


def particle_log_likelihood(
    log_sigma_measurement: Float[Array, "2"],
    run: sim.LandmarkRun,
    *,
    key: PRNGKey,
    num_particles: int = 128,
    resample: Literal["always", "ess", "never"] = "always",
    ess_threshold: float = 0.5,
    correction: bool = True,
    init_cov: Float[Array, "3 3"] | None = None,
) -> ParticleLikelihood:
    """Bootstrap particle-filter localization of one run and its log marginal likelihood.

    Each step ``t``: ``x_i ← x_i ⊕ (u_t + w_i)``, ``w_i ~ N(0, run.odometry_cov)``
    (:func:`jaxslam.models.odometry_motion`); ``log w_i = Σ_k log N(z_k − h(x_i, m_{id_k});
    0, diag(σ_r², σ_b²))`` over the valid slots of ``run.z[t]`` (**[range, bearing]**, bearing
    residual wrapped, the map ``run.landmarks`` and ids ``run.ids`` known); ``log Ẑ +=
    logsumexp(ℓ + log w)`` with ``ℓ`` the normalised log-weights; then resampling (multinomial,
    ancestors drawn from ``stop_gradient`` weights) with the Ścibior–Wood log-weight
    ``−log N + ℓ_a − stop_gradient(ℓ_a)`` (or ``−log N`` if ``correction=False``). Particles start
    at ``N(run.poses[0], init_cov)`` (default ``diag(1e-6, 1e-6, 1e-8)``, as the EKF fit).

    Differentiable in ``log_sigma_measurement`` (``σ = exp(clip(·, −12, 6))``); see the module
    docstring for what the gradient is. With ``resample="never"`` the particles do not depend on
    σ at all and ``jax.grad`` is the exact derivative of the estimate for the given ``key``.

    Static: ``num_particles``, ``resample``, ``ess_threshold``, ``correction`` and the shapes.
    Batch: ``jax.vmap(lambda r, k: particle_log_likelihood(s, r, key=k))(runs, keys)``.

    Args:
        log_sigma_measurement: (2,) log standard deviations ``[log σ_range (m), log σ_bearing
            (rad)]``.
        run: one :class:`jaxslam.sim.LandmarkRun` (no batch axis).
        key: PRNG key of the motion noise and the resampling.
        num_particles: N.
        resample: ``"always"`` (every step), ``"ess"`` (when ``N_eff < ess_threshold · N``) or
            ``"never"`` (sequential importance sampling).
        ess_threshold: the fraction of N for ``"ess"``.
        correction: add the score-function term at resampling (Ścibior & Wood); ``False`` is
            plain stop-gradient resampling (biased gradient; for comparison).
        init_cov: (3, 3) covariance of the initial particle cloud around ``run.poses[0]``.

    Returns:
        A :class:`ParticleLikelihood`.
    """
    if resample not in ("always", "ess", "never"):
        raise ValueError(f"resample: expected 'always', 'ess' or 'never', got {resample!r}")
    if not isinstance(num_particles, int) or num_particles < 1:
        raise ValueError(f"num_particles: expected a positive int, got {num_particles!r}")
    if not 0.0 < float(ess_threshold) <= 1.0:
        raise ValueError(f"ess_threshold: expected a fraction in (0, 1], got {ess_threshold}")
    lsm = jnp.asarray(log_sigma_measurement)
    if lsm.shape != (2,) or not jnp.issubdtype(lsm.dtype, jnp.floating):
        raise ValueError(
            f"log_sigma_measurement: expected a float (2,) array [log σ_range, log σ_bearing], "
            f"got shape {lsm.shape} dtype {lsm.dtype}"
        )
    dtype = run.poses.dtype
    sigma = jnp.exp(jnp.clip(lsm, -12.0, 6.0)).astype(dtype)
    n = num_particles
    log_n = jnp.log(jnp.asarray(float(n), dtype))
    if init_cov is None:
        init_cov = jnp.diag(jnp.array([1e-6, 1e-6, 1e-8], dtype=dtype))
    L0 = jnp.linalg.cholesky(jnp.asarray(init_cov, dtype))
    LQ = jnp.linalg.cholesky(run.odometry_cov.astype(dtype))
    k0, k_run = jr.split(key)
    x = run.poses[0][None, :] + jr.normal(k0, (n, 3), dtype) @ L0.T
    lw = jnp.full((n,), -log_n)  # normalised log-weights ℓ
    steps = jnp.arange(run.odometry.shape[0])

    def step(carry, t):
        x, lw, count = carry
        k_w, k_r = jr.split(jr.fold_in(k_run, t))
        w = jr.normal(k_w, (n, 3), dtype) @ LQ.T
        x = jax.vmap(models.odometry_motion, in_axes=(0, None, 0))(x, run.odometry[t], w)
        ll = jax.vmap(_obs_loglik, in_axes=(0, None, None, None, None, None))(
            x, run.z[t], run.ids[t], run.valid[t], run.landmarks, sigma
        )
        unnorm = lw + ll
        inc = jax.nn.logsumexp(unnorm)
        lw = unnorm - inc
        ess = jnp.exp(-jax.nn.logsumexp(2.0 * jax.lax.stop_gradient(lw)))
        W = jnp.exp(lw)
        mean = jnp.concatenate(
            [
                W @ x[:, :2],
                jnp.arctan2(W @ jnp.sin(x[:, 2]), W @ jnp.cos(x[:, 2]))[None],
            ]
        )
        if resample == "never":
            return (x, lw, count), (inc, ess, mean)
        a = jr.categorical(k_r, jax.lax.stop_gradient(lw), shape=(n,))
        la = lw[a]
        new_lw = (
            -log_n + (la - jax.lax.stop_gradient(la)) if correction else jnp.full_like(lw, -log_n)
        )
        if resample == "always":
            return (x[a], new_lw, count + 1), (inc, ess, mean)
        do = ess < ess_threshold * n
        x = jnp.where(do, x[a], x)
        lw = jnp.where(do, new_lw, lw)
        return (x, lw, count + do.astype(count.dtype)), (inc, ess, mean)

    (_, _, count), (incs, ess, mean) = jax.lax.scan(step, (x, lw, jnp.zeros((), jnp.int32)), steps)
    return ParticleLikelihood(log_likelihood=jnp.sum(incs), ess=ess, num_resamples=count, mean=mean)


def particle_nll(
    log_sigma_measurement: Float[Array, "2"],
    data: tuple[sim.LandmarkRun, PRNGKey],
    *,
    num_particles: int = 128,
    resample: Literal["always", "ess", "never"] = "always",
    correction: bool = True,
) -> Float[Array, ""]:
    """``−Σ_runs log Ẑ`` of :func:`particle_log_likelihood` over a batch: ``data = (runs, keys)``
    with a leading batch axis on both (one key per run; keep them fixed across a fit for common
    random numbers). A ``loss(params, data)`` for :func:`jaxslam.fitting.gradient_descent`.

    Static: ``num_particles``, ``resample``, ``correction``.
    """
    runs, keys = data

    def one(run, k):
        return particle_log_likelihood(
            log_sigma_measurement,
            run,
            key=k,
            num_particles=num_particles,
            resample=resample,
            correction=correction,
        ).log_likelihood

    return -jnp.sum(jax.vmap(one)(runs, keys))
