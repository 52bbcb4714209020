"""Gauss-Newton and Levenberg-Marquardt pose-graph solves via optimistix (dense, small graphs)."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry
from .._types import Scalar
from ._graph import PoseGraph
from ._residuals import _check_poses, edge_residuals, error, robust_cost
from ._robust import Robust

#: gtsam's benchmark protocol for the gauge: a prior on the first pose with these standard
#: deviations ``(σx, σy, σθ)`` (variances 1e-6, 1e-6, 1e-8).
PRIOR_SIGMAS = (1e-3, 1e-3, 1e-4)


class GraphSolution(eqx.Module):
    """Result of :func:`solve` (arrays only, so a plain ``jax.jit`` can return it).

    Fields:
        poses: (num_poses, 3) solved poses, θ wrapped to [-π, π).
        initial_error: F at ``poses0`` (no prior term).
        final_error: F at ``poses`` (no prior term).
        num_steps: optimistix steps taken (accepted and rejected).
        num_accepted_steps: accepted steps (iterations in gtsam's sense).
        status: the ``optimistix.RESULTS`` code (0 = successful; e.g. max steps reached or a
            failed linear solve otherwise) — compare with ``optx.RESULTS.successful._value``.
        converged: ``status == 0`` and a finite final error.
        initial_robust_cost, final_robust_cost: the robust error ``Σ_e ρ(‖r_e‖)`` at ``poses0``
            and at ``poses`` (:func:`graph.robust_cost`, no prior) for the solve's ``robust``
            kernel; equal to ``initial_error``/``final_error`` when the solve had none. Filled
            by :func:`solve` and :func:`solve_sparse` (``None`` only for a solution built
            elsewhere without them).
    """

    poses: Float[Array, "num_poses 3"]
    initial_error: Scalar
    final_error: Scalar
    num_steps: Int[Array, ""]
    num_accepted_steps: Int[Array, ""]
    status: Int[Array, ""]
    converged: Bool[Array, ""]
    initial_robust_cost: Scalar | None = None
    final_robust_cost: Scalar | None = None


class _Args(eqx.Module):
    graph: PoseGraph
    anchor: Float[Array, "3"]
    prior_weight: Float[Array, "3"]
    poses0: Float[Array, "num_poses 3"]
    robust: Robust | None = eqx.field(static=True, default=None)


def _residual_fn(poses, args: _Args):
    """Residual pytree: whitened edges, the gauge prior on pose 0, and pad poses held fixed."""
    g = args.graph
    r_edges = edge_residuals(g, poses)
    if args.robust is not None:
        # √(2ρ(e)/e²)·r: its ½‖·‖² is exactly ρ(e) (smooth at e = 0, see graph.Robust.ratio_sq)
        s = jnp.sum(r_edges * r_edges, axis=-1)
        r_edges = r_edges * jnp.sqrt(args.robust.ratio_sq(s))[:, None]
    r_prior = args.prior_weight * geometry.log(geometry.between(args.anchor, poses[0]))
    pad = ~g.pose_mask[:, None]
    r_pad = jnp.where(pad, poses - args.poses0, jnp.zeros_like(poses))
    return r_edges, r_prior, r_pad


def _default_tol(dtype) -> float:
    return 1e-8 if jnp.finfo(dtype).bits >= 64 else 1e-5


def _make_solver(solver, rtol, atol, linear_solver):
    if not isinstance(solver, str):
        if linear_solver is not None:
            raise ValueError("linear_solver: give it only with solver='lm' or 'gn'")
        return solver
    ls = lx.Normal(lx.Cholesky()) if linear_solver is None else linear_solver
    if solver == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=ls)
    if solver == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=ls)
    raise ValueError(f"solver: expected 'lm', 'gn' or an optimistix solver, got {solver!r}")


def solve(
    graph: PoseGraph,
    poses0: Float[ArrayLike, "num_poses 3"],
    *,
    solver: str | optx.AbstractLeastSquaresSolver = "lm",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    linear_solver: lx.AbstractLinearSolver | None = None,
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    adjoint: optx.AbstractAdjoint = optx.ImplicitAdjoint(),
    throw: bool = False,
    robust: Robust | None = None,
) -> GraphSolution:
    """Minimise the pose-graph error F from ``poses0`` with optimistix Gauss-Newton / LM.

    Minimises ``½ Σ_e ‖L_e Logmap(between(z_e, between(x_i, x_j)))‖² + ½ ‖W Logmap(between(
    x0⁰, x_0))‖²``: the gauge is fixed by a prior on pose 0 at its initial value with
    ``W = diag(1/prior_sigmas)`` (gtsam's protocol); F reported in the result excludes it. Pad
    poses (``pose_mask = False``) are held at ``poses0``. Each step solves the dense
    (damped) linearised system ``(JᵀJ + λI) δ = -Jᵀr`` (``λ = 0`` for GN); the update is
    additive in ``(x, y, θ)`` (the optimum is the same as with gtsam's retraction; θ is wrapped
    on output). Termination: optimistix's Cauchy test — the step and the residual change are
    both below ``atol + rtol·|·|`` elementwise.

    Robust kernels: with ``robust=Robust(kind, k)`` every edge's cost ``½‖r_e‖²`` becomes
    ``ρ(‖r_e‖)`` (gtsam's ``noiseModel.Robust`` on the whitened residual; the gauge prior and
    pad poses are never robustified), so the minimised objective is ``Σ_e ρ(‖r_e‖) + ½‖W
    Logmap(…)‖²``, gtsam's robust graph error. To stay a least-squares problem that optimistix
    solves (and differentiates) as is, each edge residual is scaled by ``√(2ρ(e)/e²)`` — its
    ``½‖·‖²`` is exactly ``ρ(e)`` — rather than reweighted by IRLS with frozen weights: the
    objective, its stationary points and so the optimum are gtsam's, the iterates differ (the
    Jacobian includes the kernel's derivative). :func:`solve_sparse` does gtsam's IRLS itself.
    ``robust=None`` (default) is the plain Gaussian solve, unchanged.

    Dense: the Jacobian is materialised, (3E+3+3P) × 3P — for small/medium graphs. The seam
    for a sparse path is ``linear_solver``: any ``lineax.AbstractLinearSolver``; it receives a
    matrix-free operator (``FunctionLinearOperator``) whose input is the (P, 3) pose pytree and
    whose output is the residual pytree ``(edges (E, 3), prior (3,), pad (P, 3))`` (for LM:
    paired with the damping block ``√λ·δ``).

    Differentiable: gradients w.r.t. ``graph`` (``z``, ``sqrt_info``) and ``poses0`` flow by
    optimistix's ``ImplicitAdjoint`` (implicit function theorem at the solution, with a dense
    linear solve) unless another ``adjoint`` is given.

    Static (recompile on change): ``solver``, ``rtol``, ``atol``, ``max_steps``,
    ``linear_solver``, ``prior_sigmas``, ``adjoint``, ``throw``, ``robust`` and the shapes.
    Batch: ``jax.vmap(lambda g, p: solve(g, p))(graphs, poses0)`` (equal padded sizes).

    Args:
        graph: the :class:`PoseGraph`.
        poses0: (num_poses, 3) initial poses ``(x, y, θ)``.
        solver: ``"lm"`` (optimistix LevenbergMarquardt), ``"gn"`` (GaussNewton), or any
            optimistix least-squares solver instance.
        rtol, atol: termination tolerances (default 1e-8 in float64, 1e-5 in float32).
        max_steps: the most optimistix steps; reaching it gives ``converged = False``.
        linear_solver: lineax solver for each step. Default ``lineax.Normal(lineax.Cholesky())``
            (Cholesky of the normal equations, as gtsam; a singular GN system gives a
            non-finite F and ``converged = False``). ``lineax.QR()`` is more robust for
            ill-conditioned graphs and much slower (FR079, 2967 unknowns: ~20 s per GN step
            with QR vs ~3 s with Cholesky on 2 CPU cores).
        prior_sigmas: standard deviations of the gauge prior (metres, metres, radians).
        adjoint: optimistix adjoint for differentiation.
        throw: raise on failure (keep ``False`` under ``vmap``: status is per problem).
        robust: a :class:`Robust` kernel for every edge, or ``None`` (Gaussian edges).

    Returns:
        A :class:`GraphSolution`.
    """
    poses0 = _check_poses(poses0, graph)
    if not jnp.issubdtype(poses0.dtype, jnp.floating):
        raise ValueError(f"poses0: expected floating-point poses, got dtype {poses0.dtype}")
    if len(prior_sigmas) != 3 or not all(float(s) > 0 for s in prior_sigmas):
        raise ValueError(f"prior_sigmas: expected three positive values, got {prior_sigmas}")
    dtype = poses0.dtype
    rtol = _default_tol(dtype) if rtol is None else rtol
    atol = _default_tol(dtype) if atol is None else atol
    if robust is not None and not isinstance(robust, Robust):
        raise TypeError(f"robust: expected a graph.Robust or None, got {type(robust).__name__}")
    optimiser = _make_solver(solver, rtol, atol, linear_solver)
    args = _Args(
        graph=graph,
        anchor=poses0[0],
        prior_weight=1.0 / jnp.asarray(prior_sigmas, dtype=dtype),
        poses0=poses0,
        robust=robust,
    )
    sol = optx.least_squares(
        _residual_fn,
        optimiser,
        poses0,
        args=args,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
    )
    poses = sol.value
    poses = poses.at[:, 2].set(geometry.wrap_angle(poses[:, 2]))
    final = error(graph, poses)
    num_steps = jnp.asarray(sol.stats["num_steps"])
    accepted: Any = getattr(sol.state, "num_accepted_steps", num_steps)
    status = jnp.asarray(sol.result._value)
    return GraphSolution(
        poses=poses,
        initial_error=error(graph, poses0),
        final_error=final,
        num_steps=num_steps,
        num_accepted_steps=jnp.asarray(accepted),
        status=status,
        converged=(status == 0) & jnp.isfinite(final),
        initial_robust_cost=robust_cost(graph, poses0, robust),
        final_robust_cost=robust_cost(graph, poses, robust),
    )
