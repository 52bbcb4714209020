"""Fuzz the pose-graph readers: mutated prefixes of real files parse to a valid graph or raise
DataFormatError — never another exception, never a partial or non-finite result."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from jaxslam import io
from jaxslam.io import DataFormatError

PREFIX_LINES = 40

# (reader, dataset file relative to the datasets dir, where to take the 40 lines from)
READERS = {
    "g2o": (io.read_g2o, "posegraph/input_INTEL_g2o.g2o", "mixed"),
    "g2o_3d": (io.read_g2o_3d, "posegraph3d/smallGrid3D.g2o", "mixed"),
    "toro": (io.read_toro, "posegraph/FR079_P_toro.graph", "mixed"),
    "load2d": (io.read_load2d, "landmark/victoria_park.txt", "head"),
}

GARBAGE = [
    b"\xff",
    b"\xc3\x28",
    b"\x00",
    b"nan",
    b"inf",
    b"-",
    b"1e999",
    b"#",
    b"\n",
    b"  ",
    b"\t",
    b"0x1F",
    b"+-1",
    b"EDGE_SE2",
]

mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("delete_token"), st.floats(0, 1)),
    st.tuples(st.just("duplicate_token"), st.floats(0, 1)),
    st.tuples(st.just("swap_tokens"), st.floats(0, 1), st.floats(0, 1)),
    st.tuples(
        st.just("insert_bytes"),
        st.floats(0, 1),
        st.sampled_from(GARBAGE) | st.binary(min_size=1, max_size=4),
    ),
    st.tuples(st.just("delete_line"), st.floats(0, 1)),
    st.tuples(st.just("duplicate_line"), st.floats(0, 1)),
)


def _prefix(path, how):
    lines = path.read_bytes().splitlines(keepends=True)
    if how == "mixed":  # some vertex lines and the first edge lines, so both kinds get mutated
        edges = [ln for ln in lines if ln.startswith(b"EDGE")][: PREFIX_LINES // 2]
        used = {t for ln in edges for t in ln.split()[1:3]}
        verts = [ln for ln in lines if not ln.startswith(b"EDGE") and ln.split()[1] in used]
        return b"".join(verts + edges)
    return b"".join(lines[:PREFIX_LINES])


def _apply(data: bytes, op) -> bytes:
    kind = op[0]
    pick = lambda n, u: min(int(u * n), n - 1) if n else 0
    if kind == "truncate":
        return data[: pick(len(data) + 1, op[1])]
    if kind == "insert_bytes":
        k = pick(len(data) + 1, op[1])
        return data[:k] + op[2] + data[k:]
    if kind in ("delete_line", "duplicate_line"):
        lines = data.splitlines(keepends=True)
        if not lines:
            return data
        k = pick(len(lines), op[1])
        return b"".join(
            lines[:k] + ([] if kind == "delete_line" else [lines[k]] * 2) + lines[k + 1 :]
        )
    # token edits within one line keep the line structure
    lines = data.splitlines(keepends=True)
    if not lines:
        return data
    k = pick(len(lines), op[1])
    toks = lines[k].split()
    if not toks:
        return data
    t = pick(len(toks), op[1] * len(lines) % 1.0)
    if kind == "delete_token":
        del toks[t]
    elif kind == "duplicate_token":
        toks.insert(t, toks[t])
    else:  # swap
        u = pick(len(toks), op[2])
        toks[t], toks[u] = toks[u], toks[t]
    lines[k] = b" ".join(toks) + b"\n"
    return b"".join(lines)


def _check_valid(g):
    if isinstance(g, io.PoseGraph3D):
        assert g.poses.shape == (g.num_poses, 7) and g.z.shape == (g.num_edges, 7)
        assert g.info.shape == (g.num_edges, 6, 6)
    else:
        assert g.poses.shape == (g.num_poses, 3) and g.z.shape == (g.num_edges, 3)
        assert g.info.shape == (g.num_edges, 3, 3)
        assert g.landmarks.shape == (g.num_landmarks, 2) and g.obs_z.shape == (g.num_obs, 2)
        assert g.obs_info.shape == (g.num_obs, 2, 2)
        for a in (g.landmarks, g.obs_z, g.obs_info):
            assert np.all(np.isfinite(a))
        if g.num_obs:
            assert 0 <= g.obs_pose.min() and g.obs_pose.max() < g.num_poses
            assert 0 <= g.obs_landmark.min() and g.obs_landmark.max() < g.num_landmarks
            np.linalg.cholesky(g.obs_info)
    assert g.num_poses > 0
    for a in (g.poses, g.z, g.info):
        assert np.all(np.isfinite(a))
    if g.num_edges:
        assert 0 <= min(g.i.min(), g.j.min()) and max(g.i.max(), g.j.max()) < g.num_poses
        np.linalg.cholesky(g.info)  # raises if any is not PD
    assert np.unique(g.pose_ids).size == g.num_poses


@pytest.mark.parametrize("name", sorted(READERS))
@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ops=st.lists(mutation, min_size=1, max_size=4))
def test_mutated_file_parses_or_raises_dataformaterror(datasets, tmp_path, name, ops):
    reader, rel, how = READERS[name]
    data = _prefix(datasets / rel, how)
    for op in ops:
        data = _apply(data, op)
    path = tmp_path / f"fuzz_{name}.txt"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter(
            "ignore", UserWarning
        )  # load2D's gtsam-style LANDMARK covariance warning
        try:
            g = reader(path)
        except DataFormatError as e:
            assert str(e).startswith(str(path))
            return
    _check_valid(g)


@pytest.mark.parametrize("name", sorted(READERS))
def test_unmutated_prefix_parses(datasets, tmp_path, name):
    # the fuzz base case is itself valid, so mutations start from a parseable file
    reader, rel, how = READERS[name]
    path = tmp_path / "prefix.txt"
    path.write_bytes(_prefix(datasets / rel, how))
    g = reader(path)
    _check_valid(g)
    assert g.num_edges > 0
