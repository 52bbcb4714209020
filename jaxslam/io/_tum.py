"""TUM RGB-D trajectory files ``t x y z qx qy qz qw``: writer and (SE(2)-projecting) reader.

NumPy only, never traced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ._errors import DataFormatError
from ._posegraph import wrap_angle_np
from ._text import check_nondecreasing as _check_nondecreasing, read_table as _read_table

_QUAT_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class TumTrajectory:
    """A planar trajectory read from a TUM file.

    Attributes:
        timestamp: ``(N,)`` seconds (or the 0-based index where the writer had no timestamps).
        pose: ``(N, 3)`` ``(x, y, yaw)``; metres, radians, yaw wrapped to [-pi, pi).
    """

    timestamp: np.ndarray
    pose: np.ndarray


def write_tum(
    path: str | os.PathLike[str],
    poses,
    timestamps=None,
) -> None:
    """Write SE(2) poses as a TUM trajectory: one line ``t x y z qx qy qz qw`` per pose.

    ``z = 0`` and ``q = (0, 0, sin(θ/2), cos(θ/2))`` with θ first wrapped to [-pi, pi) (so
    ``qw >= 0``). Positions and quaternion use ``%.17g`` (full float64 precision, at least the 9
    significant digits CONVENTIONS.md asks for), ``t`` uses ``%.9f``. A ``#`` header line names the
    columns (TUM tools skip it). Without ``timestamps`` the 0-based index is written
    (CONVENTIONS.md: sources with no time, or whose times are all 0).

    Args:
        path: output file (overwritten).
        poses: ``(N, 3)`` array-like of ``(x, y, θ)``, finite (NumPy or JAX arrays).
        timestamps: ``(N,)`` finite, non-decreasing seconds, or ``None``.

    Raises:
        ValueError naming the argument for a wrong shape or non-finite / decreasing values.
    """
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("poses must be finite")
    if timestamps is None:
        T = np.arange(P.shape[0], dtype=np.float64)
    else:
        T = np.asarray(timestamps, dtype=np.float64)
        if T.shape != (P.shape[0],):
            raise ValueError(f"timestamps must have shape ({P.shape[0]},), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("timestamps must be finite")
        if T.size > 1 and np.any(np.diff(T) < 0):
            raise ValueError("timestamps must be non-decreasing")
    theta = np.mod(P[:, 2] + np.pi, 2.0 * np.pi) - np.pi  # may give +pi (still qw >= 0)
    qz, qw = np.sin(0.5 * theta), np.cos(0.5 * theta)
    out = ["# timestamp tx ty tz qx qy qz qw"]
    cols = (T.tolist(), P[:, 0].tolist(), P[:, 1].tolist(), qz.tolist(), qw.tolist())
    for t, x, y, a, b in zip(*cols):
        out.append(f"{t:.9f} {x:.17g} {y:.17g} 0 0 0 {a:.17g} {b:.17g}")
    with open(os.fspath(path), "w", encoding="ascii") as f:
        f.write("\n".join(out) + "\n")


def read_tum(path: str | os.PathLike[str]) -> TumTrajectory:
    """Read a TUM trajectory ``t x y z qx qy qz qw`` and project it to SE(2).

    ``yaw = atan2(2 (qw qz + qx qy), qw² + qx² - qy² - qz²)`` (the Z of a ZYX Euler
    decomposition, exact for any quaternion scale), wrapped to [-pi, pi); ``z``, roll and pitch are
    dropped. ``#`` and blank lines are skipped. Timestamps must be non-decreasing and each
    quaternion of unit norm within 1e-6; bad lines are ``FILE:LINE`` :class:`DataFormatError`.
    """
    p, rows, ln = _read_table(path, 8, "a TUM trajectory", "t x y z qx qy qz qw")
    _check_nondecreasing(rows[:, 0], p, ln, "timestamp")
    qx, qy, qz, qw = rows[:, 4], rows[:, 5], rows[:, 6], rows[:, 7]
    norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    bad = np.abs(norm - 1.0) > _QUAT_TOL
    if np.any(bad):
        k = int(np.argmax(bad))
        raise DataFormatError(p, int(ln[k]), f"quaternion norm {float(norm[k])!r} is not 1")
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    yaw = wrap_angle_np(yaw)
    return TumTrajectory(rows[:, 0].copy(), np.stack([rows[:, 1], rows[:, 2], yaw], axis=1))
