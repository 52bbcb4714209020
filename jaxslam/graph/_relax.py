"""Gauss-Seidel relaxation: solve one pose with all others fixed, then sweep (small graphs)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from .._types import Scalar
from ._graph import PoseGraph
from ._residuals import _check_poses, edge_residuals, error


class RelaxationResult(eqx.Module):
    """Result of :func:`relax` (arrays only).

    Fields:
        poses: (num_poses, 3) poses after the sweeps.
        initial_error: F at ``poses0``.
        final_error: F at ``poses``.
        errors: (num_sweeps,) F after each sweep (non-increasing).
    """

    poses: Float[Array, "num_poses 3"]
    initial_error: Scalar
    final_error: Scalar
    errors: Float[Array, " num_sweeps"]


def relax(
    graph: PoseGraph, poses0: Float[ArrayLike, "num_poses 3"], *, num_sweeps: int = 50
) -> RelaxationResult:
    """Gauss-Seidel relaxation of F: each pose in turn takes a Gauss-Newton step on the edges
    touching it, all other poses fixed; repeated for ``num_sweeps`` sweeps.

    For pose ``k``: ``H = Σ_e J_eᵀ J_e``, ``g = Σ_e J_eᵀ r_e`` over the real edges with
    ``i = k`` or ``j = k`` (``J_e = ∂r_e/∂x_k``), ``x_k ← x_k - (H + εI)⁻¹ g``; the step is
    kept only if it lowers that local cost (hence F never increases, since no other term depends
    on ``x_k``). Pose 0 (the gauge) and pad poses stay fixed. Cost per sweep is
    ``O(num_poses · num_edges)`` (every pose step evaluates all edges, masked) — a baseline for
    small graphs, with the slow convergence relaxation is known for on long loops.

    Static: ``num_sweeps`` and the shapes. Batch: ``jax.vmap(relax)(graphs, poses0)``.

    Args:
        graph: the :class:`PoseGraph`.
        poses0: (num_poses, 3) initial poses.
        num_sweeps: number of sweeps over the poses (in index order 1 … P-1).

    Returns:
        A :class:`RelaxationResult`.
    """
    poses0 = _check_poses(poses0, graph)
    if int(num_sweeps) < 1:
        raise ValueError(f"num_sweeps: expected a positive integer, got {num_sweeps}")
    dtype = poses0.dtype
    eye = jnp.eye(3, dtype=dtype)

    def local_cost(x, k, poses):
        p = poses.at[k].set(x)
        touch = graph.mask & ((graph.i == k) | (graph.j == k))
        r = edge_residuals(eqx.tree_at(lambda g: g.mask, graph, touch), p)
        return r, 0.5 * jnp.sum(r * r)

    def pose_step(poses, k):
        x = poses[k]
        r, c = local_cost(x, k, poses)
        J = jax.jacfwd(lambda y: local_cost(y, k, poses)[0])(x)  # (E, 3, 3)
        H = jnp.einsum("eai,eaj->ij", J, J)
        g = jnp.einsum("eai,ea->i", J, r)
        eps = jnp.finfo(dtype).eps * (jnp.trace(H) + 1.0)
        x_new = x - jnp.linalg.solve(H + eps * eye, g)
        _, c_new = local_cost(x_new, k, poses)
        ok = jnp.isfinite(c_new) & (c_new < c) & graph.pose_mask[k]
        return poses.at[k].set(jnp.where(ok, x_new, x)), None

    def sweep(poses, _):
        poses, _ = lax.scan(pose_step, poses, jnp.arange(1, graph.num_poses))
        return poses, error(graph, poses)

    poses, errors = lax.scan(sweep, poses0, None, length=int(num_sweeps))
    return RelaxationResult(
        poses=poses,
        initial_error=error(graph, poses0),
        final_error=error(graph, poses),
        errors=errors,
    )
