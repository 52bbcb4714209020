"""Kümmerle et al. (2009) relation files (``*.relations``), the input of the relation-error metric.

NumPy only, never traced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ._errors import DataFormatError
from ._posegraph import wrap_angle_np
from ._text import read_table as _read_table

_PLANAR_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class Relations:
    """Relative poses between pairs of scans, one per relation line, in file order.

    Attributes:
        t1: ``(R,)`` timestamp of the first scan, seconds.
        t2: ``(R,)`` timestamp of the second scan, seconds.
        pose: ``(R, 3)`` the relative SE(2) pose ``(x, y, yaw)`` of scan 2 in the frame of scan 1
            (metres, radians; yaw wrapped to [-pi, pi)), i.e. ``between(x_t1, x_t2)``.
    """

    t1: np.ndarray
    t2: np.ndarray
    pose: np.ndarray


def read_relations(path: str | os.PathLike[str]) -> Relations:
    """Read a ``.relations`` file: ``timestamp1 timestamp2 x y z roll pitch yaw`` per line.

    Blank and ``#`` lines are skipped. ``z`` is ignored; ``roll`` and ``pitch`` must be zero (within
    1e-6 rad): a non-planar relation has no SE(2) equivalent and is a :class:`DataFormatError`
    rather than a silently projected value. The pairs need not be ordered in time. Every bad line
    (field count, non-numeric, nan/inf) is a ``FILE:LINE`` :class:`DataFormatError`.
    """
    columns = "timestamp1 timestamp2 x y z roll pitch yaw"
    p, rows, ln = _read_table(path, 8, "Kümmerle relations", columns)
    tilted = np.any(np.abs(rows[:, 5:7]) > _PLANAR_TOL, axis=1)
    if np.any(tilted):
        k = int(np.argmax(tilted))
        raise DataFormatError(
            p,
            int(ln[k]),
            f"roll/pitch ({float(rows[k, 5])!r}, {float(rows[k, 6])!r}) must be 0 for an SE(2) "
            "relation",
        )
    pose = np.stack([rows[:, 2], rows[:, 3], wrap_angle_np(rows[:, 7])], axis=1)
    return Relations(rows[:, 0].copy(), rows[:, 1].copy(), pose)
