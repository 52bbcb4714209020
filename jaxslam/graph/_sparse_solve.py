"""Sparse Gauss-Newton / Levenberg-Marquardt for real pose graphs (one compiled call)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .. import geometry
from . import _block_kernels
from ._edge_solve import EdgeSystem
from ._graph import PoseGraph
from ._lm import (  # noqa: F401  (SolveProgress and print_progress: re-exported here)
    _LAMBDA_UPPER,
    _SUCCESS,
    SolveProgress,
    _progress_fn,
    gauss_newton_loop,
    print_progress,
)
from ._residuals import _check_poses, error, robust_cost
from ._robust import Robust
from ._solve import PRIOR_SIGMAS, GraphSolution
from ._sparse import (
    BlockPattern,
    add_prior,
    normal_equations,
)


def _edge_residual(x_i, x_j, z, L):
    """One edge's whitened residual ``L · Logmap(between(z, between(x_i, x_j)))`` (gtsam)."""
    e = geometry.log(geometry.between(z, geometry.between(x_i, x_j)))
    # L @ e by columns: elementwise, so XLA fuses it into the residual and Jacobian fusions; as
    # a dot (batched 3x3 products over the edges and the vmapped batch) it needed layout copies
    # and took more than a quarter of XLA's time in a 64-copy batch (FR079 and CSAIL 10-23%
    # faster overall, 2026-12-21, one process; a sum over a broadcast product was slower)
    return L[:, 0] * e[0] + L[:, 1] * e[1] + L[:, 2] * e[2]


_edge_jacobians = jax.vmap(jax.jacfwd(_edge_residual, argnums=(0, 1)))
_edge_residuals = jax.vmap(_edge_residual)


def _solve_impl(
    pattern: BlockPattern,
    graph: PoseGraph,
    poses0: Array,
    max_steps: Array,
    rtol: Array,
    atol: Array,
    prior_sigmas: Array,
    lambda_initial: Array,
    *,
    solver: str,
    linear: str,
    pcg_rtol: float | None,
    pcg_max_steps: int,
    robust: Robust | None = None,
    progress: Callable[[SolveProgress], None] | None = None,
) -> GraphSolution:
    dt = poses0.dtype
    c = lambda v: jnp.asarray(v, dt)
    W = 1.0 / prior_sigmas
    anchor = poses0[0]
    pad = ~graph.pose_mask  # pad poses: held fixed
    eye = jnp.eye(3, dtype=dt)

    def prior_residual(x0):
        return W * geometry.log(geometry.between(anchor, x0))

    def cost(poses):
        r = jnp.where(
            graph.mask[:, None],
            _edge_residuals(poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info),
            c(0.0),
        )
        rp = prior_residual(poses[0])
        if robust is None:
            return 0.5 * jnp.sum(r * r) + 0.5 * jnp.sum(rp * rp)
        rho = robust.loss_sq(jnp.sum(r * r, axis=-1))  # masked edges: ρ(0) = 0
        return jnp.sum(rho) + 0.5 * jnp.sum(rp * rp)

    def linearise(poses):
        xi, xj = poses[graph.i], poses[graph.j]
        r = _edge_residuals(xi, xj, graph.z, graph.sqrt_info)
        J_i, J_j = _edge_jacobians(xi, xj, graph.z, graph.sqrt_info)
        if robust is not None:  # masked edges are dropped by the assembly anyway
            r, J_i, J_j = robust.whiten(r, J_i, J_j)
        rp, Jp = prior_residual(poses[0]), jax.jacfwd(prior_residual)(poses[0])
        if linear == "direct" and _block_kernels.importable():
            # numba: the host sums the edges' blocks into the factor storage (see _edge_solve)
            return EdgeSystem(
                r=r, J_i=J_i, J_j=J_j, mask=graph.mask, add_H=(Jp.T @ Jp)[None],
                add_g=(Jp.T @ rp)[None], fixed=pad, pattern=pattern, add_idx=(0,),
            )  # fmt: skip
        H, g = normal_equations(pattern, r, J_i, J_j, graph.mask)
        H, g = add_prior(H, g, 0, rp, Jp)
        # pad poses: identity block, zero gradient, so their step is exactly zero
        H = eqx.tree_at(
            lambda m: m.diag, H, H.diag + jnp.where(pad[:, None, None], eye[None], c(0.0))
        )
        g = jnp.where(pad[:, None], c(0.0), g)
        return H, g

    def retract(poses, delta):
        new = poses + delta
        return new.at[:, 2].set(geometry.wrap_angle(new[:, 2]))

    out = gauss_newton_loop(
        cost, linearise, retract, poses0, max_steps, rtol, atol, lambda_initial,
        solver=solver, linear=linear, pcg_rtol=pcg_rtol, pcg_max_steps=pcg_max_steps,
        progress=progress,
    )  # fmt: skip
    poses, status = out.x, out.status
    final = error(graph, poses)
    return GraphSolution(
        poses=poses,
        initial_error=error(graph, poses0),
        final_error=final,
        num_steps=out.num_steps,
        num_accepted_steps=out.num_accepted,
        status=status,
        converged=(status == _SUCCESS) & jnp.isfinite(final),
        initial_robust_cost=robust_cost(graph, poses0, robust),
        final_robust_cost=robust_cost(graph, poses, robust),
    )


_solve_jit = jax.jit(
    _solve_impl,
    static_argnames=(
        "pattern",
        "solver",
        "linear",
        "pcg_rtol",
        "pcg_max_steps",
        "robust",
        "progress",
    ),
)


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def solve_sparse(
    graph: PoseGraph,
    poses0: Float[ArrayLike, "num_poses 3"],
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
) -> GraphSolution:
    """Minimise the pose-graph error F by sparse Gauss-Newton or Levenberg-Marquardt (gtsam-like).

    Cost: ``½ Σ_e ‖L_e Logmap(between(z_e, between(x_i, x_j)))‖² + ½ ‖W Logmap(between(x0⁰,
    x_0))‖²`` with ``W = diag(1/prior_sigmas)`` (gtsam's benchmark protocol fixes the gauge with
    this prior on pose 0 at its initial value); ``final_error``/``initial_error`` are F without
    the prior. Pad poses (``pose_mask = False``) stay at ``poses0``.

    Each step linearises every edge at once (``vmap`` of ``jax.jacfwd`` of the one-edge
    whitened residual w.r.t. ``(x_i, x_j)``), assembles ``H = JᵀJ``, ``g = Jᵀr`` on
    ``pattern`` (built once) and solves ``(H + λI) δ = -g`` (``λ = 0`` for GN).
    ``linear="direct"``: the host solve of :func:`sparse.solve_direct` (a sparse Cholesky or
    LU); with numba installed (the ``fast`` extra) the edges' residuals and Jacobian blocks go to
    the host, which sums ``JᵀJ`` and ``Jᵀr`` straight into the block Cholesky's storage (the
    sums of :func:`sparse.normal_equations`, which assembles them in JAX without numba;
    unpacked into the pattern's layout for CHOLMOD and SuperLU).
    ``linear="pcg"``: :func:`sparse.normal_equations` and :func:`sparse.solve_pcg`
    (block-Jacobi CG), all in JAX. Update: additive in
    ``(x, y, θ)`` with θ wrapped, as :func:`graph.solve` (it has the same minimisers as gtsam's
    SE(2) retraction and keeps the Jacobian a plain ``jacfwd`` in the pose coordinates, so this
    solver and the dense one share one parametrisation; iteration counts can differ from
    gtsam's by one).

    LM follows gtsam's ``LevenbergMarquardtParams`` defaults: ``λ₀ = lambda_initial``, Levenberg
    damping ``λI``, a step is accepted when the actual decrease ``ΔF`` is positive and
    ``ΔF / ΔF_lin > 1e-3`` (``ΔF_lin = -(gᵀδ + ½ δᵀHδ)`` of the undamped model), then
    ``λ ← λ/10``; else ``λ ← 10λ`` (a failed linear solve counts as a rejection), giving up
    when ``λ > 1e5``. GN accepts a step only if it lowers the cost. Convergence (gtsam's
    test): an accepted step whose decrease is ``≤ max(atol, rtol · cost)``, or a step whose
    actual and predicted changes are both below that (already at the optimum). The whole loop
    is one ``lax.while_loop`` under ``jit`` (the host solve runs through ``pure_callback``).

    Robust kernels: ``robust=Robust(kind, k)`` replaces every edge's ``½‖r_e‖²`` by ``ρ(‖r_e‖)``
    exactly as gtsam's ``noiseModel.Robust``: each linearisation scales the whitened edge
    residual and Jacobian by ``√w(‖r_e‖)`` (IRLS, weights at the linearisation point), and the
    cost that LM accepts/rejects on and the convergence test use is ``Σ_e ρ(‖r_e‖)`` plus the
    (never robustified) gauge prior. ``robust=None`` (default) is the Gaussian solve, unchanged.

    Progress: ``progress=True`` prints one line per step on stderr (:func:`print_progress`);
    a callable receives a :class:`SolveProgress` per step instead. It runs through an ordered
    ``jax.debug.callback`` inside the compiled loop (a host round trip per step; meant for one
    problem: under ``vmap`` it fires per problem and keeps firing for finished problems until the
    whole batch stops). ``False`` (default) compiles no callback at all.

    Never raises on values (``throw=False`` behaviour): ``status`` is an ``optimistix.RESULTS``
    code — 0 converged, ``nonlinear_max_steps_reached`` (``max_steps`` steps, accepted and
    rejected, without convergence), ``nonlinear_divergence`` (LM: λ passed 1e5; GN: the step
    raised the cost), ``singular`` (GN: the linear solve failed, e.g. an indeterminate system),
    ``nonfinite`` (non-finite cost at ``poses0``; no step is taken). ``converged`` is
    ``status == 0`` and a finite F. NaN never reaches the result poses: a non-finite step is
    rejected.

    Not differentiable (a while loop with host solves); use :func:`graph.solve` for gradients.
    Static (recompile on change): ``solver``, ``linear``, ``pcg_rtol``, ``pcg_max_steps``,
    ``pattern``, ``robust``, ``progress`` and the shapes; ``max_steps``, ``rtol``, ``atol``,
    ``prior_sigmas`` and ``lambda_initial`` are traced (no recompile). The pattern is built on
    the host from ``graph.i``/``graph.j``, so call it with concrete arrays, or pass
    ``pattern=sparse.BlockPattern(i, j, num_poses)`` to call it under ``jit``/``vmap`` (every
    graph in a batch must then have those edge indices):
    ``jax.vmap(lambda g, p: solve_sparse(g, p, pattern=pat))(graphs, poses0)``.

    Args:
        graph: the :class:`PoseGraph`.
        poses0: (num_poses, 3) initial poses ``(x, y, θ)`` (metres, radians).
        solver: ``"lm"`` (Levenberg-Marquardt) or ``"gn"`` (Gauss-Newton).
        linear: ``"direct"`` (host sparse Cholesky or LU, default) or ``"pcg"``.
        max_steps: the most linear solves (accepted plus rejected steps).
        rtol, atol: relative and absolute decrease of the cost that ends the solve (gtsam's
            defaults, 1e-5 each; pass smaller values for a tighter optimum).
        prior_sigmas: standard deviations of the gauge prior (metres, metres, radians).
        lambda_initial: LM's initial damping λ₀.
        pcg_rtol, pcg_max_steps: CG tolerance (default 1e-10 in float64, 1e-5 in float32) and
            iteration cap, for ``linear="pcg"``.
        pattern: the :class:`sparse.BlockPattern` of ``(graph.i, graph.j, num_poses)``;
            ``None`` builds it (needs concrete ``graph.i``/``graph.j``).
        robust: a :class:`Robust` kernel for every edge, or ``None`` (Gaussian edges).
        progress: ``False``, ``True`` (print each step to stderr) or a callable taking a
            :class:`SolveProgress` (a new callable object recompiles; reuse one).

    Returns:
        A :class:`GraphSolution`: ``num_accepted_steps`` are gtsam's iterations,
        ``num_steps`` every linear solve.
    """
    if not isinstance(graph, PoseGraph):
        raise TypeError(f"graph: expected a PoseGraph, got {type(graph).__name__}")
    poses0 = _check_poses(poses0, graph)
    if not jnp.issubdtype(poses0.dtype, jnp.floating):
        raise ValueError(f"poses0: expected floating-point poses, got dtype {poses0.dtype}")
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
    progress_fn = _progress_fn(progress)
    if pattern is None:
        if _is_traced(graph.i) or _is_traced(graph.j):
            raise ValueError(
                "pattern: graph.i/graph.j are traced (under jit/vmap); pass "
                "pattern=sparse.BlockPattern(i, j, num_poses) built from concrete indices"
            )
        pattern = BlockPattern(np.asarray(graph.i), np.asarray(graph.j), graph.num_poses)
    elif not isinstance(pattern, BlockPattern):
        raise TypeError(f"pattern: expected a sparse.BlockPattern, got {type(pattern).__name__}")
    else:
        if pattern.num_poses != graph.num_poses or pattern.num_edges != graph.num_edges:
            raise ValueError(
                f"pattern: built for {pattern.num_poses} poses and {pattern.num_edges} edges, "
                f"the graph has {graph.num_poses} and {graph.num_edges}"
            )
        if not (_is_traced(graph.i) or _is_traced(graph.j)) and not (
            np.array_equal(pattern.edge_i, np.asarray(graph.i))
            and np.array_equal(pattern.edge_j, np.asarray(graph.j))
        ):
            raise ValueError("pattern: its edge indices differ from graph.i/graph.j")
    return _solve_jit(
        pattern,
        graph,
        poses0,
        jnp.asarray(max_steps, jnp.int32),
        jnp.asarray(rtol, poses0.dtype),
        jnp.asarray(atol, poses0.dtype),
        jnp.asarray(prior_sigmas, poses0.dtype),
        jnp.asarray(lambda_initial, poses0.dtype),
        solver=solver,
        linear=linear,
        pcg_rtol=None if pcg_rtol is None else float(pcg_rtol),
        pcg_max_steps=int(pcg_max_steps),
        robust=robust,
        progress=progress_fn,
    )
