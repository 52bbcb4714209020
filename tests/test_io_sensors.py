"""Sensor-log, trajectory and small-map readers of jaxslam.io (MRCLAM, CARMEN, relations, TUM,
Bailey).

Expected counts come from datasets/SOURCES.md; expected values from the raw text (split in the test)
or from closed forms / scipy, never from the reader under test.
"""

import gzip
import os
import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxslam import io

# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def _raw_lines(path):
    """Independent oracle: the file's data lines split on whitespace (gzip aware)."""
    data = pathlib.Path(path).read_bytes()
    if path.name.endswith(".gz"):
        data = gzip.decompress(data)
    return [ln.split() for ln in data.decode().splitlines()]


def _expect_error(fn, path, line, match=None):
    with pytest.raises(io.DataFormatError) as ei:
        fn()
    e = ei.value
    assert e.path == os.fspath(path)
    assert e.line == line, str(e)
    prefix = f"{path}:{line}:" if line is not None else f"{path}:"
    assert str(e).startswith(prefix), str(e)
    if match is not None:
        assert match in str(e), str(e)
    return e


# ------------------------------------------------------------------------------------------------
# MRCLAM
# ------------------------------------------------------------------------------------------------

MRCLAM = "landmark/MRCLAM_Dataset1"


@pytest.fixture(scope="module")
def mrclam():
    d = os.environ.get("JAXSLAM_DATA")
    if not d:
        pytest.skip("JAXSLAM_DATA is not set (point it at shared/datasets)")
    return io.read_mrclam(pathlib.Path(d) / MRCLAM)


def test_mrclam_counts(mrclam, datasets):
    m = mrclam
    assert m.robot == 1
    assert m.odometry.shape == (97890, 2) and m.odometry_time.shape == (97890,)
    assert m.measurement.shape == (4771, 2) and m.measurement_subject.shape == (4771,)
    assert m.robot_sighting.shape[0] == 5723 - 4771
    assert m.landmark.shape == (15, 2) and m.landmark_std.shape == (15, 2)
    assert m.barcode.shape == (20,)
    assert m.unknown_barcodes.size == 0
    assert set(m.measurement_subject.tolist()) <= set(range(6, 21))
    assert set(m.robot_sighting_subject.tolist()) <= set(range(1, 6))
    assert m.groundtruth is None and m.groundtruth_time is None  # absent in the shared copy
    assert not m.landmarks_swapped
    for a in (m.odometry, m.measurement, m.landmark, m.odometry_time, m.measurement_time):
        assert np.all(np.isfinite(a))


def test_mrclam_values_against_text(mrclam, datasets):
    d = datasets / MRCLAM
    bars = {int(t[1]): int(t[0]) for t in _raw_lines(d / "Barcodes.dat") if t and t[0] != "#"}
    assert bars[5] == 1 and bars[90] == 16  # SOURCES.md: robots have barcodes 5, 14, 41, 32, 23
    assert {bars[b] for b in (5, 14, 41, 32, 23)} == {1, 2, 3, 4, 5}
    rows = [t for t in _raw_lines(d / "Robot1_Measurement.dat") if t and t[0] != "#"]
    lm_rows = [t for t in rows if bars[int(t[1])] >= 6]
    assert len(rows) == 5723 and len(lm_rows) == 4771
    for k in (0, 1, 2000, len(lm_rows) - 1):
        t = lm_rows[k]
        assert mrclam.measurement_time[k] == float(t[0])
        assert mrclam.measurement_subject[k] == bars[int(t[1])]
        # [range, bearing] order
        np.testing.assert_array_equal(mrclam.measurement[k], [float(t[2]), float(t[3])])
    # the very first file row is barcode 90 -> subject 16, range 2.148, bearing 0.025
    assert mrclam.measurement_subject[0] == 16
    np.testing.assert_array_equal(mrclam.measurement[0], [2.148, 0.025])
    odo = [t for t in _raw_lines(d / "Robot1_Odometry.dat") if t and t[0] != "#"]
    np.testing.assert_array_equal(mrclam.odometry[-1], [float(odo[-1][1]), float(odo[-1][2])])
    assert mrclam.odometry_time[-1] == float(odo[-1][0])
    lm_lines = _raw_lines(d / "Landmark_Groundtruth.dat")
    gt = {int(t[0]): (float(t[1]), float(t[2])) for t in lm_lines if t and t[0] != "#"}
    for s, xy in zip(mrclam.landmark_subject.tolist(), mrclam.landmark):
        assert tuple(xy) == gt[s]


def test_mrclam_swap_11_17(mrclam, datasets):
    m = mrclam
    i11 = int(np.flatnonzero(m.landmark_subject == 11)[0])
    i17 = int(np.flatnonzero(m.landmark_subject == 17)[0])
    np.testing.assert_array_equal(m.landmark[i11], [3.15071999, 2.38294871])  # as published
    s = io.swap_mrclam_landmarks(m)
    assert s.landmarks_swapped
    np.testing.assert_array_equal(s.landmark[i11], m.landmark[i17])
    np.testing.assert_array_equal(s.landmark[i17], m.landmark[i11])
    np.testing.assert_array_equal(s.landmark_std[i11], m.landmark_std[i17])
    others = np.ones(15, bool)
    others[[i11, i17]] = False
    np.testing.assert_array_equal(s.landmark[others], m.landmark[others])
    back = io.swap_mrclam_landmarks(s)
    np.testing.assert_array_equal(back.landmark, m.landmark)
    assert not back.landmarks_swapped
    f = io.read_mrclam(datasets / MRCLAM, swap_11_17=True)
    np.testing.assert_array_equal(f.landmark, s.landmark)
    assert f.landmarks_swapped
    with pytest.raises(ValueError, match="subjects 11 and 99"):
        io.swap_mrclam_landmarks(m, 11, 99)


def _write_mrclam(d, *, bar=None, lm=None, odo=None, meas=None, gt=None, robot=1):
    d.mkdir(parents=True, exist_ok=True)
    hdr = "# UTIAS header\n# format line \n"
    pairs = [(1, 5), (2, 14), (6, 72), (7, 27)]
    bar = bar if bar is not None else hdr + "".join(f"  {s} \t  {b} \n" for s, b in pairs)
    lm = (
        lm
        if lm is not None
        else hdr + ("  6 \t 1.5 \t 2.5 \t 0.001 \t 0.002 \n  7 \t -1.0 \t 0.5 \t 0.001 \t 0.001 \n")
    )
    odo = (
        odo
        if odo is not None
        else hdr + ("10.000 \t 0.1 \t 0.2 \n10.015 \t 0.1 \t -0.2 \n10.030 \t 0.0 \t 0.0 \n")
    )
    meas = (
        meas
        if meas is not None
        else hdr
        + (
            "10.010 \t 72 \t 2.0 \t 0.1 \n10.010 \t 14 \t 1.0 \t -0.3 \n"
            "10.020 \t 27 \t 3.5 \t -1.2 \n"
        )
    )
    files = [
        ("Barcodes.dat", bar),
        ("Landmark_Groundtruth.dat", lm),
        (f"Robot{robot}_Odometry.dat", odo),
        (f"Robot{robot}_Measurement.dat", meas),
    ]
    for name, text in files:
        if text is not False:
            (d / name).write_text(text) if isinstance(text, str) else (d / name).write_bytes(text)
    if gt is not None:
        (d / f"Robot{robot}_Groundtruth.dat").write_text(gt)
    return d


def test_mrclam_synthetic_with_groundtruth(tmp_path):
    d = _write_mrclam(
        tmp_path / "ds", robot=3, gt="# t x y th\n10.0 0.0 0.0 0.0 \n10.5 1.0 0.5 3.0 \n"
    )
    m = io.read_mrclam(d, robot=3)
    assert m.robot == 3
    np.testing.assert_array_equal(m.measurement, [[2.0, 0.1], [3.5, -1.2]])
    np.testing.assert_array_equal(m.measurement_subject, [6, 7])
    np.testing.assert_array_equal(m.measurement_time, [10.01, 10.02])
    np.testing.assert_array_equal(m.robot_sighting, [[1.0, -0.3]])
    np.testing.assert_array_equal(m.robot_sighting_subject, [2])
    np.testing.assert_array_equal(m.odometry, [[0.1, 0.2], [0.1, -0.2], [0.0, 0.0]])
    np.testing.assert_array_equal(m.groundtruth, [[0.0, 0.0, 0.0], [1.0, 0.5, 3.0]])
    np.testing.assert_array_equal(m.groundtruth_time, [10.0, 10.5])
    np.testing.assert_array_equal(m.landmark, [[1.5, 2.5], [-1.0, 0.5]])


def test_mrclam_unknown_barcode_is_reported(tmp_path):
    meas = "10.0 72 2.0 0.1\n10.1 99 1.0 0.0\n10.2 99 1.5 0.2\n10.3 27 1.0 0.0\n"
    d = _write_mrclam(tmp_path / "ds", meas=meas)
    with pytest.warns(UserWarning, match=r"2 measurement rows .*\[99\]"):
        m = io.read_mrclam(d)
    np.testing.assert_array_equal(m.unknown_barcodes, [99, 99])
    np.testing.assert_array_equal(m.measurement_subject, [6, 7])
    assert m.robot_sighting.shape == (0, 2)


@pytest.mark.parametrize(
    "missing",
    ["Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Odometry.dat", "Robot1_Measurement.dat"],
)
def test_mrclam_missing_file_is_named(tmp_path, missing):
    d = _write_mrclam(tmp_path / "ds")
    (d / missing).unlink()
    e = _expect_error(lambda: io.read_mrclam(d), d / missing, None, match=missing)
    assert "missing" in str(e)


def test_mrclam_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="robot"):
        io.read_mrclam(tmp_path, robot=6)
    with pytest.raises(ValueError, match="robot"):
        io.read_mrclam(tmp_path, robot=True)
    nope = tmp_path / "nope"
    _expect_error(lambda: io.read_mrclam(nope), nope, None, match="not a directory")


MRCLAM_BAD = [
    # (file key, content, line, message fragment)
    ("odo", "# h\n10.0 0.1 0.2\n10.1 0.1\n", 3, "expected 3 fields"),  # truncated line
    ("odo", "# h\n10.0 0.1 0.2\n10.1 abc 0.2\n", 3, "'abc'"),  # non-numeric
    ("odo", "10.0 0.1 0.2\n10.1 nan 0.2\n", 2, "'nan'"),
    ("odo", "10.0 0.1 0.2\n10.1 0.1 inf\n", 2, "'inf'"),
    ("odo", "10.0 0.1 0.2\n10.1 0.1 1e999\n", 2, "overflows"),
    ("odo", "10.0 0.1 0.2\n9.9 0.1 0.2\n", 2, "earlier than"),  # non-monotonic time
    ("odo", "", None, "empty file"),
    ("odo", "# only a header\n\n", None, "no data rows"),
    ("odo", b"10.0 0.1 0.2\n10.1 \xff\xfe 0.2\n", 2, "undecodable"),
    ("meas", "10.0 72 2.0 0.1\n10.1 72.5 1.0 0.0\n", 2, "integer"),
    ("meas", "10.0 72 -2.0 0.1\n", 1, "negative range"),
    ("meas", "10.0 72 2.0 0.1\n9.0 72 1.0 0.0\n", 2, "earlier than"),
    ("meas", "10.0 72 2.0 0.1 7\n", 1, "expected 4 fields"),
    ("bar", "1 5\n2 5\n", 2, "barcode 5 listed twice"),
    ("bar", "1 5\n21 7\n", 2, "outside 1-20"),
    ("lm", "6 1.0 2.0 0.1 0.1\n3 1.0 2.0 0.1 0.1\n", 2, "outside 6-20"),
    ("lm", "6 1.0 2.0 0.1 0.1\n6 1.0 2.0 0.1 0.1\n", 2, "listed twice"),
]


@pytest.mark.parametrize("key,content,line,frag", MRCLAM_BAD)
def test_mrclam_bad_input(tmp_path, key, content, line, frag):
    d = _write_mrclam(tmp_path / "ds", **{key: content})
    name = {
        "odo": "Robot1_Odometry.dat",
        "meas": "Robot1_Measurement.dat",
        "bar": "Barcodes.dat",
        "lm": "Landmark_Groundtruth.dat",
    }[key]
    _expect_error(lambda: io.read_mrclam(d), d / name, line, match=frag)


def test_mrclam_bad_groundtruth(tmp_path):
    d = _write_mrclam(tmp_path / "ds", gt="10.0 0 0 0\n9.0 0 0 0\n")
    _expect_error(lambda: io.read_mrclam(d), d / "Robot1_Groundtruth.dat", 2, match="earlier")


# ------------------------------------------------------------------------------------------------
# CARMEN
# ------------------------------------------------------------------------------------------------

# SOURCES.md table: file -> (FLASER scans, beams, ODOM lines)
CARMEN_TABLE = {
    "intel-corrected.log.gz": (910, 180, 14541),
    "aces-corrected.log.gz": (440, 180, 7814),
    "csail-corrected.log.gz": (406, 361, 2394),
    "freiburg-079-corrected.log.gz": (4791, 360, 9725),
    "freiburg-campus-corrected.log.gz": (2008, 360, 17691),
    "infinite-corridor-corrected.log.gz": (1941, 180, 18191),
    "seattle-corrected.log.gz": (241, 361, 19311),
    "orebro-corrected.log.gz": (237, 181, 255),
    "belgioioso-corrected.log.gz": (395, 361, 4442),
    "fhw-corrected.log.gz": (488, 180, 13935),
    "freiburg-101-corrected.log.gz": (292, 360, 4569),
    "acapulco-corrected.log.gz": (861, 181, 12142),
    "intel-mrpt-raw.log.gz": (2726, 180, 2726),
}

_LOG_CACHE = {}


def _carmen(datasets, name):
    if name not in _LOG_CACHE:
        _LOG_CACHE[name] = io.read_carmen(datasets / "laser" / name)
    return _LOG_CACHE[name]


def test_every_log_in_the_table(datasets):
    found = {p.name for p in (datasets / "laser").glob("*.log.gz")}
    assert found == set(CARMEN_TABLE)


@pytest.mark.parametrize("name", sorted(CARMEN_TABLE))
def test_carmen_counts(datasets, name):
    scans, beams, odom = CARMEN_TABLE[name]
    log = _carmen(datasets, name)
    f = log.front
    assert f.ranges.shape == (scans, beams)
    assert f.angles.shape == (scans, beams)
    assert f.pose.shape == f.odom_pose.shape == (scans, 3)
    assert f.timestamp.shape == f.max_range.shape == f.line.shape == (scans,)
    assert log.odometry.pose.shape == (odom, 3) and log.odometry.timestamp.shape == (odom,)
    assert log.rear.num_scans == 0 and log.robot_laser.num_scans == 0
    o = log.odometry
    for a in (f.ranges, f.angles, f.pose, f.odom_pose, f.timestamp, o.pose, o.tv):
        assert np.all(np.isfinite(a))
    assert np.all(f.ranges >= 0)
    assert np.all(np.abs(f.pose[:, 2]) <= np.pi) and np.all(np.diff(f.line) > 0)
    # the SOURCES.md "max range" value is the no-return code: it is flagged by the default mask
    assert np.any(io.no_return_mask(f))
    assert not np.all(io.no_return_mask(f))


def test_intel_raw_beams_span_minus_90_to_90(datasets):
    f = _carmen(datasets, "intel-mrpt-raw.log.gz").front
    assert f.ranges.shape == (2726, 180)
    expected = np.linspace(-np.pi / 2, np.pi / 2, 180)
    np.testing.assert_allclose(f.angles[0], expected, rtol=0, atol=1e-15)
    assert f.angles[0, 0] == -np.pi / 2 and f.angles[0, -1] == pytest.approx(np.pi / 2, abs=1e-15)
    np.testing.assert_array_equal(f.angles[-1], f.angles[0])
    # values against the raw text, split independently
    raw = _raw_lines(datasets / "laser" / "intel-mrpt-raw.log.gz")
    rows = [t for t in raw if t and t[0] == "FLASER"]
    for k in (0, 1000, 2725):
        t = rows[k]
        np.testing.assert_array_equal(f.ranges[k], np.array(t[2:182], dtype=float))
        np.testing.assert_array_equal(f.pose[k, :2], np.array(t[182:184], dtype=float))
        assert f.timestamp[k] == float(t[188])
    # no PARAM: the largest reading, the "invalid" code of SOURCES.md
    assert f.max_range[0] == 81.83


def test_carmen_param_fov_and_resolution(datasets):
    # csail: PARAM laser_front_laser_fov 3.14159 (radians) with 361 beams
    c = _carmen(datasets, "csail-corrected.log.gz").front
    edges = [-3.14159 / 2, 3.14159 / 2]
    np.testing.assert_allclose(c.angles[0, [0, -1]], edges, rtol=0, atol=1e-15)
    assert c.max_range[0] == 50.0  # PARAM robot_front_laser_max 50
    # freiburg-079: PARAM laser_front_laser_resolution 0.5 (degrees) with 360 beams -> 179.5 deg
    fr = _carmen(datasets, "freiburg-079-corrected.log.gz").front
    np.testing.assert_allclose(np.diff(fr.angles[0]), np.deg2rad(0.5), rtol=1e-12)
    np.testing.assert_allclose(fr.angles[0, [0, -1]], np.deg2rad([-89.75, 89.75]), rtol=1e-14)
    # an explicit fov wins over PARAM lines
    over = io.read_carmen(datasets / "laser" / "freiburg-101-corrected.log.gz", fov=np.pi)
    np.testing.assert_allclose(over.front.angles[0, [0, -1]], [-np.pi / 2, np.pi / 2], rtol=1e-15)
    # no PARAM: default pi, spacing pi/(n-1)
    a = _carmen(datasets, "acapulco-corrected.log.gz").front
    np.testing.assert_allclose(a.angles[0], np.linspace(-np.pi / 2, np.pi / 2, 181), atol=1e-15)


def test_gfs_matches(datasets):
    g = io.read_gfs_matches(datasets / "laser" / "intel-mrpt-raw_gfs_matches.txt")
    assert g.raw_index.shape == g.corrected_index.shape == (174,) and g.pose.shape == (174, 3)
    assert (g.raw_index[0], g.corrected_index[0]) == (40, 3)
    np.testing.assert_array_equal(g.pose[0], [0.679250, -0.069866, -1.926040])
    raw = _carmen(datasets, "intel-mrpt-raw.log.gz").front
    cor = _carmen(datasets, "intel-corrected.log.gz").front
    assert g.raw_index.max() < raw.num_scans and g.corrected_index.max() < cor.num_scans
    # the file's claim: matched scans have the same ranges to the cm (the reader indexes them right)
    diff = np.abs(raw.ranges[g.raw_index] - cor.ranges[g.corrected_index])
    assert diff.max() <= 0.0051
    # GMapping's pose in the match file equals the corrected log's FLASER pose
    np.testing.assert_allclose(g.pose[:, :2], cor.pose[g.corrected_index, :2], atol=1e-5)


def test_beam_angles_closed_form():
    expected = [-np.pi / 2, -np.pi / 4, 0, np.pi / 4, np.pi / 2]
    np.testing.assert_allclose(io.beam_angles(5, np.pi), expected, atol=1e-15)
    np.testing.assert_array_equal(io.beam_angles(1), [0.0])
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="num_beams"):
            io.beam_angles(bad)
    for bad in (0.0, -1.0, 7.0, float("nan"), "pi"):
        with pytest.raises(ValueError, match="fov"):
            io.beam_angles(3, bad)


def _flaser(n, ranges, pose=(1.0, 2.0, 0.5), odom=(1.1, 2.1, 0.6), ts=12.5):
    r = " ".join(f"{x:g}" for x in ranges)
    p = " ".join(str(v) for v in (*pose, *odom))
    return f"FLASER {n} {r} {p} {ts} myhost {ts + 0.001}"


def _robotlaser(ranges, start=-1.0, fov=2.0, res=0.5, mr=8.0, rem=(0.5, 0.25)):
    r = " ".join(f"{x:g}" for x in ranges)
    m = " ".join(f"{x:g}" for x in rem)
    return (
        f"ROBOTLASER1 0 {start} {fov} {res} {mr} 0.01 0 {len(ranges)} {r} {len(rem)} {m} "
        f"0.3 0.4 0.1 0.2 0.3 0.05 0.5 0.1 0.2 0.3 0.4 33.25 host 33.3"
    )


SYNTH = "\n".join(
    [
        "# CARMEN Logfile",
        "# message formats defined: PARAM SYNC ODOM FLASER RLASER TRUEPOS",
        "PARAM robot_front_laser_max 7.5 nohost 0",
        "PARAM laser_rear_laser_resolution 45 0.0 nohost 0",
        "ODOM 0.5 -0.25 3.5 0.3 -0.1 0.0 10.0 myhost 10.001",
        "NEFF 12.5",
        _flaser(3, [1.0, 7.5, 2.25]),
        "TRUEPOS 1 2 3 4 5 6 7 host 8",
        "SYNC hello",
        "RLASER 3 " + "4 5 6 " + "0 0 -3.5 0 0 0 13.0 myhost 13.0",
        "",
        _robotlaser([1.0, 2.0, 8.0, 3.0, 4.0]),
        "ODOM 0.6 -0.20 0.1 0.3 0.1 0.2 14.0 myhost 14.001",
        _flaser(3, [0.5, 0.5, 9.0], pose=(0, 0, -4.0), ts=15.0),
        "",
    ]
)


def test_carmen_synthetic_all_messages(tmp_path):
    path = tmp_path / "s.log"
    path.write_text(SYNTH)
    log = io.read_carmen(path)
    f = log.front
    np.testing.assert_array_equal(f.ranges, [[1.0, 7.5, 2.25], [0.5, 0.5, 9.0]])
    np.testing.assert_allclose(f.angles, [[-np.pi / 2, 0, np.pi / 2]] * 2, atol=1e-15)
    np.testing.assert_allclose(f.pose, [[1.0, 2.0, 0.5], [0, 0, -4.0 + 2 * np.pi]], atol=1e-15)
    np.testing.assert_allclose(f.odom_pose[0], [1.1, 2.1, 0.6])
    np.testing.assert_array_equal(f.timestamp, [12.5, 15.0])
    np.testing.assert_array_equal(f.line, [7, 14])
    np.testing.assert_array_equal(f.max_range, [7.5, 7.5])  # from PARAM robot_front_laser_max
    mask = io.no_return_mask(f)
    np.testing.assert_array_equal(mask, [[False, True, False], [False, False, True]])
    mask = io.no_return_mask(f, 2.0)
    np.testing.assert_array_equal(mask, [[False, True, True], [False, False, True]])
    # RLASER: resolution 45 deg with 3 beams -> fov 90 deg; no robot_rear_laser_max -> largest
    # reading
    r = log.rear
    np.testing.assert_array_equal(r.ranges, [[4, 5, 6]])
    np.testing.assert_allclose(r.angles[0], np.deg2rad([-45, 0, 45]), atol=1e-15)
    np.testing.assert_allclose(r.pose[0, 2], -3.5 + 2 * np.pi)
    assert r.max_range[0] == 6.0
    # ROBOTLASER1: its own start angle and resolution, its own max range, remissions skipped
    b = log.robot_laser
    np.testing.assert_array_equal(b.ranges, [[1, 2, 8, 3, 4]])
    np.testing.assert_allclose(b.angles[0], -1.0 + 0.5 * np.arange(5), atol=1e-15)
    np.testing.assert_allclose(b.pose[0], [0.3, 0.4, 0.1])
    np.testing.assert_allclose(b.odom_pose[0], [0.2, 0.3, 0.05])
    assert b.timestamp[0] == 33.25 and b.max_range[0] == 8.0
    np.testing.assert_array_equal(io.no_return_mask(b), [[False, False, True, False, False]])
    o = log.odometry
    np.testing.assert_allclose(o.pose, [[0.5, -0.25, 3.5 - 2 * np.pi], [0.6, -0.2, 0.1]])
    np.testing.assert_array_equal(o.tv, [0.3, 0.3])
    np.testing.assert_array_equal(o.rv, [-0.1, 0.1])
    np.testing.assert_array_equal(o.accel, [0.0, 0.2])
    np.testing.assert_array_equal(o.timestamp, [10.0, 14.0])
    assert dict(log.params) == {"robot_front_laser_max": "7.5", "laser_rear_laser_resolution": "45"}
    with pytest.raises(TypeError):
        log.params["x"] = "1"  # read-only
    # explicit fov arguments override; a gzip copy gives the same result
    log2 = io.read_carmen(path, fov=np.pi / 2, rear_fov=np.pi)
    np.testing.assert_allclose(log2.front.angles[0], [-np.pi / 4, 0, np.pi / 4], atol=1e-15)
    np.testing.assert_allclose(log2.rear.angles[0], [-np.pi / 2, 0, np.pi / 2], atol=1e-15)
    gz = tmp_path / "s.log.gz"
    gz.write_bytes(gzip.compress(SYNTH.encode()))
    log3 = io.read_carmen(gz)
    np.testing.assert_array_equal(log3.front.ranges, f.ranges)
    np.testing.assert_array_equal(log3.robot_laser.angles, b.angles)
    with pytest.raises(ValueError, match="fov"):
        io.read_carmen(path, fov=10.0)
    with pytest.raises(ValueError, match="max_range"):
        io.no_return_mask(f, -1.0)


def test_carmen_param_fov_degrees(tmp_path):
    path = tmp_path / "d.log"
    path.write_text("PARAM laser_front_laser_fov 90 1.0 host 1.0\n" + _flaser(3, [1, 2, 3]) + "\n")
    angles = io.read_carmen(path).front.angles[0]
    np.testing.assert_allclose(angles, np.deg2rad([-45, 0, 45]), atol=1e-15)


CARMEN_BAD = [
    # (text, line, fragment)
    # truncated line
    (_flaser(3, [1, 2, 3]) + "\n" + _flaser(3, [1, 2, 3])[:-10] + "\n", 2, "expected 14 fields"),
    (_flaser(3, [1, 2, 3]).replace(" 2 ", " x2 ", 1) + "\n", 1, "'x2'"),
    (_flaser(3, [1, 2, 3]).replace(" 2 ", " nan ", 1) + "\n", 1, "'nan'"),
    (_flaser(3, [1, 2, 3]).replace(" 2 ", " inf ", 1) + "\n", 1, "'inf'"),
    (_flaser(3, [1, 2, 3]).replace(" 2 ", " -2 ", 1) + "\n", 1, "negative range"),
    ("FLASER 3.0 1 2 3 0 0 0 0 0 0 1 h 1\n", 1, "integer"),
    ("FLASER 0 0 0 0 0 0 0 1 h 1\n", 1, "positive"),
    (_flaser(3, [1, 2, 3]) + "\n" + _flaser(4, [1, 2, 3, 4]) + "\n", 2, "different beam counts"),
    ("ODOM 0 0 0 0 0 0 1 host\n", 1, "expected 10 fields"),
    ("# ok\nODOM 0 0 0 0 0 zz 1 host 1\n", 2, "'zz'"),
    ("ODOM 0 0 0 0 0 0 1 host 1\nPARAM onlyname\n", 2, "PARAM"),
    ("ODOM 0 0 0 0 0 0 1 host 1\nflaser 3 1 2 3\n", 2, "message type"),  # garbled type: not skipped
    ("PARAM laser_front_laser_fov wide x 0\n" + _flaser(3, [1, 2, 3]) + "\n", 1, "'wide'"),
    (
        "PARAM laser_front_laser_resolution 200 x 0\n" + _flaser(3, [1, 2, 3]) + "\n",
        1,
        "resolution",
    ),
    (_robotlaser([1, 2, 3])[:-12] + "\n", 1, "ROBOTLASER1"),
    (_robotlaser([1, 2, 3], res=-0.1) + "\n", 1, "resolution"),
    (_robotlaser([1, 2, 3], mr=0.0) + "\n", 1, "max_range"),
    ("NEFF 3\n# nothing used\n", None, "no ODOM"),
    ("", None, "empty file"),
    ("   \n\n", None, "empty file"),
]


@pytest.mark.parametrize("text,line,frag", CARMEN_BAD)
def test_carmen_bad_input(tmp_path, text, line, frag):
    path = tmp_path / "bad.log"
    path.write_text(text)
    _expect_error(lambda: io.read_carmen(path), path, line, match=frag)


def test_carmen_bad_bytes(tmp_path):
    path = tmp_path / "bad.log"
    path.write_bytes(b"ODOM 0 0 0 0 0 0 1 host 1\nODOM 0 0 \xc3\x28 0 0 0 1 host 1\n")
    _expect_error(lambda: io.read_carmen(path), path, 2, match="undecodable")
    gz = tmp_path / "bad.log.gz"
    # a truncated gzip stream
    gz.write_bytes(gzip.compress(("ODOM 0 0 0 0 0 0 1 host 1\n" * 50).encode())[:-20])
    _expect_error(lambda: io.read_carmen(gz), gz, None, match="gzip")
    none = tmp_path / "none.log"
    _expect_error(lambda: io.read_carmen(none), none, None, match="cannot read")


def test_gfs_matches_bad_input(tmp_path):
    path = tmp_path / "m.txt"
    for text, line, frag in [
        ("# h\n1 2 0.1 0.2 0.3\n1 3 0.1 0.2 0.3\n", 3, "not above"),
        ("1 2 0.1 0.2 0.3\n2 -3 0.1 0.2 0.3\n", 2, "non-negative"),
        ("1.5 2 0.1 0.2 0.3\n", 1, "integer"),
        ("1 2 0.1 0.2\n", 1, "expected 5 fields"),
        ("1 2 0.1 nan 0.3\n", 1, "'nan'"),
    ]:
        path.write_text(text)
        _expect_error(lambda: io.read_gfs_matches(path), path, line, match=frag)


# ------------------------------------------------------------------------------------------------
# relations
# ------------------------------------------------------------------------------------------------


def test_relations_generated(tmp_path):
    path = tmp_path / "x.relations"
    path.write_text(
        "1075818478.395713 1075818479.094337 0.156284 -0.000806 "
        "0.000000 0.000000 0.000000 -0.011022\n"
        "\n"
        "# a comment\n"
        "1075818479.094337 1075818478.000001 -1.5 2.25 0.3 0 0 3.5\n"
    )
    r = io.read_relations(path)
    np.testing.assert_array_equal(r.t1, [1075818478.395713, 1075818479.094337])
    np.testing.assert_array_equal(r.t2, [1075818479.094337, 1075818478.000001])
    expected = [[0.156284, -0.000806, -0.011022], [-1.5, 2.25, 3.5 - 2 * np.pi]]
    np.testing.assert_allclose(r.pose, expected, rtol=0, atol=1e-15)
    assert r.pose.shape == (2, 3)


def test_readers_wrap_half_open_at_minus_pi(tmp_path):
    # An angle one ulp below -pi: ((a + pi) mod 2pi) - pi rounds it to exactly +pi, outside the
    # documented [-pi, pi). The readers must return about -pi instead (same angle on the circle).
    below = float(np.nextafter(-np.pi, -np.inf))  # -3.1415926535897936
    rel = tmp_path / "x.relations"
    rel.write_text(f"1 2 0.5 0.25 0 0 0 {below!r}\n1 2 0 0 0 0 0 3.1415926535897927\n")
    r = io.read_relations(rel)
    assert np.all(r.pose[:, 2] >= -np.pi) and np.all(r.pose[:, 2] < np.pi), r.pose[:, 2]
    assert r.pose[0, 2] == pytest.approx(-np.pi, abs=1e-15)
    assert r.pose[1, 2] == 3.1415926535897927  # already inside: returned as written
    log = tmp_path / "x.log"
    log.write_text(f"ODOM 0.5 -0.25 {below!r} 0.3 -0.1 0.0 10.0 myhost 10.001\n")
    odo = io.read_carmen(log).odometry
    assert -np.pi <= odo.pose[0, 2] < np.pi, odo.pose
    assert odo.pose[0, 2] == pytest.approx(-np.pi, abs=1e-15)


@pytest.mark.parametrize(
    "text,line,frag",
    [
        ("1 2 0.1 0.2 0 0 0 0.3\n1 2 0.1 0.2 0 0 0\n", 2, "expected 8 fields"),
        ("1 2 0.1 0.2 0 0 0 yaw\n", 1, "'yaw'"),
        ("1 2 0.1 nan 0 0 0 0.1\n", 1, "'nan'"),
        ("1 2 0.1 0.2 0 0.2 0 0.1\n", 1, "roll/pitch"),
        ("", None, "empty"),
        ("# nothing\n", None, "no data rows"),
    ],
)
def test_relations_bad_input(tmp_path, text, line, frag):
    path = tmp_path / "x.relations"
    path.write_text(text)
    _expect_error(lambda: io.read_relations(path), path, line, match=frag)


def test_relations_bad_bytes(tmp_path):
    path = tmp_path / "x.relations"
    path.write_bytes(b"1 2 0.1 0.2 0 0 0 0.3\n\x80\n")
    _expect_error(lambda: io.read_relations(path), path, 2, match="undecodable")


# ------------------------------------------------------------------------------------------------
# TUM
# ------------------------------------------------------------------------------------------------

EDGE_THETAS = [
    0.0,
    1e-9,
    -1e-9,
    np.pi / 2,
    -np.pi / 2,
    np.pi - 1e-12,
    -np.pi + 1e-12,
    np.pi,
    -np.pi,
    3 * np.pi / 4,
    7.0,
    -7.0,
    np.nextafter(np.pi, 0),
    2 * np.pi,
]


def _angdiff(a, b):
    return np.abs(np.mod(a - b + np.pi, 2 * np.pi) - np.pi)


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    th = np.concatenate([EDGE_THETAS, rng.uniform(-10, 10, 50)])
    poses = np.stack([rng.normal(0, 100, th.size), rng.normal(0, 1e-3, th.size), th], axis=1)
    ts = 1248272272.841 + np.cumsum(rng.uniform(0.001, 0.02, th.size))
    path = tmp_path / "trajectory.tum"
    io.write_tum(path, poses, ts)
    tr = io.read_tum(path)
    np.testing.assert_allclose(tr.timestamp, ts, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(tr.pose[:, :2], poses[:, :2])  # %.17g is exact
    assert np.all(_angdiff(tr.pose[:, 2], th) < 1e-14)
    assert np.all(tr.pose[:, 2] >= -np.pi) and np.all(tr.pose[:, 2] < np.pi)  # wrapped
    # +pi comes back as -pi (the wrap's convention)
    k = EDGE_THETAS.index(np.pi)
    assert tr.pose[k, 2] == -np.pi
    # text: 8 fields, z = qx = qy = 0, q = (0, 0, sin, cos) of the wrapped angle, >= 6 decimals on t
    rows = [ln.split() for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == th.size
    for t, row in zip(th, rows):
        assert len(row) == 8 and float(row[3]) == float(row[4]) == float(row[5]) == 0.0
        w = np.mod(t + np.pi, 2 * np.pi) - np.pi
        assert float(row[6]) == pytest.approx(np.sin(w / 2), abs=1e-16)
        assert float(row[7]) == pytest.approx(np.cos(w / 2), abs=1e-16)
        assert len(row[0].split(".")[1]) >= 6
    # jax arrays are accepted
    import jax.numpy as jnp

    io.write_tum(path, jnp.asarray(poses[:3]))
    tr = io.read_tum(path)
    np.testing.assert_array_equal(tr.timestamp, [0.0, 1.0, 2.0])  # 0-based index without timestamps


def test_tum_significant_digits(tmp_path):
    path = tmp_path / "t.tum"
    io.write_tum(path, np.array([[1.23456789012, -9.87654321098e-5, 0.3]]), np.array([0.123456789]))
    row = path.read_text().splitlines()[1].split()
    assert abs(float(row[1]) - 1.23456789012) < 1e-12
    assert abs(float(row[2]) + 9.87654321098e-5) < 1e-16
    assert row[0] == "0.123456789"


def test_tum_read_3d_yaw_against_scipy(tmp_path):
    rng = np.random.default_rng(1)
    q = Rotation.random(20, random_state=2).as_quat()  # scalar-last (x, y, z, w)
    q[:5] *= -1  # q and -q are the same rotation
    xyz = rng.normal(size=(20, 3))
    path = tmp_path / "3d.tum"
    body = "".join(
        f"{i * 0.1:.6f} " + " ".join(f"{v:.17g}" for v in np.concatenate([xyz[i], q[i]])) + "\n"
        for i in range(20)
    )
    path.write_text("# t x y z qx qy qz qw\n" + body)
    tr = io.read_tum(path)
    yaw = Rotation.from_quat(q).as_euler("ZYX")[:, 0]
    assert np.all(_angdiff(tr.pose[:, 2], yaw) < 1e-12)
    np.testing.assert_array_equal(tr.pose[:, :2], xyz[:, :2])


@pytest.mark.parametrize(
    "text,line,frag",
    [
        ("0 1 2 0 0 0 0 1\n1 1 2 0 0 0 0\n", 2, "expected 8 fields"),
        ("0 1 2 0 0 0 0 1\n1 1 two 0 0 0 0 1\n", 2, "'two'"),
        ("0 1 2 0 0 0 0 1\n1 1 2 0 0 0 nan 1\n", 2, "'nan'"),
        ("0 1 2 0 0 0 0 1\n1 1 2 0 0 0 0 1.1\n", 2, "quaternion norm"),
        ("1 1 2 0 0 0 0 1\n0.5 1 2 0 0 0 0 1\n", 2, "earlier than"),
        ("", None, "empty"),
    ],
)
def test_tum_bad_input(tmp_path, text, line, frag):
    path = tmp_path / "t.tum"
    path.write_text(text)
    _expect_error(lambda: io.read_tum(path), path, line, match=frag)


def test_tum_writer_rejects_bad_arguments(tmp_path):
    p = tmp_path / "t.tum"
    with pytest.raises(ValueError, match="poses"):
        io.write_tum(p, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="poses"):
        io.write_tum(p, np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="timestamps"):
        io.write_tum(p, np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="timestamps"):
        io.write_tum(p, np.zeros((2, 3)), np.array([1.0, 0.5]))
    with pytest.raises(ValueError, match="timestamps"):
        io.write_tum(p, np.zeros((2, 3)), np.array([1.0, np.inf]))


# ------------------------------------------------------------------------------------------------
# Bailey maps
# ------------------------------------------------------------------------------------------------

BAILEY = {
    "example_loop1.mat": (22, 33),
    "example_loop2.mat": (25, 30),
    "example_loop902.mat": (117, 24),
    "example_webmap.mat": (35, 17),
}


@pytest.mark.parametrize("name", sorted(BAILEY))
def test_bailey_counts_and_values(datasets, name):
    path = datasets / "landmark" / "bailey_sim_maps" / name
    m = io.read_bailey_map(path)
    n_lm, n_wp = BAILEY[name]
    assert m.landmarks.shape == (n_lm, 2) and m.waypoints.shape == (n_wp, 2)
    rows = [t for t in _raw_lines(path) if len(t) == 2]  # the data rows: lm first, then wp
    np.testing.assert_array_equal(m.landmarks, np.array(rows[:n_lm], dtype=float))
    np.testing.assert_array_equal(m.waypoints, np.array(rows[n_lm:], dtype=float))
    assert len(rows) == n_lm + n_wp


def test_bailey_webmap_values(datasets):
    m = io.read_bailey_map(datasets / "landmark" / "bailey_sim_maps" / "example_webmap.mat")
    np.testing.assert_array_equal(m.landmarks[0], [2.9922, -25.7009])
    np.testing.assert_array_equal(m.waypoints[-1], [-17.5685, -51.5576])


@pytest.mark.parametrize(
    "text,line,frag",
    [
        ("#type columns rows\nlm 2 2\n1 2\n3 4\n\nwp 2 1\n5 6\n", "ok", None),
        (
            "lm 2 3\n1 2\n3 4\n\nwp 2 1\n5 6\n",
            4,
            "declares 3 rows but has only 2",
        ),  # truncated block
        ("lm 2 1\n1 2\n3 4\nwp 2 1\n5 6\n", 3, "block header"),  # more rows than declared
        ("lm 2 1\n1\nwp 2 1\n5 6\n", 2, "expected 2 numbers"),  # truncated row
        ("lm 2 1\n1 abc\nwp 2 1\n5 6\n", 2, "'abc'"),
        ("lm 2 1\n1 inf\nwp 2 1\n5 6\n", 2, "'inf'"),
        ("lm 3 1\n1 2 3\nwp 2 1\n5 6\n", 1, "2 columns"),
        ("lm 2 x\n", 1, "integer"),
        ("lm 2 1\n1 2\nxx 2 1\n5 6\n", 3, "block header"),  # unknown block type
        ("lm 2 1\n1 2\nlm 2 1\n5 6\n", 3, "second 'lm'"),
        ("lm 2 1\n1 2\n", None, "missing the 'wp' block"),
        ("lm 2 -1\nwp 2 0\n", 1, "non-negative"),
        ("", None, "empty"),
    ],
)
def test_bailey_bad_input(tmp_path, text, line, frag):
    path = tmp_path / "m.mat"
    path.write_text(text)
    if line == "ok":
        m = io.read_bailey_map(path)
        np.testing.assert_array_equal(m.landmarks, [[1, 2], [3, 4]])
        np.testing.assert_array_equal(m.waypoints, [[5, 6]])
        return
    _expect_error(lambda: io.read_bailey_map(path), path, line, match=frag)


def test_bailey_bad_bytes(tmp_path):
    path = tmp_path / "m.mat"
    path.write_bytes(b"lm 2 1\n1 2\nwp 2 1\n5 \xff\n")
    _expect_error(lambda: io.read_bailey_map(path), path, 4, match="undecodable")
