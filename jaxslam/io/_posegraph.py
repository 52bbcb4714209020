"""Pose-graph containers read from files (NumPy only, never traced) and the shared graph builder.

``PoseGraph2D`` / ``PoseGraph3D`` are frozen dataclasses of read-only NumPy arrays: the *file's*
view of a graph (ids, initial values, measurements, information matrices). Estimator code turns
them into its own ``eqx.Module`` (padding, masks, JAX arrays); this module never imports JAX.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import numpy as np

from ._errors import DataFormatError

__all__ = ["OBS_RANGE_BEARING", "OBS_XY", "PoseGraph2D", "PoseGraph3D"]

#: ``obs_kind`` value of a relative-position landmark measurement (g2o ``EDGE_SE2_XY``):
#: ``z = (x, y)``, the landmark in the robot frame, metres; info in (x, y) order.
OBS_XY = 0
#: ``obs_kind`` value of a range-bearing landmark measurement (load2D ``BR``/``LANDMARK``):
#: ``z = (range, bearing)`` in metres and radians (bearing in [-π, π), counter-clockwise from the
#: robot's x axis); info in (range, bearing) order. gtsam's files write bearing first.
OBS_RANGE_BEARING = 1


def _frozen(a: Any, dtype: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {np.shape(a)}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    arr.flags.writeable = False
    return arr


def _check_index(idx: np.ndarray, n: int, name: str) -> None:
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        lo, hi = idx.min(), idx.max()
        raise ValueError(f"{name}: indices must lie in [0, {n}), got range [{lo}, {hi}]")


def _check_unique(ids: np.ndarray, name: str) -> None:
    if np.unique(ids).size != ids.size:
        raise ValueError(f"{name}: ids must be unique")


def _upper_cholesky(info: np.ndarray) -> np.ndarray:
    # numpy gives lower C with C Cᵀ = info; L = Cᵀ is upper triangular with Lᵀ L = info.
    if info.shape[0] == 0:
        return np.zeros(info.shape)
    return np.swapaxes(np.linalg.cholesky(info), -1, -2)


class _GraphFields:
    """What :class:`PoseGraph2D` and :class:`PoseGraph3D` share: the pose/edge fields' validation
    and the size and edge views derived from them (not public)."""

    pose_ids: np.ndarray
    poses: np.ndarray
    i: np.ndarray
    j: np.ndarray
    z: np.ndarray
    info: np.ndarray
    has_vertices: bool

    def _freeze_edges(self, pose_dim: int, z_dim: int, info_dim: int) -> None:
        """Freeze and shape-check ``pose_ids, poses, i, j, z, info, has_vertices``; check ids."""
        s = lambda name, value: object.__setattr__(self, name, value)
        s("pose_ids", _frozen(self.pose_ids, np.int64, (None,), "pose_ids"))
        p = self.pose_ids.shape[0]
        s("poses", _frozen(self.poses, np.float64, (p, pose_dim), "poses"))
        s("i", _frozen(self.i, np.int64, (None,), "i"))
        e = self.i.shape[0]
        s("j", _frozen(self.j, np.int64, (e,), "j"))
        s("z", _frozen(self.z, np.float64, (e, z_dim), "z"))
        s("info", _frozen(self.info, np.float64, (e, info_dim, info_dim), "info"))
        s("has_vertices", bool(self.has_vertices))
        _check_unique(self.pose_ids, "pose_ids")
        _check_index(self.i, p, "i")
        _check_index(self.j, p, "j")

    @property
    def num_poses(self) -> int:
        return self.poses.shape[0]

    @property
    def num_edges(self) -> int:
        return self.z.shape[0]

    @property
    def edge_ids(self) -> np.ndarray:
        """(E, 2) the source ids ``(id_i, id_j)`` of each edge."""
        return np.stack([self.pose_ids[self.i], self.pose_ids[self.j]], axis=-1)

    @property
    def is_odometry(self) -> np.ndarray:
        """(E,) bool: edges between consecutive ids (``|id_j - id_i| == 1``); others close loops."""
        ids = self.edge_ids
        return np.abs(ids[:, 1] - ids[:, 0]) == 1

    @property
    def sqrt_info(self) -> np.ndarray:
        """(E, n, n) upper-triangular ``L`` with ``Lᵀ L = info`` (Cholesky); whitens ``r = L e``.

        ``n = 3`` in 2D; ``n = 6`` in 3D, in the order of ``info`` (g2o's).
        """
        return _upper_cholesky(self.info)


@dataclasses.dataclass(frozen=True, eq=False)
class PoseGraph2D(_GraphFields):
    """A 2D pose graph (SE(2) poses, optional 2D landmarks) as read from a file.

    Conventions: metres and radians; poses are ``(x, y, θ)`` in the world frame with θ wrapped to
    [-π, π); an edge measurement ``z = (dx, dy, dθ)`` is the pose of j in the frame of i, i.e.
    ``z ≈ between(x_i, x_j)`` (gtsam's ``BetweenFactor<Pose2>``), with an information matrix in
    the same (x, y, θ) order (the whitened residual is ``L · Logmap(between(z, between(x_i, x_j)))``
    with ``Lᵀ L = info``).

    Ordering: poses are sorted by increasing id (gtsam's ``Values`` order), so ``poses[k]`` is the
    pose with id ``pose_ids[k]``; landmarks likewise. Edges and landmark measurements keep the file
    order, and refer to poses/landmarks by *index* (``i``, ``j``, ``obs_pose``, ``obs_landmark``).

    Fields (all read-only NumPy arrays, int64 or float64):
        pose_ids: (P,) the file's pose ids, increasing.
        poses: (P, 3) initial poses: the file's VERTEX values, or, for a file without pose vertex
            lines (valid!), gtsam's chaining in file order: an edge whose first pose is new puts it
            at the identity, an edge whose second pose is new puts it at ``compose(x_i, z)``.
        i, j: (E,) pose indices of each edge's first/second vertex.
        z: (E, 3) edge measurements ``(dx, dy, dθ)``, dθ wrapped.
        info: (E, 3, 3) symmetric positive-definite information matrices.
        has_vertices: whether ``poses`` came from the file's vertex lines (else chained).
        landmark_ids: (L,) landmark ids, increasing (load2D keeps them in their own namespace).
        landmarks: (L, 2) initial landmark positions in the world frame: the file's VERTEX_XY/POINT2
            values, else the first sighting's measurement placed from that pose's initial value.
        obs_pose, obs_landmark: (M,) pose and landmark indices of each landmark measurement.
        obs_z: (M, 2) landmark measurements, ``(x, y)`` in the robot frame for :data:`OBS_XY`,
            ``(range, bearing)`` for :data:`OBS_RANGE_BEARING`.
        obs_info: (M, 2, 2) their information matrices, in the same order as ``obs_z``.
        obs_kind: (M,) :data:`OBS_XY` or :data:`OBS_RANGE_BEARING` per measurement.

    Build one from plain arrays with the constructor (it validates shapes, finiteness, index
    ranges, unique ids and positive-definite information; ``ValueError`` names the bad field) —
    that is how simulators hand data to :func:`write_g2o` / :func:`write_load2d`.
    """

    pose_ids: np.ndarray
    poses: np.ndarray
    i: np.ndarray
    j: np.ndarray
    z: np.ndarray
    info: np.ndarray
    has_vertices: bool = True
    landmark_ids: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    landmarks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    obs_pose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    obs_landmark: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    obs_z: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    obs_info: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2, 2)))
    obs_kind: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))

    def __post_init__(self):
        self._freeze_edges(3, 3, 3)
        p = self.pose_ids.shape[0]
        s = lambda name, value: object.__setattr__(self, name, value)
        s("landmark_ids", _frozen(self.landmark_ids, np.int64, (None,), "landmark_ids"))
        nl = self.landmark_ids.shape[0]
        s("landmarks", _frozen(self.landmarks, np.float64, (nl, 2), "landmarks"))
        s("obs_pose", _frozen(self.obs_pose, np.int64, (None,), "obs_pose"))
        m = self.obs_pose.shape[0]
        s("obs_landmark", _frozen(self.obs_landmark, np.int64, (m,), "obs_landmark"))
        s("obs_z", _frozen(self.obs_z, np.float64, (m, 2), "obs_z"))
        s("obs_info", _frozen(self.obs_info, np.float64, (m, 2, 2), "obs_info"))
        s("obs_kind", _frozen(self.obs_kind, np.int64, (m,), "obs_kind"))
        _check_unique(self.landmark_ids, "landmark_ids")
        _check_index(self.obs_pose, p, "obs_pose")
        _check_index(self.obs_landmark, nl, "obs_landmark")
        if not np.all(np.isin(self.obs_kind, (OBS_XY, OBS_RANGE_BEARING))):
            raise ValueError("obs_kind: values must be OBS_XY (0) or OBS_RANGE_BEARING (1)")
        for name in ("info", "obs_info"):
            mats = getattr(self, name)
            if not np.array_equal(mats, np.swapaxes(mats, -1, -2)):
                raise ValueError(f"{name}: matrices must be exactly symmetric")
            try:
                _upper_cholesky(mats)
            except np.linalg.LinAlgError:
                raise ValueError(f"{name}: matrices must be positive definite") from None

    # --- sizes (num_poses, num_edges: see _GraphFields) ---
    @property
    def num_landmarks(self) -> int:
        return self.landmarks.shape[0]

    @property
    def num_obs(self) -> int:
        return self.obs_z.shape[0]

    # --- derived views (edge_ids, is_odometry, sqrt_info: see _GraphFields) ---
    @property
    def obs_sqrt_info(self) -> np.ndarray:
        """(M, 2, 2) upper-triangular ``L`` with ``Lᵀ L = obs_info``."""
        return _upper_cholesky(self.obs_info)

    @property
    def covariance(self) -> np.ndarray:
        """(E, 3, 3) edge covariances ``info⁻¹``."""
        return np.linalg.inv(self.info) if self.num_edges else np.zeros((0, 3, 3))

    def pose_index(self, pose_id: int) -> int:
        """Index into ``poses`` of the pose with file id ``pose_id`` (``KeyError`` if absent)."""
        k = int(np.searchsorted(self.pose_ids, pose_id))
        if k >= self.num_poses or self.pose_ids[k] != pose_id:
            raise KeyError(pose_id)
        return k

    def landmark_index(self, landmark_id: int) -> int:
        """Index into ``landmarks`` of the landmark with file id ``landmark_id``."""
        k = int(np.searchsorted(self.landmark_ids, landmark_id))
        if k >= self.num_landmarks or self.landmark_ids[k] != landmark_id:
            raise KeyError(landmark_id)
        return k


@dataclasses.dataclass(frozen=True, eq=False)
class PoseGraph3D(_GraphFields):
    """A 3D pose graph (SE(3)) from a g2o ``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT`` file (read-only).

    Conventions (g2o's): a pose or measurement is ``(x, y, z, qx, qy, qz, qw)`` — translation in
    metres then a unit quaternion (the reader normalises, as gtsam does). ``z`` of an edge is the
    pose of j in the frame of i. ``info`` is in **g2o's order (translation, rotation)**, built
    from the 21 upper-triangular entries; :attr:`info_gtsam` gives gtsam's (rotation, translation)
    order.

    Fields: ``pose_ids`` (P,) increasing; ``poses`` (P, 7), the file's VERTEX values or, without
    vertex lines, the edges chained in file order (as in 2D); ``i``, ``j`` (E,) pose indices;
    ``z`` (E, 7); ``info`` (E, 6, 6) symmetric positive definite; ``has_vertices``.
    """

    pose_ids: np.ndarray
    poses: np.ndarray
    i: np.ndarray
    j: np.ndarray
    z: np.ndarray
    info: np.ndarray
    has_vertices: bool = True

    def __post_init__(self):
        self._freeze_edges(7, 7, 6)
        for name in ("poses", "z"):
            norms = np.linalg.norm(getattr(self, name)[:, 3:], axis=-1)
            if not np.allclose(norms, 1.0, rtol=0, atol=1e-9):
                raise ValueError(f"{name}: quaternions (columns 3:7) must have unit norm")
        if not np.array_equal(self.info, np.swapaxes(self.info, -1, -2)):
            raise ValueError("info: matrices must be exactly symmetric")
        try:
            _upper_cholesky(self.info)
        except np.linalg.LinAlgError:
            raise ValueError("info: matrices must be positive definite") from None

    @property
    def info_gtsam(self) -> np.ndarray:
        """(E, 6, 6) information in gtsam's Pose3 tangent order (rotation, translation)."""
        perm = np.array([3, 4, 5, 0, 1, 2])
        return self.info[:, perm][:, :, perm]


# ----------------------------------------------------------------------------------------------
# Shared numerics and the builder used by the g2o, TORO and load2D readers.

NOT_PD = "information matrix is not positive definite (Cholesky failed)"
NO_CONTENT = "no vertices or edges found (empty file or no usable lines)"


def wrap_angle_np(a):
    """Wrap angles to [-π, π); values already inside are returned unchanged (bit for bit)."""
    a = np.asarray(a, dtype=np.float64)
    inside = (a >= -math.pi) & (a < math.pi)
    w = np.mod(a + math.pi, 2.0 * math.pi) - math.pi
    w = np.where(w >= math.pi, w - 2.0 * math.pi, w)
    return np.where(inside, a, w)


def compose_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SE(2) ``a ∘ b`` for (3,) poses (float64), θ wrapped."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle_np(a[2] + b[2]))]
    )


def transform_from_np(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Point ``p`` in the frame of ``pose`` → world frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([pose[0] + c * p[0] - s * p[1], pose[1] + s * p[0] + c * p[1]])


def sym_from_upper(values, n: int) -> np.ndarray:
    """Symmetric (n, n) matrix from its row-major upper triangle (n(n+1)/2 values)."""
    m = np.zeros((n, n))
    iu = np.triu_indices(n)
    m[iu] = values
    m.T[iu] = values
    return m


def first_non_pd(mats: np.ndarray) -> int | None:
    """Index of the first matrix whose Cholesky fails, or ``None`` when all are PD."""
    if mats.shape[0] == 0:
        return None
    try:
        np.linalg.cholesky(mats)
        return None
    except np.linalg.LinAlgError:
        pass
    for k in range(mats.shape[0]):
        try:
            np.linalg.cholesky(mats[k])
        except np.linalg.LinAlgError:
            return k
    return None  # pragma: no cover (the batched call and the loop agree)


class GraphBuilder2D:
    """Collect a 2D file's records in file order, then validate and assemble a :class:`PoseGraph2D`.

    ``shared_namespace`` (g2o): pose and landmark ids share one id space, so a pose and a landmark
    with the same id is an error. Otherwise (load2D) landmarks have their own namespace (gtsam's
    ``L(id)`` keys).
    """

    def __init__(self, path: str | os.PathLike[str] | None, *, shared_namespace: bool):
        self.path = path
        self.shared = shared_namespace
        self.pose_vertices: dict[int, tuple[int, np.ndarray]] = {}  # id -> (line, value)
        self.lm_vertices: dict[int, tuple[int, np.ndarray]] = {}
        # events in file order: ("edge", line, id1, id2, z, info)
        #                    or ("obs", line, pid, lid, z, info, kind)
        self.events: list[tuple] = []
        self.num_edges = 0

    def err(self, line: int | None, message: str) -> DataFormatError:
        return DataFormatError(self.path, line, message)

    def add_pose_vertex(self, line: int, vid: int, value) -> None:
        self._check_new_vertex(line, vid, self.pose_vertices, "pose")
        self.pose_vertices[vid] = (line, np.array(value, dtype=np.float64))

    def add_landmark_vertex(self, line: int, vid: int, value) -> None:
        self._check_new_vertex(line, vid, self.lm_vertices, "landmark")
        self.lm_vertices[vid] = (line, np.array(value, dtype=np.float64))

    def _check_new_vertex(self, line, vid, table, what):
        others = [table]
        if self.shared:
            others = [self.pose_vertices, self.lm_vertices]
        for t in others:
            if vid in t:
                first = t[vid][0]
                raise self.err(line, f"duplicate vertex id {vid} (first defined on line {first})")
        del what

    def add_edge(self, line: int, id1: int, id2: int, z, info) -> None:
        if id1 == id2:
            raise self.err(line, f"edge connects vertex {id1} to itself")
        self.events.append(("edge", line, id1, id2, np.asarray(z, np.float64), info))
        self.num_edges += 1

    def add_obs(self, line: int, pose_id: int, lm_id: int, z, info, kind: int) -> None:
        if self.shared and pose_id == lm_id:
            raise self.err(line, f"landmark measurement connects vertex {pose_id} to itself")
        self.events.append(("obs", line, pose_id, lm_id, np.asarray(z, np.float64), info, kind))

    def build(self) -> PoseGraph2D:
        if not self.events and not self.pose_vertices:
            raise self.err(None, NO_CONTENT)
        has_vertices = bool(self.pose_vertices)
        has_lm_vertices = bool(self.lm_vertices)
        poses: dict[int, np.ndarray] = {k: v for k, (_, v) in self.pose_vertices.items()}
        lms: dict[int, np.ndarray] = {k: v for k, (_, v) in self.lm_vertices.items()}
        pose_seen_line: dict[int, int] = {k: ln for k, (ln, _) in self.pose_vertices.items()}
        lm_seen_line: dict[int, int] = {k: ln for k, (ln, _) in self.lm_vertices.items()}

        def need_pose(line, pid, role):
            if self.shared and pid in lm_seen_line:
                raise self.err(
                    line,
                    f"{role} {pid} is a landmark (first used on line {lm_seen_line[pid]}), "
                    "expected a pose",
                )
            if pid not in poses:
                if has_vertices:
                    raise self.err(line, f"{role} {pid} has no VERTEX line in this file")
                return False
            return True

        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, per line
            self._chain(poses, lms, pose_seen_line, lm_seen_line, need_pose, has_lm_vertices)
        for table, seen, what in ((poses, pose_seen_line, "pose"), (lms, lm_seen_line, "landmark")):
            for k, v in table.items():
                if not np.all(np.isfinite(v)):
                    raise self.err(seen[k], f"initial {what} {k} is not finite (numbers too large)")

        pose_ids = np.array(sorted(poses), dtype=np.int64)
        lm_ids = np.array(sorted(lms), dtype=np.int64)
        pose_arr = np.array([poses[k] for k in pose_ids.tolist()], dtype=np.float64).reshape(-1, 3)
        pose_arr[:, 2] = wrap_angle_np(pose_arr[:, 2])
        lm_arr = np.array([lms[k] for k in lm_ids.tolist()], dtype=np.float64).reshape(-1, 2)

        edges = [ev for ev in self.events if ev[0] == "edge"]
        obs = [ev for ev in self.events if ev[0] == "obs"]
        e_line = [ev[1] for ev in edges]
        e_i = np.searchsorted(pose_ids, np.array([ev[2] for ev in edges], dtype=np.int64))
        e_j = np.searchsorted(pose_ids, np.array([ev[3] for ev in edges], dtype=np.int64))
        e_z = np.array([ev[4] for ev in edges], dtype=np.float64).reshape(-1, 3)
        e_z[:, 2] = wrap_angle_np(e_z[:, 2])
        e_info = np.array([ev[5] for ev in edges], dtype=np.float64).reshape(-1, 3, 3)
        bad = first_non_pd(e_info)
        if bad is not None:
            raise self.err(e_line[bad], NOT_PD)

        o_line = [ev[1] for ev in obs]
        o_p = np.searchsorted(pose_ids, np.array([ev[2] for ev in obs], dtype=np.int64))
        o_l = np.searchsorted(lm_ids, np.array([ev[3] for ev in obs], dtype=np.int64))
        o_z = np.array([ev[4] for ev in obs], dtype=np.float64).reshape(-1, 2)
        o_kind = np.array([ev[6] for ev in obs], dtype=np.int64)
        rb = o_kind == OBS_RANGE_BEARING
        o_z[rb, 1] = wrap_angle_np(o_z[rb, 1])
        o_info = np.array([ev[5] for ev in obs], dtype=np.float64).reshape(-1, 2, 2)
        bad = first_non_pd(o_info)
        if bad is not None:
            raise self.err(o_line[bad], NOT_PD)
        if pose_ids.size == 0:
            raise self.err(None, "no poses found")

        return PoseGraph2D(
            pose_ids=pose_ids,
            poses=pose_arr,
            i=e_i,
            j=e_j,
            z=e_z,
            info=e_info,
            has_vertices=has_vertices,
            landmark_ids=lm_ids,
            landmarks=lm_arr,
            obs_pose=o_p,
            obs_landmark=o_l,
            obs_z=o_z,
            obs_info=o_info,
            obs_kind=o_kind,
        )

    def _chain(self, poses, lms, pose_seen_line, lm_seen_line, need_pose, has_lm_vertices):
        """gtsam's initial-value rules, applied in file order (see :class:`PoseGraph2D`)."""
        for ev in self.events:
            line = ev[1]
            if ev[0] == "edge":
                _, _, id1, id2, z, _ = ev
                if not need_pose(line, id1, "vertex"):
                    poses[id1] = np.zeros(3)
                    pose_seen_line[id1] = line
                if not need_pose(line, id2, "vertex"):
                    poses[id2] = compose_np(poses[id1], z)
                    pose_seen_line[id2] = line
            else:
                _, _, pid, lid, z, _, kind = ev
                if not need_pose(line, pid, "pose"):
                    poses[pid] = np.zeros(3)
                    pose_seen_line[pid] = line
                if self.shared and lid in pose_seen_line:
                    raise self.err(
                        line,
                        f"landmark {lid} is a pose (first used on line {pose_seen_line[lid]}), "
                        "expected a landmark",
                    )
                if lid not in lms:
                    if has_lm_vertices:
                        msg = f"landmark {lid} has no VERTEX_XY/POINT2 line in this file"
                        raise self.err(line, msg)
                    if kind == OBS_XY:
                        local = z
                    else:
                        local = np.array([z[0] * math.cos(z[1]), z[0] * math.sin(z[1])])
                    lms[lid] = transform_from_np(poses[pid], local)
                    lm_seen_line[lid] = line
