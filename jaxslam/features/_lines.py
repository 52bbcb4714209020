"""Split-and-merge line extraction from an ordered 2D laser scan (NumPy host code).

The algorithm is recursive and data-dependent (the number of segments and where they split are
decided by the data), so it runs on the host in NumPy, like the readers; it is not traced and
passes no gradient. Its outputs are plain arrays that JAX code can consume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class LineSegments:
    """Line segments found by :func:`split_and_merge` (NumPy arrays, one row per segment).

    A line is ``x cos α + y sin α = ρ`` (Hessian normal form) with ``ρ >= 0`` and ``α`` in
    [-π, π): ``(ρ, α)`` is the foot of the perpendicular from the origin of the points' frame.

    Attributes:
        rho: ``(K,)`` distance of the line from the origin, metres.
        alpha: ``(K,)`` direction of the line's normal, radians.
        endpoints: ``(K, 2, 2)`` the first and last inlier points projected onto the line.
        first, last: ``(K,)`` indices (into the input points) of the first and last points
            (for a segment joined across the end of a ``wrap`` scan, ``first > last``).
        num_points: ``(K,)`` number of points the segment's fit used (its inliers).
        rms: ``(K,)`` RMS orthogonal distance of those points to the line, metres.
        max_residual: ``(K,)`` their largest orthogonal distance, metres.
        labels: ``(N,)`` the segment of each input point, ``-1`` for points no segment explains
            (invalid points, short runs, outliers).
    """

    rho: np.ndarray
    alpha: np.ndarray
    endpoints: np.ndarray
    first: np.ndarray
    last: np.ndarray
    num_points: np.ndarray
    rms: np.ndarray
    max_residual: np.ndarray
    labels: np.ndarray

    @property
    def num_segments(self) -> int:
        return int(self.rho.shape[0])

    @property
    def length(self) -> np.ndarray:
        """``(K,)`` segment lengths in metres (between the projected endpoints)."""
        return np.linalg.norm(self.endpoints[:, 1] - self.endpoints[:, 0], axis=1)


def scan_to_points(
    ranges, angles, *, max_range: float | None = None, min_range: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Polar laser readings to Cartesian points in the sensor frame: ``p = r (cos β, sin β)``.

    Args:
        ranges: ``(N,)`` ranges in metres, in beam order.
        angles: ``(N,)`` beam bearings in radians (counter-clockwise from the forward axis).
        max_range: readings ``>= max_range`` are "no return" and invalid (default: none).
        min_range: readings ``<= min_range`` are invalid (default 0).

    Returns:
        ``(points (N, 2), valid (N,))``; invalid readings are kept in place (order matters to
        :func:`split_and_merge`) with ``valid = False``. Also invalid: non-finite readings.
    """
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if r.ndim != 1 or a.shape != r.shape:
        raise ValueError(
            f"ranges and angles must be 1D arrays of one length, got {r.shape} and {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError("angles must be finite")
    valid = np.isfinite(r) & (r > min_range)
    if max_range is not None:
        valid &= r < float(max_range)
    rr = np.where(valid, r, 0.0)
    return np.stack([rr * np.cos(a), rr * np.sin(a)], axis=1), valid


def fit_line(points) -> tuple[float, float, float, float]:
    """Total-least-squares line through points: ``(ρ, α, rms, max_residual)``.

    Minimises ``Σ_k (x_k cos α + y_k sin α − ρ)²``: the line passes through the centroid ``p̄``
    and its normal ``n = (cos α, sin α)`` is the eigenvector of the smallest eigenvalue of the
    scatter matrix ``Σ (p_k − p̄)(p_k − p̄)ᵀ``; ``ρ = n · p̄``, made ``>= 0`` by flipping ``n``.
    ``rms = √(λ_min / N)``. Needs at least 2 distinct points.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ValueError(f"points must have shape (N >= 2, 2), got {p.shape}")
    c = p.mean(axis=0)
    q = p - c
    w, v = np.linalg.eigh(q.T @ q)
    n = v[:, 0]
    if w[1] <= 0.0:
        raise ValueError("points must not all coincide")
    rho = float(n @ c)
    if rho < 0.0:
        n, rho = -n, -rho
    alpha = math.atan2(n[1], n[0])
    if alpha >= math.pi:
        alpha -= 2 * math.pi
    res = np.abs(p @ n - rho)
    return rho, alpha, float(np.sqrt(np.mean(res**2))), float(res.max())


def _chord_distances(p: np.ndarray) -> np.ndarray:
    """Orthogonal distance of each point to the chord through the first and last point."""
    d = p[-1] - p[0]
    L = math.hypot(d[0], d[1])
    if L == 0.0:
        return np.linalg.norm(p - p[0], axis=1)
    return np.abs(d[0] * (p[:, 1] - p[0, 1]) - d[1] * (p[:, 0] - p[0, 0])) / L


def _same_line(a, b, merge_angle: float, merge_distance: float) -> bool:
    """Whether (ρ, α) lines a and b agree: |Δα| < merge_angle and |Δρ| < merge_distance.

    Near ρ = 0 the normal can flip, so (ρ, α) is also compared with (−ρ, α + π).
    """
    for sign, shift in ((1.0, 0.0), (-1.0, math.pi)):
        da = (b[1] + shift - a[1] + math.pi) % (2 * math.pi) - math.pi
        if abs(da) < merge_angle and abs(sign * b[0] - a[0]) < merge_distance:
            return True
    return False


def split_and_merge(
    points,
    valid=None,
    *,
    split_distance: float = 0.05,
    merge_angle: float = math.radians(5.0),
    merge_distance: float = 0.1,
    min_points: int = 5,
    max_gap: float | None = 0.5,
    outlier_distance: float | None = None,
    min_length: float = 0.0,
    wrap: bool = False,
) -> LineSegments:
    """Extract line segments from an ordered scan by split-and-merge (iterative end-point fit).

    1. The valid points are cut into runs of consecutive beams, breaking at invalid points and
       wherever consecutive points are more than ``max_gap`` apart.
    2. Split: a run's points are compared with the chord through its first and last point; if
       the farthest lies more than ``split_distance`` from it the run is split there (the point
       starts the second part) and both parts are processed the same way (a stack, not Python
       recursion). Parts with fewer than ``min_points`` points are dropped (unexplained).
    3. Fit: each part gets a total-least-squares line (:func:`fit_line`). With
       ``outlier_distance`` set, points farther than it from the line are dropped and the line is
       refitted once (the part is dropped if fewer than ``min_points`` remain).
    4. Merge: neighbouring segments (consecutive in scan order; with ``wrap`` also the last and
       the first, for a 360° scan) whose lines differ by less than ``merge_angle`` in ``α`` and
       ``merge_distance`` in ``ρ`` are fused and refitted, provided the fused fit's largest
       residual stays within ``split_distance`` (or ``outlier_distance`` if larger); repeated
       until nothing merges. Segments shorter than ``min_length`` metres are dropped last.

    Args:
        points: ``(N, 2)`` points in scan order, metres (see :func:`scan_to_points`).
        valid: ``(N,)`` bool, default all valid.
        split_distance: split threshold in metres (> 0).
        merge_angle: merge threshold on ``α`` in radians (>= 0).
        merge_distance: merge threshold on ``ρ`` in metres (>= 0).
        min_points: minimum points per segment (>= 2).
        max_gap: largest distance between consecutive points of one segment (metres), or None.
        outlier_distance: optional residual gate for a second fit (metres), or None.
        min_length: minimum segment length in metres.
        wrap: treat the scan as closed (the last beam is next to the first).

    Returns:
        :class:`LineSegments`, in scan order of their first point.

    Host NumPy: not traced, no gradients; run it per scan (no vmap).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2) in scan order, got {p.shape}")
    n = p.shape[0]
    ok = np.ones(n, bool) if valid is None else np.asarray(valid)
    if ok.shape != (n,) or ok.dtype != np.bool_:
        raise ValueError(f"valid must be a boolean array of shape ({n},), got {ok.dtype}{ok.shape}")
    ok = ok & np.all(np.isfinite(p), axis=1)
    for name, val, low in (
        ("split_distance", split_distance, 0.0),
        ("merge_angle", merge_angle, None),
        ("merge_distance", merge_distance, None),
        ("min_length", min_length, None),
    ):
        v = float(val)
        if not math.isfinite(v) or v < 0 or (low is not None and v <= low):
            raise ValueError(
                f"{name} must be a finite number {'> 0' if low is not None else '>= 0'}, "
                f"got {val!r}"
            )
    if isinstance(min_points, bool) or int(min_points) != min_points or min_points < 2:
        raise ValueError(f"min_points must be an integer >= 2, got {min_points!r}")
    for name, val in (("max_gap", max_gap), ("outlier_distance", outlier_distance)):
        if val is not None and not (math.isfinite(float(val)) and float(val) > 0):
            raise ValueError(f"{name} must be a positive number or None, got {val!r}")
    min_points = int(min_points)

    # 1. runs of consecutive valid points (indices into p)
    idx = np.flatnonzero(ok)
    runs: list[np.ndarray] = []
    if idx.size:
        brk = np.diff(idx) > 1
        if max_gap is not None:
            brk |= np.linalg.norm(np.diff(p[idx], axis=0), axis=1) > float(max_gap)
        runs = np.split(idx, np.flatnonzero(brk) + 1)

    # 2. split (explicit stack in place of recursion)
    parts: list[np.ndarray] = []
    for run in runs:
        stack = [run]
        while stack:
            r = stack.pop()
            if r.size < min_points:
                continue
            d = _chord_distances(p[r])
            k = int(np.argmax(d))
            if d[k] > split_distance and 0 < k < r.size - 1:
                stack.append(r[k:])  # processed after the first part: keeps scan order
                stack.append(r[:k])
            else:
                parts.append(r)

    # 3. fit (with optional outlier rejection)
    gate = max(split_distance, outlier_distance or 0.0)

    def fit(members: np.ndarray):
        q = p[members]
        if np.ptp(q, axis=0).max() == 0.0:
            return None
        rho, alpha, rms, mx = fit_line(q)
        if outlier_distance is not None and mx > outlier_distance:
            n_ = np.array([math.cos(alpha), math.sin(alpha)])
            keep = np.abs(q @ n_ - rho) <= outlier_distance
            members = members[keep]
            if members.size < min_points or np.ptp(p[members], axis=0).max() == 0.0:
                return None
            rho, alpha, rms, mx = fit_line(p[members])
        return members, (rho, alpha, rms, mx)

    segs = [s for s in (fit(r) for r in parts) if s is not None]

    # 4. merge neighbours until nothing changes
    changed = True
    while changed and len(segs) > 1:
        changed = False
        pairs = [(i, i + 1) for i in range(len(segs) - 1)]
        if wrap and len(segs) > 2:
            pairs.append((len(segs) - 1, 0))
        for i, j in pairs:
            a, b = segs[i][1], segs[j][1]
            if not _same_line(a, b, merge_angle, merge_distance):
                continue
            fused = np.concatenate([segs[i][0], segs[j][0]])
            rho, alpha, rms, mx = fit_line(p[fused])
            if mx > gate:
                continue
            merged = (fused, (rho, alpha, rms, mx))
            if j == 0:  # wrap-around: the fused segment takes the first slot
                segs = [merged] + segs[1:-1]
            else:
                segs = segs[:i] + [merged] + segs[j + 1 :]
            changed = True
            break

    # endpoints and labels
    rows = []
    for members, (rho, alpha, rms, mx) in segs:
        nrm = np.array([math.cos(alpha), math.sin(alpha)])
        ends = p[[members[0], members[-1]]]
        ends = ends - (ends @ nrm - rho)[:, None] * nrm[None, :]
        if np.linalg.norm(ends[1] - ends[0]) < min_length:
            continue
        rows.append((members, rho, alpha, rms, mx, ends))
    labels = np.full(n, -1, dtype=np.int64)
    for k, row in enumerate(rows):
        labels[row[0]] = k
    K = len(rows)
    return LineSegments(
        rho=np.array([r[1] for r in rows], dtype=np.float64).reshape(K),
        alpha=np.array([r[2] for r in rows], dtype=np.float64).reshape(K),
        endpoints=np.array([r[5] for r in rows], dtype=np.float64).reshape(K, 2, 2),
        first=np.array([r[0][0] for r in rows], dtype=np.int64).reshape(K),
        last=np.array([r[0][-1] for r in rows], dtype=np.int64).reshape(K),
        num_points=np.array([r[0].size for r in rows], dtype=np.int64).reshape(K),
        rms=np.array([r[3] for r in rows], dtype=np.float64).reshape(K),
        max_residual=np.array([r[4] for r in rows], dtype=np.float64).reshape(K),
        labels=labels,
    )


def plot_lines(segments: LineSegments, points=None, valid=None, *, ax=None, **kwargs):
    """Draw the segments (and optionally the scan points, unexplained ones in grey) on ``ax``.

    Returns the axes. Extra keyword arguments go to the segments' ``ax.plot``.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots()
    if points is not None:
        pts = np.asarray(points, dtype=np.float64)
        ok = np.ones(len(pts), bool) if valid is None else np.asarray(valid, bool)
        lab = segments.labels
        ax.plot(*pts[ok & (lab < 0)].T, ".", color="0.7", ms=2, label="unexplained")
        ax.plot(*pts[lab >= 0].T, ".", color="k", ms=2, label="on a line")
    style = {"lw": 2.0, **kwargs}
    for k in range(segments.num_segments):
        ax.plot(*segments.endpoints[k].T, **style)
    ax.set_aspect("equal")
    return ax
