"""The command line: shape (`COMMAND ... --out DIR [--json]`), files, exit codes, JSON on stdout."""

import json
import os
import subprocess
import sys

import gtsam
import jax.random as jr
import numpy as np
import pytest

from jaxslam import geometry, io, metrics, sim
from jaxslam.cli import main


def last_json(out: str) -> dict:
    lines = [l for l in out.splitlines() if l.strip()]
    return json.loads(lines[-1])


# the demo's figures and numbers: tests/test_cli_demo.py


@pytest.fixture(scope="module")
def sim40(tmp_path_factory):
    """One ``jaxslam simulate --steps 40`` run, shared by the tests that read its files (each
    in-process CLI call compiles its own simulation; the same 40 steps as
    tests/test_cli_posegraph.py and tests/test_cli_ekfslam.py)."""
    import contextlib
    import io as _io

    out = tmp_path_factory.mktemp("sim40") / "s"
    stdout, stderr = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(["simulate", "--out", str(out), "--steps", "40", "--json", "--quiet"])
    assert rc == 0, stderr.getvalue()
    return out, last_json(stdout.getvalue()), stderr.getvalue()


def test_simulate_writes_a_file_gtsam_reads(sim40):
    out, res, err = sim40
    assert err == ""  # --quiet
    graph, initial = gtsam.load2D(str(out / "run.txt"))
    assert graph.size() == res["odometry_edges"] + res["sightings"]
    assert res["odometry_edges"] == 40 and res["poses"] == 41
    truth = io.read_tum(out / "truth.tum")
    import dataclasses

    run = sim.simulate(
        dataclasses.replace(sim.default_landmark_config(), num_steps=40), key=jr.key(0)
    )
    np.testing.assert_allclose(truth.pose, np.asarray(run.poses), atol=1e-9)
    ours = io.read_load2d(out / "run.txt")
    # the file's odometry chains to the same initial guess as composing the noisy increments
    x = np.asarray(run.poses[0])
    for u in np.asarray(run.odometry):
        x = np.asarray(geometry.compose(x, u))
    np.testing.assert_allclose(ours.poses[-1], x, atol=1e-9)
    header, *rows = (out / "landmarks.csv").read_text().splitlines()
    assert header == "id,x,y" and len(rows) == res["landmarks"]


def test_inspect_counts_and_bad_input_exit_codes(tmp_path, capsys):
    good = tmp_path / "g.g2o"
    good.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\n"
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2 0 2 2 0 0 1 0 0 1 0 1\n"
    )
    rc = main(["inspect", str(good), "--out", str(tmp_path / "o"), "--json", "--plot"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    assert (res["poses"], res["edges"], res["odometry_edges"], res["loop_closures"]) == (3, 3, 2, 1)
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["poses"] == 3
    assert (tmp_path / "o" / "input.png").stat().st_size > 0

    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 zero 0\n")
    rc = main(["inspect", str(bad), "--out", str(tmp_path / "o2")])
    cap = capsys.readouterr()
    assert rc == 1
    assert f"{bad}:2:" in cap.err and cap.out == ""

    rc = main(["inspect", str(tmp_path / "missing.g2o"), "--out", str(tmp_path / "o3")])
    assert rc == 1 and "file not found" in capsys.readouterr().err

    odd = tmp_path / "data.xyz"
    odd.write_text("1 2 3\n")
    rc = main(["inspect", str(odd), "--out", str(tmp_path / "o4")])
    assert rc == 2 and "--format" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        [],  # no command
        ["demo"],  # --out missing
        ["demo", "--out", "x", "--steps", "0"],
        ["nosuchcommand", "--out", "x"],
        ["inspect", "--out", "x"],  # INPUT missing
    ],
)
def test_usage_errors_exit_2(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert capsys.readouterr().out == ""


def test_out_must_be_a_directory(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    assert main(["simulate", "--out", str(f), "--steps", "2"]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_console_entry_point_json_is_last_stdout_line(tmp_path):
    """The installed entry point (as `python -m jaxslam`) keeps stdout parseable (with a command
    that compiles nothing, so the subprocess pays only the import; progress bars on stderr are
    checked in-process, e.g. tests/test_cli_fastslam.py)."""
    good = tmp_path / "g.g2o"
    good.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    argv = ["inspect", str(good), "--out", str(tmp_path / "o"), "--json"]
    p = subprocess.run(
        [sys.executable, "-m", "jaxslam", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    assert last_json(p.stdout)["odometry_edges"] == 1
    assert (tmp_path / "o" / "summary.json").is_file()
    help_ = subprocess.run(
        [sys.executable, "-m", "jaxslam", "--help"], capture_output=True, text=True, timeout=120
    )
    assert help_.returncode == 0 and "demo" in help_.stdout and "inspect" in help_.stdout


def test_ekfslam_on_a_simulated_load2d_run(sim40, tmp_path, capsys):
    sim_out, out = sim40[0], tmp_path / "e"
    rc = main(["ekfslam", str(sim_out / "run.txt"), "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    assert res["steps"] == 41  # a zero-motion first step for pose 0, then 40 odometry edges
    est = io.read_tum(out / "trajectory.tum")
    truth = io.read_tum(sim_out / "truth.tum")
    assert est.pose.shape == truth.pose.shape == (41, 3)
    np.testing.assert_array_equal(est.timestamp, np.arange(41))  # load2D: the pose id
    err = np.linalg.norm(est.pose[:, :2] - truth.pose[:, :2], axis=1)
    chained = io.read_load2d(sim_out / "run.txt").poses  # dead reckoning of the same odometry
    err_dr = np.linalg.norm(chained[:, :2] - truth.pose[:, :2], axis=1)
    assert err.mean() < err_dr.mean()
    header, *rows = (out / "landmarks.csv").read_text().splitlines()
    assert header == "id,x,y" and len(rows) == res["landmarks"] > 0
    true_lm = {int(r.split(",")[0]): np.array(r.split(",")[1:], float)
               for r in (sim_out / "landmarks.csv").read_text().splitlines()[1:]}  # fmt: skip
    est_lm = np.array([r.split(",")[1:] for r in rows], float)
    tru_lm = np.stack([true_lm[int(r.split(",")[0])] for r in rows])
    aligned = float(metrics.landmark_rmse(est_lm, tru_lm).rmse)
    dr_lm = float(metrics.landmark_rmse(first_sighting_map(sim_out / "run.txt", rows), tru_lm).rmse)
    print(f"landmarks: aligned RMSE {aligned:.3f} m (SLAM) vs {dr_lm:.3f} m (dead reckoning)")
    assert aligned < dr_lm  # the SLAM map beats placing each landmark from dead reckoning
    assert aligned < 0.2
    assert (out / "map.png").stat().st_size > 0
    assert 0.5 < res["nis_mean"] < 4.0


def first_sighting_map(run_txt, rows):
    """Landmarks placed from their first sighting at the dead-reckoned pose (the reader's guess)."""
    g = io.read_load2d(run_txt)
    pos = {int(i): xy for i, xy in zip(g.landmark_ids, g.landmarks)}
    return np.stack([pos[int(r.split(",")[0])] for r in rows])


def test_ekfslam_rejects_a_broken_odometry_chain(tmp_path, capsys):
    f = tmp_path / "gap.txt"
    f.write_text(
        "ODOMETRY 0 1 1 0 0 0.01 0 0 0.01 0 0.01\nODOMETRY 2 3 1 0 0 0.01 0 0 0.01 0 0.01\n"
    )
    rc = main(["ekfslam", str(f), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1
    assert str(f) in err and "odometry" in err


@pytest.mark.slow
@pytest.mark.runtime_bound
def test_ekfslam_mrclam_landmark_map(datasets, tmp_path, capsys):
    """MRCLAM robot 1 with a priori noise: the reference NumPy EKF-SLAM reaches 0.094 m on the
    whole run (97890 steps). CI cost: a 20000-step prefix (``--max-steps``), in which all 15
    landmarks are already mapped (a 10000-step prefix maps only 11); its SE(2)-aligned map RMSE
    is 0.148 m (measured; the run is deterministic), inside the same 0.15 m bound.

    NIS on real data, same run: with the documented a priori noise (σ_r 0.15 m, σ_b 0.07 rad)
    the NIS per update is well below its expectation 2 and fewer steps than the nominal 95 % lie
    in the χ² band: the noise is conservative (too large) and the innovations are not Gaussian.
    This prefix: 0.67 per update, 64 % inside (1222 updates); the whole run: 0.74, 72 %."""
    rc = main(["ekfslam", str(datasets / "landmark" / "MRCLAM_Dataset1"), "--out", str(tmp_path),
               "--json", "--quiet", "--max-steps", "20000"])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    assert res["steps"] == 20000 and res["landmarks"] == 15
    assert res["landmark_rmse"] < 0.15
    assert res["updates"] > 300
    assert 0.3 < res["nis_mean"] < 1.2
    assert 0.4 < res["nis_band_fraction"] < 0.9
    rows = (tmp_path / "trajectory.tum").read_text().splitlines()
    assert sum(1 for r in rows if not r.startswith("#")) == 20000


def small_loop_g2o(path, n=12, seed=0):
    """A noisy square loop with one loop closure, vertices at a perturbed initial guess."""
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for k in range(1, n):
        truth.append(
            np.asarray(
                geometry.compose(truth[-1], np.array([1.0, 0.0, np.pi / 2 if k % 3 == 0 else 0.0]))
            )
        )
    lines = []
    for k, p in enumerate(truth):
        q = p + (rng.normal(0, 0.1, 3) if k else 0.0)
        lines.append(f"VERTEX_SE2 {k} {q[0]:.17g} {q[1]:.17g} {q[2]:.17g}")
    pairs = [(k, k + 1) for k in range(n - 1)] + [(0, n - 1)]
    for i, j in pairs:
        z = np.asarray(geometry.between(truth[i], truth[j])) + rng.normal(0, 0.02, 3)
        lines.append(f"EDGE_SE2 {i} {j} {z[0]:.17g} {z[1]:.17g} {z[2]:.17g} 100 0 0 100 0 400")
    path.write_text("\n".join(lines) + "\n")


def test_posegraph_reaches_gtsam_optimum_and_writes_g2o(tmp_path, capsys):
    f = tmp_path / "loop.g2o"
    small_loop_g2o(f)
    out = tmp_path / "pg"
    rc = main(["posegraph", str(f), "--out", str(out), "--json", "--plot"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    graph_, initial = gtsam.readG2o(str(f), False)
    prior = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    graph_.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), prior))
    opt = gtsam.LevenbergMarquardtOptimizer(graph_, initial).optimize()
    g_no_prior, _ = gtsam.readG2o(str(f), False)
    f_gtsam = g_no_prior.error(opt)
    assert res["initial_error"] == pytest.approx(g_no_prior.error(initial), rel=1e-9)
    assert res["final_error"] <= f_gtsam * (1 + 1e-6)
    assert res["converged"] and res["iterations"] >= 1 and res["steps"] >= res["iterations"]
    back = io.read_g2o(out / "optimized.g2o")
    ours = gtsam.Values()
    for k, p in zip(back.pose_ids, back.poses):
        ours.insert(int(k), gtsam.Pose2(*p))
    assert g_no_prior.error(ours) == pytest.approx(res["final_error"], rel=1e-9)
    assert (out / "graph.png").stat().st_size > 0


def test_posegraph_rejects_3d_input(tmp_path, capsys):
    # landmark (load2D) inputs are solved jointly now: tests/test_cli_posegraph.py covers them
    f3 = tmp_path / "a.g2o"
    f3.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n")
    assert main(["posegraph", str(f3), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "a.g2o:1:" in err and "3D (SE(3))" in err


# jaxslam fastslam on an Intel-raw prefix (keys, files, progress): tests/test_cli_fastslam.py
