"""UTIAS Multi-Robot Cooperative Localization and Mapping (MRCLAM) dataset reader. NumPy only.

K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, "The UTIAS Multi-Robot Cooperative
Localization and Mapping Dataset", IJRR 30(8), 2011.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from dataclasses import dataclass

import numpy as np

from ._errors import DataFormatError
from ._text import check_nondecreasing as _check_nondecreasing, read_table as _read_table

ROBOT_SUBJECTS = range(1, 6)
LANDMARK_SUBJECTS = range(6, 21)


@dataclass(frozen=True, eq=False)
class MrclamData:
    """One robot's view of an MRCLAM dataset directory.

    Attributes:
        robot: the robot number ``N`` (1-5) whose ``RobotN_*.dat`` files were read.
        odometry_time: ``(K,)`` seconds (Unix time), non-decreasing.
        odometry: ``(K, 2)`` velocity commands ``[v, omega]`` in m/s and rad/s (~67 Hz).
        measurement_time: ``(M,)`` seconds, non-decreasing.
        measurement: ``(M, 2)`` landmark sightings ``[range, bearing]`` (m, rad; bearing as written,
            counter-clockwise from the robot's heading).
        measurement_subject: ``(M,)`` int64 landmark subject number 6-20 (barcodes already mapped
            through ``Barcodes.dat``).
        robot_sighting_time, robot_sighting, robot_sighting_subject: the same for sightings of the
            other robots (subjects 1-5), kept apart from the landmark measurements.
        unknown_barcodes: ``(U,)`` int64 barcode of each measurement row whose barcode is not in
            ``Barcodes.dat`` (those rows are dropped from both tables; a warning is issued).
        landmark_subject: ``(L,)`` int64 subjects of ``Landmark_Groundtruth.dat``, file order.
        landmark: ``(L, 2)`` landmark ground-truth positions ``[x, y]`` in metres (Vicon frame).
        landmark_std: ``(L, 2)`` their standard deviations ``[sx, sy]`` in metres.
        barcode_subject, barcode: ``(B,)`` int64, the ``Barcodes.dat`` table.
        groundtruth_time: ``(G,)`` seconds, or ``None`` when ``RobotN_Groundtruth.dat`` is absent.
        groundtruth: ``(G, 3)`` robot poses ``[x, y, theta]`` (theta as written), or ``None``.
        landmarks_swapped: True when ``landmark``/``landmark_std`` of subjects 11 and 17 were
            swapped (see :func:`swap_mrclam_landmarks`).
    """

    robot: int
    odometry_time: np.ndarray
    odometry: np.ndarray
    measurement_time: np.ndarray
    measurement: np.ndarray
    measurement_subject: np.ndarray
    robot_sighting_time: np.ndarray
    robot_sighting: np.ndarray
    robot_sighting_subject: np.ndarray
    unknown_barcodes: np.ndarray
    landmark_subject: np.ndarray
    landmark: np.ndarray
    landmark_std: np.ndarray
    barcode_subject: np.ndarray
    barcode: np.ndarray
    groundtruth_time: np.ndarray | None
    groundtruth: np.ndarray | None
    landmarks_swapped: bool = False


def swap_mrclam_landmarks(data: MrclamData, a: int = 11, b: int = 17) -> MrclamData:
    """Return ``data`` with the ground truth of landmark subjects ``a`` and ``b`` exchanged.

    MRCLAM Dataset 1 has a known label swap (measured, see ``datasets/SOURCES.md``): the landmark
    seen under subject 11's barcode (18) lies within 0.05 m of subject 17's listed position and
    the one seen under subject 17's barcode (61) within 0.08 m of subject 11's; each is ~6 m from
    its own listed truth. The files cannot tell whether ``Barcodes.dat`` or
    ``Landmark_Groundtruth.dat`` is wrong, so the readers leave the data as published (swap
    **off** by default) and this helper swaps the ground truth (positions and std) for scoring.
    Applying it twice restores the original; ``landmarks_swapped`` toggles.
    """
    subj = data.landmark_subject
    ia, ib = np.flatnonzero(subj == a), np.flatnonzero(subj == b)
    if ia.size != 1 or ib.size != 1:
        raise ValueError(f"subjects {a} and {b} must each appear once in data.landmark_subject")
    perm = np.arange(subj.size)
    perm[ia[0]], perm[ib[0]] = ib[0], ia[0]
    return dataclasses.replace(
        data,
        landmark=data.landmark[perm].copy(),
        landmark_std=data.landmark_std[perm].copy(),
        landmarks_swapped=not data.landmarks_swapped,
    )


def read_mrclam(
    directory: str | os.PathLike[str], robot: int = 1, *, swap_11_17: bool = False
) -> MrclamData:
    """Read an MRCLAM dataset directory for robot ``N``.

    Files (``#`` header lines and trailing spaces allowed, whitespace separated):

    - ``Barcodes.dat``: ``subject barcode`` (subjects 1-5 robots, 6-20 landmarks; both unique).
    - ``Landmark_Groundtruth.dat``: ``subject x y sx sy`` (subjects 6-20, each once).
    - ``RobotN_Odometry.dat``: ``time v omega``.
    - ``RobotN_Measurement.dat``: ``time barcode range bearing`` (the header calls the column
      "Subject #" but it holds barcodes). Barcodes are mapped to subjects; rows of subjects 6-20
      become ``measurement`` (``[range, bearing]`` order), rows of subjects 1-5 ``robot_sighting``;
      rows with a barcode missing from ``Barcodes.dat`` are dropped, listed in
      ``unknown_barcodes`` and reported with a :class:`UserWarning`.
    - ``RobotN_Groundtruth.dat`` (optional, loaded when present): ``time x y theta``.

    Times must be non-decreasing in each file (equal stamps are allowed: several sightings share
    one). Ranges must be non-negative. Every problem is a :class:`DataFormatError`
    (``FILE:LINE: ...``; a missing required file names that file); no partial result.

    Args:
        directory: the dataset directory, e.g. ``.../MRCLAM_Dataset1``.
        robot: robot number 1-5 (default 1).
        swap_11_17: when True apply :func:`swap_mrclam_landmarks` (Dataset 1's known 11↔17
            ground-truth label swap). Default False: the data as published.
    """
    is_int = isinstance(robot, int | np.integer) and not isinstance(robot, bool)
    if not is_int or robot not in ROBOT_SUBJECTS:
        raise ValueError(f"robot must be an integer 1-5, got {robot!r}")
    robot = int(robot)
    d = os.fspath(directory)
    if not os.path.isdir(d):
        raise DataFormatError(d, None, "not a directory (expected an MRCLAM dataset directory)")

    def need(name: str) -> str:
        f = os.path.join(d, name)
        if not os.path.isfile(f):
            raise DataFormatError(f, None, f"missing required MRCLAM file {name} in {d}")
        return f

    files = {
        "bar": need("Barcodes.dat"),
        "lm": need("Landmark_Groundtruth.dat"),
        "odo": need(f"Robot{robot}_Odometry.dat"),
        "meas": need(f"Robot{robot}_Measurement.dat"),
    }

    # Barcodes
    p, rows, ln = _read_table(
        files["bar"], 2, "MRCLAM barcodes", "subject barcode", int_cols=(0, 1)
    )
    bsub = rows[:, 0].astype(np.int64)
    bcode = rows[:, 1].astype(np.int64)
    for k in range(bsub.size):
        if not 1 <= bsub[k] <= 20:
            raise DataFormatError(p, int(ln[k]), f"subject {bsub[k]} is outside 1-20")
        if bsub[k] in bsub[:k]:
            raise DataFormatError(p, int(ln[k]), f"subject {bsub[k]} listed twice")
        if bcode[k] in bcode[:k]:
            raise DataFormatError(p, int(ln[k]), f"barcode {bcode[k]} listed twice")
    code_to_subject = dict(zip(bcode.tolist(), bsub.tolist()))

    # Landmark ground truth
    p, rows, ln = _read_table(
        files["lm"], 5, "MRCLAM landmark ground truth", "subject x y sx sy", int_cols=(0,)
    )
    lsub = rows[:, 0].astype(np.int64)
    for k in range(lsub.size):
        if lsub[k] not in LANDMARK_SUBJECTS:
            raise DataFormatError(p, int(ln[k]), f"landmark subject {lsub[k]} is outside 6-20")
        if lsub[k] in lsub[:k]:
            raise DataFormatError(p, int(ln[k]), f"landmark subject {lsub[k]} listed twice")
    if np.any(rows[:, 3:5] < 0):
        raise DataFormatError(
            p, int(ln[np.argmax(np.any(rows[:, 3:5] < 0, axis=1))]), "negative standard deviation"
        )
    landmark = rows[:, 1:3].copy()
    landmark_std = rows[:, 3:5].copy()

    # Odometry
    p, rows, ln = _read_table(files["odo"], 3, "MRCLAM odometry", "time v omega")
    _check_nondecreasing(rows[:, 0], p, ln, "time")
    odometry_time, odometry = rows[:, 0].copy(), rows[:, 1:3].copy()

    # Measurements
    p, rows, ln = _read_table(
        files["meas"], 4, "MRCLAM measurements", "time barcode range bearing", int_cols=(1,)
    )
    _check_nondecreasing(rows[:, 0], p, ln, "time")
    if np.any(rows[:, 2] < 0):
        raise DataFormatError(p, int(ln[np.argmax(rows[:, 2] < 0)]), "negative range")
    codes = rows[:, 1].astype(np.int64)
    subj = np.array([code_to_subject.get(c, 0) for c in codes.tolist()], dtype=np.int64)
    is_lm = (subj >= 6) & (subj <= 20)
    is_robot = (subj >= 1) & (subj <= 5)
    unknown = codes[subj == 0]
    if unknown.size:
        warnings.warn(
            f"{p}: {unknown.size} measurement rows with barcodes not in Barcodes.dat were dropped "
            f"(barcodes {sorted(set(unknown.tolist()))})",
            stacklevel=2,
        )
    gt_time = gt = None
    gpath = os.path.join(d, f"Robot{robot}_Groundtruth.dat")
    if os.path.exists(gpath):
        gp, grows, gln = _read_table(gpath, 4, "MRCLAM robot ground truth", "time x y theta")
        _check_nondecreasing(grows[:, 0], gp, gln, "time")
        gt_time, gt = grows[:, 0].copy(), grows[:, 1:4].copy()

    data = MrclamData(
        robot=robot,
        odometry_time=odometry_time,
        odometry=odometry,
        measurement_time=rows[is_lm, 0].copy(),
        measurement=rows[is_lm][:, 2:4].copy(),
        measurement_subject=subj[is_lm],
        robot_sighting_time=rows[is_robot, 0].copy(),
        robot_sighting=rows[is_robot][:, 2:4].copy(),
        robot_sighting_subject=subj[is_robot],
        unknown_barcodes=unknown,
        landmark_subject=lsub,
        landmark=landmark,
        landmark_std=landmark_std,
        barcode_subject=bsub,
        barcode=bcode,
        groundtruth_time=gt_time,
        groundtruth=gt,
    )
    return swap_mrclam_landmarks(data) if swap_11_17 else data
