"""The sparse loops' direct step assembled on the host from the edges.

:func:`solve_edges` solves ``(H + λI) δ = −g`` for ``H = Σ_e JᵀJ`` and ``g = Σ_e Jᵀr`` of the
edges' whitened residuals and Jacobian blocks (plus a few extra diagonal terms: the gauge prior,
the identity of padded poses), like :func:`._sparse.normal_equations` followed by
:func:`._sparse._solve_direct`, except that the sums over edges run on the host, inside the
callback that factorises: with ``numba`` (the ``fast`` extra) straight into the block Cholesky's
factor storage. In XLA the normal equations were the largest part of a batched step after the
Jacobians: its products and segment sums over ``(batch, edges, 3, 3)`` arrays (about a quarter of
a 64-copy FR079 solve, 2026-12-21), where the compiled loop adds each edge's blocks in place.

The Jacobians still come from ``jax.jacfwd`` in the caller; this module only sums their products.
Not differentiable (a host callback with ``stop_gradient`` inputs): the solvers that use it are
not differentiable either (:func:`graph.solve` is).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._sparse import BlockPattern, _host_solver


class EdgeSystem(eqx.Module):
    """A linearised least-squares problem on a :class:`BlockPattern`, by edges.

    ``H = Σ_e JᵀJ`` and ``g = Σ_e Jᵀr`` over the edges with ``mask`` (as
    :func:`._sparse.normal_equations`: an ``i == j`` edge adds ``(J_i + J_j)ᵀ(J_i + J_j)``;
    masked edges add nothing, whatever their values), plus ``add_H[k]``, ``add_g[k]`` at pose
    ``add_idx[k]`` (distinct, static), and an identity block with a zero gradient at each pose
    with ``fixed`` (padding: its step is exactly zero)."""

    r: Float[Array, "num_edges 3"]
    J_i: Float[Array, "num_edges 3 3"]
    J_j: Float[Array, "num_edges 3 3"]
    mask: Bool[Array, " num_edges"]
    add_H: Float[Array, "num_add 3 3"]
    add_g: Float[Array, "num_add 3"]
    fixed: Bool[Array, " num_poses"]
    pattern: BlockPattern = eqx.field(static=True)
    add_idx: tuple[int, ...] = eqx.field(static=True)


#: trailing (per-problem) dimensions of the callback's operands, in order
_CORE = (2, 3, 3, 1, 3, 2, 1, 0, 0)


def solve_edges(
    sys: EdgeSystem, lam: Array, skip: Array
) -> tuple[Float[Array, "num_poses 3"], Array, Array]:
    """``(δ, gᵀδ, ok)`` with ``(H + λI) δ = −g`` for the system ``sys`` (``λ = lam``, a traced
    scalar; 0 for Gauss-Newton). ``skip`` (a traced boolean) returns ``δ = 0``, ``gᵀδ = 0`` and
    ``ok`` without a factorisation (the loops' stopped members). ``ok``: the assembled system
    was finite and its Cholesky completed with positive pivots (no backward-error test, as the
    loops' ``check=False`` solves; see :func:`._sparse._solve_direct`); ``δ = 0`` where not.

    Host (like :func:`._sparse.solve_direct`): under ``vmap`` the whole batch in one call; with
    the numba kernels available the batch is assembled into the block Cholesky's storage and
    factorised there (chunked and threaded as ``_BlockCholesky.solve_batch``); a single system
    uses the backend of ``JAXSLAM_HOST_SOLVER`` (the numba single-system kernels by default).
    Otherwise the blocks are summed in NumPy and solved as :func:`._sparse.solve_direct` does.
    """
    pattern, N = sys.pattern, sys.pattern.num_poses
    dt = sys.r.dtype
    _host_solver()  # a bad JAXSLAM_HOST_SOLVER: an error here, at trace time
    shapes = (
        jax.ShapeDtypeStruct((N, 3), dt),
        jax.ShapeDtypeStruct((), dt),
        jax.ShapeDtypeStruct((), jnp.bool_),
    )
    add_idx = np.asarray(sys.add_idx, np.int64)

    def cb(*ops):
        ops = [np.asarray(a) for a in ops]
        lead = np.broadcast_shapes(*(a.shape[: a.ndim - k] for a, k in zip(ops, _CORE)))
        B = int(np.prod(lead))
        flat = [
            np.broadcast_to(a, lead + a.shape[a.ndim - k :]).reshape((B,) + a.shape[a.ndim - k :])
            for a, k in zip(ops, _CORE)
        ]
        skip = flat.pop().astype(bool)
        live = np.flatnonzero(~skip)
        if live.size == B:
            x, gd, ok = _host_solve(pattern, add_idx, flat, batched=lead != ())
        else:
            x, gd, ok = np.zeros((B, N, 3)), np.zeros(B), np.ones(B, bool)
            if live.size:
                sub = [a[live] for a in flat]
                x[live], gd[live], ok[live] = _host_solve(pattern, add_idx, sub, batched=True)
        return (
            x.astype(dt).reshape(lead + (N, 3)),
            gd.astype(dt).reshape(lead),
            ok.reshape(lead),
        )

    s = jax.lax.stop_gradient(sys)
    ops = (s.r, s.J_i, s.J_j, s.mask, s.add_H, s.add_g, s.fixed, jnp.asarray(lam, dt), skip)
    x, gd, ok = jax.pure_callback(cb, shapes, *ops, vmap_method="expand_dims")
    return x, gd, ok


def _host_solve(pattern: BlockPattern, add_idx: np.ndarray, ops, *, batched: bool):
    from . import _block_kernels

    r, Ji, Jj, mask, add_H, add_g, fixed, lam = ops
    fast = _block_kernels.available() if batched else _host_solver() == "block"
    if fast:
        bc = pattern.block_cholesky()
        with pattern._lock:
            if bc._schedule is None:
                bc._schedule = _block_kernels.Schedule(bc)
        sched = bc._schedule
        if batched:
            return sched.solve_edges_batch(r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam)
        f64 = lambda a: np.ascontiguousarray(a, np.float64)
        b_ = lambda a: np.ascontiguousarray(a, np.bool_)
        return sched._edges_part(
            f64(r), f64(Ji), f64(Jj), b_(mask), f64(add_H), f64(add_g), b_(fixed), f64(lam), add_idx
        )
    diag, off, g = assemble_numpy(pattern, r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam)
    if batched:
        x, _, ok = pattern.block_cholesky().solve_batch(diag, off, -g, None, False)
    else:
        x, _, ok = pattern.host_direct().solve_many(diag[0], off[0], -g, None, False)
    x = np.where(ok[:, None, None], x, 0.0)
    gd = np.sum(np.where(ok[:, None, None], g, 0.0) * x, axis=(1, 2))  # g may be NaN
    return x, gd, ok


def _segment_sum(vals: np.ndarray, ids: np.ndarray, n: int) -> np.ndarray:
    """``out[b, s] = Σ_{e: ids[e] = s} vals[b, e]`` for ``vals (B, E, ...)``, by bincounts."""
    B, E = vals.shape[:2]
    tail = vals.shape[2:]
    v = vals.reshape(B, E, -1)
    flat = (np.arange(B)[:, None] * n + np.asarray(ids, np.int64)[None, :]).ravel()
    cols = range(v.shape[2])
    out = [np.bincount(flat, weights=v[:, :, q].ravel(), minlength=B * n) for q in cols]
    return np.stack(out, -1).reshape((B, n) + tail)


def assemble_numpy(pattern, r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam):
    """The NumPy assembly of a batch (leading axis ``B``) of edge systems: ``(diag (B, N, 3,
    3), off (B, P, 3, 3), g (B, N, 3))`` of ``H + λI`` in the pattern's layout (the oracle of
    the numba kernels' assembly, and the host path without them)."""
    N, P = pattern.num_poses, pattern.num_pairs
    m = np.asarray(mask, bool)
    if not m.all():  # masked edges add nothing, whatever their values
        r = np.where(m[..., None], r, 0.0)
        Ji = np.where(m[..., None, None], Ji, 0.0)
        Jj = np.where(m[..., None, None], Jj, 0.0)
    ei, ej = np.asarray(pattern.edge_i, np.int64), np.asarray(pattern.edge_j, np.int64)
    same = (ei == ej)[None, :, None, None]
    if same.any():  # i == j edges: one diagonal block of J_i + J_j
        Ji, Jj = np.where(same, Ji + Jj, Ji), np.where(same, 0.0, Jj)
    # matmul, not einsum: 4x faster on (64, 1217, 3, 3) stacks
    JtJ = lambda A, C: np.matmul(np.swapaxes(A, -1, -2), C)
    Jtr = lambda A: np.matmul(np.swapaxes(A, -1, -2), r[..., None])[..., 0]
    ids = np.concatenate([ei, ej])
    diag = _segment_sum(np.concatenate([JtJ(Ji, Ji), JtJ(Jj, Jj)], 1), ids, N)
    g = _segment_sum(np.concatenate([Jtr(Ji), Jtr(Jj)], 1), ids, N)
    Hij = JtJ(Ji, Jj)
    Hup = np.where((ei > ej)[None, :, None, None], np.swapaxes(Hij, -1, -2), Hij)
    off = _segment_sum(Hup, np.asarray(pattern.edge_pair, np.int64), P + 1)[:, :P]
    diag[:, add_idx] += add_H
    g[:, add_idx] += add_g
    fixed = np.asarray(fixed, bool)
    d = np.arange(3)
    diag[:, :, d, d] += fixed[..., None] + np.asarray(lam, np.float64)[:, None, None]
    g[fixed] = 0.0
    return diag, off, g
