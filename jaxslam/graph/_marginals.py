"""Marginal covariances of chosen poses: 3×3 blocks of ``(JᵀWJ)⁻¹`` (sparse block-column solves)."""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .. import geometry
from ._graph import PoseGraph
from ._residuals import _check_poses
from ._robust import Robust
from ._solve import PRIOR_SIGMAS
from ._sparse import BlockPattern, add_prior, normal_equations, solve_direct
from ._sparse_solve import _edge_jacobians, _edge_residuals, _is_traced


def _information(pattern, graph, poses, anchor, W, robust):
    """``H = Σ_e w_e J_eᵀJ_e + J_pᵀJ_p`` (block-sparse), pad poses given identity blocks."""
    dt = poses.dtype
    xi, xj = poses[graph.i], poses[graph.j]
    r = _edge_residuals(xi, xj, graph.z, graph.sqrt_info)
    J_i, J_j = _edge_jacobians(xi, xj, graph.z, graph.sqrt_info)
    if robust is not None:
        sw = jnp.sqrt(robust.weight_sq(jnp.sum(r * r, axis=-1)))
        r, J_i, J_j = r * sw[:, None], J_i * sw[:, None, None], J_j * sw[:, None, None]
    H, _ = normal_equations(pattern, r, J_i, J_j, graph.mask)

    def prior_residual(x0):
        return W * geometry.log(geometry.between(anchor, x0))

    H, _ = add_prior(
        H,
        jnp.zeros_like(poses),
        0,
        prior_residual(poses[0]),
        jax.jacfwd(prior_residual)(poses[0]),
    )
    pad = ~graph.pose_mask
    eye = jnp.eye(3, dtype=dt)
    return eqx.tree_at(
        lambda m: m.diag, H, H.diag + jnp.where(pad[:, None, None], eye[None], jnp.zeros((), dt))
    )


def _marginals_impl(pattern, graph, poses, indices, anchor, prior_sigmas, *, robust, method):
    dt = poses.dtype
    W = 1.0 / prior_sigmas
    H = _information(pattern, graph, poses, anchor, W, robust)
    N = pattern.num_poses
    m = indices.shape[0]
    if method == "dense":
        L = jnp.linalg.cholesky(H.todense())  # NaN when H is not positive definite
        eye = jnp.eye(3 * N, dtype=dt)
        full = jax.scipy.linalg.cho_solve((L, True), eye).reshape(N, 3, N, 3)
        cov = full[indices, :, indices, :]
        ok = jnp.all(jnp.isfinite(L))
    else:
        # unit right-hand sides e_{k,c} for every chosen pose k and component c: (3m, N, 3)
        rows = jnp.repeat(indices, 3)
        comps = jnp.tile(jnp.arange(3), m)
        B = jnp.zeros((3 * m, N, 3), dt).at[jnp.arange(3 * m), rows, comps].set(1.0)
        sol = jax.vmap(lambda b: solve_direct(H, b))(B)  # one factorisation, reused per column
        cols = sol.x[jnp.arange(3 * m), rows]  # (3m, 3): column c of Σ_k, rows of pose k
        cov = jnp.swapaxes(cols.reshape(m, 3, 3), -1, -2)
        ok = jnp.all(sol.converged)
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    # body frame (gtsam's Pose2 tangent): δ_world = A ξ, A = blockdiag(R(θ), 1) ⇒ Σ_b = A⁻¹ΣA⁻ᵀ
    th = poses[indices, 2]
    c, s = jnp.cos(th), jnp.sin(th)
    A_inv = jnp.zeros((m, 3, 3), dt).at[:, 2, 2].set(1.0)  # blockdiag(R(θ)ᵀ, 1)
    A_inv = A_inv.at[:, 0, 0].set(c).at[:, 0, 1].set(s).at[:, 1, 0].set(-s).at[:, 1, 1].set(c)
    cov_body = A_inv @ cov @ jnp.swapaxes(A_inv, -1, -2)
    return cov, cov_body, ok


_marginals_jit = jax.jit(_marginals_impl, static_argnames=("pattern", "robust", "method"))


def marginals(
    graph: PoseGraph,
    poses: Float[ArrayLike, "num_poses 3"],
    indices: Int[ArrayLike, " num_indices"],
    *,
    frame: Literal["world", "body"] = "world",
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    anchor: Float[ArrayLike, "3"] | None = None,
    robust: Robust | None = None,
    method: Literal["sparse", "dense"] = "sparse",
    pattern: BlockPattern | None = None,
) -> Float[Array, "num_indices 3 3"]:
    """Marginal covariances of the poses ``indices``: 3×3 diagonal blocks of ``H⁻¹``.

    ``H = Σ_e w_e J_eᵀ J_e + J_pᵀ J_p`` is the Gauss-Newton information matrix of the solvers at
    ``poses`` (the Laplace approximation of the posterior; usually ``poses`` is a solution):
    ``J_e`` the Jacobian of edge ``e``'s whitened residual ``L_e Logmap(between(z_e,
    between(x_i, x_j)))`` (exact, by ``jax.jacfwd``), ``w_e = w(‖r_e‖)`` the IRLS weight of the
    ``robust`` kernel (1 without one, as gtsam linearises a ``noiseModel.Robust`` factor), and
    ``J_p`` the gauge prior the solvers use, ``W Logmap(between(anchor, x_0))`` with ``W =
    diag(1/prior_sigmas)`` and ``anchor = poses[0]`` by default. Pad poses get identity blocks.
    The covariance is then that of the gauge-fixed problem — pose 0 is known to ``prior_sigmas``.

    Frames: ``frame="world"`` (default) is the solvers' additive tangent ``x = x̂ + δ``, ``δ =
    (δx, δy, δθ)`` in the world frame (m, m, rad); ``frame="body"`` is gtsam's Pose2 tangent
    ``x = x̂ · Exp(ξ)``, ``ξ = (v_x, v_y, ω)`` in the pose's own frame, as
    ``gtsam.Marginals.marginalCovariance`` returns: ``Σ_body = A⁻¹ Σ_world A⁻ᵀ`` with ``A =
    blockdiag(R(θ̂), 1)`` (exact: ``δ = A ξ`` to first order and H is a first-order object).

    ``method="sparse"`` (default, real graphs): ``H`` is assembled block-sparsely
    (:func:`sparse.normal_equations`) and the ``3 m`` block columns ``H⁻¹ e_{k,c}`` are solved
    with :func:`sparse.solve_direct` (one host factorisation, reused for every column): memory
    ``O(nnz(L) + 3 m N)``. ``method="dense"`` inverts the dense ``3N × 3N`` matrix (small graphs).

    Static (recompile on change): ``robust``, ``method``, ``pattern`` and the shapes (so the
    number of indices); ``frame`` only selects an output. Host-side checks need concrete
    ``graph.i``/``graph.j`` and ``indices`` unless ``pattern`` is given.

    Args:
        graph: the :class:`PoseGraph`.
        poses: (num_poses, 3) the linearisation point (metres, radians).
        indices: which poses (0-based rows of ``poses``); real poses only.
        frame: ``"world"`` or ``"body"`` (see above).
        prior_sigmas: the gauge prior's standard deviations, as in the solvers.
        anchor: the gauge prior's mean; default ``poses[0]``.
        robust: the solve's :class:`Robust` kernel, or ``None``.
        method: ``"sparse"`` or ``"dense"``.
        pattern: the :class:`sparse.BlockPattern` of ``(graph.i, graph.j, num_poses)``.

    Returns:
        ``(num_indices, 3, 3)`` symmetric covariances.

    Raises:
        ValueError: bad ``indices``/``frame``/``method``/``prior_sigmas``, or (at run time,
            through ``eqx.error_if``) an information matrix that is singular or not positive
            definite — a pose that no edge constrains, e.g. a disconnected component.
    """
    if not isinstance(graph, PoseGraph):
        raise TypeError(f"graph: expected a PoseGraph, got {type(graph).__name__}")
    poses = _check_poses(poses, graph)
    if not jnp.issubdtype(poses.dtype, jnp.floating):
        raise ValueError(f"poses: expected floating-point poses, got dtype {poses.dtype}")
    if frame not in ("world", "body"):
        raise ValueError(f"frame: expected 'world' or 'body', got {frame!r}")
    if method not in ("sparse", "dense"):
        raise ValueError(f"method: expected 'sparse' or 'dense', got {method!r}")
    if robust is not None and not isinstance(robust, Robust):
        raise TypeError(f"robust: expected a graph.Robust or None, got {type(robust).__name__}")
    if len(prior_sigmas) != 3 or not all(float(s) > 0 for s in prior_sigmas):
        raise ValueError(f"prior_sigmas: expected three positive values, got {prior_sigmas}")
    if not _is_traced(indices):
        idx = np.asarray(indices)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"indices: expected a non-empty 1-D array of ints, got {indices!r}")
        bad = (idx < 0) | (idx >= graph.num_poses)
        if bad.any():
            k = int(idx[bad][0])
            raise ValueError(f"indices: {k} is not a pose index in [0, {graph.num_poses})")
        if not _is_traced(graph.pose_mask):
            pm = np.asarray(graph.pose_mask)
            if not pm[idx].all():
                k = int(idx[~pm[idx]][0])
                raise ValueError(f"indices: pose {k} is a pad pose (pose_mask is False)")
    indices = jnp.asarray(indices)
    if pattern is None:
        if _is_traced(graph.i) or _is_traced(graph.j):
            raise ValueError(
                "pattern: graph.i/graph.j are traced (under jit/vmap); pass "
                "pattern=sparse.BlockPattern(i, j, num_poses) built from concrete indices"
            )
        pattern = BlockPattern(np.asarray(graph.i), np.asarray(graph.j), graph.num_poses)
    elif not isinstance(pattern, BlockPattern):
        raise TypeError(f"pattern: expected a sparse.BlockPattern, got {type(pattern).__name__}")
    elif pattern.num_poses != graph.num_poses or pattern.num_edges != graph.num_edges:
        raise ValueError(
            f"pattern: built for {pattern.num_poses} poses and {pattern.num_edges} edges, "
            f"the graph has {graph.num_poses} and {graph.num_edges}"
        )
    anchor = poses[0] if anchor is None else jnp.asarray(anchor, poses.dtype)
    if anchor.shape != (3,):
        raise ValueError(f"anchor: expected shape (3,), got {anchor.shape}")
    cov, cov_body, ok = _marginals_jit(
        pattern,
        graph,
        poses,
        indices,
        anchor,
        jnp.asarray(prior_sigmas, poses.dtype),
        robust=robust,
        method=method,
    )
    out = cov if frame == "world" else cov_body
    return eqx.error_if(
        out,
        ~ok,
        "marginals: the information matrix is singular or not positive definite (a pose no "
        "edge constrains, e.g. a disconnected component?)",
    )
