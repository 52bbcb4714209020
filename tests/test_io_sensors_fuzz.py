"""Fuzz the sensor readers: mutated real (or generated) input either parses to a valid result or
raises DataFormatError; never another exception, never a hang."""

import functools
import gzip
import os
import pathlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from jaxslam import io

# JAXSLAM_FUZZ_EXAMPLES=N runs N random (not derandomized) examples per reader for a longer hunt.
_N = int(os.environ.get("JAXSLAM_FUZZ_EXAMPLES", "0"))
SETTINGS = settings(
    max_examples=_N or 60,
    deadline=None,
    derandomize=not _N,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

GARBAGE = [
    b"nan",
    b"inf",
    b"-inf",
    b"1e999",
    b"-1",
    b"0",
    b"x",
    b"#",
    b"\xff",
    b"\xc3\x28",
    b"\x00",
    b"1_0",
    b"\xd9\xa1",
    b"FLASER",
    b"ODOM",
    b"lm",
    b"wp",
    b"  ",
    b"\t",
    b"\r",
    b"\n",
]


def _data_root() -> pathlib.Path:
    d = os.environ.get("JAXSLAM_DATA")
    if not d:
        pytest.skip("JAXSLAM_DATA is not set (point it at shared/datasets)")
    return pathlib.Path(d)


@st.composite
def mutated(draw, lines: tuple[bytes, ...]):
    """Apply 1-4 random mutations to a list of byte lines and return the joined bytes."""
    lines = list(lines)
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        toks = lines[i].split()
        op = draw(
            st.sampled_from(
                [
                    "truncate",
                    "del_tok",
                    "dup_tok",
                    "swap_tok",
                    "garbage",
                    "replace_tok",
                    "del_line",
                    "dup_line",
                    "swap_lines",
                ]
            )
        )
        if op == "truncate":
            lines[i] = lines[i][: draw(st.integers(0, max(len(lines[i]) - 1, 0)))]
        elif op == "del_tok" and toks:
            del toks[draw(st.integers(0, len(toks) - 1))]
            lines[i] = b" ".join(toks)
        elif op == "dup_tok" and toks:
            k = draw(st.integers(0, len(toks) - 1))
            toks.insert(k, toks[k])
            lines[i] = b" ".join(toks)
        elif op == "swap_tok" and len(toks) > 1:
            a, b = draw(st.integers(0, len(toks) - 1)), draw(st.integers(0, len(toks) - 1))
            toks[a], toks[b] = toks[b], toks[a]
            lines[i] = b" ".join(toks)
        elif op == "garbage":
            g = draw(st.one_of(st.sampled_from(GARBAGE), st.binary(min_size=1, max_size=4)))
            k = draw(st.integers(0, len(lines[i])))
            lines[i] = lines[i][:k] + g + lines[i][k:]
        elif op == "replace_tok" and toks:
            toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(GARBAGE))
            lines[i] = b" ".join(toks)
        elif op == "del_line":
            del lines[i]
        elif op == "dup_line":
            lines.insert(i, lines[i])
        elif op == "swap_lines":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines) + b"\n"


def _finite(*arrays):
    for a in arrays:
        assert np.all(np.isfinite(a))


def _head(path: pathlib.Path, n: int = 40) -> tuple[bytes, ...]:
    data = path.read_bytes()
    if data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return tuple(data.split(b"\n")[:n])


# --- MRCLAM -------------------------------------------------------------------------------------


@functools.cache
def _mrclam_files():
    d = _data_root() / "landmark" / "MRCLAM_Dataset1"
    return {
        name: _head(d / name)
        for name in (
            "Barcodes.dat",
            "Landmark_Groundtruth.dat",
            "Robot1_Odometry.dat",
            "Robot1_Measurement.dat",
        )
    }


@pytest.mark.filterwarnings("ignore:.*barcodes not in Barcodes.dat:UserWarning")
@SETTINGS
@given(data=st.data())
def test_fuzz_mrclam(tmp_path_factory, data):
    files = _mrclam_files()
    target = data.draw(st.sampled_from(sorted(files)))
    d = tmp_path_factory.mktemp("mrclam")
    for name, lines in files.items():
        content = data.draw(mutated(lines)) if name == target else b"\n".join(lines)
        (d / name).write_bytes(content)
    try:
        m = io.read_mrclam(d)
    except io.DataFormatError as e:
        assert str(e).startswith(str(d))
        return
    M = m.measurement.shape[0]
    assert m.measurement.shape == (M, 2)
    assert m.measurement_time.shape == m.measurement_subject.shape == (M,)
    assert m.odometry.shape == (m.odometry_time.shape[0], 2) and m.odometry.shape[0] > 0
    assert m.landmark.shape == m.landmark_std.shape == (m.landmark_subject.shape[0], 2)
    assert np.all((m.measurement_subject >= 6) & (m.measurement_subject <= 20))
    assert np.all((m.robot_sighting_subject >= 1) & (m.robot_sighting_subject <= 5))
    assert np.all(m.measurement[:, 0] >= 0) and np.all(np.diff(m.odometry_time) >= 0)
    _finite(
        m.measurement, m.measurement_time, m.odometry, m.odometry_time, m.landmark, m.robot_sighting
    )


# --- CARMEN -------------------------------------------------------------------------------------


@functools.cache
def _carmen_lines():
    """A few lines of several logs: header/PARAM lines, ODOM and FLASER of three real gz logs, plus
    one generated ROBOTLASER1 and one RLASER line (no real log has them)."""
    out = []
    # FLASER lines only from the two 180-beam logs (mixed beam counts are an error by design)
    for name, n_flaser in (
        ("csail-corrected.log.gz", 0),
        ("intel-corrected.log.gz", 2),
        ("intel-mrpt-raw.log.gz", 2),
    ):
        lines = gzip.decompress((_data_root() / "laser" / name).read_bytes()).split(b"\n")
        out += [ln for ln in lines[:400] if ln.startswith((b"#", b"PARAM"))][:5]
        out += [ln for ln in lines if ln.startswith(b"ODOM")][:2]
        out += [ln for ln in lines if ln.startswith(b"FLASER")][:n_flaser]
        out += [ln for ln in lines if ln.startswith(b"NEFF")][:1]
    out.append(
        b"ROBOTLASER1 0 -1.5708 3.1416 0.7854 8.0 0.01 0 5 1 2 8 3 4 2 0.5 0.25 "
        b"0.3 0.4 0.1 0.2 0.3 0.05 0.5 0.1 0.2 0.3 0.4 33.25 host 33.3"
    )
    out.append(b"RLASER 3 4 5 6 0 0 -3.5 0 0 0 13.0 myhost 13.0")
    return tuple(out)


def _check_scans(s):
    S, n = s.ranges.shape
    assert s.angles.shape == (S, n)
    assert s.pose.shape == s.odom_pose.shape == (S, 3)
    assert s.timestamp.shape == s.max_range.shape == s.line.shape == (S,)
    assert np.all(s.ranges >= 0) and np.all(np.abs(s.pose[:, 2]) <= np.pi)
    assert io.no_return_mask(s).shape == (S, n)
    _finite(s.ranges, s.angles, s.pose, s.odom_pose, s.timestamp, s.max_range)


@SETTINGS
@given(data=st.data(), compress=st.booleans(), corrupt_gz=st.integers(-1, 200))
def test_fuzz_carmen(tmp_path_factory, data, compress, corrupt_gz):
    content = data.draw(mutated(_carmen_lines()))
    path = tmp_path_factory.mktemp("carmen") / "x.log.gz"
    if compress:
        content = gzip.compress(content)
        if corrupt_gz >= 0:  # flip a byte of the compressed stream (or cut it there)
            k = corrupt_gz % len(content)
            if k % 2:
                content = content[:k] + bytes([content[k] ^ 0x5A]) + content[k + 1 :]
            else:
                content = content[:k]
    path.write_bytes(content)
    try:
        log = io.read_carmen(path)
    except io.DataFormatError as e:
        assert str(e).startswith(str(path))
        return
    for s in (log.front, log.rear, log.robot_laser):
        _check_scans(s)
    o = log.odometry
    K = o.pose.shape[0]
    assert o.pose.shape == (K, 3)
    assert o.tv.shape == o.rv.shape == o.accel.shape == o.timestamp.shape == (K,)
    _finite(o.pose, o.tv, o.rv, o.accel, o.timestamp)


@SETTINGS
@given(data=st.data())
def test_fuzz_gfs_matches(tmp_path_factory, data):
    lines = _head(_data_root() / "laser" / "intel-mrpt-raw_gfs_matches.txt")
    path = tmp_path_factory.mktemp("gfs") / "m.txt"
    path.write_bytes(data.draw(mutated(lines)))
    try:
        g = io.read_gfs_matches(path)
    except io.DataFormatError:
        return
    K = g.raw_index.shape[0]
    assert g.corrected_index.shape == (K,) and g.pose.shape == (K, 3) and K > 0
    assert np.all(np.diff(g.raw_index) > 0) and np.all(g.corrected_index >= 0)
    _finite(g.pose)


# --- relations and TUM (no real file exists here: generated, then mutated) ---------------------


def _generated_relations() -> tuple[bytes, ...]:
    rng = np.random.default_rng(3)
    t = 1075818478.0 + np.cumsum(rng.uniform(0.1, 1.0, 40))
    rows = [
        f"{t[i]:.6f} {t[i] + 0.7:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {a:.6f}"
        for i, (x, y, a) in enumerate(rng.normal(0, 1, (40, 3)))
    ]
    return tuple(r.encode() for r in rows)


@SETTINGS
@given(data=st.data())
def test_fuzz_relations(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("rel") / "x.relations"
    path.write_bytes(data.draw(mutated(_generated_relations())))
    try:
        r = io.read_relations(path)
    except io.DataFormatError:
        return
    R = r.t1.shape[0]
    assert R > 0 and r.t2.shape == (R,) and r.pose.shape == (R, 3)
    assert np.all(np.abs(r.pose[:, 2]) <= np.pi)
    _finite(r.t1, r.t2, r.pose)


@functools.cache
def _generated_tum(tmpdir: str) -> tuple[bytes, ...]:
    rng = np.random.default_rng(4)
    path = pathlib.Path(tmpdir) / "g.tum"
    io.write_tum(path, rng.normal(0, 3, (39, 3)), 1248272272.841 + np.arange(39) * 0.015)
    return tuple(path.read_bytes().split(b"\n")[:40])


@SETTINGS
@given(data=st.data())
def test_fuzz_tum(tmp_path_factory, data):
    lines = _generated_tum(str(tmp_path_factory.getbasetemp()))
    path = tmp_path_factory.mktemp("tum") / "t.tum"
    path.write_bytes(data.draw(mutated(lines)))
    try:
        tr = io.read_tum(path)
    except io.DataFormatError:
        return
    N = tr.timestamp.shape[0]
    assert N > 0 and tr.pose.shape == (N, 3)
    assert np.all(np.diff(tr.timestamp) >= 0) and np.all(np.abs(tr.pose[:, 2]) <= np.pi)
    _finite(tr.timestamp, tr.pose)


# --- Bailey maps ------------------------------------------------------------------------------


@SETTINGS
@given(data=st.data())
def test_fuzz_bailey(tmp_path_factory, data):
    lines = _head(_data_root() / "landmark" / "bailey_sim_maps" / "example_webmap.mat", 60)
    path = tmp_path_factory.mktemp("bailey") / "m.mat"
    path.write_bytes(data.draw(mutated(lines)))
    try:
        m = io.read_bailey_map(path)
    except io.DataFormatError:
        return
    assert m.landmarks.ndim == 2 and m.landmarks.shape[1] == 2
    assert m.waypoints.ndim == 2 and m.waypoints.shape[1] == 2
    _finite(m.landmarks, m.waypoints)
