"""Sparse Gauss-Newton / Levenberg-Marquardt over poses and landmarks (one compiled call).

Layout of the linear system: the unknowns are ``num_poses + num_landmarks`` *nodes* of three
coordinates each — a pose node is ``(x, y, θ)``, a landmark node ``(l_x, l_y, ·)`` whose third
coordinate is a dummy that no residual depends on (its diagonal entry is set to 1 and its
gradient to 0, so its step is exactly 0). With that padding every factor couples two 3-vectors,
and the pose-graph block machinery of :mod:`jaxslam.graph.sparse` (``BlockPattern``,
``normal_equations``, ``damp``, ``solve_direct``) assembles and solves the pose-pose,
pose-landmark and landmark-landmark blocks unchanged.

Why not Schur-complement the landmarks: measured on Victoria Park (``bench/victoria_park.py``),
a landmark seen from k poses couples all k² pose pairs, so the reduced pose system has 2.05 M
non-zeros and an LU fill of 2.8 M against 232 k and 430 k for the full system under SuperLU's
minimum-degree ordering (factor 0.73 s + 0.21 s to form vs 0.11 s). The ordering of the full
system already eliminates landmarks where that pays.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry
from .._types import Scalar
from ._landmarks import (
    LandmarkGraph,
    _check_landmarks,
    _sighting_residual,
    bearing_range_residuals,
    landmark_error,
)
from ._lm import _LAMBDA_UPPER, _SUCCESS, SolveProgress, _progress_fn, gauss_newton_loop
from ._residuals import _check_poses, robust_cost
from ._robust import Robust
from ._solve import PRIOR_SIGMAS
from ._sparse import (
    BlockPattern,
    BlockSparseMatrix,
    add_prior,
    normal_equations,
)
from ._sparse_solve import _edge_residual as _between_residual  # the pose solver's, shared


class LandmarkSolution(eqx.Module):
    """Result of :func:`solve_landmarks` (arrays only, so a plain ``jax.jit`` can return it).

    Fields:
        poses: (num_poses, 3) solved poses, θ wrapped to [-π, π).
        landmarks: (num_landmarks, 2) solved landmarks.
        initial_error: F at the initial values (no prior term).
        final_error: F at the solution (no prior term).
        num_steps: linear solves (accepted and rejected steps).
        num_accepted_steps: accepted steps (gtsam's iterations).
        status: an ``optimistix.RESULTS`` code (0 = converged).
        converged: ``status == 0`` and a finite final error.
        initial_robust_cost, final_robust_cost: with ``robust``, ``Σ ρ(‖r‖)`` over every real
            between-edge and sighting at the initial values and at the solution (no prior);
            ``None`` without.
    """

    poses: Float[Array, "num_poses 3"]
    landmarks: Float[Array, "num_landmarks 2"]
    initial_error: Scalar
    final_error: Scalar
    num_steps: Int[Array, ""]
    num_accepted_steps: Int[Array, ""]
    status: Int[Array, ""]
    converged: Bool[Array, ""]
    initial_robust_cost: Scalar | None = None
    final_robust_cost: Scalar | None = None


def landmark_pattern(graph: LandmarkGraph) -> BlockPattern:
    """The block pattern of :func:`landmark_normal_equations` for ``graph`` (host, NumPy).

    Nodes ``0..num_poses-1`` are the poses, ``num_poses + l`` landmark ``l``; the pattern's
    "edges" are the between-edges ``(i, j)`` followed by the sightings ``(p, num_poses + l)``.
    Needs concrete index arrays (not traced). Build it once per topology and pass it to
    :func:`solve_landmarks` to call that under ``jit``/``vmap``.
    """
    P = graph.num_poses
    i = np.concatenate([np.asarray(graph.between.i), np.asarray(graph.obs_pose)])
    j = np.concatenate([np.asarray(graph.between.j), P + np.asarray(graph.obs_landmark)])
    return BlockPattern(i.astype(np.int64), j.astype(np.int64), P + graph.num_landmarks)


def _plus(x, d):
    """gtsam's ``Pose2`` retraction ``x ⊕ δ = x ∘ Expmap(δ)`` (``δ`` in the body frame)."""
    return geometry.compose(x, geometry.exp(d))


def _sighting_residual3(x, l3, z, L):
    """A sighting's residual padded to three rows (the third is 0) for the 3x3 blocks."""
    r = _sighting_residual(x, l3, z, L)
    return jnp.concatenate([r, jnp.zeros((1,), r.dtype)])


def _local_frame(x):
    """``∂(x ⊕ δ)/∂δ`` at ``δ = 0``: ``blockdiag(R(θ), 1)`` (``d Expmap`` at 0 is ``I``)."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _with_jacobians(f, local_j: bool):
    """vmap of ``(r, (∂r/∂δ_i, ∂r/∂δ_j))``: ``jax.jacfwd`` in the plain coordinates, then the
    chain rule to gtsam's local pose coordinates (and, for a landmark, the identity)."""
    jac = jax.jacfwd(f, argnums=(0, 1))

    def one(a, b, z, L):
        Ja, Jb = jac(a, b, z, L)
        Ja = Ja @ _local_frame(a)
        if local_j:
            Jb = Jb @ _local_frame(b)
        return f(a, b, z, L), (Ja, Jb)

    return jax.vmap(one)


_between_rJ = _with_jacobians(_between_residual, True)
_sighting_rJ = _with_jacobians(_sighting_residual3, False)


def _nodes(poses: Array, landmarks: Array) -> Array:
    pad = jnp.zeros((landmarks.shape[0], 1), landmarks.dtype)
    return jnp.concatenate([poses, jnp.concatenate([landmarks, pad], axis=1)])


def _held_fixed(graph: LandmarkGraph) -> Array:
    """(num_poses + num_landmarks,) nodes the solver holds fixed: pad poses, pad landmarks and
    landmarks that no real sighting touches (their blocks would be singular)."""
    seen = jax.ops.segment_sum(
        graph.obs_mask.astype(jnp.int32), graph.obs_landmark, num_segments=graph.num_landmarks
    )
    free_lm = graph.landmark_mask & (seen > 0)
    return jnp.concatenate([~graph.between.pose_mask, ~free_lm])


def _linearise(pattern: BlockPattern, graph: LandmarkGraph, X: Array, robust: Robust | None = None):
    """``H = JᵀJ``, ``g = Jᵀr`` of all factors at the nodes ``X`` (no prior, no fixing); with
    ``robust``, each factor's whitened residual and Jacobian scaled by ``√w(‖r‖)`` first."""
    P = graph.num_poses
    b = graph.between
    xi, xj = X[b.i], X[b.j]
    xp, xl = X[graph.obs_pose], X[P + graph.obs_landmark]
    dt = X.dtype
    zb, Lb = b.z.astype(dt), b.sqrt_info.astype(dt)
    zo, Lo = graph.obs_z.astype(dt), graph.obs_sqrt_info.astype(dt)
    rb, (Ai, Aj) = _between_rJ(xi, xj, zb, Lb)
    ro, (Bi, Bj) = _sighting_rJ(xp, xl, zo, Lo)
    r = jnp.concatenate([rb, ro])
    J_i, J_j = jnp.concatenate([Ai, Bi]), jnp.concatenate([Aj, Bj])
    if robust is not None:  # masked factors are dropped by normal_equations anyway
        r, J_i, J_j = robust.whiten(r, J_i, J_j)
    mask = jnp.concatenate([b.mask, graph.obs_mask])
    return normal_equations(pattern, r, J_i, J_j, mask)


def landmark_robust_cost(
    graph: LandmarkGraph,
    poses: Float[Array, "num_poses 3"],
    landmarks: Float[Array, "num_landmarks 2"],
    robust: Robust | None = None,
) -> Scalar:
    """``Σ ρ(‖r‖)`` over the real between-edges and sightings (gtsam's
    ``NonlinearFactorGraph.error`` when every factor's noise model is
    ``noiseModel.Robust(kernel, Gaussian(L))``); ``robust=None`` gives :func:`landmark_error`.
    No prior term. Static: ``robust`` and the shapes."""
    if robust is None:
        return landmark_error(graph, poses, landmarks)
    if not isinstance(robust, Robust):
        raise TypeError(f"robust: expected a graph.Robust or None, got {type(robust).__name__}")
    rk = bearing_range_residuals(graph, poses, landmarks)
    rho_k = robust.loss_sq(jnp.sum(rk * rk, axis=-1))
    rho_k = jnp.where(graph.obs_mask, rho_k, jnp.zeros_like(rho_k))
    return robust_cost(graph.between, poses, robust) + jnp.sum(rho_k)


def landmark_normal_equations(
    graph: LandmarkGraph,
    poses: Float[ArrayLike, "num_poses 3"],
    landmarks: Float[ArrayLike, "num_landmarks 2"],
    *,
    pattern: BlockPattern | None = None,
) -> tuple[BlockSparseMatrix, Float[Array, "num_nodes 3"]]:
    """The Gauss-Newton information form ``(Ω, ξ)`` = ``(JᵀJ, Jᵀr)`` of all factors (no prior).

    ``J`` is the Jacobian of the stacked whitened residuals (between-edges, then sightings)
    w.r.t. gtsam's local coordinates: ``δ`` of a pose with ``x ⊕ δ = x ∘ Expmap(δ)`` (``δ`` in
    the body frame, ``(x, y, θ)`` order) and ``(l_x, l_y)`` of a landmark (additive) — so ``Ω``
    and ``ξ`` equal gtsam's ``GaussianFactorGraph.hessian`` (``ξ = −η``). Computed by
    ``jax.jacfwd`` of the one-factor residual in ``(x, y, θ)`` and the chain rule
    ``∂(x ⊕ δ)/∂δ|₀ = blockdiag(R(θ), 1)``. Nodes ``0..num_poses-1`` are the poses and
    ``num_poses + l`` landmark ``l``; each node has three rows/columns, the third of a landmark
    node being a dummy with zero entries. ``ξ`` is the gradient of F in those coordinates (rows of
    landmark ``l``: ``ξ[num_poses + l, :2] = ∂F/∂l``); the Gauss-Newton step solves
    ``Ω δ = −ξ``.

    Static: ``pattern`` (built by :func:`landmark_pattern` when ``None``, which needs concrete
    indices) and the shapes.
    """
    poses = _check_poses(poses, graph.between)
    landmarks = _check_landmarks(landmarks, graph)
    if pattern is None:
        pattern = landmark_pattern(graph)
    dt = jnp.result_type(poses, landmarks)
    return _linearise(pattern, graph, _nodes(poses.astype(dt), landmarks.astype(dt)))


def _cast(graph: LandmarkGraph, dt) -> LandmarkGraph:
    """The graph with its floating-point arrays in ``dt`` (the solve's dtype)."""
    f = lambda a: a.astype(dt) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree_util.tree_map(f, graph)


def _solve_impl(
    pattern, graph, poses0, landmarks0, max_steps, rtol, atol, prior_sigmas, lambda_initial,
    *, solver, linear, pcg_rtol, pcg_max_steps, robust=None, progress=None,
):  # fmt: skip
    dt = poses0.dtype
    c = lambda v: jnp.asarray(v, dt)
    graph = _cast(graph, dt)
    P = graph.num_poses
    W = 1.0 / prior_sigmas
    anchor = poses0[0]
    fixed = _held_fixed(graph)
    is_lm_node = np.arange(P + graph.num_landmarks) >= P  # static
    eye = jnp.eye(3, dtype=dt)
    dummy = jnp.zeros((3, 3), dt).at[2, 2].set(1.0)
    # identity on fixed nodes, 1 on the dummy coordinate of free landmark nodes
    extra = jnp.where(
        fixed[:, None, None], eye[None], jnp.where(is_lm_node[:, None, None], dummy[None], c(0.0))
    )

    def prior_residual(x0):
        return W * geometry.log(geometry.between(anchor, x0))

    def split(X):
        return X[:P], X[P:, :2]

    def cost(X):
        rp = prior_residual(X[0])
        return landmark_robust_cost(graph, *split(X), robust) + 0.5 * jnp.sum(rp * rp)

    def linearise(X):
        H, g = _linearise(pattern, graph, X, robust)
        Jp = jax.jacfwd(prior_residual)(X[0]) @ _local_frame(X[0])
        H, g = add_prior(H, g, 0, prior_residual(X[0]), Jp)
        H = eqx.tree_at(lambda m: m.diag, H, H.diag + extra)
        g = jnp.where(fixed[:, None] | (is_lm_node[:, None] & (np.arange(3) == 2)), c(0.0), g)
        return H, g

    def retract(X, delta):
        poses = jax.vmap(_plus)(X[:P], delta[:P])
        return jnp.concatenate([poses, X[P:] + delta[P:]])

    X0 = _nodes(poses0, landmarks0)
    out = gauss_newton_loop(
        cost, linearise, retract, X0, max_steps, rtol, atol, lambda_initial,
        solver=solver, linear=linear, pcg_rtol=pcg_rtol, pcg_max_steps=pcg_max_steps,
        progress=progress,
    )  # fmt: skip
    status = out.status
    poses, landmarks = split(out.x)
    final = landmark_error(graph, poses, landmarks)
    return LandmarkSolution(
        poses=poses,
        landmarks=landmarks,
        initial_error=landmark_error(graph, poses0, landmarks0),
        final_error=final,
        num_steps=out.num_steps,
        num_accepted_steps=out.num_accepted,
        status=status,
        converged=(status == _SUCCESS) & jnp.isfinite(final),
        initial_robust_cost=None
        if robust is None
        else landmark_robust_cost(graph, poses0, landmarks0, robust),
        final_robust_cost=None
        if robust is None
        else landmark_robust_cost(graph, poses, landmarks, robust),
    )


_solve_jit = jax.jit(
    _solve_impl,
    static_argnames=(
        "pattern", "solver", "linear", "pcg_rtol", "pcg_max_steps", "robust", "progress",
    ),
)  # fmt: skip


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def solve_landmarks(
    graph: LandmarkGraph,
    poses0: Float[ArrayLike, "num_poses 3"],
    landmarks0: Float[ArrayLike, "num_landmarks 2"],
    *,
    solver: Literal["lm", "gn"] = "lm",
    linear: Literal["direct", "pcg"] = "direct",
    max_steps: int = 100,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    lambda_initial: float = 1e-5,
    pcg_rtol: float | None = None,
    pcg_max_steps: int = 5000,
    pattern: BlockPattern | None = None,
    robust: Robust | None = None,
    progress: bool | Callable[[SolveProgress], None] = False,
) -> LandmarkSolution:
    """Minimise F over poses and landmarks by sparse Levenberg-Marquardt or Gauss-Newton.

    Cost: :func:`landmark_error` (between-edges plus bearing-range sightings) plus the gauge
    prior ``½ ‖W Logmap(between(x0⁰, x_0))‖²``, ``W = diag(1/prior_sigmas)``, on pose 0 at its
    initial value (gtsam's protocol); ``initial_error``/``final_error`` are F without the prior.

    Each step linearises every factor at once (``vmap`` of ``jax.jacfwd`` of the one-factor
    whitened residual), assembles ``H = JᵀJ`` and ``g = Jᵀr`` on the block pattern of
    :func:`landmark_pattern` (pose-pose, pose-landmark and landmark-landmark blocks; a landmark
    is a 3-coordinate node with a dummy third coordinate) and solves ``(H + λI) δ = −g``
    (``λ = 0`` for GN) with :func:`sparse.solve_direct` (host sparse factorisation, fill-reducing
    ordering computed once per pattern) or :func:`sparse.solve_pcg`. Update: gtsam's retraction,
    ``x ∘ Expmap(δ)`` for a pose (``δ`` in the body frame) and ``l + δ`` for a landmark, so the
    linear systems, the damping and hence the iterates are gtsam's up to rounding (on Victoria
    Park from the EKF-SLAM estimate both take 7 iterations to F 2339.2196). The LM schedule
    and the convergence test are :func:`solve_sparse`'s (gtsam's ``LevenbergMarquardtParams``
    defaults: ``λ₀ = lambda_initial``, ``λ/10`` on acceptance, ``10λ`` on rejection, accept
    when ``ΔF > 0`` and ``ΔF/ΔF_lin > 1e-3``, give up past ``λ = 1e5``; converged when an
    accepted decrease is ``≤ max(atol, rtol · cost)``). Pad poses, pad landmarks and
    landmarks with no real sighting are held at their initial values.

    Never raises on values: ``status`` is an ``optimistix.RESULTS`` code as in
    :func:`solve_sparse` (``nonlinear_max_steps_reached``, ``nonlinear_divergence``,
    ``singular``, ``nonfinite``). Not differentiable (a while loop with host solves).

    Static (recompile on change): ``solver``, ``linear``, ``pcg_rtol``, ``pcg_max_steps``,
    ``pattern``, ``robust``, ``progress`` and the shapes; ``max_steps``, ``rtol``, ``atol``,
    ``prior_sigmas`` and ``lambda_initial`` are traced. Batch graphs sharing one topology with
    ``jax.vmap(lambda g, p, l: solve_landmarks(g, p, l, pattern=pat))(graphs, poses0, lms0)``.

    Args:
        graph: the :class:`LandmarkGraph`.
        poses0: (num_poses, 3) initial poses (metres, radians).
        landmarks0: (num_landmarks, 2) initial landmarks (metres).
        solver: ``"lm"`` or ``"gn"``.
        linear: ``"direct"`` (host sparse LU, default) or ``"pcg"`` (block-Jacobi CG in JAX).
        max_steps: the most linear solves (accepted plus rejected).
        rtol, atol: relative and absolute decrease that ends the solve (gtsam's 1e-5 each).
        prior_sigmas: standard deviations of the gauge prior (metres, metres, radians).
        lambda_initial: LM's initial damping.
        pcg_rtol, pcg_max_steps: CG tolerance and cap for ``linear="pcg"``.
        pattern: :func:`landmark_pattern` of ``graph``; ``None`` builds it (needs concrete
            indices).
        robust: a :class:`jaxslam.graph.Robust` kernel on every between-edge and sighting
            (gtsam's ``noiseModel.Robust``, as in :func:`solve_sparse`: IRLS weights at each
            linearisation, the robust cost for acceptance and convergence; the gauge prior is
            never robust); ``None`` (default) is the Gaussian solve. Static.
        progress: ``True`` prints one line per step on stderr
            (:func:`jaxslam.graph.print_progress`); a callable receives a
            :class:`jaxslam.graph.SolveProgress` per step (through ``jax.debug.callback``, in
            order; static: a new callable recompiles). As :func:`solve_sparse`'s.

    Returns:
        A :class:`LandmarkSolution`.
    """
    if not isinstance(graph, LandmarkGraph):
        raise TypeError(f"graph: expected a LandmarkGraph, got {type(graph).__name__}")
    poses0 = _check_poses(poses0, graph.between)
    landmarks0 = _check_landmarks(landmarks0, graph)
    for name, a in (("poses0", poses0), ("landmarks0", landmarks0)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"{name}: expected floating-point values, got dtype {a.dtype}")
    if landmarks0.dtype != poses0.dtype:
        raise ValueError(
            f"landmarks0: dtype {landmarks0.dtype} differs from poses0's {poses0.dtype}"
        )
    if solver not in ("lm", "gn"):
        raise ValueError(f"solver: expected 'lm' or 'gn', got {solver!r}")
    if linear not in ("direct", "pcg"):
        raise ValueError(f"linear: expected 'direct' or 'pcg', got {linear!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive int, got {max_steps!r}")
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    if not (isinstance(lambda_initial, int | float) and 0 < lambda_initial < _LAMBDA_UPPER):
        raise ValueError(f"lambda_initial: expected a number in (0, 1e5), got {lambda_initial!r}")
    if pcg_rtol is not None and not (isinstance(pcg_rtol, int | float) and pcg_rtol >= 0):
        raise ValueError(f"pcg_rtol: expected None or a number >= 0, got {pcg_rtol!r}")
    if isinstance(pcg_max_steps, bool) or not isinstance(pcg_max_steps, int) or pcg_max_steps < 1:
        raise ValueError(f"pcg_max_steps: expected a positive int, got {pcg_max_steps!r}")
    if len(prior_sigmas) != 3 or not all(float(s) > 0 for s in prior_sigmas):
        raise ValueError(f"prior_sigmas: expected three positive values, got {prior_sigmas}")
    if robust is not None and not isinstance(robust, Robust):
        raise TypeError(f"robust: expected a graph.Robust or None, got {type(robust).__name__}")
    n_nodes = graph.num_poses + graph.num_landmarks
    n_fac = graph.num_edges + graph.num_obs
    if pattern is None:
        idx = (graph.between.i, graph.between.j, graph.obs_pose, graph.obs_landmark)
        if any(_is_traced(a) for a in idx):
            raise ValueError(
                "pattern: the graph's indices are traced (under jit/vmap); pass "
                "pattern=landmark_pattern(graph) built from concrete indices"
            )
        pattern = landmark_pattern(graph)
    elif not isinstance(pattern, BlockPattern):
        raise TypeError(f"pattern: expected a sparse.BlockPattern, got {type(pattern).__name__}")
    elif pattern.num_poses != n_nodes or pattern.num_edges != n_fac:
        raise ValueError(
            f"pattern: built for {pattern.num_poses} nodes and {pattern.num_edges} factors, "
            f"the graph has {n_nodes} (poses + landmarks) and {n_fac} (edges + sightings); "
            "build it with landmark_pattern(graph)"
        )
    else:
        idx = (graph.between.i, graph.between.j, graph.obs_pose, graph.obs_landmark)
        if not any(_is_traced(a) for a in idx):
            want = landmark_pattern(graph)
            if not (
                np.array_equal(pattern.edge_i, want.edge_i)
                and np.array_equal(pattern.edge_j, want.edge_j)
            ):
                raise ValueError("pattern: its indices differ from landmark_pattern(graph)")
    dt = poses0.dtype
    return _solve_jit(
        pattern,
        graph,
        poses0,
        landmarks0,
        jnp.asarray(max_steps, jnp.int32),
        jnp.asarray(rtol, dt),
        jnp.asarray(atol, dt),
        jnp.asarray(prior_sigmas, dt),
        jnp.asarray(lambda_initial, dt),
        solver=solver,
        linear=linear,
        pcg_rtol=None if pcg_rtol is None else float(pcg_rtol),
        pcg_max_steps=int(pcg_max_steps),
        robust=robust,
        progress=_progress_fn(progress),
    )
