"""TORO 2D pose-graph files (``VERTEX2``/``EDGE2``), NumPy only, never traced."""

from __future__ import annotations

import os

import numpy as np

from ._errors import DataFormatError
from ._posegraph import GraphBuilder2D, PoseGraph2D
from ._text import (
    expect_fields,
    iter_tokens,
    parse_float,
    parse_floats as _floats,
    parse_int,
    read_lines,
)

__all__ = ["read_toro", "toro_info_matrix"]


def toro_info_matrix(v) -> np.ndarray:
    """3×3 information matrix from TORO's six entries ``xx xy yy θθ xθ yθ``.

    ``[[v0, v1, v4], [v1, v2, v5], [v4, v5, v3]]`` in (x, y, θ) order (gtsam's NoiseFormatTORO).
    """
    v0, v1, v2, v3, v4, v5 = (float(x) for x in v)
    return np.array([[v0, v1, v4], [v1, v2, v5], [v4, v5, v3]])


def read_toro(path: str | os.PathLike[str]) -> PoseGraph2D:
    """Read a TORO 2D graph file into a :class:`PoseGraph2D`.

    Lines (blank lines and ``#`` comments skipped; ``.gz`` read transparently):

    - ``VERTEX2 id x y θ`` (alias ``VERTEX``) — a pose, metres and radians.
    - ``EDGE2 i j dx dy dθ I_xx I_xy I_yy I_θθ I_xθ I_yθ`` (alias ``EDGE``) — the pose of j in
      the frame of i and its **information** matrix in TORO's order (θθ before the θ cross
      terms); it is stored in the usual (x, y, θ) order, see :func:`toro_info_matrix`.

    Any other tag is an error (g2o tags point to :func:`read_g2o`). Files without vertex lines chain
    the edges in file order. Errors as for :func:`read_g2o`.
    """
    lines = read_lines(path)
    b = GraphBuilder2D(path, shared_namespace=True)
    for line, tok in iter_tokens(lines):
        tag = tok[0]
        if tag in ("VERTEX2", "VERTEX"):
            expect_fields(tok, 5, path, line, f"{tag} id x y theta")
            vid = parse_int(tok[1], path, line, "the vertex id", min_value=0)
            b.add_pose_vertex(line, vid, _floats(tok[2:], "xyθ", path, line))
        elif tag in ("EDGE2", "EDGE"):
            expect_fields(tok, 12, path, line, f"{tag} i j dx dy dtheta + 6 information entries")
            id1 = parse_int(tok[1], path, line, "the first vertex id", min_value=0)
            id2 = parse_int(tok[2], path, line, "the second vertex id", min_value=0)
            z = [parse_float(t, path, line, "the measurement") for t in tok[3:6]]
            v = [parse_float(t, path, line, "an information entry") for t in tok[6:12]]
            b.add_edge(line, id1, id2, z, toro_info_matrix(v))
        elif tag in ("VERTEX_SE2", "EDGE_SE2", "VERTEX_XY", "EDGE_SE2_XY"):
            raise DataFormatError(path, line, f"{tag} is a g2o tag; read it with io.read_g2o")
        elif tag in ("VERTEX3", "EDGE3"):
            raise DataFormatError(path, line, f"{tag}: 3D TORO files are not supported")
        else:
            raise DataFormatError(path, line, f"unknown TORO tag {tag!r}")
    return b.build()
