"""The JAX pose-graph container: SE(2) between-factors with static padded shapes and masks."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import io


class PoseGraph(eqx.Module):
    """SE(2) between-factors of one pose graph, padded to static sizes (arrays only).

    Edge ``e`` measures ``z[e] ≈ between(x[i[e]], x[j[e]])`` — the pose of ``j`` in the frame of
    ``i`` (metres, radians; gtsam's ``BetweenFactor<Pose2>``) — with whitening ``sqrt_info[e]``,
    the upper-triangular ``L`` with ``Lᵀ L = info`` (io's :attr:`io.PoseGraph2D.sqrt_info`). Its
    whitened residual is ``r_e = L · Logmap(between(z, between(x_i, x_j)))``.

    Padding: an edge with ``mask[e] = False`` contributes nothing (its residual is zeroed; pad
    edges use ``i = j = 0``, ``z = 0``, ``L = I``). A pose with ``pose_mask[k] = False`` is
    padding: no real edge touches it, it is excluded from F and solvers hold it fixed. Graphs of
    equal ``(num_poses, num_edges)`` batch with ``jax.vmap``.

    Fields:
        i, j: (num_edges,) int pose indices (into the ``(num_poses, 3)`` pose array).
        z: (num_edges, 3) measurements ``(dx, dy, dθ)``.
        sqrt_info: (num_edges, 3, 3) upper-triangular square-root information.
        mask: (num_edges,) bool, True for real edges.
        pose_mask: (num_poses,) bool, True for real poses.
    """

    i: Int[Array, " num_edges"]
    j: Int[Array, " num_edges"]
    z: Float[Array, "num_edges 3"]
    sqrt_info: Float[Array, "num_edges 3 3"]
    mask: Bool[Array, " num_edges"]
    pose_mask: Bool[Array, " num_poses"]

    @property
    def num_edges(self) -> int:
        return self.z.shape[-2]

    @property
    def num_poses(self) -> int:
        return self.pose_mask.shape[-1]


def from_io(
    g: io.PoseGraph2D, *, num_edges: int | None = None, num_poses: int | None = None
) -> tuple[PoseGraph, Float[Array, "num_poses 3"]]:
    """Convert a file's :class:`io.PoseGraph2D` into a :class:`PoseGraph` and its initial poses.

    Host-side (NumPy) conversion; not traced. Edges keep the file order, poses the graph's order
    (increasing id). Landmark measurements of ``g`` are not carried (poses-only graph).

    Args:
        g: the graph as read (``io.read_g2o`` / ``read_toro`` / ``read_load2d``).
        num_edges: pad the edges to this many (``None``: no padding). Pad edges have
            ``mask = False``, ``i = j = 0``, ``z = 0``, ``sqrt_info = I``.
        num_poses: pad the poses to this many (``None``: no padding); pad poses are at the
            origin with ``pose_mask = False``.

    Returns:
        ``(graph, poses0)``: the padded graph and the (num_poses, 3) initial poses (the file's
        vertex values, or io's chaining for files without vertices). Arrays take JAX's default
        float dtype (float32 unless x64 is enabled).

    Raises:
        ValueError: ``num_edges``/``num_poses`` smaller than the graph's, or a graph with no
            poses.
    """
    if not isinstance(g, io.PoseGraph2D):
        raise TypeError(f"g: expected an io.PoseGraph2D, got {type(g).__name__}")
    e, p = g.num_edges, g.num_poses
    if p == 0:
        raise ValueError("g: the graph has no poses")
    ne = e if num_edges is None else int(num_edges)
    np_ = p if num_poses is None else int(num_poses)
    if ne < e:
        raise ValueError(f"num_edges: {ne} is smaller than the graph's {e} edges")
    if np_ < p:
        raise ValueError(f"num_poses: {np_} is smaller than the graph's {p} poses")
    i = np.zeros(ne, np.int64)
    j = np.zeros(ne, np.int64)
    z = np.zeros((ne, 3))
    L = np.tile(np.eye(3), (ne, 1, 1))
    mask = np.zeros(ne, bool)
    i[:e], j[:e], z[:e], L[:e], mask[:e] = g.i, g.j, g.z, g.sqrt_info, True
    poses = np.zeros((np_, 3))
    poses[:p] = g.poses
    pose_mask = np.arange(np_) < p
    graph = PoseGraph(
        i=jnp.asarray(i, dtype=int),
        j=jnp.asarray(j, dtype=int),
        z=jnp.asarray(z, dtype=float),
        sqrt_info=jnp.asarray(L, dtype=float),
        mask=jnp.asarray(mask),
        pose_mask=jnp.asarray(pose_mask),
    )
    return graph, jnp.asarray(poses, dtype=float)
