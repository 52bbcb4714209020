"""Whitened pose-graph residuals and the error F (gtsam's Pose2 convention)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import geometry
from .._types import Scalar
from ._graph import PoseGraph
from ._robust import Robust


def _check_poses(poses: Array, graph: PoseGraph) -> Array:
    poses = jnp.asarray(poses)
    want = (graph.num_poses, 3)
    if poses.shape != want:
        raise ValueError(f"poses: expected shape {want} (num_poses, 3), got {poses.shape}")
    return poses


def edge_residuals(
    graph: PoseGraph, poses: Float[Array, "num_poses 3"]
) -> Float[Array, "num_edges 3"]:
    """Whitened residual of every edge: ``r_e = L_e · Logmap(between(z_e, between(x_i, x_j)))``.

    gtsam's ``BetweenFactor<Pose2>`` error (``Logmap`` is :func:`geometry.log`, so the
    translation part is ``V(θ)⁻¹ t`` of the error pose, not its plain ``(x, y)``). Padded edges
    (``mask = False``) give exact zeros. Differentiable in ``poses`` and in ``graph.z`` /
    ``graph.sqrt_info``.

    Static: the shapes only. Batch: ``jax.vmap(edge_residuals)(graphs, poses)``.

    Args:
        graph: the :class:`PoseGraph`.
        poses: (num_poses, 3) poses ``(x, y, θ)`` in the world frame.

    Returns:
        (num_edges, 3) whitened residuals (dimensionless).
    """
    poses = _check_poses(poses, graph)

    def one(i, j, z, L, m):
        err = geometry.log(geometry.between(z, geometry.between(poses[i], poses[j])))
        return jnp.where(m, L @ err, jnp.zeros_like(err))

    return jax.vmap(one)(graph.i, graph.j, graph.z, graph.sqrt_info, graph.mask)


def error(graph: PoseGraph, poses: Float[Array, "num_poses 3"]) -> Scalar:
    """The pose-graph error ``F = ½ Σ_e ‖r_e‖²`` over the real edges (CONVENTIONS.md).

    No prior term and no robust kernel; χ² = 2F. Equals gtsam's
    ``NonlinearFactorGraph.error(values)`` for the same between-factors.

    Static: the shapes only. Batch: ``jax.vmap(error)(graphs, poses)``.
    """
    r = edge_residuals(graph, poses)
    return 0.5 * jnp.sum(r * r)


def robust_cost(
    graph: PoseGraph, poses: Float[Array, "num_poses 3"], robust: Robust | None = None
) -> Scalar:
    """The robust error ``Σ_e ρ(‖r_e‖)`` over the real edges (gtsam's
    ``NonlinearFactorGraph.error`` when every between-factor has the noise model
    ``noiseModel.Robust(kernel, Gaussian(L))``); ``robust=None`` gives F (``ρ(e) = e²/2``).

    ``robust`` is a :class:`Robust` kernel (static). No prior term. Differentiable in ``poses``
    and ``graph.z``/``graph.sqrt_info`` (also at ``r_e = 0``).
    Batch: ``jax.vmap(lambda g, p: robust_cost(g, p, kernel))(graphs, poses)``.
    """
    if robust is None:
        return error(graph, poses)
    if not isinstance(robust, Robust):
        raise TypeError(f"robust: expected a graph.Robust or None, got {type(robust).__name__}")
    r = edge_residuals(graph, poses)
    rho = robust.loss_sq(jnp.sum(r * r, axis=-1))
    return jnp.sum(jnp.where(graph.mask, rho, jnp.zeros_like(rho)))
