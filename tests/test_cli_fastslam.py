"""CLI tests of ``jaxslam fastslam`` options (GMapping-style updates, extent, float32)."""

import json
import types

import numpy as np
import pytest

from jaxslam import grid, io
from jaxslam.cli import main


def last_json(out: str) -> dict:
    lines = [l for l in out.splitlines() if l.strip()]
    return json.loads(lines[-1])


@pytest.mark.slow  # ~40 s on the loaded 2-core CI machine (compile)
def test_fastslam_gmapping_options_on_intel_prefix(datasets, tmp_path, capsys):
    """The command on the first 50 scans of Intel raw with every GMapping-style option: the
    ``--json`` keys, the files (PNG, map_server PGM + YAML, TUM), progress on stderr (the one
    end-to-end CLI run of the command in the suite; the filter itself: tests/test_fastslam.py)."""
    log = datasets / "laser" / "intel-mrpt-raw.log.gz"
    out = tmp_path / "f"
    rc = main(["fastslam", str(log), "--out", str(out), "--particles", "3", "--resolution", "0.2",
               "--max-range", "8", "--match-range", "8", "--scans", "50", "--float32",
               "--extent=-12,20,-12,20", "--update-distance", "0.5", "--update-angle", "0.25",
               "--iterations", "8", "--refinements", "2", "--json"])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    for key in ("scans", "particles", "seconds", "seconds_per_scan", "compile_seconds",
                "resamples", "peak_memory_mb", "updates", "grid_shape"):  # fmt: skip
        assert key in res
    assert res["scans"] == 50 and res["particles"] == 3
    # The robot stands still for ~25 scans, then drives and turns (~1.7 m and 6.6 rad by scan
    # 60): updates only every few scans, and more than the first one.
    assert 3 <= res["updates"] < 40
    assert res["grid_shape"] == [160, 160]
    np.testing.assert_allclose(res["map_megabytes"], 3 * 160 * 160 * 4 / 1e6)
    traj = io.read_tum(out / "trajectory.tum")
    assert traj.pose.shape == (50, 3) and np.all(np.isfinite(traj.pose))
    m = grid.read_map_server(out / "map.yaml")
    np.testing.assert_allclose(m.origin[:2], [-12.0, -12.0], atol=1e-9)
    occ = np.asarray(m.occupancy)
    assert occ.shape == (160, 160)
    assert (occ == 100).sum() > 30 and (occ == 0).sum() > 300  # walls and free space mapped
    assert m.resolution == pytest.approx(0.2)
    assert (out / "map.png").stat().st_size > 0
    assert "fastslam" in cap.err  # progress on stderr


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--motion-noise", "0.1,0.2"], "--motion-noise"),
        (["--motion-noise", "0.1,0.2,-1,0.2"], "--motion-noise"),
        (["--extent=3,1,0,1"], "--extent"),
        (["--update-distance", "-1"], "--update-distance"),
        (["--ogain", "0"], "--ogain"),
        (["--refinements", "-1"], "--refinements"),
        (["--refinements", "five"], "--refinements"),
    ],
)
def test_fastslam_bad_options_are_usage_errors(flags, message, tmp_path, capsys):
    rc = main(["fastslam", str(tmp_path / "missing.log"), "--out", str(tmp_path / "o"), *flags])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_fastslam_refinements_option():
    """--refinements: an int >= 0, or 'none' for the fixed --iterations loop; passed to the
    parameters (GMapping's stop, default 5)."""
    from jaxslam.cli._fastslam import _refinements, fastslam_params

    assert _refinements("none") is None and _refinements("None") is None
    assert _refinements("0") == 0 and _refinements("7") == 7
    scans = types.SimpleNamespace(max_range=np.array([8.0]), angles=np.linspace(-1, 1, 5)[None])
    spec = grid.GridSpec(origin=np.zeros(2), resolution=0.1, shape=(20, 20))
    assert fastslam_params(scans, spec, 3).match_refinements == 5
    assert fastslam_params(scans, spec, 3, refinements=None).match_refinements is None
