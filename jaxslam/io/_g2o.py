"""g2o pose-graph files: 2D reader/writer (SE(2) + XY landmarks), 3D reader (SE(3), quaternions).

NumPy only, never traced. Every reader raises :class:`DataFormatError` (``FILE:LINE: message``)
for malformed content and never returns a partial result.
"""

from __future__ import annotations

import gzip
import math
import os

import numpy as np

from ._errors import DataFormatError
from ._posegraph import (
    NO_CONTENT,
    NOT_PD,
    OBS_RANGE_BEARING,
    OBS_XY,
    GraphBuilder2D,
    PoseGraph2D,
    PoseGraph3D,
    first_non_pd,
    sym_from_upper,
)
from ._text import (
    expect_fields,
    iter_tokens,
    parse_float,
    parse_floats as _floats,
    parse_int,
    read_lines,
)

__all__ = ["read_g2o", "read_g2o_3d", "write_g2o"]

#: g2o tags that are skipped on purpose (they do not change the graph's measurements):
#: ``FIX id...`` marks vertices g2o holds fixed (jaxslam's solvers fix the gauge themselves).
SKIPPED_TAGS_2D = frozenset({"FIX"})
_TAGS_3D = frozenset(
    {"VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "VERTEX3", "EDGE3", "VERTEX_TRACKXYZ", "EDGE_SE3_TRACKXYZ"}
)
_TAGS_2D = frozenset({"VERTEX_SE2", "EDGE_SE2", "VERTEX_XY", "EDGE_SE2_XY"})
_TAGS_TORO = frozenset({"VERTEX2", "EDGE2", "VERTEX", "EDGE"})


def _id(tok, path, line, what):
    return parse_int(tok, path, line, what, min_value=0)


def read_g2o(path: str | os.PathLike[str]) -> PoseGraph2D:
    """Read a 2D g2o file into a :class:`PoseGraph2D`.

    Lines (whitespace-separated; blank lines and ``#`` comments skipped; ``.gz`` read as gzip):

    - ``VERTEX_SE2 id x y θ`` — a pose (metres, radians).
    - ``VERTEX_XY id x y`` — a landmark position in the world frame.
    - ``EDGE_SE2 i j dx dy dθ I11 I12 I13 I22 I23 I33`` — ``z = (dx, dy, dθ)``, the pose of j in
      the frame of i, and the upper triangle of its 3×3 information matrix in g2o's row-major
      order (xx xy xθ yy yθ θθ).
    - ``EDGE_SE2_XY i j x y I11 I12 I22`` — landmark j seen from pose i at ``(x, y)`` in the robot
      frame, with its 2×2 information matrix (xx xy yy). Stored with kind :data:`OBS_XY`.
    - ``FIX ...`` lines are skipped (g2o's gauge hint). Every other tag is an error; 3D tags
      (``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT``, …) say to use :func:`read_g2o_3d`, TORO tags
      (``VERTEX2``/``EDGE2``) say to use :func:`read_toro`.

    g2o ids share one namespace: a pose and a landmark may not use the same id. A file without
    vertex lines is valid: poses are chained from the edges in file order (gtsam's rule, see
    :class:`PoseGraph2D`) and landmarks placed from their first sighting.

    Errors (:class:`DataFormatError`): wrong field count, a non-numeric or non-finite number, a
    negative or non-integer id, an unknown tag, an information matrix whose Cholesky fails, a
    duplicate vertex id, an edge to a vertex the file does not define (when it defines vertices),
    an edge from a vertex to itself, undecodable bytes, or a file with no vertices or edges.
    """
    lines = read_lines(path)
    b = GraphBuilder2D(path, shared_namespace=True)
    for line, tok in iter_tokens(lines):
        tag = tok[0]
        if tag == "VERTEX_SE2":
            expect_fields(tok, 5, path, line, "VERTEX_SE2 id x y theta")
            vid = _id(tok[1], path, line, "the vertex id")
            b.add_pose_vertex(line, vid, _floats(tok[2:], "xyθ", path, line))
        elif tag == "VERTEX_XY":
            expect_fields(tok, 4, path, line, "VERTEX_XY id x y")
            vid = _id(tok[1], path, line, "the vertex id")
            b.add_landmark_vertex(line, vid, _floats(tok[2:], "xy", path, line))
        elif tag == "EDGE_SE2":
            expect_fields(tok, 12, path, line, "EDGE_SE2 i j dx dy dtheta + 6 information entries")
            id1 = _id(tok[1], path, line, "the first vertex id")
            id2 = _id(tok[2], path, line, "the second vertex id")
            z = [parse_float(t, path, line, "the measurement") for t in tok[3:6]]
            v = [parse_float(t, path, line, "an information entry") for t in tok[6:12]]
            b.add_edge(line, id1, id2, z, sym_from_upper(v, 3))
        elif tag == "EDGE_SE2_XY":
            expect_fields(tok, 8, path, line, "EDGE_SE2_XY i j x y + 3 information entries")
            id1 = _id(tok[1], path, line, "the pose id")
            id2 = _id(tok[2], path, line, "the landmark id")
            z = [parse_float(t, path, line, "the measurement") for t in tok[3:5]]
            v = [parse_float(t, path, line, "an information entry") for t in tok[5:8]]
            b.add_obs(line, id1, id2, z, sym_from_upper(v, 2), OBS_XY)
        elif tag in SKIPPED_TAGS_2D:
            continue
        elif tag in _TAGS_3D:
            raise DataFormatError(
                path, line, f"{tag}: this is a 3D (SE(3)) g2o file; read it with io.read_g2o_3d"
            )
        elif tag in _TAGS_TORO:
            raise DataFormatError(
                path, line, f"{tag} is a TORO tag (TORO info order); read it with io.read_toro"
            )
        else:
            raise DataFormatError(path, line, f"unknown g2o tag {tag!r} (2D reader)")
    return b.build()


# ----------------------------------------------------------------------------------------------
# 3D


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


def _compose3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    q = _quat_mul(a[3:], b[3:])
    return np.concatenate([a[:3] + _quat_rotate(a[3:], b[:3]), q / np.linalg.norm(q)])


def _pose3(tok, path, line) -> np.ndarray:
    v = np.array(_floats(tok, ("x", "y", "z", "qx", "qy", "qz", "qw"), path, line))
    n = float(np.linalg.norm(v[3:]))
    if not (math.isfinite(n) and n > 1e-12):
        msg = f"quaternion (qx qy qz qw) has norm {n}, expected a rotation"
        raise DataFormatError(path, line, msg)
    v[3:] /= n
    return v


def read_g2o_3d(path: str | os.PathLike[str]) -> PoseGraph3D:
    """Read a 3D g2o file (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``) into a :class:`PoseGraph3D`.

    - ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` — a pose; the quaternion is normalised (as gtsam).
    - ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + 21 entries — the pose of j in the frame of i and
      the row-major upper triangle of its 6×6 information matrix in g2o's (translation, rotation)
      order; stored as read (see :attr:`PoseGraph3D.info_gtsam` for gtsam's order).
    - ``FIX`` lines are skipped; other tags are errors (2D tags point to :func:`read_g2o`).

    Without vertex lines the edges are chained in file order (new first vertex at the identity,
    new second vertex at ``x_i ∘ z``); gtsam's ``load3D`` does not do this. Errors as in
    :func:`read_g2o` (plus a zero or non-finite quaternion).
    """
    lines = read_lines(path)
    verts: dict[int, tuple[int, np.ndarray]] = {}
    edges: list[tuple[int, int, int, np.ndarray, np.ndarray]] = []
    iu = np.triu_indices(6)
    for line, tok in iter_tokens(lines):
        tag = tok[0]
        if tag == "VERTEX_SE3:QUAT":
            expect_fields(tok, 9, path, line, "VERTEX_SE3:QUAT id x y z qx qy qz qw")
            vid = _id(tok[1], path, line, "the vertex id")
            if vid in verts:
                msg = f"duplicate vertex id {vid} (first defined on line {verts[vid][0]})"
                raise DataFormatError(path, line, msg)
            verts[vid] = (line, _pose3(tok[2:9], path, line))
        elif tag == "EDGE_SE3:QUAT":
            what = "EDGE_SE3:QUAT i j x y z qx qy qz qw + 21 information entries"
            expect_fields(tok, 31, path, line, what)
            id1 = _id(tok[1], path, line, "the first vertex id")
            id2 = _id(tok[2], path, line, "the second vertex id")
            if id1 == id2:
                raise DataFormatError(path, line, f"edge connects vertex {id1} to itself")
            z = _pose3(tok[3:10], path, line)
            v = np.array([parse_float(t, path, line, "an information entry") for t in tok[10:31]])
            m = np.zeros((6, 6))
            m[iu] = v
            m.T[iu] = v
            edges.append((line, id1, id2, z, m))
        elif tag in SKIPPED_TAGS_2D:
            continue
        elif tag in _TAGS_2D or tag in _TAGS_TORO:
            raise DataFormatError(path, line, f"{tag}: this is a 2D file; read it with io.read_g2o")
        else:
            raise DataFormatError(path, line, f"unknown g2o tag {tag!r} (3D reader)")
    if not verts and not edges:
        raise DataFormatError(path, None, NO_CONTENT)
    has_vertices = bool(verts)
    poses = {k: v for k, (_, v) in verts.items()}
    identity = np.array([0.0, 0, 0, 0, 0, 0, 1])
    for line, id1, id2, z, _ in edges:
        for vid in (id1, id2):
            if has_vertices and vid not in poses:
                raise DataFormatError(path, line, f"vertex {vid} has no VERTEX line in this file")
        if id1 not in poses:
            poses[id1] = identity
        if id2 not in poses:
            with np.errstate(over="ignore", invalid="ignore"):  # reported just below
                p = _compose3(poses[id1], z)
            if not np.all(np.isfinite(p)):
                msg = f"initial pose {id2} is not finite (numbers too large)"
                raise DataFormatError(path, line, msg)
            poses[id2] = p
    ids = np.array(sorted(poses), dtype=np.int64)
    info = np.array([e[4] for e in edges]).reshape(-1, 6, 6)
    bad = first_non_pd(info)
    if bad is not None:
        raise DataFormatError(path, edges[bad][0], NOT_PD)
    return PoseGraph3D(
        pose_ids=ids,
        poses=np.array([poses[k] for k in ids.tolist()]).reshape(-1, 7),
        i=np.searchsorted(ids, np.array([e[1] for e in edges], dtype=np.int64)),
        j=np.searchsorted(ids, np.array([e[2] for e in edges], dtype=np.int64)),
        z=np.array([e[3] for e in edges]).reshape(-1, 7),
        info=info,
        has_vertices=has_vertices,
    )


# ----------------------------------------------------------------------------------------------
# writer


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def _open_write(path: str | os.PathLike[str]):
    name = os.fspath(path)
    if name.endswith(".gz"):
        return gzip.open(name, "wt", encoding="utf-8", newline="\n")
    return open(name, "w", encoding="utf-8", newline="\n")


def write_g2o(
    path: str | os.PathLike[str],
    graph: PoseGraph2D,
    *,
    poses: np.ndarray | None = None,
    landmarks: np.ndarray | None = None,
) -> None:
    """Write ``graph`` as a 2D g2o file that :func:`read_g2o` reads back exactly.

    Order: ``VERTEX_SE2 id x y θ`` for every pose (increasing id), ``VERTEX_XY id x y`` for every
    landmark, then ``EDGE_SE2`` lines (g2o info order xx xy xθ yy yθ θθ) and ``EDGE_SE2_XY``
    lines in the graph's order. Every number is written with ``%.17g`` (float64 round-trips
    exactly).

    Args:
        path: output file (``.gz`` is gzip-compressed).
        graph: the graph; build one from plain arrays with the :class:`PoseGraph2D` constructor.
        poses: optional (P, 3) poses written instead of ``graph.poses`` (e.g. a solver's estimate,
            same order as ``graph.pose_ids``); θ is written as given.
        landmarks: optional (L, 2) landmark positions written instead of ``graph.landmarks``.

    Raises:
        ValueError: ``poses``/``landmarks`` of the wrong shape or non-finite, or a graph with
            range-bearing measurements (g2o 2D has no such edge: use :func:`write_load2d`).
    """
    p = graph.poses if poses is None else np.asarray(poses, dtype=np.float64)
    lm = graph.landmarks if landmarks is None else np.asarray(landmarks, dtype=np.float64)
    if p.shape != (graph.num_poses, 3) or not np.all(np.isfinite(p)):
        want = (graph.num_poses, 3)
        raise ValueError(f"poses: expected finite values of shape {want}, got {p.shape}")
    if lm.shape != (graph.num_landmarks, 2) or not np.all(np.isfinite(lm)):
        want = (graph.num_landmarks, 2)
        raise ValueError(f"landmarks: expected finite values of shape {want}, got {lm.shape}")
    if np.any(graph.obs_kind == OBS_RANGE_BEARING):
        raise ValueError(
            "graph: has range-bearing landmark measurements, which g2o 2D cannot store; "
            "use write_load2d"
        )
    overlap = np.intersect1d(graph.pose_ids, graph.landmark_ids)
    if overlap.size:
        raise ValueError(
            f"graph: pose and landmark ids overlap ({overlap[:5].tolist()}); "
            "g2o ids share one namespace"
        )
    iu3 = np.triu_indices(3)
    iu2 = np.triu_indices(2)
    out = []
    for vid, v in zip(graph.pose_ids.tolist(), p):
        out.append(f"VERTEX_SE2 {vid} {_fmt(v)}\n")
    for vid, v in zip(graph.landmark_ids.tolist(), lm):
        out.append(f"VERTEX_XY {vid} {_fmt(v)}\n")
    ids = graph.edge_ids
    for (a, b), z, info in zip(ids.tolist(), graph.z, graph.info):
        out.append(f"EDGE_SE2 {a} {b} {_fmt(z)} {_fmt(info[iu3])}\n")
    obs_ids = zip(
        graph.pose_ids[graph.obs_pose].tolist(), graph.landmark_ids[graph.obs_landmark].tolist()
    )
    for (a, b), z, info in zip(obs_ids, graph.obs_z, graph.obs_info):
        out.append(f"EDGE_SE2_XY {a} {b} {_fmt(z)} {_fmt(info[iu2])}\n")
    with _open_write(path) as f:
        f.writelines(out)
