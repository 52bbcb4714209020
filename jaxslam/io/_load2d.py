"""gtsam ``load2D`` text files (ODOMETRY/EDGE, BR, LANDMARK lines): reader and writer.

NumPy only, never traced. The rules mirror gtsam 4.3's ``gtsam/slam/dataset.cpp`` (``load2D`` with
its defaults, ``NoiseFormatAUTO``), except that malformed input is an error here (gtsam skips
unknown tags and reads garbage as zeros).
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np

from ._errors import DataFormatError
from ._g2o import _fmt, _open_write
from ._posegraph import OBS_RANGE_BEARING, OBS_XY, GraphBuilder2D, PoseGraph2D, sym_from_upper
from ._text import (
    expect_fields,
    iter_tokens,
    parse_float,
    parse_floats as _floats,
    parse_int,
    read_lines,
)
from ._toro import toro_info_matrix

__all__ = ["NOISE_FORMATS", "read_load2d", "write_load2d"]

#: ``noise_format`` values of :func:`read_load2d` (gtsam's ``NoiseFormat`` enum, lower case).
NOISE_FORMATS = ("auto", "cov", "graph", "g2o", "toro")

_POSE_TAGS = ("VERTEX2", "VERTEX_SE2", "VERTEX")
_LM_TAGS = ("VERTEX_XY", "POINT2")
_EDGE_TAGS = ("ODOMETRY", "EDGE", "EDGE2", "EDGE_SE2")
_ZERO_DIAG = "noise matrix has a zero diagonal entry (xx, yy or θθ)"


def _edge_info(v: list[float], noise_format: str, path, line) -> np.ndarray:
    """Information matrix of an edge from its six noise numbers (gtsam's ``createNoiseModel``)."""
    fmt = noise_format
    nz = [x != 0.0 for x in v]
    if fmt == "auto":
        if nz == [True, False, True, True, False, False]:
            fmt = "graph"
        elif nz == [True, False, False, True, False, True]:
            fmt = "cov"
        else:
            raise DataFormatError(
                path,
                line,
                "unrecognised noise layout: gtsam's NoiseFormatAUTO accepts a diagonal covariance "
                "'a 0 0 b 0 c' (cov) or 'a 0 b c 0 0' (TORO order); pass noise_format= explicitly",
            )
    if fmt in ("cov", "g2o"):
        if not (nz[0] and nz[3] and nz[5]):
            raise DataFormatError(path, line, _ZERO_DIAG)
        m = sym_from_upper(v, 3)
    else:  # graph / toro
        if not (nz[0] and nz[2] and nz[3]):
            raise DataFormatError(path, line, _ZERO_DIAG)
        m = toro_info_matrix(v)
    if fmt in ("cov", "graph"):  # a covariance: invert
        try:
            np.linalg.cholesky(m)
        except np.linalg.LinAlgError:
            msg = "covariance matrix is not positive definite (Cholesky failed)"
            raise DataFormatError(path, line, msg) from None
        inv = np.linalg.inv(m)
        m = 0.5 * (inv + inv.T)
    return m


def read_load2d(path: str | os.PathLike[str], *, noise_format: str = "auto") -> PoseGraph2D:
    """Read a gtsam ``load2D`` text file into a :class:`PoseGraph2D` (what ``gtsam.load2D`` builds).

    Lines (blank lines and ``#`` comments skipped; ``.gz`` read transparently):

    - ``VERTEX2|VERTEX_SE2|VERTEX id x y θ`` — a pose.
    - ``VERTEX_XY|POINT2 id x y`` — a landmark in the world frame (landmark ids are their own
      namespace, gtsam's ``L(id)``). gtsam itself ignores ``POINT2``; here it is a synonym.
    - ``ODOMETRY|EDGE|EDGE2|EDGE_SE2 i j dx dy dθ n1..n6`` — the pose of j in the frame of i plus
      six noise numbers read per ``noise_format`` (gtsam's ``NoiseFormat``):
      ``"auto"`` (gtsam's default): ``a 0 0 b 0 c`` is a covariance in g2o layout
      (xx xy xθ yy yθ θθ), ``a 0 b c 0 0`` a covariance in TORO layout (xx xy yy θθ xθ yθ),
      anything else an error;
      ``"cov"``/``"graph"``: a covariance in g2o/TORO layout; ``"g2o"``/``"toro"``: an information
      matrix in g2o/TORO layout. Covariances are inverted to the stored information.
    - ``BR i j bearing range σ_bearing σ_range`` — pose i sees landmark j; **bearing first in the
      file**, stored as ``obs_z = (range, bearing)`` with ``obs_info = diag(1/σ_r², 1/σ_b²)``
      (kind :data:`OBS_RANGE_BEARING`). Range must be ≥ 0 and both σ > 0.
    - ``LANDMARK i j x y v1 v2 v3`` — landmark j at (x, y) in the frame of pose i, converted as
      gtsam does to a range-bearing measurement: ``bearing = atan2(y, x)``, ``range = hypot(x, y)``,
      and if ``|v1 − v3| < 1e-4`` then ``σ_b = sqrt(v1 / 10)``, ``σ_r = sqrt(v1)`` (gtsam treats the
      x-y variance as the uncertainty at 10 m), else ``σ_b = σ_r = 1`` with a warning (as gtsam).

    Without pose vertex lines, poses are chained in file order (gtsam: a new first pose of an edge
    or measurement sits at the identity, a new second pose at ``x_i ∘ z``); landmarks without
    vertices are placed from their first sighting, ``x_i ∘ (r cos b, r sin b)``.

    Differences from gtsam (stricter): unknown tags, wrong field counts, non-finite numbers and
    non-PD noise are :class:`DataFormatError` (``FILE:LINE``); in a file with pose vertex lines
    every referenced pose must have one; duplicate vertex ids and self-edges are errors.

    Args:
        path: the file.
        noise_format: how to read the six noise numbers of an edge line (see above).
    """
    if noise_format not in NOISE_FORMATS:
        raise ValueError(f"noise_format: expected one of {NOISE_FORMATS}, got {noise_format!r}")
    lines = read_lines(path)
    b = GraphBuilder2D(path, shared_namespace=False)
    warned = False
    for line, tok in iter_tokens(lines):
        tag = tok[0]
        if tag in _POSE_TAGS:
            expect_fields(tok, 5, path, line, f"{tag} id x y theta")
            vid = parse_int(tok[1], path, line, "the pose id", min_value=0)
            b.add_pose_vertex(line, vid, _floats(tok[2:], "xyθ", path, line))
        elif tag in _LM_TAGS:
            expect_fields(tok, 4, path, line, f"{tag} id x y")
            vid = parse_int(tok[1], path, line, "the landmark id", min_value=0)
            b.add_landmark_vertex(line, vid, _floats(tok[2:], "xy", path, line))
        elif tag in _EDGE_TAGS:
            expect_fields(tok, 12, path, line, f"{tag} i j dx dy dtheta + 6 noise entries")
            id1 = parse_int(tok[1], path, line, "the first pose id", min_value=0)
            id2 = parse_int(tok[2], path, line, "the second pose id", min_value=0)
            z = [parse_float(t, path, line, "the measurement") for t in tok[3:6]]
            v = [parse_float(t, path, line, "a noise entry") for t in tok[6:12]]
            b.add_edge(line, id1, id2, z, _edge_info(v, noise_format, path, line))
        elif tag == "BR":
            what = "BR pose landmark bearing range bearing_std range_std"
            expect_fields(tok, 7, path, line, what)
            pid = parse_int(tok[1], path, line, "the pose id", min_value=0)
            lid = parse_int(tok[2], path, line, "the landmark id", min_value=0)
            names = ("bearing", "range", "bearing_std", "range_std")
            bearing, rng, sb, sr = _floats(tok[3:7], names, path, line)
            if rng < 0:
                raise DataFormatError(path, line, f"expected range >= 0, got {rng}")
            if not (sb > 0 and sr > 0):
                msg = f"expected standard deviations > 0, got {sb} and {sr}"
                raise DataFormatError(path, line, msg)
            info = _diag_info(sr, sb, path, line)
            b.add_obs(line, pid, lid, [rng, bearing], info, OBS_RANGE_BEARING)
        elif tag == "LANDMARK":
            expect_fields(tok, 8, path, line, "LANDMARK pose landmark x y v1 v2 v3")
            pid = parse_int(tok[1], path, line, "the pose id", min_value=0)
            lid = parse_int(tok[2], path, line, "the landmark id", min_value=0)
            x, y, v1, _v2, v3 = _floats(tok[3:8], ("x", "y", "v1", "v2", "v3"), path, line)
            if abs(v1 - v3) < 1e-4:
                if not v1 > 0:
                    raise DataFormatError(path, line, f"landmark variance v1 must be > 0, got {v1}")
                sb, sr = math.sqrt(v1 / 10.0), math.sqrt(v1)
            else:
                sb, sr = 1.0, 1.0
                if not warned:
                    warnings.warn(
                        f"{os.fspath(path)}:{line}: non-uniform LANDMARK covariance; using "
                        "σ_bearing = σ_range = 1 as gtsam.load2D does",
                        stacklevel=2,
                    )
                    warned = True
            rng = math.hypot(x, y)
            if not math.isfinite(rng):
                raise DataFormatError(path, line, "landmark position too large")
            info = _diag_info(sr, sb, path, line)
            b.add_obs(line, pid, lid, [rng, math.atan2(y, x)], info, OBS_RANGE_BEARING)
        else:
            raise DataFormatError(path, line, f"unknown load2D tag {tag!r}")
    return b.build()


def _diag_info(sigma_range: float, sigma_bearing: float, path, line) -> np.ndarray:
    info = np.diag([1.0 / sigma_range**2, 1.0 / sigma_bearing**2])
    if not np.all(np.isfinite(info)):
        raise DataFormatError(path, line, "standard deviation too small (information overflows)")
    return info


def write_load2d(
    path: str | os.PathLike[str], graph: PoseGraph2D, *, vertices: bool | None = None
) -> None:
    """Write ``graph`` as a gtsam ``load2D`` text file (for ``gtsam.load2D``, :func:`read_load2d`).

    Conventions of the file written (gtsam's; numbers with ``%.17g``):

    - ``ODOMETRY i j dx dy dθ σxx 0 0 σyy 0 σθθ`` per edge: the pose of j in the frame of i
      (metres, radians) and the **covariance** ``info⁻¹`` in g2o layout (xx xy xθ yy yθ θθ),
      which gtsam's ``NoiseFormatAUTO`` recognises only when diagonal — so every edge's
      information must be diagonal (else ``ValueError``).
    - ``BR i j bearing range σ_bearing σ_range`` per range-bearing measurement: **bearing first**
      (the container stores ``(range, bearing)``), standard deviations from the diagonal
      ``obs_info = diag(1/σ_r², 1/σ_b²)`` (must be diagonal). Relative-position (:data:`OBS_XY`)
      measurements cannot be written (``ValueError``; use :func:`write_g2o`).
    - With ``vertices`` (default ``graph.has_vertices``): ``VERTEX2 id x y θ`` per pose and
      ``VERTEX_XY id x y`` per landmark first. Without, the reader chains the edges.

    Each pose's BR lines follow the first edge line that mentions the pose (measurements of poses
    on no edge come last), so chaining readers see the pose before its measurements; within a pose
    the graph's measurement order is kept.
    """
    if np.any(graph.obs_kind == OBS_XY):
        raise ValueError(
            "graph: has relative-position (x, y) landmark measurements; "
            "load2D BR lines need range-bearing"
        )
    off3 = ~np.eye(3, dtype=bool)
    if np.any(graph.info[:, off3] != 0):
        raise ValueError(
            "graph: edge information matrices must be diagonal "
            "(gtsam's NoiseFormatAUTO reads diagonal covariances only)"
        )
    off2 = ~np.eye(2, dtype=bool)
    if np.any(graph.obs_info[:, off2] != 0):
        raise ValueError("graph: landmark measurement information matrices must be diagonal")
    if vertices is None:
        vertices = graph.has_vertices
    out = []
    if vertices:
        for vid, v in zip(graph.pose_ids.tolist(), graph.poses):
            out.append(f"VERTEX2 {vid} {_fmt(v)}\n")
        for vid, v in zip(graph.landmark_ids.tolist(), graph.landmarks):
            out.append(f"VERTEX_XY {vid} {_fmt(v)}\n")
    by_pose: dict[int, list[int]] = {}
    for k, p in enumerate(graph.obs_pose.tolist()):
        by_pose.setdefault(p, []).append(k)

    def obs_lines(p: int):
        for k in by_pose.pop(p, []):
            rng, bearing = graph.obs_z[k]
            sr = 1.0 / math.sqrt(graph.obs_info[k, 0, 0])
            sb = 1.0 / math.sqrt(graph.obs_info[k, 1, 1])
            lid = graph.landmark_ids[graph.obs_landmark[k]]
            out.append(f"BR {graph.pose_ids[p]} {lid} {_fmt([bearing, rng, sb, sr])}\n")

    for a, b, z, info in zip(graph.i.tolist(), graph.j.tolist(), graph.z, graph.info):
        d = 1.0 / np.diag(info)
        cov = _fmt([d[0], 0, 0, d[1], 0, d[2]])
        out.append(f"ODOMETRY {graph.pose_ids[a]} {graph.pose_ids[b]} {_fmt(z)} {cov}\n")
        obs_lines(a)
        obs_lines(b)
    for p in sorted(by_pose):
        obs_lines(p)
    with _open_write(path) as f:
        f.writelines(out)
