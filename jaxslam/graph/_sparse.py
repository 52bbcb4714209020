"""Block-sparse normal equations of SE(2) pose graphs, and their linear solves.

A pose graph with ``num_poses`` poses and edges ``(i_k, j_k)`` has a Gauss-Newton system
``H δ = -g`` with ``H = Jᵀ J`` and ``g = Jᵀ r`` (``r`` the whitened residuals, ``J`` their
Jacobian). ``H`` is made of 3x3 blocks: one diagonal block per pose and one off-diagonal block per
unique unordered pair ``{i, j}`` of the edges. That *pattern* depends only on the edge indices, so
it is computed once on the host (:class:`BlockPattern`, NumPy) and reused by every assembly,
matvec and solve under ``jit``/``vmap``; only the block values are traced.

Vectors (``g``, ``b``, ``x``, ``v``) have shape ``(num_poses, 3)``, one row per pose in the order
``(x, y, θ)`` of the pose tangent.

Solvers:
- :func:`solve_pcg`: preconditioned conjugate gradient in JAX (``lax.while_loop``, block-Jacobi
  preconditioner), jit/vmap/grad-able.
- :func:`solve_direct`: a sparse direct factorisation on the host through ``jax.pure_callback``:
  the block Cholesky of :class:`_BlockCholesky` (ordering, fill and elimination-tree levels
  computed once per pattern) compiled with the optional ``numba`` (the ``fast`` extra), else
  CHOLMOD through the optional ``cholespy``, else SciPy's SuperLU on a scalar layout computed
  once per pattern (``JAXSLAM_HOST_SOLVER`` picks one). The last factorisation is reused by the
  adjoint solve of a gradient. SciPy is imported lazily (only this solver needs it). Under
  ``jax.vmap`` the host gets the whole batch in one call and factorises it with the block
  Cholesky vectorised across the batch.

Both go through ``jax.lax.custom_linear_solve`` (symmetric), so derivatives are implicit: the
tangent/adjoint of ``x = H⁻¹ b`` is another solve with the same ``H`` (``x̄ ↦ b̄ = H⁻¹ x̄``,
``H̄ = -b̄ xᵀ``), never a differentiation of the iterations; forward and reverse mode both work.
"""

import hashlib
import threading
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

# --------------------------------------------------------------------------------------------
# The pattern (host, NumPy, static)
# --------------------------------------------------------------------------------------------


class BlockPattern:
    """The fixed 3x3-block sparsity pattern of ``H = JᵀJ`` for edges ``(i, j)`` (host object).

    Blocks: the ``num_poses`` diagonal blocks, and one off-diagonal block per unique unordered
    pair ``{i, j}`` with ``i ≠ j`` (stored as the upper block ``(rows[p], cols[p])`` with
    ``rows[p] < cols[p]``; the lower block is its transpose). Repeated edges share a block;
    an edge with ``i == j`` only touches a diagonal block. Masked edges are in the pattern too
    (the mask is a traced value; their blocks are then zero).

    Build it once on the host per graph topology, ``BlockPattern(i, j, num_poses)``, and pass it
    to :func:`normal_equations`. It is hashable by content (two patterns built from the same
    ``(i, j, num_poses)`` are equal), so it is a static argument of ``jit``: a new pattern
    recompiles, new values do not.

    Attributes (read-only NumPy ``int32``):
        num_poses, num_pairs, num_edges: sizes.
        rows, cols: ``(num_pairs,)`` block coordinates, ``rows < cols``, sorted.
        edge_i, edge_j: ``(num_edges,)`` the edges' pose indices, as given.
        edge_pair: ``(num_edges,)`` the pair of each edge, ``num_pairs`` for an ``i == j`` edge.
    """

    def __init__(self, i: Int[ArrayLike, " num_edges"], j: Int[ArrayLike, " num_edges"], num_poses):
        i = np.asarray(i)
        j = np.asarray(j)
        if isinstance(num_poses, bool) or not isinstance(num_poses, int | np.integer):
            raise TypeError(f"num_poses must be an int, got {type(num_poses).__name__}")
        num_poses = int(num_poses)
        if num_poses < 1:
            raise ValueError(f"num_poses must be >= 1, got {num_poses}")
        for name, a in (("i", i), ("j", j)):
            if a.ndim != 1:
                raise ValueError(f"{name} must be a 1-D array of pose indices, got shape {a.shape}")
            if a.size and not np.issubdtype(a.dtype, np.integer):
                raise TypeError(f"{name} must hold integer pose indices, got dtype {a.dtype}")
            if a.size and (a.min() < 0 or a.max() >= num_poses):
                bad = int(np.flatnonzero((a < 0) | (a >= num_poses))[0])
                raise ValueError(
                    f"{name}[{bad}] = {int(a[bad])} is not a pose index in [0, {num_poses})"
                )
        if i.shape != j.shape:
            raise ValueError(f"i and j must have the same shape, got {i.shape} and {j.shape}")
        i = i.astype(np.int64)
        j = j.astype(np.int64)
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        off = lo != hi
        keys = lo[off] * num_poses + hi[off]
        uniq, inv = np.unique(keys, return_inverse=True)
        num_pairs = int(uniq.size)
        edge_pair = np.full(i.shape, num_pairs, dtype=np.int64)
        edge_pair[off] = inv.reshape(-1)

        def ro(a):
            a = np.ascontiguousarray(a, dtype=np.int32)
            a.setflags(write=False)
            return a

        self.num_poses = num_poses
        self.num_pairs = num_pairs
        self.num_edges = int(i.size)
        self.rows = ro(uniq // num_poses)
        self.cols = ro(uniq % num_poses)
        self.edge_i = ro(i)
        self.edge_j = ro(j)
        self.edge_pair = ro(edge_pair)
        h = hashlib.sha1()
        h.update(np.int64(num_poses).tobytes())
        h.update(self.edge_i.tobytes())
        h.update(self.edge_j.tobytes())
        self._digest = h.hexdigest()
        self._host: _HostDirect | None = None
        self._chol: _BlockCholesky | None = None
        self._lock = threading.Lock()

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other) -> bool:
        return isinstance(other, BlockPattern) and other._digest == self._digest

    def __repr__(self) -> str:
        return (
            f"BlockPattern(num_poses={self.num_poses}, num_edges={self.num_edges}, "
            f"num_pairs={self.num_pairs})"
        )

    @property
    def nnz(self) -> int:
        """Scalar non-zeros of the full symmetric ``H``: ``9 (num_poses + 2 num_pairs)``."""
        return 9 * (self.num_poses + 2 * self.num_pairs)

    def host_direct(self) -> "_HostDirect":
        """The host direct-solver state of this pattern (ordering, CSC layout), built once."""
        with self._lock:
            if self._host is None:
                self._host = _HostDirect(self)
            return self._host

    def block_cholesky(self) -> "_BlockCholesky":
        """The symbolic block Cholesky of this pattern (ordering, fill, levels), built once."""
        with self._lock:
            if self._chol is None:
                self._chol = _BlockCholesky(self)
            return self._chol


# --------------------------------------------------------------------------------------------
# The matrix and its assembly
# --------------------------------------------------------------------------------------------


class BlockSparseMatrix(eqx.Module):
    """A symmetric block-sparse ``(3 num_poses) x (3 num_poses)`` matrix on a :class:`BlockPattern`.

    ``H[3a:3a+3, 3a:3a+3] = diag[a]``; ``H[3r:3r+3, 3c:3c+3] = off[p]`` and the ``(c, r)`` block is
    ``off[p]ᵀ`` for ``(r, c) = (pattern.rows[p], pattern.cols[p])``; other blocks are zero. The
    diagonal blocks must be symmetric for the solvers (assembly guarantees it).

    ``pattern`` is static (part of the tree structure); ``diag`` and ``off`` are traced. Batch
    problems sharing a pattern with ``jax.vmap`` over the arrays.
    """

    diag: Float[Array, "num_poses 3 3"]
    off: Float[Array, "num_pairs 3 3"]
    pattern: BlockPattern = eqx.field(static=True)

    def todense(self) -> Float[Array, "n n"]:
        """The dense ``(3 num_poses, 3 num_poses)`` matrix (small problems and tests only)."""
        p = self.pattern
        n = p.num_poses
        dt = self.diag.dtype
        H = jnp.zeros((n, n, 3, 3), dt)
        a = np.arange(n)
        H = H.at[a, a].set(self.diag)
        H = H.at[p.rows, p.cols].add(self.off)
        H = H.at[p.cols, p.rows].add(jnp.swapaxes(self.off, -1, -2))
        return jnp.transpose(H, (0, 2, 1, 3)).reshape(3 * n, 3 * n)


def _check_edges(pattern: BlockPattern, name: str, a, shape: tuple[int, ...]):
    a = jnp.asarray(a)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape} for this pattern, got {a.shape}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise TypeError(f"{name} must be a floating-point array, got dtype {a.dtype}")
    return a


def _static_segment_sum(vals: Array, ids: np.ndarray, num_segments: int) -> Array:
    """``jax.ops.segment_sum(vals, ids, num_segments)`` for static ``ids`` (a NumPy array) as
    gathers and sums, no scatter: the segments are grouped by their number of members ``d``,
    each group's members gathered as a ``(n_d, d)`` table and summed, and the groups put back in
    segment order by one more gather (empty segments read a zero row). XLA:CPU's scatter-add,
    which ``segment_sum`` lowers to, was the largest cost of assembling a vmapped batch of
    normal equations."""
    ids = np.asarray(ids, np.int64)
    order = np.argsort(ids, kind="stable")
    counts = np.bincount(ids, minlength=num_segments)[:num_segments]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    zero = jnp.zeros((1,) + vals.shape[1:], vals.dtype)
    parts, where = [zero], np.zeros(num_segments, np.int64)  # where: row of each segment
    row = 1
    for d in np.unique(counts[counts > 0]):
        segs = np.flatnonzero(counts == d)
        table = order[starts[segs][:, None] + np.arange(d)[None, :]]  # (n_d, d) member rows
        parts.append(jnp.sum(vals[table], axis=1) if d > 1 else vals[table[:, 0]])
        where[segs] = row + np.arange(segs.size)
        row += segs.size
    return jnp.concatenate(parts)[where]


def normal_equations(
    pattern: BlockPattern,
    r: Float[ArrayLike, "num_edges 3"],
    J_i: Float[ArrayLike, "num_edges 3 3"],
    J_j: Float[ArrayLike, "num_edges 3 3"],
    mask: Bool[ArrayLike, " num_edges"] | None = None,
) -> tuple[BlockSparseMatrix, Float[Array, "num_poses 3"]]:
    """Assemble ``H = JᵀJ`` (block-sparse) and ``g = Jᵀr`` of the edges' whitened residuals.

    Edge ``k`` with residual ``r_k(x_i, x_j)`` and blocks ``J_i = ∂r_k/∂x_i``, ``J_j = ∂r_k/∂x_j``
    (3x3, already whitened) adds ``J_iᵀJ_i`` to ``H_ii``, ``J_jᵀJ_j`` to ``H_jj``, ``J_iᵀJ_j`` to
    ``H_ij`` (and its transpose to ``H_ji``), ``J_iᵀr`` to ``g_i`` and ``J_jᵀr`` to ``g_j``; an
    edge with ``i == j`` adds ``(J_i + J_j)ᵀ(J_i + J_j)`` and ``(J_i + J_j)ᵀ r``. Sums over
    edges are gathers and sums on the pattern's static indices (``_static_segment_sum``). A
    masked-out edge (``mask[k] = False``) contributes nothing, whatever its values (even NaN).
    The Gauss-Newton step is ``δ = -H⁻¹ g``; ``½‖r‖²`` has gradient ``g``.

    Args:
        pattern: the :class:`BlockPattern` of the edges (static: a new pattern recompiles).
        r: ``(num_edges, 3)`` whitened residuals.
        J_i, J_j: ``(num_edges, 3, 3)`` whitened Jacobian blocks w.r.t. the edges' first and
            second pose (in the tangent coordinates the caller retracts with).
        mask: ``(num_edges,)`` booleans, ``True`` for real edges; ``None`` means all.

    Returns:
        ``(H, g)``: a :class:`BlockSparseMatrix` and ``g`` of shape ``(num_poses, 3)``.

    Example (problems sharing a pattern): ``jax.vmap(lambda r, a, b: normal_equations(pattern,
    r, a, b))(rs, J_is, J_js)``.
    """
    E = pattern.num_edges
    r = _check_edges(pattern, "r", r, (E, 3))
    J_i = _check_edges(pattern, "J_i", J_i, (E, 3, 3))
    J_j = _check_edges(pattern, "J_j", J_j, (E, 3, 3))
    dt = jnp.result_type(r, J_i, J_j)
    r, J_i, J_j = r.astype(dt), J_i.astype(dt), J_j.astype(dt)
    if mask is None:
        mask = jnp.ones((E,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (E,):
        raise ValueError(f"mask must have shape ({E},) for this pattern, got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean, got dtype {mask.dtype}")
    zero = jnp.zeros((), dt)
    r = jnp.where(mask[:, None], r, zero)
    J_i = jnp.where(mask[:, None, None], J_i, zero)
    J_j = jnp.where(mask[:, None, None], J_j, zero)

    N, P = pattern.num_poses, pattern.num_pairs
    same = pattern.edge_i == pattern.edge_j  # static
    flip = pattern.edge_i > pattern.edge_j  # static: the stored block is (j, i)
    JtJ = lambda A, B: jnp.einsum("eki,ekj->eij", A, B)
    Jtr = lambda A: jnp.einsum("eki,ek->ei", A, r)
    # i == j edges: fold J_j into J_i and drop J_j, so that only a diagonal block is touched.
    Ji = jnp.where(same[:, None, None], J_i + J_j, J_i)
    Jj = jnp.where(same[:, None, None], zero, J_j)
    diag_vals = jnp.concatenate([JtJ(Ji, Ji), JtJ(Jj, Jj)])
    diag_ids = np.concatenate([pattern.edge_i, pattern.edge_j])
    diag = _static_segment_sum(diag_vals, diag_ids, N)
    Hij = JtJ(Ji, Jj)
    Hup = jnp.where(flip[:, None, None], jnp.swapaxes(Hij, -1, -2), Hij)
    off = _static_segment_sum(Hup, pattern.edge_pair, P + 1)[:P]
    g = _static_segment_sum(jnp.concatenate([Jtr(Ji), Jtr(Jj)]), diag_ids, N)
    return BlockSparseMatrix(diag=diag, off=off, pattern=pattern), g


def assemble(
    pattern: BlockPattern,
    H_ii: Float[ArrayLike, "num_edges 3 3"],
    H_ij: Float[ArrayLike, "num_edges 3 3"],
    H_jj: Float[ArrayLike, "num_edges 3 3"],
    mask: Bool[ArrayLike, " num_edges"] | None = None,
) -> BlockSparseMatrix:
    """Assemble a symmetric block-sparse matrix from per-edge 6x6 blocks (e.g. exact Hessians).

    Edge ``k`` with the symmetric 6x6 matrix ``[[H_ii, H_ij], [H_ijᵀ, H_jj]]`` in the tangent
    coordinates of ``(x_i, x_j)`` adds ``H_ii`` to block ``(i, i)``, ``H_jj`` to ``(j, j)`` and
    ``H_ij`` to ``(i, j)`` (its transpose to ``(j, i)``); an edge with ``i == j`` adds
    ``H_ii + H_ij + H_ijᵀ + H_jj`` to its diagonal block. This is :func:`normal_equations` for
    blocks that are not of the form ``JᵀJ`` (``H_ii = J_iᵀJ_i``, ``H_ij = J_iᵀJ_j`` there), e.g.
    the exact Hessian ``JᵀJ + Σ r ∇²r`` of an edge cost. ``H_ii`` and ``H_jj`` should be
    symmetric (the result's diagonal blocks are symmetrised, ``½(D + Dᵀ)``). A masked-out edge
    contributes nothing, even with NaN values.

    Static: ``pattern``. Batch: ``jax.vmap(lambda a, b, c: assemble(pattern, a, b, c))(...)``.

    Returns:
        The :class:`BlockSparseMatrix` on ``pattern``.
    """
    E = pattern.num_edges
    H_ii = _check_edges(pattern, "H_ii", H_ii, (E, 3, 3))
    H_ij = _check_edges(pattern, "H_ij", H_ij, (E, 3, 3))
    H_jj = _check_edges(pattern, "H_jj", H_jj, (E, 3, 3))
    dt = jnp.result_type(H_ii, H_ij, H_jj)
    H_ii, H_ij, H_jj = H_ii.astype(dt), H_ij.astype(dt), H_jj.astype(dt)
    if mask is None:
        mask = jnp.ones((E,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (E,):
        raise ValueError(f"mask must have shape ({E},) for this pattern, got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean, got dtype {mask.dtype}")
    zero = jnp.zeros((), dt)
    m = mask[:, None, None]
    H_ii, H_ij, H_jj = (jnp.where(m, a, zero) for a in (H_ii, H_ij, H_jj))
    same = (pattern.edge_i == pattern.edge_j)[:, None, None]  # static
    flip = (pattern.edge_i > pattern.edge_j)[:, None, None]  # static: the stored block is (j, i)
    T = lambda a: jnp.swapaxes(a, -1, -2)
    Dii = jnp.where(same, H_ii + H_ij + T(H_ij) + H_jj, H_ii)
    Djj = jnp.where(same, zero, H_jj)
    Hij = jnp.where(same, zero, H_ij)
    N, P = pattern.num_poses, pattern.num_pairs
    diag_ids = np.concatenate([pattern.edge_i, pattern.edge_j])
    diag = _static_segment_sum(jnp.concatenate([Dii, Djj]), diag_ids, N)
    diag = 0.5 * (diag + T(diag))
    Hup = jnp.where(flip, T(Hij), Hij)
    off = _static_segment_sum(Hup, pattern.edge_pair, P + 1)[:P]
    return BlockSparseMatrix(diag=diag, off=off, pattern=pattern)


def damp(
    H: BlockSparseMatrix,
    lam: Float[ArrayLike, ""],
    *,
    mode: Literal["diag", "identity"] = "diag",
) -> BlockSparseMatrix:
    """Levenberg-Marquardt damping: ``H + λ diag(H)`` (``mode="diag"``, Marquardt's scaling by
    the scalar diagonal) or ``H + λ I`` (``mode="identity"``, Levenberg). ``mode`` is static;
    ``lam`` (≥ 0) is traced."""
    if mode not in ("diag", "identity"):
        raise ValueError(f"mode must be 'diag' or 'identity', got {mode!r}")
    lam = jnp.asarray(lam, H.diag.dtype)
    if lam.shape != ():
        raise ValueError(f"lam must be a scalar, got shape {lam.shape}")
    eye = jnp.eye(3, dtype=H.diag.dtype)
    if mode == "diag":
        d = jnp.diagonal(H.diag, axis1=-2, axis2=-1)  # (N, 3)
        add = lam * (d[:, :, None] * eye[None, :, :])
    else:
        add = lam * jnp.broadcast_to(eye, H.diag.shape)
    return eqx.tree_at(lambda m: m.diag, H, H.diag + add)


def add_prior(
    H: BlockSparseMatrix,
    g: Float[ArrayLike, "num_poses 3"],
    index: Int[ArrayLike, ""],
    r: Float[ArrayLike, "3"],
    J: Float[ArrayLike, "3 3"],
) -> tuple[BlockSparseMatrix, Float[Array, "num_poses 3"]]:
    """Add a unary (prior / gauge) factor on pose ``index``: ``H_kk += JᵀJ``, ``g_k += Jᵀr``.

    ``r`` is the prior's whitened residual and ``J`` its whitened Jacobian w.r.t. pose ``index``;
    e.g. fixing the gauge at the anchor with standard deviations ``σ``:
    ``r = (x_k - anchor) / σ`` (or the Logmap error), ``J = diag(1/σ)``. ``index`` may be traced
    (it is not checked under ``jit``; out of range raises outside of it).
    """
    g = jnp.asarray(g)
    r = jnp.asarray(r)
    J = jnp.asarray(J)
    if g.shape != (H.pattern.num_poses, 3):
        raise ValueError(f"g must have shape ({H.pattern.num_poses}, 3), got {g.shape}")
    if r.shape != (3,):
        raise ValueError(f"r must have shape (3,), got {r.shape}")
    if J.shape != (3, 3):
        raise ValueError(f"J must have shape (3, 3), got {J.shape}")
    if isinstance(index, int | np.integer) and not 0 <= index < H.pattern.num_poses:
        raise ValueError(f"index {index} is not a pose index in [0, {H.pattern.num_poses})")
    dt = H.diag.dtype
    J = J.astype(dt)
    H = eqx.tree_at(lambda m: m.diag, H, H.diag.at[index].add(J.T @ J))
    return H, g.astype(dt).at[index].add(J.T @ r.astype(dt))


def matvec(H: BlockSparseMatrix, v: Float[ArrayLike, "num_poses 3"]) -> Float[Array, "num_poses 3"]:
    """Matrix-free block-sparse product ``H v``:
    ``(H v)_a = D_a v_a + Σ_{p: r_p = a} O_p v_{c_p} + Σ_{p: c_p = a} O_pᵀ v_{r_p}``
    (two static segment sums over the pairs). No static arguments beyond the pattern."""
    p = H.pattern
    v = jnp.asarray(v)
    if v.shape != (p.num_poses, 3):
        raise ValueError(f"v must have shape ({p.num_poses}, 3), got {v.shape}")
    v = v.astype(H.diag.dtype)
    y = jnp.einsum("nij,nj->ni", H.diag, v)
    up = jnp.einsum("pij,pj->pi", H.off, v[p.cols])
    lo = jnp.einsum("pji,pj->pi", H.off, v[p.rows])
    y = y + _static_segment_sum(up, p.rows, p.num_poses)
    return y + _static_segment_sum(lo, p.cols, p.num_poses)


def block_jacobi(H: BlockSparseMatrix) -> Float[Array, "num_poses 3 3"]:
    """The block-Jacobi preconditioner: the inverses of the 3x3 diagonal blocks of ``H``.

    A diagonal block that is not positive definite (e.g. a pose that no unmasked edge touches)
    gets the identity instead, so the preconditioner is always finite and SPD."""
    D = H.diag
    eye = jnp.eye(3, dtype=D.dtype)
    L = jnp.linalg.cholesky(D)
    ok = jnp.all(jnp.isfinite(L), axis=(-2, -1)) & jnp.all(
        jnp.diagonal(L, axis1=-2, axis2=-1) > 0, axis=-1
    )
    L = jnp.where(ok[:, None, None], L, eye)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.broadcast_to(eye, D.shape), lower=True)
    Minv = jnp.swapaxes(Linv, -1, -2) @ Linv
    return jnp.where(ok[:, None, None], Minv, eye)


# --------------------------------------------------------------------------------------------
# Solves
# --------------------------------------------------------------------------------------------


class SparseSolution(eqx.Module):
    """Result of a sparse solve of ``H x = b`` (arrays only, so ``jax.jit`` can return it).

    Fields:
        x: ``(num_poses, 3)`` the solution (the last iterate when not converged; zeros when the
            direct factorisation failed).
        num_steps: CG iterations (0 for the direct solve).
        residual_norm: ``‖H x - b‖₂``.
        converged: ``True`` when the tolerance was met (CG) or the factorisation succeeded with a
            small backward error (direct; the solvers' loops skip that test, see
            ``_solve_direct``).
    """

    x: Float[Array, "num_poses 3"]
    num_steps: Int[Array, ""]
    residual_norm: Float[Array, ""]
    converged: Bool[Array, ""]


def _default_rtol(dtype) -> float:
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5


def _check_rhs(H: BlockSparseMatrix, b):
    b = jnp.asarray(b)
    if b.shape != (H.pattern.num_poses, 3):
        raise ValueError(f"b must have shape ({H.pattern.num_poses}, 3), got {b.shape}")
    if not jnp.issubdtype(b.dtype, jnp.floating):
        raise TypeError(f"b must be floating-point, got dtype {b.dtype}")
    return b.astype(H.diag.dtype)


def _pcg(H: BlockSparseMatrix, Minv, b, rtol, atol, max_steps):
    """Plain PCG iterations (not differentiated: wrapped by custom_linear_solve)."""
    dt = b.dtype
    A = lambda v: matvec(H, v)
    M = lambda v: jnp.einsum("nij,nj->ni", Minv, v)
    dot = lambda a, c: jnp.sum(a * c)
    tol = jnp.maximum(jnp.asarray(atol, dt), jnp.asarray(rtol, dt) * jnp.linalg.norm(b))
    x = jnp.zeros_like(b)
    res = b
    z = M(res)
    init = (x, res, z, dot(res, z), jnp.zeros((), jnp.int32), jnp.array(False))

    def cond(s):
        _, res, _, _, k, broke = s
        return (k < max_steps) & (jnp.linalg.norm(res) > tol) & ~broke

    def body(s):
        x, res, p, rz, k, _ = s
        Ap = A(p)
        pAp = dot(p, Ap)
        broke = ~(pAp > 0)  # H not positive definite along p (or a NaN): stop, unconverged
        alpha = rz / jnp.where(broke, jnp.ones_like(pAp), pAp)
        alpha = jnp.where(broke, jnp.zeros_like(alpha), alpha)
        x = x + alpha * p
        res = res - alpha * Ap
        z = M(res)
        rz_new = dot(res, z)
        beta = rz_new / jnp.where(rz > 0, rz, jnp.ones_like(rz))
        return x, res, z + beta * p, rz_new, k + 1, broke

    x, res, _, _, k, broke = jax.lax.while_loop(cond, body, init)
    # the recurrence residual drifts from the true one; report the true one
    true_res = jnp.linalg.norm(b - A(x))
    converged = (true_res <= 10 * tol) & ~broke & jnp.all(jnp.isfinite(x))
    return x, (k, true_res, converged)


def solve_pcg(
    H: BlockSparseMatrix,
    b: Float[ArrayLike, "num_poses 3"],
    *,
    rtol: float | None = None,
    atol: float = 0.0,
    max_steps: int = 1000,
) -> SparseSolution:
    """Solve ``H x = b`` (``H`` SPD) by conjugate gradient with the block-Jacobi preconditioner.

    Iterates from ``x = 0`` until ``‖b - H x‖ ≤ max(atol, rtol ‖b‖)`` or ``max_steps``
    (``lax.while_loop``); ``rtol`` defaults to 1e-10 in float64 and 1e-5 in float32.
    Differentiable in ``H`` and ``b`` (forward and reverse) by implicit differentiation through
    ``jax.lax.custom_linear_solve``: the adjoint is a second PCG solve with ``H``, so gradients are
    as accurate as the solves. Never raises on values: check ``converged``.

    Static arguments: ``rtol``, ``atol``, ``max_steps`` and ``H.pattern``.

    Example (a batch sharing a pattern): ``jax.vmap(solve_pcg)(H_batch, b_batch)``.
    """
    b = _check_rhs(H, b)
    if rtol is None:
        rtol = _default_rtol(b.dtype)
    if isinstance(max_steps, bool) or not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if not (rtol >= 0 and atol >= 0):
        raise ValueError(f"rtol and atol must be >= 0, got rtol={rtol}, atol={atol}")
    Minv = jax.lax.stop_gradient(block_jacobi(H))
    Hs = jax.lax.stop_gradient(H)
    x, (k, res, ok) = jax.lax.custom_linear_solve(
        lambda v: matvec(H, v),
        b,
        lambda _, rhs: _pcg(Hs, Minv, rhs, rtol, atol, max_steps),
        symmetric=True,
        has_aux=True,
    )
    return SparseSolution(x=x, num_steps=k, residual_norm=res, converged=ok)


_HOST_SOLVERS = ("block", "cholespy", "superlu")


def _host_solver() -> str:
    """The host factorisation of single systems: ``JAXSLAM_HOST_SOLVER`` if set (``block``,
    ``cholespy`` or ``superlu``), else the first available of ``block`` (the numba block
    Cholesky, the ``fast`` extra, unless ``JAXSLAM_BLOCK_CHOLESKY=numpy``), ``cholespy``
    (CHOLMOD, the ``fast`` extra) and ``superlu`` (SciPy). A requested backend that is not
    installed is a ``RuntimeError``; an unknown name a ``ValueError``."""
    import os

    from . import _block_kernels

    want = os.environ.get("JAXSLAM_HOST_SOLVER", "").strip().lower()
    if want not in ("",) + _HOST_SOLVERS:
        raise ValueError(
            f"JAXSLAM_HOST_SOLVER={want!r}: expected one of {', '.join(_HOST_SOLVERS)} (or unset)"
        )
    has_block = _block_kernels.available()
    has_cholmod = _cholespy() is not None
    if want == "block" and not has_block:
        raise RuntimeError(
            "JAXSLAM_HOST_SOLVER=block needs numba (pip install 'jaxslam[fast]') and "
            "JAXSLAM_BLOCK_CHOLESKY not set to numpy"
        )
    if want == "cholespy" and not has_cholmod:
        raise RuntimeError(
            "JAXSLAM_HOST_SOLVER=cholespy needs cholespy (pip install 'jaxslam[fast]')"
        )
    if want:
        return want
    return "block" if has_block else "cholespy" if has_cholmod else "superlu"


def _cholespy():
    """The optional ``cholespy`` module (CHOLMOD), or ``None``."""
    try:
        import cholespy
    except ImportError:
        return None
    return cholespy


class _BlockFactor:
    """A single-system block Cholesky factor (:meth:`._block_kernels.Schedule.factor_one`)."""

    def __init__(self, schedule, diag, off):
        self._s = schedule
        self._diag, self._off = diag, off
        self.W, self.ok = schedule.factor_one(diag, off)

    def solve_checked(self, b, check=True):
        """``(x, ‖Hx − b‖₂, ok)`` for one right-hand side ``b (N, 3)``
        (:meth:`._block_kernels.Schedule.solve_checked`)."""
        return self._s.solve_checked(self.W, self.ok, self._diag, self._off, b, check)


class _CholmodFactor:
    """A CHOLMOD Cholesky factor (``cholespy.CholeskySolverD``) with SuperLU's ``solve(b)``."""

    def __init__(self, chol, n, indptr, indices, data):
        self._f = chol.CholeskySolverD(
            n,
            np.ascontiguousarray(indptr, np.int32),
            np.ascontiguousarray(indices, np.int32),
            np.ascontiguousarray(data, np.float64),
            chol.MatrixType.CSC,
        )

    def solve(self, b):
        b = np.ascontiguousarray(b, np.float64)
        x = np.zeros_like(b)
        self._f.solve(b, x)
        return x


class _HostDirect:
    """Host state of the direct solver of single systems for one pattern: the last factor (any
    backend, see :func:`_host_solver`) and, for CHOLMOD and SuperLU, a fill-reducing ordering and
    the scalar CSC layout of the permuted full symmetric matrix (built on their first use)."""

    def __init__(self, pattern: BlockPattern):
        self._pattern = pattern
        self._scalar_built = False
        self._last: tuple | None = None  # (values, factor, backend, CSC matrix or None)
        self._lock = threading.Lock()

    def _scalar(self):
        """The scalar ordering and CSC layout (SuperLU's minimum degree, computed once)."""
        with self._lock:
            if self._scalar_built:
                return
            import scipy.sparse as sp
            import scipy.sparse.linalg as spla

            pattern = self._pattern
            self._sp, self._spla = sp, spla
            N = pattern.num_poses
            n = 3 * N
            k3 = np.arange(3)
            # scalar coordinates of every stored value, in concat(diag.ravel(), off.ravel()) order
            bi = np.concatenate([np.arange(N), pattern.rows]).astype(np.int64)
            bj = np.concatenate([np.arange(N), pattern.cols]).astype(np.int64)
            row = (3 * bi[:, None, None] + k3[None, :, None]) + 0 * k3[None, None, :]
            col = (3 * bj[:, None, None] + k3[None, None, :]) + 0 * k3[None, :, None]
            row, col = row.reshape(-1), col.reshape(-1)
            src = np.arange(row.size)
            nd = 9 * N
            # the lower blocks: transposes of the off-diagonal ones
            row, col = np.concatenate([row, col[nd:]]), np.concatenate([col, row[nd:]])
            src = np.concatenate([src, src[nd:]])
            # fill-reducing ordering from the structure (minimum degree via SuperLU, once)
            S = sp.csc_matrix((np.ones(row.size), (row, col)), shape=(n, n))
            S = S + sp.identity(n, format="csc") * float(n)  # diagonally dominant: no pivoting
            lu = spla.splu(
                S.tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            q = np.argsort(lu.perm_c)  # A_perm[a, b] = A[q[a], q[b]]
            qinv = np.empty_like(q)
            qinv[q] = np.arange(n)
            prow, pcol = qinv[row], qinv[col]
            order = np.lexsort((prow, pcol))  # CSC: by column, then row
            self.src = src[order]
            self.indices = prow[order].astype(np.int32)
            self.indptr = np.searchsorted(pcol[order], np.arange(n + 1)).astype(np.int32)
            self.q = q
            self.n = n
            self._fill = int(lu.L.nnz + lu.U.nnz)
            self._scalar_built = True

    @property
    def fill(self) -> int:
        """Non-zeros of SuperLU's ``L + U`` for the structure under the scalar ordering."""
        self._scalar()
        return self._fill

    def factor(self, diag: np.ndarray, off: np.ndarray):
        """The factor of one system, kept and reused while the values ``concat(diag.ravel(),
        off.ravel())`` stay equal: a :class:`_BlockFactor`, a CHOLMOD or SuperLU factor (see
        :func:`_host_solver`), or ``None`` where the factorisation failed; and the scalar CSC
        matrix (``None`` for the block backend)."""
        backend = _host_solver()
        vals = np.concatenate([diag.reshape(-1), off.reshape(-1)]).astype(np.float64)
        with self._lock:
            last = self._last
        if last is not None and last[2] == backend and np.array_equal(last[0], vals):
            return last[1], last[3]
        A = None
        if backend == "block":
            sched = self._pattern.block_cholesky().schedule()
            # copies: the factor is kept (for the adjoint solve) beyond the callback's buffers
            lu = _BlockFactor(sched, np.array(diag, np.float64), np.array(off, np.float64))
        else:
            self._scalar()
            data = vals[self.src]
            A = self._sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
            try:
                if not np.all(np.isfinite(data)):
                    raise RuntimeError("non-finite matrix")
                if backend == "cholespy":  # CHOLMOD's supernodal Cholesky
                    lu = _CholmodFactor(_cholespy(), self.n, self.indptr, self.indices, data)
                else:
                    lu = self._spla.splu(
                        A,
                        permc_spec="NATURAL",
                        diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True},
                    )
            except (RuntimeError, ValueError):  # SuperLU: singular; CHOLMOD: not pos. definite
                lu = None
        with self._lock:
            self._last = (vals, lu, backend, A)
        return lu, A

    def solve(self, diag, off, b):
        x, rn, ok = self.solve_many(diag, off, np.asarray(b)[None])
        return x[0], float(rn[0]), bool(ok[0])

    def solve_many(self, diag, off, bs, skip=None, check=True):
        """Solve ``H x_k = b_k`` for a stack ``bs`` (K, ...) of right-hand sides with one
        factorisation of ``H``; returns ``(x (K, ...), residual norms (K,), ok (K,))``, with the
        normwise backward-error test; a failed solve gives ``x = 0`` and an infinite norm.
        ``skip`` (K,) booleans: right-hand sides not to solve (``x = 0``, norm 0, ``ok``); if
        all are skipped, ``H`` is not factorised. ``check=False`` drops the backward-error test
        of the block Cholesky (see :func:`_solve_direct`; the norms are then NaN where ``ok``);
        CHOLMOD's and SuperLU's solves are always tested."""
        bs = np.asarray(bs)
        K = bs.shape[0]
        xs, rns, oks = np.zeros(bs.shape), np.zeros(K), np.ones(K, bool)
        live = [k for k in range(K) if skip is None or not skip[k]]
        if not live:
            return xs, rns, oks
        lu, A = self.factor(np.asarray(diag), np.asarray(off))
        if lu is None:
            rns[live], oks[live] = np.inf, False
            return xs, rns, oks
        if isinstance(lu, _BlockFactor):
            for k in live:
                bk = np.asarray(bs[k], np.float64).reshape(-1, 3)
                x, rns[k], oks[k] = lu.solve_checked(bk, check)
                xs[k] = x.reshape(bs.shape[1:])
            return xs, rns, oks
        anorm = float(abs(A).sum(axis=0).max()) if A.nnz else 0.0
        for k in live:
            bf = bs[k].reshape(-1).astype(np.float64)
            y = lu.solve(bf[self.q])
            x = np.empty_like(y)
            x[self.q] = y
            rn = float(np.linalg.norm(A @ y - bf[self.q]))
            # normwise backward error |Ax - b| / (|A| |x| + |b|)
            denom = anorm * float(np.linalg.norm(x, 1)) + float(np.linalg.norm(bf, 1))
            ok = bool(np.all(np.isfinite(x)) and rn <= 1e-8 * max(denom, np.finfo(float).tiny))
            oks[k] = ok
            if ok:
                xs[k], rns[k] = x.reshape(bs.shape[1:]), rn
            else:
                rns[k] = np.inf
        return xs, rns, oks


def solve_direct(
    H: BlockSparseMatrix,
    b: Float[ArrayLike, "num_poses 3"],
    *,
    throw: bool = False,
) -> SparseSolution:
    """Solve ``H x = b`` (``H`` SPD) by a sparse direct factorisation on the host.

    Host factorisation of one system (``JAXSLAM_HOST_SOLVER=block|cholespy|superlu`` picks
    one; by default the first that is installed, in that order):
    - ``block``: the block Cholesky of the pattern (``pattern.block_cholesky()``: a minimum-degree
      ordering of the poses, the block fill and the elimination tree, computed once per
      pattern), compiled with ``numba`` (the ``fast`` extra). On city10000's 30 000 unknowns its
      numeric factorisation took 20-37 ms against 87-139 ms for CHOLMOD's analysis and
      factorisation in the same process (2026-12-20).
    - ``cholespy``: CHOLMOD's supernodal Cholesky (the ``fast`` extra) of the permuted scalar
      matrix.
    - ``superlu``: SciPy's ``splu`` with diagonal pivots (``SymmetricMode``; for SPD ``H`` that
      is ``LDLᵀ`` in LU form) of the matrix permuted by a minimum-degree ordering (SuperLU's
      ``MMD_AT_PLUS_A``, computed once per pattern). It can solve an indefinite ``H`` that the
      two Cholesky factorisations report as failed (``converged = False``).
    The layouts are precomputed gathers, so a call costs one numeric factorisation and two
    triangular solves. The host computes in float64 and returns ``b``'s dtype. The backend is
    read at every call (a bad ``JAXSLAM_HOST_SOLVER`` raises when the solve is traced).
    Differentiable in ``H`` and ``b`` (forward and reverse) through
    ``jax.lax.custom_linear_solve``: the adjoint solve reuses the forward factorisation.

    Under ``jax.vmap`` the host receives the whole batch in one call
    (``vmap_method="expand_dims"``) and factorises all members at once with a block Cholesky
    vectorised across the batch: a minimum-degree ordering of the poses, the block fill and the
    elimination tree's levels are computed once per pattern (``pattern.block_cholesky()``), and
    each level's 3x3 pivots, ``L_ik = H_ik L_kk⁻ᵀ`` and ``H_ij -= L_ik L_jkᵀ`` updates run over
    (blocks × batch): compiled loops when ``numba`` is installed (the ``fast`` extra; the batch
    is factorised in chunks whose factor storage stays near 4 MB, shared among the cores), else
    NumPy operations. Members share the symbolic analysis, not the values; each member gets its
    own ``converged`` (a non-positive pivot or a large backward error fails only that member).
    (The solvers' loops under ``vmap`` tell the host which members have stopped, through a
    private entry point, and those are not factorised.) A batch of one uses the single-matrix
    host path, and so does a batch of right-hand sides against one unbatched ``H`` (factorised
    once, then one pair of triangular solves per right-hand side).

    Failure (singular or indefinite ``H``, non-finite values) gives ``converged = False`` and
    ``x = 0``; with ``throw=True`` it raises instead (``eqx.error_if``; not under ``vmap``).

    Known limit: inside ``jax.shard_map`` over several *CPU* devices (``XLA_FLAGS=
    --xla_force_host_platform_device_count``), JAX's host callbacks hung on a 2-core machine
    once their inputs were large: a batch of FR079-size systems, or a plain ``pure_callback`` /
    ``io_callback`` of an 800 KB array (8 KB was fine); no jaxslam code is involved. There, use
    :func:`solve_pcg` (``linear="pcg"`` in the solvers), which has no callback.
    Needs SciPy (imported on first use). Static arguments: ``throw`` and ``H.pattern``.

    Example: ``jax.vmap(solve_direct)(H_batch, b_batch)``.
    """
    return _solve_direct(H, b, None, throw=throw)


def _flat_batch(ops, core: tuple[int, ...]):
    """A host callback's operands under ``vmap`` (``vmap_method="expand_dims"``: leading batch
    axes, of size 1 where an operand is unbatched), ``core[k]`` the per-problem dimensions of
    ``ops[k]``: ``(lead, flat)``, the broadcast leading shape and each operand broadcast to it
    and flattened to one leading axis of ``prod(lead)`` members (views, not copies)."""
    ops = [np.asarray(a) for a in ops]
    lead = np.broadcast_shapes(*(a.shape[: a.ndim - k] for a, k in zip(ops, core)))
    B = int(np.prod(lead))
    flat = [
        np.broadcast_to(a, lead + a.shape[a.ndim - k :]).reshape((B,) + a.shape[a.ndim - k :])
        for a, k in zip(ops, core)
    ]
    return lead, flat


def _solve_direct(
    H: BlockSparseMatrix, b, skip, *, throw: bool = False, check: bool = True
) -> SparseSolution:
    """:func:`solve_direct`, with ``skip`` (a traced boolean scalar, or ``None``): ``True``
    returns ``x = 0`` (``converged``, residual 0) without a factorisation. The LM loop passes
    its members' stop flags, so that under ``vmap`` the host factorises only the members that
    are still running (the others' results are discarded).

    ``check=False`` (static; the LM loop's setting) drops the block Cholesky's backward-error
    test (one more pass over ``H``; 3-8% of a batched FR079/CSAIL solve, 2026-12-21) and returns
    NaN for the residual norms of the members solved. For a finite symmetric ``H`` (the loops'
    ``JᵀJ`` plus diagonal terms; the kernels read only the lower triangle) a Cholesky
    factorisation that completes with positive pivots is backward stable whatever the
    conditioning (Higham, *Accuracy and Stability of Numerical Algorithms*, Thm 10.3-10.4, for
    the scalar algorithm; this one applies explicit 3x3 pivot inverses): on the starting
    systems of city10000, M3500b and INTEL the backward error was 4e-23 to 8e-21 against the
    test's 1e-8, and in about 6,000 ill-conditioned or barely indefinite random systems the
    test never failed where the pivots passed (2026-12-21 review). Non-finite values fail the
    pivot and finiteness checks either way, and the loop's acceptance test judges every step
    besides. CHOLMOD's and SuperLU's solves are always tested (SuperLU's LU without pivoting is
    not backward stable on indefinite ``H``)."""
    b = _check_rhs(H, b)
    _host_solver()  # a bad JAXSLAM_HOST_SOLVER: an error here, at trace time
    host = H.pattern.host_direct()
    if skip is None:
        skip = jnp.zeros((), jnp.bool_)
    dt = b.dtype
    shapes = (
        jax.ShapeDtypeStruct(b.shape, dt),
        jax.ShapeDtypeStruct((), dt),
        jax.ShapeDtypeStruct((), jnp.bool_),
    )

    def cb(diag, off, rhs, skip):
        diag, off, rhs, skip = (np.asarray(a) for a in (diag, off, rhs, skip))
        if diag.ndim == 3 and rhs.ndim == 2 and skip.ndim == 0:  # not under vmap
            x, rn, ok = host.solve_many(diag, off, rhs[None], skip[None], check)
            return np.asarray(x[0], dt), np.asarray(rn[0], dt), np.asarray(ok[0])
        # under vmap (expand_dims): leading batch axes, size 1 where an operand is unbatched
        lead, (D, O, R, S) = _flat_batch((diag, off, rhs, skip), (3, 3, 2, 0))
        if int(np.prod(diag.shape[:-3])) == 1 and int(np.prod(off.shape[:-3])) == 1:
            # one matrix, one or many right-hand sides (e.g. the block columns of marginals):
            # one factorisation (the host solver keeps its last factor), one pair of
            # triangular solves per right-hand side
            x, rn, ok = host.solve_many(D[0], O[0], R, S, check)
        else:
            x, rn, ok = H.pattern.block_cholesky().solve_batch(D, O, R, S, check)
        return (
            np.asarray(x, dt).reshape(lead + rhs.shape[-2:]),
            np.asarray(rn, dt).reshape(lead),
            np.asarray(ok).reshape(lead),
        )

    Hs = jax.lax.stop_gradient(H)

    def _solve(_, rhs):
        x, rn, ok = jax.pure_callback(
            cb, shapes, Hs.diag, Hs.off, rhs, skip, vmap_method="expand_dims"
        )
        return x, (rn, ok)

    x, (rn, ok) = jax.lax.custom_linear_solve(
        lambda v: matvec(H, v), b, _solve, symmetric=True, has_aux=True
    )
    if throw:
        x = eqx.error_if(x, ~ok, "solve_direct: H is singular or not positive definite")
    return SparseSolution(x=x, num_steps=jnp.zeros((), jnp.int32), residual_norm=rn, converged=ok)


# --------------------------------------------------------------------------------------------
# Block Cholesky in JAX on a precomputed symbolic analysis (vectorised across a batch)
# --------------------------------------------------------------------------------------------


def _block_ordering(pattern: BlockPattern) -> np.ndarray:
    """A fill-reducing ordering of the poses (minimum degree on the block graph, via SuperLU's
    ``MMD_AT_PLUS_A`` on a diagonally dominant matrix with that structure): ``order[k]`` is the
    pose eliminated k-th."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    N = pattern.num_poses
    r = np.concatenate([pattern.rows, pattern.cols]).astype(np.int64)
    c = np.concatenate([pattern.cols, pattern.rows]).astype(np.int64)
    S = sp.csc_matrix((np.ones(r.size), (r, c)), shape=(N, N))
    S = (S + sp.identity(N, format="csc") * float(N + 1)).tocsc()
    lu = spla.splu(
        S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    return np.argsort(lu.perm_c)


class _Level(NamedTuple):
    cols: np.ndarray  # (n,) permuted columns eliminated at this level (= their diagonal slots)
    off_slots: np.ndarray  # (m,) slots of the L blocks (i, k) of those columns, by column
    off_col: np.ndarray  # (m,) index into ``cols`` of each block's column k
    off_row: np.ndarray  # (m,) permuted row i of each block
    col_has: np.ndarray  # indices into ``cols`` of the columns with off-diagonal blocks
    col_start: np.ndarray  # their first block in ``off_*`` (for reduceat)
    row_perm: np.ndarray  # (m,) blocks sorted by row, for the forward scatter
    row_uniq: np.ndarray  # the distinct rows
    row_start: np.ndarray  # first sorted block of each distinct row
    # W_ii -= Σ L_ik L_ikᵀ over the level's blocks, grouped by row i (row_perm/row_uniq/start)
    # W_ij -= L_ik L_jkᵀ (i > j) in rounds whose targets are distinct (plain fancy assignment)
    upd_rounds: tuple  # of (a, b, t): indices into the level's blocks, target slots


def _ro(a) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _ri(a) -> np.ndarray:
    return _ro(np.asarray(a, dtype=np.int64).reshape(-1))


def _starts(sorted_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if sorted_keys.size == 0:
        return _ri([]), _ri([])
    first = np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]])
    return _ri(sorted_keys[first]), _ri(np.flatnonzero(first))


class _BlockCholesky:
    """Symbolic block Cholesky ``P H Pᵀ = L Lᵀ`` of a pattern (host, computed once), and a
    NumPy numeric factorisation/solve vectorised across a batch of matrices on the pattern.

    Ordering: :func:`_block_ordering`. The block structure of ``L`` comes from the elimination
    tree (``struct(k) = A's rows below k ∪ ⋃_children struct(c) \\ {k}``); columns are grouped
    by their height in the tree (leaves first), so the columns of one level do not depend on
    each other and are eliminated together. Storage: one ``(num_slots, 3, 3, B)`` array
    (batch last, so every operation is a contiguous elementwise loop over the batch): slots
    ``0..N-1`` are the diagonal blocks (holding ``L_kk⁻¹`` after factorisation), the rest the
    off-diagonal blocks ``L_ik`` (row ``i`` > column ``k``, permuted indices).
    """

    def __init__(self, pattern: BlockPattern):
        N = pattern.num_poses
        order = _block_ordering(pattern) if pattern.num_pairs else np.arange(N)
        inv = np.empty(N, np.int64)
        inv[order] = np.arange(N)
        pr = inv[pattern.rows.astype(np.int64)]
        pc = inv[pattern.cols.astype(np.int64)]
        lo_row, lo_col = np.maximum(pr, pc), np.minimum(pr, pc)
        below: list[list[int]] = [[] for _ in range(N)]
        for a, k in zip(lo_row.tolist(), lo_col.tolist()):
            below[k].append(a)
        struct: list[list[int]] = [[] for _ in range(N)]
        children: list[list[int]] = [[] for _ in range(N)]
        parent = np.full(N, -1, np.int64)
        for k in range(N):
            s = set(below[k])
            for ch in children[k]:
                s.update(struct[ch])
            s.discard(k)
            struct[k] = sorted(s)
            if struct[k]:
                parent[k] = struct[k][0]
                children[struct[k][0]].append(k)
        height = np.zeros(N, np.int64)
        for k in range(N):  # children come before parents in elimination order
            if parent[k] >= 0:
                height[parent[k]] = max(height[parent[k]], height[k] + 1)
        # slots: 0..N-1 the diagonal blocks, then the blocks (i, k) of L, column by column in
        # level order; key(i, k) = i N + k. Targets of the Schur updates are resolved once
        # every slot exists (a target's column is an ancestor, in a later level).
        struct_np = [np.asarray(st, np.int64) for st in struct]
        tri: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)
        keys_all, raw = [], []
        nslot = N
        for h in range(int(height.max()) + 1 if N else 0):
            cols = np.flatnonzero(height == h)
            osl, ocl, orw, ua, ub, tk = [], [], [], [], [], []
            base = 0
            for c_local, k in enumerate(cols.tolist()):
                st = struct_np[k]
                m = st.size
                if m == 0:
                    continue
                osl.append(np.arange(nslot, nslot + m))
                ocl.append(np.full(m, c_local, np.int64))
                orw.append(st)
                keys_all.append(st * N + k)
                if m > 1:  # W[s_a, s_b] -= L_ak L_bkᵀ for a > b (row-major, as the loops had)
                    if m not in tri:
                        tri[m] = np.tril_indices(m, -1)
                    ia, ib = tri[m]
                    ua.append(base + ia)
                    ub.append(base + ib)
                    tk.append(st[ia] * N + st[ib])
                base += m
                nslot += m
            raw.append((cols, cat(osl), cat(ocl), cat(orw), cat(ua), cat(ub), cat(tk)))
        keys = cat(keys_all)
        key_order = np.argsort(keys, kind="stable")
        sorted_keys = keys[key_order]

        def slot_of(key):
            pos = np.minimum(np.searchsorted(sorted_keys, key), max(sorted_keys.size - 1, 0))
            if key.size and not np.array_equal(sorted_keys[pos], key):  # a block not in L: a bug
                raise AssertionError("block Cholesky: an update targets a block outside L")
            return N + key_order[pos]

        self.levels: list[_Level] = []
        for cols, off_slots, off_col, off_row, upd_a, upd_b, upd_key in raw:
            off_col = np.asarray(off_col, np.int64)
            off_row = np.asarray(off_row, np.int64)
            col_has, col_start = _starts(off_col)
            rp = np.argsort(off_row, kind="stable")
            row_uniq, row_start = _starts(off_row[rp])
            t = slot_of(upd_key).astype(np.int64)
            ua, ub = np.asarray(upd_a, np.int64), np.asarray(upd_b, np.int64)
            # round of each update = its rank among the updates of the same target
            up = np.argsort(t, kind="stable")
            ts = t[up]
            first = np.concatenate([[True], ts[1:] != ts[:-1]]) if ts.size else ts.astype(bool)
            start = np.maximum.accumulate(np.where(first, np.arange(ts.size), 0))
            rnd = np.empty_like(t)
            rnd[up] = np.arange(ts.size) - start
            rounds = tuple(
                (_ri(ua[rnd == q]), _ri(ub[rnd == q]), _ri(t[rnd == q]))
                for q in range(int(rnd.max()) + 1 if rnd.size else 0)
            )
            self.levels.append(
                _Level(
                    cols=_ri(cols),
                    off_slots=_ri(off_slots),
                    off_col=_ri(off_col),
                    off_row=_ri(off_row),
                    col_has=col_has,
                    col_start=col_start,
                    row_perm=_ri(rp),
                    row_uniq=row_uniq,
                    row_start=row_start,
                    upd_rounds=rounds,
                )
            )
        self.num_poses = N
        self.order = _ri(order)
        self.inv = _ri(inv)
        self.num_slots = nslot
        self.pair_slot = _ri(slot_of(lo_row * N + lo_col))
        self.pair_flip = _ro(np.asarray(pr < pc, dtype=bool))  # the lower block is off[p]ᵀ
        self.num_levels = len(self.levels)
        self.pattern = pattern
        by = []
        for idx in (pattern.rows.astype(np.int64), pattern.cols.astype(np.int64)):
            o = np.argsort(idx, kind="stable")
            by.append((_ri(o), *_starts(idx[o])))
        self._by_row_col = tuple(by)
        self._schedule = None  # the compiled kernels' flat schedule, built on first use
        self._schedule_lock = threading.Lock()

    def schedule(self):
        """The numba kernels' flat schedule (:class:`._block_kernels.Schedule`), built once."""
        from . import _block_kernels

        with self._schedule_lock:
            if self._schedule is None:
                self._schedule = _block_kernels.Schedule(self)
            return self._schedule

    # -- numeric (NumPy, float64, batch last) ---------------------------------------------------

    @staticmethod
    def _chol3_inv(D):
        """``L⁻¹`` of the Cholesky factors of SPD 3x3 blocks ``D (n, 3, 3, B)``, and which
        were positive definite ``(n, B)`` (failed ones get finite garbage)."""
        pos = lambda t: (t > 0) & np.isfinite(t)
        t0 = D[:, 0, 0]
        ok = pos(t0)
        l00 = np.sqrt(np.where(ok, t0, 1.0))
        l10, l20 = D[:, 1, 0] / l00, D[:, 2, 0] / l00
        t1 = D[:, 1, 1] - l10 * l10
        ok &= pos(t1)
        l11 = np.sqrt(np.where(pos(t1), t1, 1.0))
        l21 = (D[:, 2, 1] - l20 * l10) / l11
        t2 = D[:, 2, 2] - l20 * l20 - l21 * l21
        ok &= pos(t2)
        l22 = np.sqrt(np.where(pos(t2), t2, 1.0))
        M = np.zeros_like(D)
        M[:, 0, 0] = 1.0 / l00
        M[:, 1, 1] = 1.0 / l11
        M[:, 2, 2] = 1.0 / l22
        M[:, 1, 0] = -l10 * M[:, 0, 0] / l11
        M[:, 2, 1] = -l21 * M[:, 1, 1] / l22
        M[:, 2, 0] = -(l20 * M[:, 0, 0] + l21 * M[:, 1, 0]) / l22
        return M, ok

    def factor(self, diag: np.ndarray, off: np.ndarray):
        """Factor ``B`` matrices: ``diag (B, N, 3, 3)``, ``off (B, P, 3, 3)``; returns the
        factor storage ``W (num_slots, 3, 3, B)`` and ``ok (B,)`` (positive pivots, finite)."""
        B = diag.shape[0]
        W = np.zeros((self.num_slots, 3, 3, B))
        W[: self.num_poses] = np.moveaxis(diag, 0, -1)[self.order]
        if off.shape[1]:
            offT = np.moveaxis(off, 0, -1)  # (P, 3, 3, B)
            W[self.pair_slot] = np.where(
                self.pair_flip[:, None, None, None], np.swapaxes(offT, 1, 2), offT
            )
        ok = np.all(np.isfinite(diag), axis=(1, 2, 3)) & np.all(np.isfinite(off), axis=(1, 2, 3))
        with np.errstate(all="ignore"):
            for lv in self.levels:
                M, okl = self._chol3_inv(W[lv.cols])
                ok &= np.all(okl, axis=0)
                W[lv.cols] = M
                if lv.off_slots.size:
                    Lik = np.einsum("nijb,nkjb->nikb", W[lv.off_slots], M[lv.off_col])
                    W[lv.off_slots] = Lik
                    sq = np.einsum("nijb,nkjb->nikb", Lik, Lik)[lv.row_perm]
                    if lv.row_uniq.size == sq.shape[0]:
                        W[lv.row_uniq] -= sq
                    else:
                        W[lv.row_uniq] -= np.add.reduceat(sq, lv.row_start, axis=0)
                    for a, b, t in lv.upd_rounds:
                        W[t] -= np.einsum("nijb,nkjb->nikb", Lik[a], Lik[b])
        return W, ok

    def solve(self, W: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Solve with the factors: ``b (B, N, 3)`` → ``x (B, N, 3)``."""
        y = np.moveaxis(b, 0, -1)[self.order]  # (N, 3, B)
        with np.errstate(all="ignore"):
            for lv in self.levels:  # L y = P b
                yk = np.einsum("nijb,njb->nib", W[lv.cols], y[lv.cols])
                y[lv.cols] = yk
                if lv.off_slots.size:
                    t = np.einsum("nijb,njb->nib", W[lv.off_slots], yk[lv.off_col])[lv.row_perm]
                    if lv.row_uniq.size == t.shape[0]:
                        y[lv.row_uniq] -= t
                    else:
                        y[lv.row_uniq] -= np.add.reduceat(t, lv.row_start, axis=0)
            for lv in reversed(self.levels):  # Lᵀ x = y
                s = y[lv.cols]
                if lv.off_slots.size:
                    t = np.einsum("nijb,nib->njb", W[lv.off_slots], y[lv.off_row])
                    s[lv.col_has] -= np.add.reduceat(t, lv.col_start, axis=0)
                y[lv.cols] = np.einsum("nijb,nib->njb", W[lv.cols], s)
        return np.moveaxis(y[self.inv], -1, 0)

    def matvec(self, diag, off, x):
        """``H x`` for a batch: ``diag (B, N, 3, 3)``, ``off (B, P, 3, 3)``, ``x (B, N, 3)``."""
        p = self.pattern
        y = np.einsum("bnij,bnj->bni", diag, x)
        if p.num_pairs:
            r, c = p.rows.astype(np.int64), p.cols.astype(np.int64)
            up = np.einsum("bpij,bpj->bpi", off, x[:, c])
            lo = np.einsum("bpji,bpj->bpi", off, x[:, r])
            for (o, u, st), v in zip(self._by_row_col, (up, lo)):
                y[:, u] += np.add.reduceat(v[:, o], st, axis=1)
        return y

    def solve_batch(self, diag, off, b, skip=None, check=True):
        """Factor and solve ``B`` systems; ``(x, ‖Hx - b‖₂, ok)`` per member, with the normwise
        backward error test of :class:`_HostDirect` (``x = 0`` where it fails).

        With ``numba`` importable (the ``fast`` extra) the same schedule runs as compiled loops
        (:mod:`._block_kernels`; FR079, 64 systems: factorisation about 4 ms and triangular
        solves about 3 ms, against 64 ms and 17 ms in NumPy, 2026-12-20); else, or with
        ``JAXSLAM_BLOCK_CHOLESKY=numpy``, as the NumPy code below (:meth:`solve_batch_numpy`).

        ``skip`` ``(B,)`` booleans (or ``None``): members not to solve, not factorised (``x = 0``,
        norm 0, ``ok``); the solvers' loops under ``vmap`` skip the members that have stopped.
        ``check=False``: no backward-error test (see :func:`_solve_direct`), the norms NaN where
        ``ok``."""
        from . import _block_kernels

        b = np.asarray(b)
        B = b.shape[0]
        if skip is None:
            live = np.arange(B)
        else:
            live = np.flatnonzero(~np.asarray(skip, bool).reshape(B))
        x, rn, ok = np.zeros(b.shape), np.zeros(B), np.ones(B, bool)
        if live.size == 0:
            return x, rn, ok
        if live.size < B:
            diag, off, b = np.asarray(diag)[live], np.asarray(off)[live], b[live]
        if _block_kernels.available():
            out = self.schedule().solve_batch(diag, off, b, check)
        else:
            out = self.solve_batch_numpy(diag, off, b, check)
        if live.size == B:
            return out
        x[live], rn[live], ok[live] = out
        return x, rn, ok

    def solve_batch_numpy(self, diag, off, b, check=True):
        """:meth:`solve_batch` in NumPy (one vectorised call per level and operation)."""
        diag = np.asarray(diag, np.float64)
        off = np.asarray(off, np.float64)
        b = np.asarray(b, np.float64)
        W, ok = self.factor(diag, off)
        x = self.solve(W, b)
        ok &= np.all(np.isfinite(x), axis=(1, 2))
        x = np.where(ok[:, None, None], x, 0.0)
        if not check:
            return x, np.where(ok, np.nan, np.inf), ok
        res = self.matvec(diag, off, x) - b
        rn = np.sqrt(np.sum(res * res, axis=(1, 2)))
        p = self.pattern
        cs = np.abs(diag).sum(axis=2)  # (B, N, 3) column sums of |H|
        if p.num_pairs:
            aoff = np.abs(off)
            (o_r, u_r, s_r), (o_c, u_c, s_c) = self._by_row_col
            cs[:, u_c] += np.add.reduceat(aoff.sum(axis=2)[:, o_c], s_c, axis=1)
            cs[:, u_r] += np.add.reduceat(aoff.sum(axis=3)[:, o_r], s_r, axis=1)
        anorm = cs.reshape(cs.shape[0], -1).max(axis=1)
        denom = anorm * np.abs(x).sum(axis=(1, 2)) + np.abs(b).sum(axis=(1, 2))
        ok &= rn <= 1e-8 * np.maximum(denom, np.finfo(float).tiny)
        x = np.where(ok[:, None, None], x, 0.0)
        return x, np.where(ok, rn, np.inf), ok


# --------------------------------------------------------------------------------------------
# lineax seam
# --------------------------------------------------------------------------------------------


def as_lineax_operator(H: BlockSparseMatrix) -> lx.FunctionLinearOperator:
    """``H`` as a matrix-free lineax operator on ``(num_poses, 3)`` vectors, tagged symmetric and
    positive semidefinite, e.g. for ``lx.linear_solve(op, b, lx.CG(rtol, atol),
    options={"preconditioner": block_jacobi_operator(H)})``."""
    struct = jax.ShapeDtypeStruct((H.pattern.num_poses, 3), H.diag.dtype)
    return lx.FunctionLinearOperator(
        lambda v: matvec(H, v),
        struct,
        tags=(lx.symmetric_tag, lx.positive_semidefinite_tag),
    )


def block_jacobi_operator(H: BlockSparseMatrix) -> lx.FunctionLinearOperator:
    """The block-Jacobi preconditioner of :func:`block_jacobi` as a lineax operator (symmetric,
    positive definite), the form ``lx.CG`` takes in ``options["preconditioner"]``."""
    Minv = block_jacobi(H)
    struct = jax.ShapeDtypeStruct((H.pattern.num_poses, 3), H.diag.dtype)
    return lx.FunctionLinearOperator(
        lambda v: jnp.einsum("nij,nj->ni", Minv, v),
        struct,
        tags=(lx.symmetric_tag, lx.positive_semidefinite_tag),
    )
