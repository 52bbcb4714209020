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


@jax.custom_batching.custom_vmap
def _permute_maps(grids: Array, idx: Array, extent: Array) -> Array:
    """``grids[idx]`` for a non-decreasing ``idx``, in place, copying only rows ``r0:r1`` and
    columns ``c0:c1`` of each moved map (``extent``; every map is 0 outside it, so the rest of
    the copy is the same zeros). See :func:`_permute_rows` for the order of the copies.

    The box is copied in static ``(64, 256)`` tiles (fewer where the grid is smaller), the last
    tile of a row or column shifted back to stay inside the grid (an overlap copies the same
    values twice)."""
    _, h, w = grids.shape
    th, tw = min(64, h), min(256, w)
    r0, r1, c0, c1 = (extent[i].astype(jnp.int32) for i in range(4))
    nr = jnp.where(r1 > r0, (r1 - r0 + th - 1) // th, 0)
    nc = jnp.where(c1 > c0, (c1 - c0 + tw - 1) // tw, 0)

    def copy(a, src, dst):
        src, dst = src.astype(jnp.int32), dst.astype(jnp.int32)

        def tile(t, a):
            i, j = t // nc, t % nc
            rs = jnp.minimum(r0 + i * th, h - th).astype(jnp.int32)
            cs = jnp.minimum(c0 + j * tw, w - tw).astype(jnp.int32)
            block = jax.lax.dynamic_slice(a, (src, rs, cs), (1, th, tw))
            return jax.lax.dynamic_update_slice(a, block, (dst, rs, cs))

        return jax.lax.fori_loop(0, nr * nc, tile, a)

    return _permute_rows((grids,), idx, copy=copy)[0]


@_permute_maps.def_vmap
def _permute_maps_batched(axis_size, in_batched, grids, idx, extent):
    """Under ``vmap``, whole maps are copied (the extent is not used). The loops' trip counts
    differ between the batch's members there, and a batched loop selects its whole carry, all
    maps of all members, at every trip: once per moved map is the least."""
    del extent
    g_b, i_b, _ = in_batched
    grids = grids if g_b else jnp.broadcast_to(grids, (axis_size, *grids.shape))
    idx = idx if i_b else jnp.broadcast_to(idx, (axis_size, *idx.shape))
    out = jax.vmap(lambda g, i: _permute_rows((g,), i)[0])(grids, idx)
    return out, True


def _copy_row(a: Array, src: Array, dst: Array) -> Array:
    return jax.lax.dynamic_update_index_in_dim(
        a, jax.lax.dynamic_index_in_dim(a, src, 0, keepdims=True), dst, 0
    )


def _permute_rows(arrays: tuple[Array, ...], idx: Array, *, copy=_copy_row) -> tuple[Array, ...]:
    """``a[idx]`` for each array (rows = first axis), in place, for a non-decreasing ``idx``.

    Only the rows with ``idx[k] != k`` are copied, one ``dynamic_update_slice`` each in two
    ``while_loop``s over the moved rows: first the rows with ``idx[k] > k`` in ascending ``k``,
    then those with ``idx[k] < k`` in descending ``k``. For non-decreasing ``idx`` no copy reads
    a row that an earlier copy overwrote (a row ``j`` read by a later copy of the ascending pass
    has ``j > k`` for every ``k`` written so far; in the descending pass ``j < k``; and a row
    written by one pass is never read by the other). A gather ``a[idx]`` would instead copy every
    row into a new buffer (the maps of all particles: 77 MB for 30 particles of 800 x 800 cells).
    ``copy(a, src, dst)`` copies row ``src`` of ``a`` onto row ``dst`` (default: the whole row).
    """
    n = idx.shape[0]
    k = jnp.arange(n, dtype=idx.dtype)
    up, down = idx > k, idx < k
    order_up = jnp.argsort(jnp.where(up, k, n + k), stable=True)  # moved rows first, ascending
    order_down = jnp.argsort(jnp.where(down, -k, n + k), stable=True)  # then descending

    def copy_rows(order, count, arrays):
        def body(i, arrs):
            dst = order[i]
            src = idx[dst]
            return tuple(copy(a, src, dst) for a in arrs)

        return jax.lax.fori_loop(0, count, body, arrays)

    arrays = copy_rows(order_up, jnp.sum(up), arrays)
    return copy_rows(order_down, jnp.sum(down), arrays)


def resample(
    particles: ParticleSet, *, key: PRNGKey, threshold: float = 0.5
) -> tuple[ParticleSet, Array]:
    """Resample when ``N_eff < threshold * N``; otherwise return the set unchanged.

    Resampling copies poses, grids and trajectories with :func:`systematic_resample`'s indices
    and resets the log-weights to uniform ``-log N``; ``num_resamples`` counts it. With
    ``N_eff >= threshold * N`` the set (weights included) is returned as is. The grids and
    trajectories are permuted in place, copying only the particles that are replaced (no
    ``lax.cond``, no full copy of the maps; see ``_permute_rows``), and of a replaced map only
    its part inside ``particles.extent`` (the rest is 0 in every map; under ``vmap`` whole maps,
    see ``_permute_maps_batched``).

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
    return _resample_if(particles, jnp.ones((), bool), key=key, threshold=threshold)


def _resample_if(
    particles: ParticleSet,
    allowed: Array,
    *,
    key: PRNGKey,
    threshold: float,
    score_correction: bool = False,
) -> tuple[ParticleSet, Array]:
    """:func:`resample`, and only where the boolean scalar ``allowed`` is true.

    ``score_correction``: the new log-weights are ``-log N + ℓ_a - stop_gradient(ℓ_a)`` (the
    Ścibior–Wood term, exactly 0 in value; ``ℓ`` the normalised log-weights) instead of
    ``-log N``, so that gradients of later weights carry the score of the ancestor choice."""
    n = particles.num_particles
    lw = particles.log_weights
    do = allowed & (effective_sample_size(lw) < threshold * n)
    idx = jnp.where(do, systematic_resample(lw, key=key), jnp.arange(n, dtype=jnp.int32))
    grids = _permute_maps(particles.grids, idx, particles.extent)
    (trajectories,) = _permute_rows((particles.trajectories,), idx)
    uniform = jnp.full_like(lw, -jnp.log(jnp.asarray(float(n), lw.dtype)))
    if score_correction:
        la = normalize_log_weights(lw)[idx]
        # an ancestor has weight > 0, so ``la`` is finite; the guard keeps a NaN out regardless
        la = jnp.where(jnp.isfinite(la), la, jnp.zeros_like(la))
        uniform = uniform + (la - jax.lax.stop_gradient(la))
    out = ParticleSet(
        poses=particles.poses[idx],
        log_weights=jnp.where(do, uniform, lw),
        grids=grids,
        trajectories=trajectories,
        step_index=particles.step_index,
        num_resamples=particles.num_resamples + do.astype(particles.num_resamples.dtype),
        motion_since_update=particles.motion_since_update,
        extent=particles.extent,
    )
    return out, do
