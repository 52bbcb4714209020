"""Implicit differentiation of the sparse pose-graph solve, with a sparse adjoint.

At a minimiser ``x*(θ)`` of ``Φ(x; θ)`` the gradient vanishes, ``∇ₓΦ(x*(θ); θ) = 0``, so by the
implicit function theorem ``dx*/dθ = -H⁻¹ ∂θ∇ₓΦ`` with ``H = ∇²ₓΦ(x*)``, and a loss ``ℓ(x*)``
has ``dℓ/dθ = -(∂θ∇ₓΦ)ᵀ H⁻¹ ∇ₓℓ``: one linear solve with ``H`` (the adjoint) and one
vector-Jacobian product of ``∇ₓΦ``, whatever the number of parameters and however many solver
iterations led to ``x*``. ``H`` is the *exact* Hessian, assembled block-sparsely from per-edge
6x6 Hessians (it has the pattern of ``JᵀJ``), and the adjoint system is solved by the sparse
solvers of :mod:`jaxslam.graph.sparse`, never as a dense ``3N x 3N`` matrix.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .. import geometry
from ._graph import PoseGraph
from ._residuals import _check_poses, error
from ._solve import PRIOR_SIGMAS, GraphSolution
from ._sparse import BlockPattern, BlockSparseMatrix, assemble, solve_direct, solve_pcg
from ._sparse_solve import solve_sparse

if TYPE_CHECKING:
    from ._robust import Robust


def _edge_cost(x_i, x_j, z, L, robust=None):
    """One edge's cost: ``½‖r‖²``, or ``ρ(‖r‖)`` with a robust kernel (``r`` whitened)."""
    r = L @ geometry.log(geometry.between(z, geometry.between(x_i, x_j)))
    s = jnp.sum(r * r)
    return 0.5 * s if robust is None else robust.loss_sq(s)


def _edge_hessians(xi, xj, z, L, robust):
    h = jax.hessian(lambda a, b, zz, LL: _edge_cost(a, b, zz, LL, robust), argnums=(0, 1))
    return jax.vmap(h)(xi, xj, z, L)


def _edges_total(graph: PoseGraph, poses, robust):
    c = jax.vmap(lambda a, b, zz, LL: _edge_cost(a, b, zz, LL, robust))(
        poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info
    )
    return jnp.sum(jnp.where(graph.mask, c, jnp.zeros((), c.dtype)))


def _prior_cost(x0, anchor, W):
    r = W * geometry.log(geometry.between(anchor, x0))
    return 0.5 * jnp.sum(r * r)


def objective(
    graph: PoseGraph,
    poses: Float[Array, "num_poses 3"],
    poses0: Float[Array, "num_poses 3"],
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    robust: Robust | None = None,
) -> Float[Array, ""]:
    """The cost ``Φ`` that :func:`solve_sparse` minimises, as a differentiable function.

    ``Φ(x) = Σ_e ρ(‖r_e‖) + ½ ‖W Logmap(between(x0⁰, x_0))‖² + ½ Σ_{pad k} ‖x_k - x_k⁰‖²``
    with ``r_e`` the whitened edge residuals, ``ρ(e) = e²/2`` (so the first term is the error F)
    or a robust kernel's ``ρ`` (``robust``), ``W = diag(1/prior_sigmas)`` the gauge prior on
    pose 0 at its initial value ``x0⁰ = poses0[0]``, and pad poses (``pose_mask = False``) tied
    to ``poses0`` (solve_sparse holds them fixed; this term has the same stationary point and
    gives them a unit Hessian block). Masked edges contribute nothing.

    Static: ``prior_sigmas``, ``robust`` and the shapes. Batch:
    ``jax.vmap(objective)(graphs, poses, poses0s)``.
    """
    dt = poses.dtype
    W = 1.0 / jnp.asarray(prior_sigmas, dt)
    pad = ~graph.pose_mask[:, None]
    d = jnp.where(pad, poses - poses0, jnp.zeros((), dt))
    prior = _prior_cost(poses[0], poses0[0], W)
    return _edges_total(graph, poses, robust) + prior + 0.5 * jnp.sum(d * d)


def hessian(
    graph: PoseGraph,
    poses: Float[Array, "num_poses 3"],
    poses0: Float[Array, "num_poses 3"],
    *,
    pattern: BlockPattern,
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    robust: Robust | None = None,
) -> BlockSparseMatrix:
    """The exact Hessian ``∇²ₓΦ`` of :func:`objective`, block-sparse on ``pattern``.

    Each edge contributes the 6x6 Hessian of its cost (``½‖r‖²`` or ``ρ(‖r‖)``,
    ``r = L Logmap(between(z, between(x_i, x_j)))``) w.r.t. ``(x_i, x_j)``: for the Gaussian
    cost ``J_eᵀJ_e + Σ_k r_k ∇²r_k``, i.e. Gauss-Newton's ``JᵀJ`` plus the residual-curvature
    term (which vanishes only at zero residual). It is ``jax.hessian`` of the one-edge cost,
    assembled with :func:`sparse.assemble`; the prior adds its 3x3 Hessian to pose 0 and pad
    poses get identity blocks. Coordinates: additive ``(x, y, θ)``, as :func:`solve_sparse`.

    Static: ``pattern``, ``prior_sigmas``, ``robust``. Batch:
    ``jax.vmap(lambda g, x, x0: hessian(g, x, x0, pattern=pattern))(graphs, xs, x0s)``.
    """
    dt = poses.dtype
    W = 1.0 / jnp.asarray(prior_sigmas, dt)
    (Hii, Hij), (_, Hjj) = _edge_hessians(
        poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info, robust
    )
    H = assemble(pattern, Hii, Hij, Hjj, graph.mask)
    Hp = jax.hessian(_prior_cost)(poses[0], poses0[0], W)
    eye = jnp.eye(3, dtype=dt)
    pad = ~graph.pose_mask[:, None, None]
    diag = H.diag.at[0].add(Hp) + jnp.where(pad, eye[None], jnp.zeros((), dt))
    return eqx.tree_at(lambda m: m.diag, H, diag)


def _solve_kwargs(opts):
    kw = dict(opts)
    if kw.get("robust") is None:
        kw.pop("robust", None)  # works with or without solve_sparse's robust argument
    return kw


@eqx.filter_custom_vjp
def _solve_poses(vjp_arg, pattern, opts):
    graph, poses0 = vjp_arg
    return solve_sparse(graph, poses0, pattern=pattern, **_solve_kwargs(opts))


@_solve_poses.def_fwd
def _solve_poses_fwd(perturbed, vjp_arg, pattern, opts):
    sol = _solve_poses.fn(vjp_arg, pattern, opts)
    return sol, sol.poses


@_solve_poses.def_bwd
def _solve_poses_bwd(poses, grad_obj, perturbed, vjp_arg, pattern, opts):
    graph, poses0 = vjp_arg
    kw = dict(opts)
    sigmas, robust = kw["prior_sigmas"], kw.get("robust")
    xbar = grad_obj.poses
    if xbar is None:
        xbar = jnp.zeros_like(poses)
    # the adjoint system H λ = x̄ with the exact Hessian at the solution, solved sparsely
    H = hessian(graph, poses, poses0, pattern=pattern, prior_sigmas=sigmas, robust=robust)
    if kw["linear"] == "pcg":
        adj = solve_pcg(H, xbar, rtol=kw["pcg_rtol"], max_steps=kw["pcg_max_steps"])
    else:
        adj = solve_direct(H, xbar)
    lam = jax.lax.stop_gradient(adj.x)
    # a failed adjoint solve (singular Hessian: under-determined graph) gives NaN, not zeros
    lam = jnp.where(adj.converged, lam, jnp.full_like(lam, jnp.nan))
    diff, static = eqx.partition((graph, poses0), eqx.is_inexact_array)

    def grad_phi(d):
        g, p0 = eqx.combine(d, static)
        return jax.grad(lambda x: objective(g, x, p0, sigmas, robust))(poses)

    _, vjp = jax.vjp(grad_phi, diff)
    (cot,) = vjp(-lam)
    return cot


def solve_sparse_implicit(
    graph: PoseGraph,
    poses0: Float[ArrayLike, "num_poses 3"],
    *,
    solver: Literal["lm", "gn"] = "lm",
    linear: Literal["direct", "pcg"] = "direct",
    max_steps: int = 100,
    rtol: float | None = None,
    atol: float | None = None,
    prior_sigmas: tuple[float, float, float] = PRIOR_SIGMAS,
    lambda_initial: float = 1e-5,
    pcg_rtol: float | None = None,
    pcg_max_steps: int = 5000,
    pattern: BlockPattern | None = None,
    robust: Robust | None = None,
) -> GraphSolution:
    """:func:`solve_sparse`, differentiable by the implicit function theorem with a sparse adjoint.

    The forward pass is exactly :func:`solve_sparse` (sparse GN/LM, same arguments), with
    tolerances defaulting tighter (1e-10 in float64, 1e-5 in float32): gradients are only as
    good as the optimum. Reverse mode (``jax.grad``/``jax.vjp``) does not unroll the iterations:
    with ``Φ`` the solved cost (:func:`objective`) and ``x*`` its minimiser, ``∇ₓΦ(x*; θ) = 0``
    gives, for the cotangent ``x̄`` of the poses,

        ``H λ = x̄``  with ``H = ∇²ₓΦ(x*)`` the exact Hessian (:func:`hessian`),
        ``θ̄ = -(∂θ ∇ₓΦ(x*; θ))ᵀ λ``  (one ``jax.vjp`` of ``∇ₓΦ``),

    for ``θ`` = the float leaves of ``graph`` (``z``, ``sqrt_info``) and ``poses0``. The adjoint
    system is solved on ``pattern`` by :func:`sparse.solve_direct` (host sparse factorisation,
    ``linear="direct"``) or :func:`sparse.solve_pcg` (``linear="pcg"``), never as a dense
    matrix. The exact Hessian (not Gauss-Newton's ``JᵀJ``, which is exact only at zero residual)
    makes the gradient exact at the optimum. ``poses0`` enters only through the gauge prior's
    anchor ``poses0[0]`` and the pad poses (a local minimiser does not depend on the rest of the
    start), so its gradient is zero elsewhere. ``initial_error``/``final_error`` (and the robust
    costs) are recomputed from the poses, so they are differentiable too. A noise scale ``s``
    is differentiated by passing ``sqrt_info = s · L`` (chain rule). ``robust`` (a
    ``graph.Robust`` kernel) is passed to :func:`solve_sparse`; its ``Φ`` is then
    ``Σ ρ(‖r_e‖) + prior`` (the stationary points of gtsam's IRLS).

    Valid where the solve converged (check ``converged``) to a strict local minimum (``H``
    positive definite); a singular Hessian (a pose no edge touches, a missing gauge) gives NaN
    gradients rather than silently wrong ones. Forward mode (``jax.jvp``) is not supported (a
    ``custom_vjp``). Static: everything but ``graph`` and ``poses0`` (here the solver options
    are compile-time). Batch (graphs sharing a pattern):
    ``jax.vmap(jax.grad(lambda z: loss(solve_sparse_implicit(
    eqx.tree_at(lambda g: g.z, G, z), p0, pattern=pat))))(zs)``.

    Returns:
        A :class:`GraphSolution` (as :func:`solve_sparse`).
    """
    if not isinstance(graph, PoseGraph):
        raise TypeError(f"graph: expected a PoseGraph, got {type(graph).__name__}")
    poses0 = _check_poses(poses0, graph)
    if not jnp.issubdtype(poses0.dtype, jnp.floating):
        raise ValueError(f"poses0: expected floating-point poses, got dtype {poses0.dtype}")
    if linear not in ("direct", "pcg"):
        raise ValueError(f"linear: expected 'direct' or 'pcg', got {linear!r}")
    big = jnp.finfo(poses0.dtype).bits >= 64
    rtol = (1e-10 if big else 1e-5) if rtol is None else rtol
    atol = (1e-10 if big else 1e-5) if atol is None else atol
    if pattern is None:
        if isinstance(graph.i, jax.core.Tracer) or isinstance(graph.j, jax.core.Tracer):
            raise ValueError(
                "pattern: graph.i/graph.j are traced (under jit/vmap); pass "
                "pattern=sparse.BlockPattern(i, j, num_poses) built from concrete indices"
            )
        pattern = BlockPattern(np.asarray(graph.i), np.asarray(graph.j), graph.num_poses)
    if len(prior_sigmas) != 3 or not all(float(s) > 0 for s in prior_sigmas):
        raise ValueError(f"prior_sigmas: expected three positive values, got {prior_sigmas}")
    opts = (
        ("solver", solver),
        ("linear", linear),
        ("max_steps", max_steps),
        ("rtol", rtol),
        ("atol", atol),
        ("prior_sigmas", tuple(float(s) for s in prior_sigmas)),
        ("lambda_initial", lambda_initial),
        ("pcg_rtol", pcg_rtol),
        ("pcg_max_steps", pcg_max_steps),
        ("robust", robust),
    )
    return _solve_implicit_jit(graph, poses0, pattern, opts)


@eqx.filter_jit
def _solve_implicit_jit(graph, poses0, pattern, opts):
    # jitted so that the backward pass (Hessian assembly, adjoint solve, vjp) is compiled too
    robust = dict(opts)["robust"]
    sol = _solve_poses((graph, poses0), pattern, opts)
    poses = sol.poses
    # recompute the reported costs from the differentiable poses
    sol = eqx.tree_at(
        lambda s: (s.initial_error, s.final_error),
        sol,
        (error(graph, poses0), error(graph, poses)),
    )
    if getattr(sol, "final_robust_cost", None) is not None:
        sol = eqx.tree_at(
            lambda s: (s.initial_robust_cost, s.final_robust_cost),
            sol,
            (_edges_total(graph, poses0, robust), _edges_total(graph, poses, robust)),
        )
    return sol
