"""Fitting pose-graph noise: the odometry / loop-closure σ ratio by gradients through the solve,
and the absolute σ scales by the likelihood of the measurements at the true poses.

Why two losses. Scaling every information matrix by one factor ``c`` multiplies the error F by
``c`` and leaves its minimiser unchanged, so any loss computed from the *solved poses* (here the
squared error to the true poses, :func:`solved_pose_loss`) depends on the noise only through the
ratio of the odometry to the loop-closure standard deviations. The absolute scales need a
likelihood with its normalising ``−½ log det Ω`` term: :func:`true_pose_nll` is the negative
log-likelihood of the measurements given the true poses (simulation knows them). That is the
exact likelihood, not the Laplace approximation of a marginal one, and each edge class's σ is
identified by its own residuals; its minimiser has a closed form (the per-component RMS of the
true-pose residuals), which the tests use as the oracle.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float

from .. import geometry, graph
from .._types import PRNGKey


class PoseGraphNoise(eqx.Module):
    """Log standard deviations of the two edge classes of a pose graph (arrays only).

    ``log_sigma_odometry`` and ``log_sigma_loop``: (3,) each, of the tangent-space edge error
    ``Logmap(between(z, between(x_i, x_j)))`` components ``(x, y, θ)`` (m, m, rad). An edge's
    square-root information is ``diag(1 / σ)`` with ``σ = exp(clip(log σ, −12, 6))``.
    """

    log_sigma_odometry: Float[Array, "3"]
    log_sigma_loop: Float[Array, "3"]

    @staticmethod
    def from_sigmas(odometry, loop) -> PoseGraphNoise:
        return PoseGraphNoise(
            log_sigma_odometry=jnp.log(jnp.asarray(odometry)),
            log_sigma_loop=jnp.log(jnp.asarray(loop)),
        )

    def scaled(self, log_scale: Float[Array, ""]) -> PoseGraphNoise:
        """Both classes' σ multiplied by ``exp(log_scale)`` (every Ω divided by its square)."""
        return PoseGraphNoise(self.log_sigma_odometry + log_scale, self.log_sigma_loop + log_scale)

    def with_ratio(self, log_ratio: Float[Array, ""]) -> PoseGraphNoise:
        """Odometry σ multiplied by ``exp(log_ratio)``, loop σ kept: ``log_ratio`` moves only the
        ratio ``σ_odometry / σ_loop`` (the one thing a solved-pose loss identifies)."""
        return PoseGraphNoise(self.log_sigma_odometry + log_ratio, self.log_sigma_loop)


class SimulatedGraph(eqx.Module):
    """A simulated pose graph with its ground truth (arrays only; batch with ``jax.vmap``).

    Fields:
        graph: the :class:`jaxslam.graph.PoseGraph`; its ``sqrt_info`` holds the simulator's true
            noise (use :func:`apply_noise` to put other values in).
        poses0: (num_poses, 3) initial guess: the measured odometry chained from the true pose 0.
        true_poses: (num_poses, 3) the true poses.
        is_loop: (num_edges,) True for loop closures, False for odometry edges.
    """

    graph: graph.PoseGraph
    poses0: Float[Array, "num_poses 3"]
    true_poses: Float[Array, "num_poses 3"]
    is_loop: Bool[Array, " num_edges"]


def _ring_structure(side: int, laps: int, loop_every: int):
    """Host-side (static) structure: true poses of a square ring and the edge index lists."""
    n = 4 * side  # poses per lap
    num = laps * n + 1
    poses = np.zeros((num, 3))
    for t in range(num):
        k, s = divmod(t % n, side)  # side k of the square, s steps along it
        corner = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side)][k]
        d = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][k]
        poses[t] = corner[0] + s * d[0], corner[1] + s * d[1], np.arctan2(d[1], d[0])
    oi, oj = np.arange(num - 1), np.arange(1, num)
    li = np.array([t for t in range(num) if t + n < num and t % loop_every == 0], dtype=np.int64)
    lj = li + n
    return poses, np.concatenate([oi, li]), np.concatenate([oj, lj]), oi.size, li.size


def simulate_ring_graph(
    sigma_odometry: Float[Array, "3"],
    sigma_loop: Float[Array, "3"],
    *,
    key: PRNGKey,
    side: int = 4,
    laps: int = 2,
    loop_every: int = 1,
) -> SimulatedGraph:
    """A Manhattan ring world: ``laps`` laps of a square of ``side`` 1 m steps, with odometry
    edges ``t → t+1`` and loop closures ``t → t + 4·side`` (the same place one lap later, every
    ``loop_every``-th pose), all generated from the true poses.

    Each measurement is ``z = between(x_i, x_j) ⊕ Exp(ε)``, ``ε ~ N(0, diag(σ²))`` with
    ``σ = sigma_odometry`` or ``sigma_loop`` (m, m, rad), so the true-pose residual
    ``Logmap(between(z, between(x_i, x_j))) = −ε`` is exactly Gaussian — the pose-graph
    factor model holds exactly. ``sqrt_info = diag(1/σ)`` of the true noise. The heading at a
    pose is the direction of the next step (a 90° turn at each corner).

    Pure function of ``key``. Static: ``side``, ``laps``, ``loop_every`` (they set the shapes).
    Batch: ``jax.vmap(lambda k: simulate_ring_graph(so, sl, key=k))(jr.split(key, 64))``.
    """
    for name, v in (("side", side), ("laps", laps), ("loop_every", loop_every)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a positive int, got {v!r}")
    if laps < 2:
        raise ValueError(f"laps: expected at least 2 (loop closures need a second lap), got {laps}")
    so, sl = jnp.asarray(sigma_odometry), jnp.asarray(sigma_loop)
    for name, s in (("sigma_odometry", so), ("sigma_loop", sl)):
        if s.shape != (3,) or not jnp.issubdtype(s.dtype, jnp.floating):
            raise ValueError(f"{name}: expected a float (3,) array of (σx, σy, σθ), got {s.shape}")
    dtype = so.dtype
    true_np, i_np, j_np, n_odo, n_loop = _ring_structure(side, laps, loop_every)
    true = jnp.asarray(true_np, dtype=dtype)
    i, j = jnp.asarray(i_np), jnp.asarray(j_np)
    is_loop = jnp.arange(n_odo + n_loop) >= n_odo
    sigma = jnp.where(is_loop[:, None], sl.astype(dtype)[None, :], so[None, :])
    eps = sigma * jr.normal(key, sigma.shape, dtype)
    z = jax.vmap(lambda a, b, e: geometry.compose(geometry.between(a, b), geometry.exp(e)))(
        true[i], true[j], eps
    )
    sqrt_info = jax.vmap(jnp.diag)(1.0 / sigma)

    def chain(x, u):
        x = geometry.compose(x, u)
        return x, x

    _, rest = jax.lax.scan(chain, true[0], z[:n_odo])
    poses0 = jnp.concatenate([true[:1], rest])
    g = graph.PoseGraph(
        i=i,
        j=j,
        z=z,
        sqrt_info=sqrt_info,
        mask=jnp.ones(i.shape, bool),
        pose_mask=jnp.ones(true.shape[0], bool),
    )
    return SimulatedGraph(graph=g, poses0=poses0, true_poses=true, is_loop=is_loop)


def _sigmas(noise: PoseGraphNoise, is_loop: Bool[Array, " num_edges"]):
    so = jnp.exp(jnp.clip(noise.log_sigma_odometry, -12.0, 6.0))
    sl = jnp.exp(jnp.clip(noise.log_sigma_loop, -12.0, 6.0))
    return jnp.where(is_loop[:, None], sl[None, :], so[None, :])


def apply_noise(data: SimulatedGraph, noise: PoseGraphNoise) -> graph.PoseGraph:
    """The graph of ``data`` with every edge's ``sqrt_info = diag(1/σ)`` of its class in ``noise``.

    Differentiable in ``noise``. Static: the shapes. Batch: ``jax.vmap(apply_noise,
    in_axes=(0, None))(data, noise)``.
    """
    L = jax.vmap(jnp.diag)(1.0 / _sigmas(noise, data.is_loop))
    return eqx.tree_at(lambda g: g.sqrt_info, data.graph, L.astype(data.graph.sqrt_info.dtype))


def solve_with_noise(
    data: SimulatedGraph, noise: PoseGraphNoise, *, solver: str = "gn", max_steps: int = 50
) -> graph.GraphSolution:
    """:func:`jaxslam.graph.solve` (dense optimistix, ImplicitAdjoint) of ``data``'s graph under
    ``noise``, from ``data.poses0`` (the gauge prior holds pose 0 at the true pose 0).

    Gauss-Newton by default: from the odometry chain these small simulated graphs converge in
    about 7 steps (LM takes 7–27 and compiles twice as slowly); ``solver="lm"`` is the safe
    choice for harder graphs. Gradients w.r.t. ``noise`` flow by the implicit function theorem
    at the optimum. Static: ``solver``, ``max_steps`` and the shapes.
    """
    return graph.solve(apply_noise(data, noise), data.poses0, solver=solver, max_steps=max_steps)


def solved_pose_loss(noise: PoseGraphNoise, data: SimulatedGraph) -> Float[Array, ""]:
    """Mean over a batch of graphs of ``Σ_k ‖t*_k − t_k‖²``: squared position error (m²) of the
    solved poses ``x*(noise)`` to the true ones.

    ``data`` carries a leading batch axis (``jax.vmap`` of :func:`simulate_ring_graph`). The
    gradient w.r.t. ``noise`` goes through the solve (optimistix ``ImplicitAdjoint``:
    ``dx*/dθ = −(∂²F/∂x²)⁻¹ ∂²F/∂x∂θ`` at the optimum). Invariant to scaling every σ by one
    factor, so it identifies only the odometry / loop-closure ratio (fit it with
    :meth:`PoseGraphNoise.with_ratio`).
    """

    def one(d):
        sol = solve_with_noise(d, noise)
        return jnp.sum((sol.poses[:, :2] - d.true_poses[:, :2]) ** 2)

    return jnp.mean(jax.vmap(one)(data))


def true_pose_nll(noise: PoseGraphNoise, data: SimulatedGraph) -> Float[Array, ""]:
    """Negative log-likelihood of every measurement given the true poses, summed over a batch:

    ``Σ_e ½ r̃_eᵀ Ω_e r̃_e − ½ log det Ω_e + (3/2) log 2π``, ``r̃_e = Logmap(between(z_e,
    between(x_i, x_j)))`` at the true poses, ``Ω_e = diag(σ⁻²)`` of the edge's class.

    The exact likelihood of the simulated measurements (their tangent-space errors are exactly
    Gaussian); the ``log det`` term is what pins the absolute scales. Its minimiser in closed form:
    ``σ_c,k² = mean over the class-c edges of r̃_k²``. ``data`` carries a leading batch axis.
    """

    def one(d):
        g = d.graph
        r = jax.vmap(lambda i, j, z: geometry.log(geometry.between(z, geometry.between(i, j))))(
            d.true_poses[g.i], d.true_poses[g.j], g.z
        )
        s = _sigmas(noise, d.is_loop).astype(r.dtype)
        m = g.mask[:, None]
        terms = 0.5 * (r / s) ** 2 + jnp.log(s) + 0.5 * jnp.log(2.0 * jnp.pi)
        return jnp.sum(jnp.where(m, terms, jnp.zeros_like(terms)))

    return jnp.sum(jax.vmap(one)(data))
