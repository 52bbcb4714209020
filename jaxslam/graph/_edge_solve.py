"""The sparse loops' direct step, assembled on the host from the edges.

:func:`solve_edges` solves ``(H + λI) δ = −g`` for ``H = Σ_e JᵀJ`` and ``g = Σ_e Jᵀr`` of the
edges' whitened residuals and Jacobian blocks (plus a few diagonal terms: the gauge prior, the
identity of padded poses), as :func:`._sparse.normal_equations` followed by
:func:`._sparse._solve_direct` would, except that the sums over the edges run on the host,
inside the callback that factorises: a numba kernel (the ``fast`` extra) adds each edge's blocks
straight into the block Cholesky's factor storage. In XLA the normal equations were the largest
part of a batched step after the Jacobians (their products and segment sums over ``(batch,
edges, 3, 3)`` arrays; about a quarter of a 64-copy FR079 solve, 2026-12-21). The solvers use
this path only when numba is installed; without it they assemble in JAX as before.

The Jacobians still come from ``jax.jacfwd`` in the caller; this module only sums their products.
Not differentiable (a host callback on ``stop_gradient`` inputs), like the solvers that use it
(:func:`graph.solve` is differentiable).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._sparse import BlockPattern, _flat_batch, _host_solver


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
    was finite and the solve succeeded: for the block Cholesky (numba or NumPy) a factorisation
    with positive pivots, without the backward-error test (as the loops' ``check=False``
    solves; see :func:`._sparse._solve_direct`); for CHOLMOD and SuperLU their own test, as in
    :func:`._sparse.solve_direct`. ``δ = 0`` and ``gᵀδ = 0`` where not ``ok``.

    Host (like :func:`._sparse.solve_direct`): under ``vmap`` the whole batch in one call, the
    stopped members left out. The numba kernel assembles every system into the block
    Cholesky's storage (:meth:`._block_kernels.Schedule.assemble`); a batch is then factorised
    there (chunked and threaded as ``_BlockCholesky.solve_batch``; a batch of one too), a
    single system with the numba single-system kernels. Another backend
    (``JAXSLAM_BLOCK_CHOLESKY=numpy`` for a batch, ``JAXSLAM_HOST_SOLVER=cholespy|superlu`` for
    a single system) gets the assembled blocks unpacked into the pattern's layout. Needs numba
    (see ``_block_kernels.importable``).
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
        lead, flat = _flat_batch(ops, _CORE)
        B = int(np.prod(lead))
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
    """The host's part: ``(x (B, N, 3), gᵀx (B,), ok (B,))`` for ``ops`` with a leading batch
    axis (``B = 1`` when not ``batched``)."""
    from . import _block_kernels

    bc = pattern.block_cholesky()
    sched = bc.schedule()
    if batched and _block_kernels.available():
        return sched.solve_edges_batch(*ops[:4], add_idx, *ops[4:])
    if not batched and _host_solver() == "block":
        return sched.solve_edges_part(add_idx, *ops)
    # the NumPy block Cholesky (JAXSLAM_BLOCK_CHOLESKY=numpy), CHOLMOD or SuperLU: the same
    # assembly, unpacked into the pattern's layout
    W, g = sched.assemble(*ops[:4], add_idx, *ops[4:])
    diag, off = sched.unpack(W)
    if batched:
        x, _, ok = bc.solve_batch(diag, off, -g, None, False)
    else:
        x, _, ok = pattern.host_direct().solve_many(diag[0], off[0], -g, None, False)
    x = np.where(ok[:, None, None], x, 0.0)
    gd = np.sum(np.where(ok[:, None, None], g, 0.0) * x, axis=(1, 2))  # g may be NaN
    return x, gd, ok
