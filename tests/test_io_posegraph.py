"""Pose-graph file formats: g2o 2D/3D, TORO, gtsam load2D readers and the g2o/load2D writers.

Oracles: SOURCES.md's count tables, gtsam 4.3's readG2o/load2D (built independently in C++),
hand-derived values for small hand-written files, and the TORO↔g2o derived file pairs.
"""

import gzip
import math
import warnings

import gtsam
import numpy as np
import pytest

from jaxslam import io
from jaxslam.io import DataFormatError

# ---------------------------------------------------------------------------------------------
# helpers


def _write(tmp_path, name, content):
    p = tmp_path / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content)
    return p


def _gtsam_between(graph):
    """(ids (E,2), z (E,3), info (E,3,3)) of gtsam's BetweenFactorPose2s, in graph order."""
    ids, z, info = [], [], []
    for k in range(graph.size()):
        f = graph.at(k)
        if isinstance(f, gtsam.BetweenFactorPose2):
            m = f.measured()
            ids.append(f.keys())
            z.append([m.x(), m.y(), m.theta()])
            info.append(f.noiseModel().information())
    return np.array(ids), np.array(z).reshape(-1, 3), np.array(info).reshape(-1, 3, 3)


def _angle_close(a, b, atol):
    return np.all(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))) <= atol)


def _info_close(a, b, rtol=1e-9):
    """Per-matrix agreement relative to each matrix's largest entry (INTEL spans 1 .. 2.7e12)."""
    scale = np.abs(b).max(axis=(-1, -2), keepdims=True)
    return np.all(np.abs(a - b) <= rtol * scale)


def _assert_same_graph(a, b, exact=True):
    names = ["pose_ids", "poses", "i", "j", "z", "info", "landmark_ids", "landmarks"]
    names += ["obs_pose", "obs_landmark", "obs_z", "obs_info", "obs_kind"]
    for name in names:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        if exact:
            assert np.array_equal(x, y), name
        else:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=name)


# ---------------------------------------------------------------------------------------------
# every real graph: counts from SOURCES.md

# file: (V, E, odo, LC)
COUNTS_2D = {
    "input_INTEL_g2o.g2o": (1228, 1483, 1227, 256),
    "input_MITb_g2o.g2o": (808, 827, 807, 20),
    "input_M3500_g2o.g2o": (3500, 5453, 3499, 1954),
    "input_M3500b_g2o.g2o": (3500, 5453, 3499, 1954),
    "CSAIL_P_toro.graph": (1045, 1172, 1044, 128),
    "FR079_P_toro.graph": (989, 1217, 988, 229),
    "FRH_P_toro.graph": (1316, 2820, 1315, 1505),
    "CSAIL_P_toro.g2o": (1045, 1172, 1044, 128),
    "FR079_P_toro.g2o": (989, 1217, 988, 229),
    "FRH_P_toro.g2o": (1316, 2820, 1315, 1505),
    "city10000.g2o": (10000, 20687, 9999, 10688),
    "intel.g2o": (1728, 2512, 1727, 785),
    "CSAIL.g2o": (0, 1172, 1044, 128),
}
COUNTS_3D = {
    "sphere2500.g2o": (2500, 4949),
    "torus3D.g2o": (5000, 9048),
    "parking-garage.g2o": (1661, 6275),
    "smallGrid3D.g2o": (125, 297),
}

_cache = {}


def _read(path):
    """Read each real file once per test session (they are re-used by several tests)."""
    key = str(path)
    if key not in _cache:
        if key.endswith(".graph"):
            _cache[key] = io.read_toro(path)
        elif "posegraph3d" in key:
            _cache[key] = io.read_g2o_3d(path)
        elif key.endswith(".txt"):
            _cache[key] = io.read_load2d(path)
        else:
            _cache[key] = io.read_g2o(path)
    return _cache[key]


@pytest.mark.parametrize("name", sorted(COUNTS_2D))
def test_counts_2d(datasets, name):
    v, e, odo, lc = COUNTS_2D[name]
    g = _read(datasets / "posegraph" / name)
    assert g.has_vertices == (v > 0)
    assert g.num_poses == (v if v else 1045)  # CSAIL.g2o: same 1045 poses as CSAIL_P_toro, chained
    assert g.num_edges == e
    assert int(g.is_odometry.sum()) == odo and int((~g.is_odometry).sum()) == lc
    assert g.num_landmarks == 0 and g.num_obs == 0
    assert np.all(np.isfinite(g.poses)) and np.all(np.isfinite(g.z))
    assert np.all(g.poses[:, 2] >= -math.pi) and np.all(g.poses[:, 2] < math.pi)
    # every information matrix is PD (INTEL's eigenvalue ratios ~4e-12 included) and sqrt_info
    # whitens
    L = g.sqrt_info
    assert np.allclose(np.swapaxes(L, -1, -2) @ L, g.info, rtol=1e-10, atol=0)
    assert np.all(np.tril(L, -1) == 0)


def test_intel_near_singular_information_loads(datasets):
    g = _read(datasets / "posegraph" / "input_INTEL_g2o.g2o")
    ev = np.linalg.eigvalsh(g.info)
    assert g.info.max() > 1e12  # SOURCES.md: entries reach 2.7e12
    assert (ev[:, 0] / ev[:, -1]).min() < 1e-10  # nearly singular, still PD


@pytest.mark.parametrize("name", sorted(COUNTS_3D))
def test_counts_3d(datasets, name):
    v, e = COUNTS_3D[name]
    g = _read(datasets / "posegraph3d" / name)
    assert (g.num_poses, g.num_edges) == (v, e)
    assert g.has_vertices
    assert np.allclose(np.linalg.norm(g.poses[:, 3:], axis=1), 1.0)


def test_cubicle_3d_has_indefinite_information(datasets):
    # cubicle.g2o stores indefinite information matrices (5021 of 16869 edges; the first on line
    # 5753 has eigenvalue -1.57e5). gtsam silently replaces them; we refuse, naming the line.
    with pytest.raises(DataFormatError, match="positive definite") as e:
        io.read_g2o_3d(datasets / "posegraph3d" / "cubicle.g2o")
    assert e.value.line == 5753


@pytest.mark.parametrize("stem", ["CSAIL_P_toro", "FR079_P_toro", "FRH_P_toro"])
def test_toro_equals_derived_g2o(datasets, stem):
    a = _read(datasets / "posegraph" / f"{stem}.graph")
    b = _read(datasets / "posegraph" / f"{stem}.g2o")
    _assert_same_graph(a, b, exact=True)
    # the comparison can tell the two info orders apart: yy and θθ differ on some edge
    assert np.any(a.info[:, 1, 1] != a.info[:, 2, 2])


def test_toro_information_order_by_hand(tmp_path):
    # TORO: xx xy yy tt xt yt ; g2o: xx xy xt yy yt tt
    p = _write(
        tmp_path, "a.graph", "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 10 1 20 30 2 3\n"
    )
    q = _write(
        tmp_path,
        "a.g2o",
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 10 1 2 20 3 30\n",
    )
    want = np.array([[10.0, 1, 2], [1, 20, 3], [2, 3, 30]])
    assert np.array_equal(io.read_toro(p).info[0], want)
    assert np.array_equal(io.read_g2o(q).info[0], want)


# ---------------------------------------------------------------------------------------------
# cross-checks against gtsam


@pytest.mark.parametrize("name", sorted(n for n in COUNTS_2D if n.endswith(".g2o")))
def test_g2o_matches_gtsam_readG2o(datasets, name):
    path = datasets / "posegraph" / name
    g = _read(path)
    gg, values = gtsam.readG2o(str(path), False)
    ids, z, info = _gtsam_between(gg)
    assert np.array_equal(ids, g.edge_ids)
    np.testing.assert_allclose(z[:, :2], g.z[:, :2], rtol=0, atol=1e-12)
    assert _angle_close(z[:, 2], g.z[:, 2], 1e-12)
    assert _info_close(info, g.info)
    ref = gtsam.utilities.extractPose2(values)  # key order == increasing id
    assert ref.shape == g.poses.shape
    np.testing.assert_allclose(ref[:, :2], g.poses[:, :2], rtol=1e-12, atol=1e-9)
    assert _angle_close(ref[:, 2], g.poses[:, 2], 1e-9)


@pytest.mark.parametrize("name", ["CSAIL_P_toro.graph", "FR079_P_toro.graph", "FRH_P_toro.graph"])
def test_toro_matches_gtsam_load2D(datasets, name):
    path = datasets / "posegraph" / name
    g = _read(path)
    gg, values = gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    ids, z, info = _gtsam_between(gg)
    assert np.array_equal(ids, g.edge_ids)
    np.testing.assert_allclose(z[:, :2], g.z[:, :2], atol=1e-12)
    assert _info_close(info, g.info)
    np.testing.assert_allclose(
        gtsam.utilities.extractPose2(values)[:, :2], g.poses[:, :2], atol=1e-12
    )


def test_csail_without_vertices_chains_like_gtsam(datasets):
    path = datasets / "posegraph" / "CSAIL.g2o"
    g = _read(path)
    assert not g.has_vertices
    _, values = gtsam.readG2o(str(path), False)
    ref = gtsam.utilities.extractPose2(values)
    np.testing.assert_allclose(ref[:, :2], g.poses[:, :2], rtol=1e-10, atol=1e-9)
    assert _angle_close(ref[:, 2], g.poses[:, 2], 1e-9)
    assert np.array_equal(g.poses[0], np.zeros(3))


def test_chaining_by_hand(tmp_path):
    # 0 -> 1: (1, 0, π/2); 1 -> 2: (1, 0, 0) so x2 = (1, 1, π/2). Landmark 7 seen from x2 at (2, 0)
    # in the robot frame is at (1, 3). Edge 5 -> 6 starts a new component: x5 = identity.
    text = (
        f"EDGE_SE2 0 1 1 0 {math.pi / 2!r} 1 0 0 1 0 1\n"
        "EDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2_XY 2 7 2 0 1 0 1\n"
        "EDGE_SE2 5 6 0 2 0 1 0 0 1 0 1\n"
    )
    g = io.read_g2o(_write(tmp_path, "c.g2o", text))
    assert g.pose_ids.tolist() == [0, 1, 2, 5, 6]
    np.testing.assert_allclose(
        g.poses,
        [[0, 0, 0], [1, 0, math.pi / 2], [1, 1, math.pi / 2], [0, 0, 0], [0, 2, 0]],
        atol=1e-15,
    )
    assert g.landmark_ids.tolist() == [7]
    np.testing.assert_allclose(g.landmarks, [[1, 3]], atol=1e-15)
    assert g.obs_kind.tolist() == [io.OBS_XY] and g.obs_pose.tolist() == [2]
    assert g.edge_ids.tolist() == [[0, 1], [1, 2], [5, 6]]


def test_victoria_park_matches_gtsam_load2D(datasets):
    path = datasets / "landmark" / "victoria_park.txt"
    g = _read(path)
    # SOURCES.md: 6969 poses, 6968 odometry, 3640 landmark sightings, 151 landmarks
    assert (g.num_poses, g.num_edges, g.num_obs, g.num_landmarks) == (6969, 6968, 3640, 151)
    assert not g.has_vertices and np.all(g.obs_kind == io.OBS_RANGE_BEARING)
    gg, values = gtsam.load2D(str(path))
    assert gg.size() == 6968 + 3640
    ids, z, info = _gtsam_between(gg)
    assert np.array_equal(ids, g.edge_ids)
    np.testing.assert_allclose(z[:, :2], g.z[:, :2], atol=1e-12)
    assert _info_close(info, g.info, rtol=1e-12)
    br_keys, br_z, br_sig = [], [], []
    for k in range(gg.size()):
        f = gg.at(k)
        if isinstance(f, gtsam.BearingRangeFactor2D):
            m = f.measured()
            br_keys.append([f.keys()[0], gtsam.Symbol(f.keys()[1]).index()])
            br_z.append([m.range(), m.bearing().theta()])
            br_sig.append(f.noiseModel().sigmas())
    assert np.array_equal(
        np.array(br_keys), np.stack([g.pose_ids[g.obs_pose], g.landmark_ids[g.obs_landmark]], 1)
    )
    br_z = np.array(br_z)
    np.testing.assert_allclose(br_z[:, 0], g.obs_z[:, 0], rtol=1e-14)
    assert _angle_close(br_z[:, 1], g.obs_z[:, 1], 1e-14)
    br_sig = np.array(br_sig)  # gtsam order (bearing, range)
    np.testing.assert_allclose(1 / np.sqrt(g.obs_info[:, 1, 1]), br_sig[:, 0], rtol=1e-14)
    np.testing.assert_allclose(1 / np.sqrt(g.obs_info[:, 0, 0]), br_sig[:, 1], rtol=1e-14)
    assert np.all(g.obs_info[:, 0, 1] == 0)
    # initial values: chained poses and first-sighting landmarks
    np.testing.assert_allclose(
        gtsam.utilities.extractPose2(values)[:, :2], g.poses[:, :2], rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(
        gtsam.utilities.extractPoint2(values), g.landmarks, rtol=1e-9, atol=1e-9
    )


def test_victoria_landmark_line_by_hand(datasets):
    # line 5: "LANDMARK 4 5 11.5387 -3.2007 0.4 0 0.4" -> σ_b = sqrt(0.04) = 0.2, σ_r = sqrt(0.4)
    g = _read(datasets / "landmark" / "victoria_park.txt")
    assert g.pose_ids[g.obs_pose[0]] == 4 and g.landmark_ids[g.obs_landmark[0]] == 5
    np.testing.assert_allclose(
        g.obs_z[0], [math.hypot(11.5387, -3.2007), math.atan2(-3.2007, 11.5387)], rtol=1e-15
    )
    np.testing.assert_allclose(g.obs_info[0], np.diag([1 / 0.4, 1 / 0.04]), rtol=1e-12)
    # ODOMETRY covariance 0.0001 0 0 4e-06 0 4e-06 -> information diag(1e4, 2.5e5, 2.5e5)
    np.testing.assert_allclose(g.info[0], np.diag([1e4, 2.5e5, 2.5e5]), rtol=1e-12)


def test_load2d_formats_and_tags_by_hand(tmp_path):
    text = (
        "VERTEX2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX 2 2 0 0\nPOINT2 3 5 5\nVERTEX_XY 4 6 6\n"
        "EDGE2 0 1 1 0 0 1 0 0 2 0 4\n"  # auto: diagonal covariance (g2o layout)
        "EDGE 1 2 1 0 0 1 0 2 4 0 0\n"  # auto: TORO-layout covariance, θθ = 4, yy = 2
        "BR 1 3 0.5 2.0 0.1 0.2\n"
        "LANDMARK 2 4 3 4 0.4 0 0.4\n"
    )
    g = io.read_load2d(_write(tmp_path, "h.txt", text))
    np.testing.assert_allclose(g.info, [np.diag([1, 0.5, 0.25])] * 2, rtol=1e-15)
    assert g.landmark_ids.tolist() == [3, 4]
    np.testing.assert_array_equal(g.landmarks, [[5, 5], [6, 6]])
    np.testing.assert_allclose(g.obs_z, [[2.0, 0.5], [5.0, math.atan2(4, 3)]], rtol=1e-15)
    np.testing.assert_allclose(g.obs_info[0], np.diag([1 / 0.2**2, 1 / 0.1**2]), rtol=1e-14)
    # explicit formats: the same six numbers as an information matrix in g2o layout
    p = _write(tmp_path, "i.txt", "EDGE 0 1 1 0 0 10 1 2 20 3 30\n")
    assert np.array_equal(
        io.read_load2d(p, noise_format="g2o").info[0], [[10, 1, 2], [1, 20, 3], [2, 3, 30]]
    )
    # TORO layout xx xy yy θθ xθ yθ: [[10, 1, 3], [1, 2, 30], [3, 30, 20]] (not PD -> error),
    # so use a PD one
    q = _write(tmp_path, "t.txt", "EDGE 0 1 1 0 0 10 1 20 30 2 3\n")
    assert np.array_equal(
        io.read_load2d(q, noise_format="toro").info[0], [[10, 1, 2], [1, 20, 3], [2, 3, 30]]
    )
    cov = np.array([[10.0, 1, 2], [1, 20, 3], [2, 3, 30]])
    np.testing.assert_allclose(
        io.read_load2d(p, noise_format="cov").info[0], np.linalg.inv(cov), rtol=1e-12
    )
    with pytest.raises(DataFormatError, match="unrecognised noise layout") as e:
        io.read_load2d(p)
    assert e.value.line == 1
    with pytest.raises(ValueError, match="noise_format"):
        io.read_load2d(p, noise_format="COV")


def test_load2d_nonuniform_landmark_covariance_warns_like_gtsam(tmp_path):
    p = _write(tmp_path, "w.txt", "LANDMARK 0 1 3 4 0.4 0 0.9\n")
    with pytest.warns(UserWarning, match="non-uniform"):
        g = io.read_load2d(p)
    np.testing.assert_array_equal(g.obs_info[0], np.eye(2))
    gg, _ = gtsam.load2D(str(p))
    np.testing.assert_array_equal(gg.at(0).noiseModel().sigmas(), [1.0, 1.0])


# ---------------------------------------------------------------------------------------------
# writers


def test_g2o_roundtrip_exact(datasets, tmp_path):
    g = _read(datasets / "posegraph" / "intel.g2o")
    out = tmp_path / "out.g2o"
    io.write_g2o(out, g)
    _assert_same_graph(io.read_g2o(out), g, exact=True)
    first = out.read_text().splitlines()[0].split()
    assert first[0] == "VERTEX_SE2" and len(first) == 5


def test_g2o_roundtrip_chained_and_gz(datasets, tmp_path):
    g = _read(datasets / "posegraph" / "CSAIL.g2o")
    out = tmp_path / "out.g2o.gz"
    io.write_g2o(out, g)
    assert gzip.open(out, "rt").readline().startswith("VERTEX_SE2 0 ")
    back = io.read_g2o(out)
    assert back.has_vertices and not g.has_vertices
    _assert_same_graph(back, g, exact=True)


def test_g2o_roundtrip_landmarks_and_custom_poses(tmp_path):
    rng = np.random.default_rng(0)
    g = io.PoseGraph2D(
        pose_ids=[0, 1, 2],
        poses=rng.normal(size=(3, 3)) * [1, 1, 0.5],
        i=[0, 1],
        j=[1, 2],
        z=rng.normal(size=(2, 3)) / 3,
        info=[[[10.0, 1, 2], [1, 20, 3], [2, 3, 30]]] * 2,
        landmark_ids=[10, 11],
        landmarks=rng.normal(size=(2, 2)),
        obs_pose=[0, 2, 1],
        obs_landmark=[0, 1, 1],
        obs_z=rng.normal(size=(3, 2)),
        obs_info=[[[4.0, 0.5], [0.5, 3.0]]] * 3,
        obs_kind=[io.OBS_XY] * 3,
    )
    out = tmp_path / "lm.g2o"
    io.write_g2o(out, g)
    _assert_same_graph(io.read_g2o(out), g, exact=True)
    new = g.poses + 0.1 / 3
    io.write_g2o(out, g, poses=new)
    assert np.array_equal(io.read_g2o(out).poses, new)
    with pytest.raises(ValueError, match="poses"):
        io.write_g2o(out, g, poses=new[:2])


def _sim_graph():
    """A simulator-like graph built from plain arrays: diagonal noise, range-bearing sightings."""
    rng = np.random.default_rng(1)
    n = 6
    z = np.stack(
        [np.full(n - 1, 1.0), rng.normal(size=n - 1) * 0.1, rng.normal(size=n - 1) * 0.2], 1
    )
    return io.PoseGraph2D(
        pose_ids=np.arange(n),
        poses=np.zeros((n, 3)),
        i=np.arange(n - 1),
        j=np.arange(1, n),
        z=z,
        info=np.array([np.diag([100.0, 400.0, 2500.0])] * (n - 1)),
        has_vertices=False,
        landmark_ids=[0, 3],
        landmarks=np.zeros((2, 2)),
        obs_pose=[1, 1, 3, 5],
        obs_landmark=[0, 1, 1, 0],
        obs_z=[[3.0, 0.5], [4.0, -2.9], [2.0, 1.0], [5.0, 3.1]],
        obs_info=np.array([np.diag([1 / 0.3**2, 1 / 0.05**2])] * 4),
        obs_kind=[io.OBS_RANGE_BEARING] * 4,
    )


def test_load2d_writer_read_by_gtsam(tmp_path):
    g = _sim_graph()
    out = tmp_path / "sim.txt"
    io.write_load2d(out, g)
    gg, values = gtsam.load2D(str(out))
    ids, z, info = _gtsam_between(gg)
    assert np.array_equal(ids, g.edge_ids)
    np.testing.assert_allclose(z[:, :2], g.z[:, :2], atol=1e-15)
    assert _angle_close(z[:, 2], g.z[:, 2], 1e-15)
    np.testing.assert_allclose(info, g.info, rtol=1e-12)
    brs = [gg.at(k) for k in range(gg.size()) if isinstance(gg.at(k), gtsam.BearingRangeFactor2D)]
    assert len(brs) == 4
    got = {
        (f.keys()[0], gtsam.Symbol(f.keys()[1]).index(), round(f.measured().range(), 12)): f
        for f in brs
    }
    for k in range(4):
        key = (
            int(g.pose_ids[g.obs_pose[k]]),
            int(g.landmark_ids[g.obs_landmark[k]]),
            round(g.obs_z[k, 0], 12),
        )
        f = got[key]
        assert _angle_close(f.measured().bearing().theta(), g.obs_z[k, 1], 1e-15)
        np.testing.assert_allclose(f.noiseModel().sigmas(), [0.05, 0.3], rtol=1e-14)
    # our reader agrees with the written file and with gtsam's chained initial values
    back = io.read_load2d(out)
    np.testing.assert_allclose(back.z, g.z, rtol=1e-15)
    np.testing.assert_allclose(back.info, g.info, rtol=1e-12)
    np.testing.assert_allclose(back.obs_z, g.obs_z, rtol=1e-15)
    np.testing.assert_allclose(back.obs_info, g.obs_info, rtol=1e-12)
    np.testing.assert_allclose(
        gtsam.utilities.extractPose2(values)[:, :2], back.poses[:, :2], atol=1e-12
    )
    np.testing.assert_allclose(gtsam.utilities.extractPoint2(values), back.landmarks, atol=1e-12)


def test_load2d_roundtrip_victoria_with_vertices(datasets, tmp_path):
    g = _read(datasets / "landmark" / "victoria_park.txt")
    out = tmp_path / "v.txt"
    io.write_load2d(out, g, vertices=True)
    back = io.read_load2d(out)
    assert back.has_vertices
    _assert_same_graph(back, g, exact=False)


def test_writers_reject_what_they_cannot_store(tmp_path):
    g = _sim_graph()
    with pytest.raises(ValueError, match="range-bearing"):
        io.write_g2o(tmp_path / "x.g2o", g)
    full = io.PoseGraph2D(
        pose_ids=[0, 1],
        poses=np.zeros((2, 3)),
        i=[0],
        j=[1],
        z=[[1.0, 0, 0]],
        info=[[[2.0, 1, 0], [1, 2, 0], [0, 0, 1]]],
    )
    with pytest.raises(ValueError, match="diagonal"):
        io.write_load2d(tmp_path / "x.txt", full)


def test_container_validates():
    base = dict(
        pose_ids=[0, 1], poses=np.zeros((2, 3)), i=[0], j=[1], z=[[1.0, 0, 0]], info=[np.eye(3)]
    )
    g = io.PoseGraph2D(**base)
    assert g.num_poses == 2 and g.pose_index(1) == 1 and g.poses.flags.writeable is False
    with pytest.raises(KeyError):
        g.pose_index(5)
    for k, v, msg in [
        ("poses", np.zeros((3, 3)), "poses"),
        ("j", [2], "j"),
        ("info", [-np.eye(3)], "positive definite"),
        ("z", [[np.nan, 0, 0]], "non-finite"),
        ("pose_ids", [1, 1], "unique"),
    ]:
        with pytest.raises(ValueError, match=msg):
            io.PoseGraph2D(**{**base, k: v})


# ---------------------------------------------------------------------------------------------
# bad input: one DataFormatError per case, with FILE:LINE

V2 = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n"
E_OK = "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"

BAD_G2O = [
    ("truncated", V2 + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", 3, "expected 12 fields"),
    ("non-numeric", V2 + "EDGE_SE2 0 1 1 abc 0 1 0 0 1 0 1\n", 3, "expected a number"),
    ("nan", "VERTEX_SE2 0 nan 0 0\n", 1, "finite"),
    ("inf", V2 + "EDGE_SE2 0 1 1 0 0 inf 0 0 1 0 1\n", 3, "finite"),
    ("unknown tag", V2 + "EDGE_FOO 0 1\n", 3, "unknown g2o tag"),
    ("non-PD", V2 + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n", 3, "positive definite"),
    ("singular", V2 + "EDGE_SE2 0 1 1 0 0 1 1 0 1 0 1\n", 3, "positive definite"),
    ("duplicate vertex", V2 + "VERTEX_SE2 1 2 0 0\n", 3, "duplicate vertex id 1"),
    ("pose/landmark id clash", V2 + "VERTEX_XY 1 2 0\n", 3, "duplicate vertex id 1"),
    ("undefined vertex", V2 + "EDGE_SE2 0 2 1 0 0 1 0 0 1 0 1\n", 3, "vertex 2 has no VERTEX"),
    ("undefined landmark", V2 + "VERTEX_XY 5 0 0\nEDGE_SE2_XY 0 6 1 0 1 0 1\n", 4, "landmark 6"),
    ("self edge", V2 + "EDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n", 3, "itself"),
    ("negative id", "VERTEX_SE2 -1 0 0 0\n", 1, ">= 0"),
    ("float id", "VERTEX_SE2 1.0 0 0 0\n", 1, "integer"),
    ("3D file", "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n", 1, "read_g2o_3d"),
    ("TORO tag", "VERTEX2 0 0 0 0\n", 1, "read_toro"),
    (
        "overflowing chain",
        "EDGE_SE2 0 1 1e308 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1e308 0 0 1 0 0 1 0 1\n",
        2,
        "not finite",
    ),
]


@pytest.mark.parametrize("case,text,line,msg", BAD_G2O, ids=[c[0] for c in BAD_G2O])
def test_bad_g2o(tmp_path, case, text, line, msg):
    p = _write(tmp_path, "bad.g2o", text)
    with pytest.raises(DataFormatError, match=msg) as e:
        io.read_g2o(p)
    assert e.value.line == line
    assert str(e.value).startswith(f"{p}:{line}: ")


@pytest.mark.parametrize("text", ["", "\n\n   \n", "# only a comment\n# another\n", "FIX 0\n"])
def test_empty_files(tmp_path, text):
    for reader, name in [
        (io.read_g2o, "e.g2o"),
        (io.read_toro, "e.graph"),
        (io.read_load2d, "e.txt"),
        (io.read_g2o_3d, "e3.g2o"),
    ]:
        if reader is not io.read_g2o and reader is not io.read_g2o_3d and text.startswith("FIX"):
            continue
        p = _write(tmp_path, name, text)
        with pytest.raises(DataFormatError, match="no vertices or edges") as e:
            reader(p)
        assert e.value.line is None and str(e.value).startswith(f"{p}: ")


def test_undecodable_bytes(tmp_path):
    data = (V2 + E_OK).encode() + b"VERTEX_SE2 2 \xff\xfe 0 0\n"
    for reader in (io.read_g2o, io.read_toro, io.read_load2d, io.read_g2o_3d):
        p = _write(tmp_path, "u.g2o", data)
        with pytest.raises(DataFormatError, match="undecodable") as e:
            reader(p)
        assert e.value.line == 4
    p = _write(tmp_path, "n.g2o", (V2 + "\x00").encode())
    with pytest.raises(DataFormatError, match="NUL") as e:
        io.read_g2o(p)
    assert e.value.line == 3
    p = _write(tmp_path, "bad.g2o.gz", b"not gzip at all")
    with pytest.raises(DataFormatError, match="gzip"):
        io.read_g2o(p)


BAD_TORO = [
    ("truncated", "VERTEX2 0 0 0\n", 1, "expected 5 fields"),
    (
        "non-PD",
        "VERTEX2 0 0 0 0\nVERTEX2 1 0 0 0\nEDGE2 0 1 1 0 0 1 0 1 0 0 0\n",
        3,
        "positive definite",
    ),
    ("g2o tag", "VERTEX_SE2 0 0 0 0\n", 1, "read_g2o"),
    ("unknown", "FOO 1\n", 1, "unknown TORO tag"),
    ("duplicate", "VERTEX2 0 0 0 0\nVERTEX2 0 0 0 0\n", 2, "duplicate"),
    ("undefined", "VERTEX2 0 0 0 0\nEDGE2 0 1 1 0 0 1 0 1 1 0 0\n", 2, "no VERTEX"),
]


@pytest.mark.parametrize("case,text,line,msg", BAD_TORO, ids=[c[0] for c in BAD_TORO])
def test_bad_toro(tmp_path, case, text, line, msg):
    p = _write(tmp_path, "bad.graph", text)
    with pytest.raises(DataFormatError, match=msg) as e:
        io.read_toro(p)
    assert e.value.line == line


BAD_LOAD2D = [
    ("truncated BR", "BR 0 1 0.5 2.0 0.1\n", 1, "expected 7 fields"),
    ("nan range", "BR 0 1 0.5 nan 0.1 0.2\n", 1, "finite"),
    ("negative range", "BR 0 1 0.5 -2 0.1 0.2\n", 1, "range >= 0"),
    ("zero sigma", "BR 0 1 0.5 2 0 0.2\n", 1, "standard deviations"),
    ("landmark variance", "LANDMARK 0 1 3 4 -0.4 0 -0.4\n", 1, "v1 must be > 0"),
    ("zero diagonal", "ODOMETRY 0 1 1 0 0 1 0 0 0 0 1\n", 1, "noise layout"),
    ("non-PD cov", "ODOMETRY 0 1 1 0 0 1 0 0 -1 0 1\n", 1, "not positive definite"),
    ("unknown", "ODOMETRY 0 1 1 0 0 1 0 0 1 0 1\nGPS 1 2 3\n", 2, "unknown load2D tag"),
    ("duplicate landmark", "POINT2 1 0 0\nVERTEX_XY 1 0 0\n", 2, "duplicate"),
    ("undefined pose", "VERTEX2 0 0 0 0\nBR 1 1 0.5 2 0.1 0.2\n", 2, "pose 1 has no VERTEX"),
]


@pytest.mark.parametrize("case,text,line,msg", BAD_LOAD2D, ids=[c[0] for c in BAD_LOAD2D])
def test_bad_load2d(tmp_path, case, text, line, msg):
    p = _write(tmp_path, "bad.txt", text)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DataFormatError, match=msg) as e:
            io.read_load2d(p)
    assert e.value.line == line


BAD_3D = [
    ("truncated", "VERTEX_SE3:QUAT 0 0 0 0 0 0 0\n", 1, "expected 9 fields"),
    ("zero quaternion", "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", 1, "norm"),
    ("2D tag", "VERTEX_SE2 0 0 0 0\n", 1, "read_g2o"),
    (
        "non-PD",
        "EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 " + " ".join(["1"] * 21) + "\n",
        1,
        "positive definite",
    ),
    (
        "undefined",
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 "
        + "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n",
        2,
        "no VERTEX",
    ),
]


@pytest.mark.parametrize("case,text,line,msg", BAD_3D, ids=[c[0] for c in BAD_3D])
def test_bad_g2o_3d(tmp_path, case, text, line, msg):
    p = _write(tmp_path, "bad3.g2o", text)
    with pytest.raises(DataFormatError, match=msg) as e:
        io.read_g2o_3d(p)
    assert e.value.line == line


# ---------------------------------------------------------------------------------------------
# 3D against gtsam


def test_g2o_3d_matches_gtsam(datasets):
    path = datasets / "posegraph3d" / "smallGrid3D.g2o"
    g = _read(path)
    gg, values = gtsam.readG2o(str(path), True)
    assert gg.size() == g.num_edges
    for k in range(g.num_edges):
        f = gg.at(k)
        assert f.keys() == g.edge_ids[k].tolist()
        m = f.measured()
        np.testing.assert_allclose(m.translation(), g.z[k, :3], atol=1e-12)
        q = m.rotation().toQuaternion()  # gtsam Quaternion: w, x, y, z
        qg = np.array([q.x(), q.y(), q.z(), q.w()])
        assert min(np.abs(qg - g.z[k, 3:]).max(), np.abs(qg + g.z[k, 3:]).max()) < 1e-12
        assert _info_close(f.noiseModel().information(), g.info_gtsam[k])
    ref = gtsam.utilities.extractPose3(values)  # rows: 9 rotation entries (row-major) then t
    np.testing.assert_allclose(ref[:, 9:], g.poses[:, :3], atol=1e-12)


def test_g2o_3d_chaining_matches_gtsam_compose(tmp_path):
    info = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"
    text = (
        f"EDGE_SE3:QUAT 0 1 1 2 3 0.1 0.2 0.3 0.9 {info}\n"
        f"EDGE_SE3:QUAT 1 2 -1 0.5 2 -0.3 0.1 0.4 0.8 {info}\n"
    )
    g = io.read_g2o_3d(_write(tmp_path, "c3.g2o", text))
    assert not g.has_vertices

    def pose3(v):
        q = np.array(v[3:]) / np.linalg.norm(v[3:])
        return gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), np.array(v[:3]))

    x2 = pose3([1, 2, 3, 0.1, 0.2, 0.3, 0.9]).compose(pose3([-1, 0.5, 2, -0.3, 0.1, 0.4, 0.8]))
    np.testing.assert_allclose(g.poses[2, :3], x2.translation(), atol=1e-12)
    q = x2.rotation().toQuaternion()
    qg = np.array([q.x(), q.y(), q.z(), q.w()])
    assert min(np.abs(qg - g.poses[2, 3:]).max(), np.abs(qg + g.poses[2, 3:]).max()) < 1e-12
