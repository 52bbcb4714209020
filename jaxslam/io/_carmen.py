"""CARMEN laser/odometry logs (``.log`` or gzip ``.log.gz``) and the Intel raw↔GMapping matches.

NumPy only, never traced. The strict text helpers it shares with the other sensor readers
(``read_text``, ``parse_numbers``, ``read_table``, ...) live in ``_text.py``.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ._errors import DataFormatError
from ._posegraph import wrap_angle_np
from ._text import (
    parse_numbers as _floats,
    read_table as _read_table,
    read_text as _read_lines,
    show_token as _show,
    strict_int as _int,
)

# ---------------------------------------------------------------------------------------------
# CARMEN logs
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LaserScans:
    """Laser scans of one CARMEN message type (FLASER, RLASER or ROBOTLASER1), in file order.

    Attributes:
        ranges: ``(num_scans, num_beams)`` ranges in metres, as written (max-range "no return"
            readings are kept; see :func:`no_return_mask`).
        angles: ``(num_scans, num_beams)`` beam angles in radians in the laser frame
            (counter-clockwise from the laser's forward axis).
        pose: ``(num_scans, 3)`` the message's first pose triplet ``x y theta`` (the laser pose in
            the log's world frame; in the ``*-corrected`` logs GMapping's corrected pose), theta
            wrapped to [-pi, pi).
        odom_pose: ``(num_scans, 3)`` the second triplet ``odom_x odom_y odom_theta`` (robot
            odometry pose; ROBOTLASER1's ``robot_pose``), theta wrapped.
        timestamp: ``(num_scans,)`` ``ipc_timestamp`` in seconds (not checked for order: several
            logs hold only zeros; synchronise by ``line`` then).
        max_range: ``(num_scans,)`` the "no return" threshold in metres used by
            :func:`no_return_mask` (see :func:`read_carmen` for where it comes from).
        line: ``(num_scans,)`` 1-based line numbers in the log (file order across message types).
    """

    ranges: np.ndarray
    angles: np.ndarray
    pose: np.ndarray
    odom_pose: np.ndarray
    timestamp: np.ndarray
    max_range: np.ndarray
    line: np.ndarray

    @property
    def num_scans(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[1])


@dataclass(frozen=True, eq=False)
class CarmenOdometry:
    """CARMEN ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp`` messages.

    Attributes:
        pose: ``(num_odom, 3)`` odometry pose (m, m, rad; theta wrapped to [-pi, pi)).
        tv: ``(num_odom,)`` translational velocity, m/s.
        rv: ``(num_odom,)`` rotational velocity, rad/s.
        accel: ``(num_odom,)`` acceleration, m/s².
        timestamp: ``(num_odom,)`` ``ipc_timestamp`` in seconds (order not checked).
        line: ``(num_odom,)`` 1-based line numbers in the log.
    """

    pose: np.ndarray
    tv: np.ndarray
    rv: np.ndarray
    accel: np.ndarray
    timestamp: np.ndarray
    line: np.ndarray


@dataclass(frozen=True, eq=False)
class CarmenLog:
    """A parsed CARMEN log.

    Attributes:
        front: FLASER scans (front laser).
        rear: RLASER scans (rear laser; angles in the rear laser's own frame).
        robot_laser: ROBOTLASER1 scans (each with its own start angle and resolution).
        odometry: the ODOM messages.
        params: ``PARAM name value ...`` pairs as strings (a later PARAM of the same name wins);
            a read-only mapping.

    A message type absent from the log gives an empty :class:`LaserScans` (``ranges`` of shape
    ``(0, 0)``) or empty odometry arrays.
    """

    front: LaserScans
    rear: LaserScans
    robot_laser: LaserScans
    odometry: CarmenOdometry
    params: Mapping[str, str]


def beam_angles(num_beams: int, fov: float = math.pi) -> np.ndarray:
    """Beam angles of a centred scan: beam ``i`` of ``n`` at ``-fov/2 + i * fov / (n - 1)``.

    So the first and last beams sit exactly at ``∓fov/2`` (radians, counter-clockwise from the
    laser's forward axis); a single beam points forward.

    Args:
        num_beams: ``n >= 1``.
        fov: field of view in radians, ``0 < fov <= 2 pi`` (default pi, CARMEN's 180° SICK).

    Returns:
        ``(n,)`` float64 angles in radians.
    """
    if isinstance(num_beams, bool) or int(num_beams) != num_beams or num_beams < 1:
        raise ValueError(f"num_beams must be a positive integer, got {num_beams!r}")
    _check_fov(fov, "fov")
    n = int(num_beams)
    if n == 1:
        return np.zeros(1)
    return -0.5 * fov + np.arange(n, dtype=np.float64) * (fov / (n - 1))


def no_return_mask(scans: LaserScans, max_range: float | None = None) -> np.ndarray:
    """``(num_scans, num_beams)`` bool: True where a beam has no return, ``range >= max_range``.

    Args:
        scans: the scans.
        max_range: threshold in metres; ``None`` (default) uses ``scans.max_range`` per scan.
    """
    if max_range is None:
        thr = scans.max_range[:, None]
    else:
        if not (isinstance(max_range, int | float) and math.isfinite(max_range) and max_range > 0):
            raise ValueError(f"max_range must be a positive finite number, got {max_range!r}")
        thr = float(max_range)
    return scans.ranges >= thr


def _check_fov(fov: float, name: str) -> None:
    if not (isinstance(fov, int | float) and not isinstance(fov, bool)):
        raise ValueError(f"{name} must be a number in radians, got {fov!r}")
    if not (math.isfinite(fov) and 0.0 < fov <= 2.0 * math.pi + 1e-12):
        raise ValueError(f"{name} must be in (0, 2 pi] radians, got {fov!r}")


_TYPE_RE = re.compile(r"[A-Z][A-Z0-9_]*", re.ASCII)
_USED = ("ODOM", "FLASER", "RLASER", "ROBOTLASER1", "PARAM")


def _empty_scans() -> LaserScans:
    z = np.empty((0, 0))
    return LaserScans(
        z,
        z.copy(),
        np.empty((0, 3)),
        np.empty((0, 3)),
        np.empty(0),
        np.empty(0),
        np.empty(0, dtype=np.int64),
    )


def _param_fov(
    params: dict[str, str], plines: dict[str, int], path: str, names_fov, names_res, n: int
) -> float | None:
    """Field of view from PARAM lines: an explicit fov (radians, or degrees when > 2 pi) wins over
    a resolution in degrees (fov = (n - 1) * resolution)."""
    for name in names_fov:
        if name in params:
            v = _floats([params[name]], path, plines[name], f"PARAM {name}")[0]
            fov = math.radians(v) if v > 2.0 * math.pi + 1e-6 else float(v)
            if not 0.0 < fov <= 2.0 * math.pi + 1e-6:
                msg = f"PARAM {name}: fov {float(v)!r} out of (0, 360°]"
                raise DataFormatError(path, plines[name], msg)
            return min(fov, 2.0 * math.pi)
    for name in names_res:
        if name in params:
            v = _floats([params[name]], path, plines[name], f"PARAM {name}")[0]
            fov = math.radians(v) * (n - 1)
            if not (v > 0.0 and fov <= 2.0 * math.pi + 1e-6):
                raise DataFormatError(
                    path,
                    plines[name],
                    f"PARAM {name}: resolution {float(v)!r}° with {n} beams is invalid",
                )
            return fov if n > 1 else math.pi
    return None


def read_carmen(
    path: str | os.PathLike[str],
    *,
    fov: float | None = None,
    rear_fov: float | None = None,
) -> CarmenLog:
    """Read a CARMEN log (plain text, or gzip detected by its magic bytes whatever the name).

    Message formats read (one message a line, whitespace separated):

    - ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``
    - ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname
      logger_timestamp`` (``RLASER`` the same for the rear laser)
    - ``ROBOTLASER1 laser_type start_angle fov resolution max_range accuracy remission_mode n
      r_1..r_n k m_1..m_k laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
      forward_safety side_safety turn_axis ipc_timestamp ipc_hostname logger_timestamp``
    - ``PARAM name value ...`` (anything after the value is ignored: logs write either
      ``ipc_timestamp host logger_timestamp`` or only ``host logger_timestamp``).

    ``#`` comment lines, blank lines and other message types (NEFF, TRUEPOS, SYNC, RAWLASER*, ...)
    are skipped. A line whose first token is not an upper-case message name is an error, as is a
    malformed line of a used type (wrong field count, non-numeric/nan/inf field, negative range,
    non-integer beam count) and a beam count that changes between scans of one type (mixed counts
    are not supported). Timestamps are not checked for order (several logs hold zeros).

    Beam angles. FLASER/RLASER: beam ``i`` of ``n`` at ``-fov/2 + i * fov / (n - 1)``
    (:func:`beam_angles`). The fov is, in order of precedence: the ``fov`` (``rear_fov``) argument;
    PARAM ``laser_front_laser_fov`` (``laser_rear_laser_fov``; radians, read as degrees when the
    value exceeds 2 pi); PARAM ``laser_front_laser_resolution`` or ``laser_frontlaser_resolution``
    (rear: ``laser_rear_laser_resolution``/``laser_rearlaser_resolution``; degrees per beam,
    fov = (n - 1) * resolution); else pi. Start-angle PARAMs of other modules
    (``mapper_startangle``, ``linemapping_laser_start_angle``) are ignored: scans are centred.
    ROBOTLASER1: beam ``i`` at ``start_angle + i * resolution`` from its own fields.

    "No return": readings are kept as written; ``LaserScans.max_range`` (used by
    :func:`no_return_mask`) is ROBOTLASER1's own ``max_range`` field; for FLASER/RLASER PARAM
    ``robot_front_laser_max``/``robot_rear_laser_max`` when present, else the largest reading of
    that laser in the log (CARMEN writes "no return" as the scanner's maximum code, e.g. 81.83 m).

    Args:
        path: the log file.
        fov: front-laser field of view in radians, overriding PARAM lines and the default pi.
        rear_fov: the same for the rear laser.

    Returns:
        A :class:`CarmenLog`. Raises :class:`DataFormatError` (``FILE:LINE: ...``) on bad input and
        never returns a partial result.
    """
    if fov is not None:
        _check_fov(fov, "fov")
    if rear_fov is not None:
        _check_fov(rear_fov, "rear_fov")
    p, lines = _read_lines(path, "a CARMEN log")

    params: dict[str, str] = {}
    plines: dict[str, int] = {}
    odom_vals: list[np.ndarray] = []
    odom_lines: list[int] = []
    # per laser type: list of (ranges, poses6+ts, line) and for ROBOTLASER1 (start, res, max_range)
    lasers: dict[str, dict[str, list]] = {
        t: {"ranges": [], "rest": [], "line": [], "cfg": []}
        for t in ("FLASER", "RLASER", "ROBOTLASER1")
    }
    nbeams: dict[str, tuple[int, int]] = {}

    for i, raw in enumerate(lines, start=1):
        t = raw.split()
        if not t or t[0].startswith("#"):
            continue
        kind = t[0]
        if kind not in _USED:
            if _TYPE_RE.fullmatch(kind) is None:
                raise DataFormatError(
                    p,
                    i,
                    f"expected a CARMEN message type (ODOM, FLASER, ...) or '#', got {_show(kind)}",
                )
            continue  # unused message type (NEFF, TRUEPOS, SYNC, ...)
        if kind == "ODOM":
            if len(t) != 10:
                raise DataFormatError(
                    p,
                    i,
                    f"ODOM: expected 10 fields (ODOM x y theta tv rv accel ipc_timestamp "
                    f"ipc_hostname logger_timestamp), got {len(t)}",
                )
            v = _floats(t[1:8] + t[9:10], p, i, "ODOM")
            odom_vals.append(v[:7])
            odom_lines.append(i)
        elif kind == "PARAM":
            if len(t) < 3:
                msg = f"PARAM: expected 'PARAM name value ...', got {len(t)} fields"
                raise DataFormatError(p, i, msg)
            params[t[1]] = t[2]
            plines[t[1]] = i
        elif kind in ("FLASER", "RLASER"):
            if len(t) < 2:
                raise DataFormatError(p, i, f"{kind}: missing the beam count")
            n = _int(t[1], p, i, f"{kind} beam count")
            if n < 1:
                raise DataFormatError(p, i, f"{kind}: beam count must be positive, got {n}")
            if len(t) != n + 11:
                raise DataFormatError(
                    p,
                    i,
                    f"{kind}: expected {n + 11} fields for {n} beams (n ranges, x y theta "
                    "odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp), "
                    f"got {len(t)}",
                )
            _same_beams(nbeams, kind, n, p, i)
            v = _floats(t[2 : n + 9] + t[n + 10 :], p, i, kind)
            r = v[:n]
            if np.any(r < 0):
                msg = f"{kind}: negative range {float(r[np.argmax(r < 0)])!r}"
                raise DataFormatError(p, i, msg)
            d = lasers[kind]
            d["ranges"].append(r)
            d["rest"].append(v[n : n + 7])
            d["line"].append(i)
        else:  # ROBOTLASER1
            if len(t) < 10:
                raise DataFormatError(p, i, f"ROBOTLASER1: truncated line ({len(t)} fields)")
            n = _int(t[8], p, i, "ROBOTLASER1 num_readings")
            if n < 1 or len(t) < n + 10:
                msg = f"ROBOTLASER1: bad num_readings {n} for {len(t)} fields"
                raise DataFormatError(p, i, msg)
            k = _int(t[9 + n], p, i, "ROBOTLASER1 num_remissions")
            if k < 0 or len(t) != n + k + 24:
                raise DataFormatError(
                    p,
                    i,
                    f"ROBOTLASER1: expected {n + k + 24} fields for {n} ranges and {k} "
                    f"remissions, got {len(t)}",
                )
            _same_beams(nbeams, kind, n, p, i)
            head = _floats(t[1:8], p, i, "ROBOTLASER1 header")
            r = _floats(t[9 : 9 + n], p, i, "ROBOTLASER1 ranges")
            _floats(t[10 + n : 10 + n + k], p, i, "ROBOTLASER1 remissions")
            tail = _floats(t[10 + n + k : n + k + 22] + t[n + k + 23 :], p, i, "ROBOTLASER1")
            start, res, mr = float(head[1]), float(head[3]), float(head[4])
            if not (res > 0 and (n - 1) * res <= 2.0 * math.pi + 1e-6):
                raise DataFormatError(p, i, f"ROBOTLASER1: invalid angular resolution {res!r}")
            if not mr > 0:
                raise DataFormatError(p, i, f"ROBOTLASER1: max_range must be positive, got {mr!r}")
            if np.any(r < 0):
                msg = f"ROBOTLASER1: negative range {float(r[np.argmax(r < 0)])!r}"
                raise DataFormatError(p, i, msg)
            d = lasers[kind]
            d["ranges"].append(r)
            d["rest"].append(np.concatenate([tail[0:6], tail[11:12]]))
            d["line"].append(i)
            d["cfg"].append((start, res, mr))

    if not odom_vals and not any(lasers[k]["line"] for k in lasers):
        raise DataFormatError(p, None, "no ODOM, FLASER, RLASER or ROBOTLASER1 messages")

    def build(kind: str, fov_arg, names_fov, names_res, names_max) -> LaserScans:
        d = lasers[kind]
        if not d["line"]:
            return _empty_scans()
        ranges = np.stack(d["ranges"])
        rest = np.stack(d["rest"])
        s, n = ranges.shape
        if kind == "ROBOTLASER1":
            cfg = np.asarray(d["cfg"], dtype=np.float64)
            angles = cfg[:, :1] + np.arange(n, dtype=np.float64)[None, :] * cfg[:, 1:2]
            max_range = cfg[:, 2].copy()
        else:
            f = fov_arg
            if f is None:
                f = _param_fov(params, plines, p, names_fov, names_res, n)
            angles = np.broadcast_to(beam_angles(n, math.pi if f is None else f), (s, n)).copy()
            mr = None
            for name in names_max:
                if name in params:
                    mr = float(_floats([params[name]], p, plines[name], f"PARAM {name}")[0])
                    if not mr > 0:
                        raise DataFormatError(p, plines[name], f"PARAM {name} must be positive")
            if mr is None:
                mr = float(ranges.max())
            max_range = np.full(s, mr)
        pose = rest[:, 0:3].copy()
        odom = rest[:, 3:6].copy()
        pose[:, 2] = wrap_angle_np(pose[:, 2])
        odom[:, 2] = wrap_angle_np(odom[:, 2])
        return LaserScans(
            ranges,
            angles,
            pose,
            odom,
            rest[:, 6].copy(),
            max_range,
            np.asarray(d["line"], dtype=np.int64),
        )

    front = build(
        "FLASER",
        fov,
        ("laser_front_laser_fov",),
        ("laser_front_laser_resolution", "laser_frontlaser_resolution"),
        ("robot_front_laser_max",),
    )
    rear = build(
        "RLASER",
        rear_fov,
        ("laser_rear_laser_fov",),
        ("laser_rear_laser_resolution", "laser_rearlaser_resolution"),
        ("robot_rear_laser_max",),
    )
    robot = build("ROBOTLASER1", None, (), (), ())
    if odom_vals:
        o = np.stack(odom_vals)
    else:
        o = np.empty((0, 7))
    opose = o[:, 0:3].copy()
    opose[:, 2] = wrap_angle_np(opose[:, 2])
    odometry = CarmenOdometry(
        pose=opose,
        tv=o[:, 3].copy(),
        rv=o[:, 4].copy(),
        accel=o[:, 5].copy(),
        timestamp=o[:, 6].copy(),
        line=np.asarray(odom_lines, dtype=np.int64),
    )
    return CarmenLog(front, rear, robot, odometry, MappingProxyType(dict(params)))


def _same_beams(nbeams: dict, kind: str, n: int, path: str, line: int) -> None:
    if kind not in nbeams:
        nbeams[kind] = (n, line)
    elif nbeams[kind][0] != n:
        n0, l0 = nbeams[kind]
        raise DataFormatError(
            path,
            line,
            f"{kind}: {n} beams, but the scan on line {l0} has {n0}; scans with "
            "different beam counts in one log are not supported",
        )


# ---------------------------------------------------------------------------------------------
# intel-mrpt-raw_gfs_matches.txt
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GfsMatches:
    """Raw-log scans matched to GMapping-corrected scans (``raw_index corrected_index x y theta``).

    Attributes:
        raw_index: ``(K,)`` int64, 0-based FLASER index in ``intel-mrpt-raw.log.gz`` (strictly
            increasing).
        corrected_index: ``(K,)`` int64, 0-based FLASER index in ``intel-corrected.log.gz``.
        pose: ``(K, 3)`` GMapping's corrected pose there (m, m, rad; theta wrapped to [-pi, pi)).
            A pseudo ground truth, not ground truth.
    """

    raw_index: np.ndarray
    corrected_index: np.ndarray
    pose: np.ndarray


def read_gfs_matches(path: str | os.PathLike[str]) -> GfsMatches:
    """Read ``intel-mrpt-raw_gfs_matches.txt``: rows ``raw_index corrected_index x y theta``.

    ``#`` lines are comments. Indices must be non-negative integers and ``raw_index`` strictly
    increasing; anything else is a :class:`DataFormatError` with ``FILE:LINE``.
    """
    p, rows, ln = _read_table(
        path, 5, "GMapping match rows", "raw_index corrected_index x y theta", int_cols=(0, 1)
    )
    ri = rows[:, 0].astype(np.int64)
    ci = rows[:, 1].astype(np.int64)
    neg = (ri < 0) | (ci < 0)
    if np.any(neg):
        raise DataFormatError(p, int(ln[np.argmax(neg)]), "scan indices must be non-negative")
    if ri.size > 1 and np.any(np.diff(ri) <= 0):
        k = int(np.argmax(np.diff(ri) <= 0)) + 1
        msg = f"raw_index {ri[k]} is not above the previous {ri[k - 1]}"
        raise DataFormatError(p, int(ln[k]), msg)
    pose = rows[:, 2:5].copy()
    pose[:, 2] = wrap_angle_np(pose[:, 2])
    return GfsMatches(ri, ci, pose)
