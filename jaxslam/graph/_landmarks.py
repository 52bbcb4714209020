"""Graphs of SE(2) poses and 2D point landmarks: between-factors plus bearing-range factors.

The landmark part follows gtsam's ``BearingRangeFactor2D`` (what ``gtsam.load2D`` builds from
``BR`` and ``LANDMARK`` lines); the between part is a :class:`PoseGraph`. Shapes are static and
padded with masks, so graphs of one padded size batch with ``jax.vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import io, models
from .._types import Scalar
from ._graph import PoseGraph, from_io
from ._residuals import _check_poses, edge_residuals


class LandmarkGraph(eqx.Module):
    """SE(2) between-factors and bearing-range landmark factors of one graph (arrays only).

    Sighting ``k`` says that pose ``obs_pose[k]`` sees landmark ``obs_landmark[k]`` at
    ``obs_z[k] = [range (m), bearing (rad)]`` (**range first**, the library's order; gtsam's files
    and ``BearingRange2D`` put the bearing first). Its whitened residual is
    ``r_k = L_k · [z_r − ‖l − t‖, wrap(z_b − bearing(x, l))]`` with ``L_k = obs_sqrt_info[k]``
    (upper triangular, ``Lᵀ L`` = the information of ``[range, bearing]``), ``bearing(x, l) =
    atan2`` of the landmark in the robot frame — gtsam's ``BearingRangeFactor2D`` error (its
    ``Rot2`` bearing difference is the wrapped angle difference), up to a sign and the order of
    the two components, neither of which changes ``‖r_k‖``.

    Padding: a sighting with ``obs_mask[k] = False`` contributes nothing (pad sightings use pose
    0, landmark 0, ``z = [1, 0]``, ``L = I``); a landmark with ``landmark_mask[l] = False`` is
    padding (at the origin; the solver holds it fixed, as it does a real landmark that no real
    sighting touches). Pose padding and between-edge padding are :class:`PoseGraph`'s.

    Fields:
        between: the :class:`PoseGraph` of between-factors (odometry, loop closures) and the
            pose mask.
        obs_pose, obs_landmark: (num_obs,) int pose and landmark indices of each sighting.
        obs_z: (num_obs, 2) ``[range, bearing]`` measurements.
        obs_sqrt_info: (num_obs, 2, 2) upper-triangular square-root information.
        obs_mask: (num_obs,) bool, True for real sightings.
        landmark_mask: (num_landmarks,) bool, True for real landmarks.
    """

    between: PoseGraph
    obs_pose: Int[Array, " num_obs"]
    obs_landmark: Int[Array, " num_obs"]
    obs_z: Float[Array, "num_obs 2"]
    obs_sqrt_info: Float[Array, "num_obs 2 2"]
    obs_mask: Bool[Array, " num_obs"]
    landmark_mask: Bool[Array, " num_landmarks"]

    @property
    def num_poses(self) -> int:
        return self.between.num_poses

    @property
    def num_edges(self) -> int:
        return self.between.num_edges

    @property
    def num_obs(self) -> int:
        return self.obs_z.shape[-2]

    @property
    def num_landmarks(self) -> int:
        return self.landmark_mask.shape[-1]


def landmark_graph_from_io(
    g: io.PoseGraph2D,
    *,
    num_edges: int | None = None,
    num_poses: int | None = None,
    num_obs: int | None = None,
    num_landmarks: int | None = None,
) -> tuple[LandmarkGraph, Float[Array, "num_poses 3"], Float[Array, "num_landmarks 2"]]:
    """Convert a file's :class:`io.PoseGraph2D` (edges and range-bearing sightings) into a
    :class:`LandmarkGraph` with its initial poses and landmarks.

    Host-side (NumPy) conversion; not traced. Edges and sightings keep the file order; poses and
    landmarks the graph's order (increasing id). The initial values are the reader's: for
    ``io.read_load2d`` files without vertices, the odometry chain and each landmark placed from
    its first sighting — exactly ``gtsam.load2D``'s initial ``Values``.

    Args:
        g: the graph as read (e.g. ``io.read_load2d``); every landmark measurement must be
            range-bearing (:data:`io.OBS_RANGE_BEARING`).
        num_edges, num_poses: padding of the between part (see :func:`from_io`).
        num_obs: pad the sightings to this many (``None``: no padding).
        num_landmarks: pad the landmarks to this many (``None``: no padding; pad landmarks sit at
            the origin with ``landmark_mask = False``).

    Returns:
        ``(graph, poses0, landmarks0)`` with ``poses0`` (num_poses, 3) and ``landmarks0``
        (num_landmarks, 2); arrays take JAX's default float dtype (float32 unless x64 is on).

    Raises:
        TypeError: ``g`` is not an :class:`io.PoseGraph2D`.
        ValueError: relative-position (``OBS_XY``) sightings, or a padded size smaller than the
            graph's.
    """
    if not isinstance(g, io.PoseGraph2D):
        raise TypeError(f"g: expected an io.PoseGraph2D, got {type(g).__name__}")
    if np.any(g.obs_kind != io.OBS_RANGE_BEARING):
        k = int(np.flatnonzero(g.obs_kind != io.OBS_RANGE_BEARING)[0])
        raise ValueError(
            f"g: landmark measurement {k} is a relative position (OBS_XY); LandmarkGraph holds "
            "range-bearing sightings only"
        )
    between, poses0 = from_io(g, num_edges=num_edges, num_poses=num_poses)
    m, nl = g.num_obs, g.num_landmarks
    nm = m if num_obs is None else int(num_obs)
    nl_ = nl if num_landmarks is None else int(num_landmarks)
    if nm < m:
        raise ValueError(f"num_obs: {nm} is smaller than the graph's {m} sightings")
    if nl_ < nl:
        raise ValueError(f"num_landmarks: {nl_} is smaller than the graph's {nl} landmarks")
    op = np.zeros(nm, np.int64)
    ol = np.zeros(nm, np.int64)
    z = np.tile(np.array([1.0, 0.0]), (nm, 1))
    L = np.tile(np.eye(2), (nm, 1, 1))
    mask = np.zeros(nm, bool)
    op[:m], ol[:m], z[:m], mask[:m] = g.obs_pose, g.obs_landmark, g.obs_z, True
    if m:
        L[:m] = g.obs_sqrt_info
    lms = np.zeros((nl_, 2))
    lms[:nl] = g.landmarks
    graph = LandmarkGraph(
        between=between,
        obs_pose=jnp.asarray(op, dtype=int),
        obs_landmark=jnp.asarray(ol, dtype=int),
        obs_z=jnp.asarray(z, dtype=float),
        obs_sqrt_info=jnp.asarray(L, dtype=float),
        obs_mask=jnp.asarray(mask),
        landmark_mask=jnp.asarray(np.arange(nl_) < nl),
    )
    return graph, poses0, jnp.asarray(lms, dtype=float)


def _check_landmarks(landmarks, graph: LandmarkGraph) -> Array:
    landmarks = jnp.asarray(landmarks)
    want = (graph.num_landmarks, 2)
    if landmarks.shape != want:
        raise ValueError(
            f"landmarks: expected shape {want} (num_landmarks, 2), got {landmarks.shape}"
        )
    return landmarks


def _sighting_residual(x, l, z, L):
    """One sighting's whitened residual ``L · [z_r − r̂, wrap(z_b − b̂)]`` (``l`` may carry
    extra trailing coordinates, which are ignored)."""
    return L @ models.range_bearing_residual(z, models.range_bearing(x, l[:2]))


def bearing_range_residuals(
    graph: LandmarkGraph,
    poses: Float[Array, "num_poses 3"],
    landmarks: Float[Array, "num_landmarks 2"],
) -> Float[Array, "num_obs 2"]:
    """Whitened residual of every sighting: ``r_k = L_k · [z_r − ‖l − t‖, wrap(z_b − b̂)]``.

    ``b̂ = atan2(l_y', l_x')`` of the landmark ``l`` in the frame of the pose ``x = (t, θ)``
    (:func:`models.range_bearing`; zero range is guarded, derivatives stay finite). Order
    **[range, bearing]**; the bearing difference is wrapped to [-π, π). Padded sightings give
    exact zeros. Differentiable in ``poses``, ``landmarks``, ``graph.obs_z`` and
    ``graph.obs_sqrt_info``.

    Static: the shapes only. Batch: ``jax.vmap(bearing_range_residuals)(graphs, poses, lms)``.

    Args:
        graph: the :class:`LandmarkGraph`.
        poses: (num_poses, 3) poses ``(x, y, θ)`` in the world frame.
        landmarks: (num_landmarks, 2) landmark positions in the world frame (metres).

    Returns:
        (num_obs, 2) whitened residuals (dimensionless).
    """
    poses = _check_poses(poses, graph.between)
    landmarks = _check_landmarks(landmarks, graph)

    def one(p, l, z, L, m):
        r = _sighting_residual(poses[p], landmarks[l], z, L)
        return jnp.where(m, r, jnp.zeros_like(r))

    return jax.vmap(one)(
        graph.obs_pose, graph.obs_landmark, graph.obs_z, graph.obs_sqrt_info, graph.obs_mask
    )


def landmark_error(
    graph: LandmarkGraph,
    poses: Float[Array, "num_poses 3"],
    landmarks: Float[Array, "num_landmarks 2"],
) -> Scalar:
    """``F = ½ Σ_e ‖r_e‖² + ½ Σ_k ‖r_k‖²`` over the real between-edges and sightings.

    The between residuals are :func:`edge_residuals`' (gtsam's ``Logmap`` convention), the
    sighting residuals :func:`bearing_range_residuals`'. No prior term (CONVENTIONS.md): equals
    gtsam's ``NonlinearFactorGraph.error(values)`` of the graph ``gtsam.load2D`` builds.

    Static: the shapes only. Batch: ``jax.vmap(landmark_error)(graphs, poses, landmarks)``.
    """
    re = edge_residuals(graph.between, poses)
    rk = bearing_range_residuals(graph, poses, landmarks)
    return 0.5 * jnp.sum(re * re) + 0.5 * jnp.sum(rk * rk)
