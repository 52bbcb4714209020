"""Systematic (low-variance) resampling, applied only when the effective sample size is low."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, Int

from .._types import PRNGKey
from ._particles import ParticleSet, effective_sample_size, normalize_log_weights


def systematic_resample(
    log_weights: Float[ArrayLike, " num_particles"], *, key: PRNGKey
) -> Int[Array, " num_particles"]:
    """Ancestor indices of systematic (low-variance) resampling (Probabilistic Robotics, Table 4.4).

    With ``w = softmax(log_weights)``, ``C_j = sum_{i <= j} w_i`` and one uniform
    ``u ~ U[0, 1)``, the ``k``-th new particle copies ``j`` with ``C_{j-1} <= (k + u) / N < C_j``.
    Particle ``j`` is therefore copied ``floor(N C_j - u) - floor(N C_{j-1} - u)`` times: within
    ``±1`` of ``N w_j`` (never more than one off), and the indices come out sorted.

    Args:
        log_weights: unnormalised log-weights (``-inf`` = weight 0; at least one must be finite).
        key: PRNG key of the single uniform offset.

    Returns:
        ``(N,)`` int32 indices into the particle set.

    Not differentiable: it passes no gradient to the weights. Static arguments: none (``N`` is a
    shape). Batch: ``jax.vmap(lambda lw, k: systematic_resample(lw, key=k))(LW, keys)``.
    """
    lw = jnp.asarray(log_weights)
    if lw.ndim != 1 or lw.shape[0] < 1:
        raise ValueError(f"log_weights must be 1D with at least one entry, got shape {lw.shape}")
    if not jnp.issubdtype(lw.dtype, jnp.floating):
        lw = lw.astype(jnp.zeros(()).dtype)
    n = lw.shape[0]
    w = jnp.exp(normalize_log_weights(lw))
    cdf = jnp.cumsum(w)
    cdf = cdf / cdf[-1]  # exact 1 at the end: every position finds an ancestor
    u = jr.uniform(key, (), lw.dtype)
    positions = (jnp.arange(n, dtype=lw.dtype) + u) / float(n)
    idx = jnp.searchsorted(cdf, positions, side="right")
    return jnp.minimum(idx, n - 1).astype(jnp.int32)


def resample(
    particles: ParticleSet, *, key: PRNGKey, threshold: float = 0.5
) -> tuple[ParticleSet, Array]:
    """Resample when ``N_eff < threshold * N`` (a ``lax.cond``); otherwise return the set unchanged.

    Resampling gathers poses, grids and trajectories with :func:`systematic_resample`'s indices
    and resets the log-weights to uniform ``-log N``; ``num_resamples`` counts it. With
    ``N_eff >= threshold * N`` the set (weights included) is returned as is.

    Args:
        particles: the set, log-weights normalised or not.
        key: PRNG key of the resampling.
        threshold: the fraction of ``N`` below which ``N_eff`` triggers resampling (static;
            ``0.5`` is the usual ``N/2`` rule, GMapping's ``resampleThreshold``).

    Returns:
        ``(particles, resampled)``, ``resampled`` a boolean scalar.

    Not differentiable in the weights. Static arguments: ``threshold``.
    """
    threshold = float(threshold)
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    n = particles.num_particles
    lw = particles.log_weights
    do = effective_sample_size(lw) < threshold * n

    def yes(p: ParticleSet) -> ParticleSet:
        idx = systematic_resample(p.log_weights, key=key)
        return ParticleSet(
            poses=p.poses[idx],
            log_weights=jnp.full_like(p.log_weights, -jnp.log(jnp.asarray(float(n), lw.dtype))),
            grids=p.grids[idx],
            trajectories=p.trajectories[idx],
            step_index=p.step_index,
            num_resamples=p.num_resamples + 1,
            motion_since_update=p.motion_since_update,
        )

    def no(p: ParticleSet) -> ParticleSet:
        return p

    return jax.lax.cond(do, yes, no, particles), do
