"""``jaxslam demo``: one figure per estimator (dead reckoning, EKF localization, EKF-SLAM,
pose-graph LM, grid FastSLAM) and the JSON numbers, checked against independent oracles."""

import json

import gtsam
import jax.random as jr
import numpy as np
import pytest

from jaxslam import sim
from jaxslam.cli import main
from jaxslam.cli._demo import _loop_closures

SEED = 3
FIGURES = [
    "dead_reckoning.png",
    "uncertainty.png",
    "ekf_localization.png",
    "ekf_slam.png",
    "pose_graph.png",
    "fastslam.png",
]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One default-length demo run (150 steps: a full lap, so loop closures exist)."""
    out = tmp_path_factory.mktemp("demo") / "d"
    import contextlib
    import io as _io

    stdout, stderr = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(["demo", "--out", str(out), "--seed", str(SEED), "--json"])
    assert rc == 0, stderr.getvalue()
    lines = [l for l in stdout.getvalue().splitlines() if l.strip()]
    return out, json.loads(lines[-1]), stderr.getvalue()


@pytest.fixture(scope="module")
def landmark_run():
    """The demo's landmark run, re-simulated from its documented key."""
    return sim.simulate(sim.default_landmark_config(), key=jr.key(SEED))


def _chain(x0, increments):
    """Dead reckoning by plain NumPy composition (the oracle of the odometry chain)."""
    x, out = np.asarray(x0, float), []
    for u in np.asarray(increments):
        c, s = np.cos(x[2]), np.sin(x[2])
        x = np.array([x[0] + c * u[0] - s * u[1], x[1] + s * u[0] + c * u[1], x[2] + u[2]])
        out.append(x)
    return np.stack(out)


def test_demo_writes_one_figure_per_estimator(demo):
    out, res, err = demo
    assert res["figures"] == FIGURES
    for name in FIGURES:
        p = out / name
        assert p.is_file() and p.stat().st_size > 10_000, name
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "demo:" in err  # progress on stderr
    assert res["steps"] == 150 and res["seed"] == SEED
    assert res["seconds"] > 0 and res["compile_seconds"] > 0
    # the EKF on the known map must beat dead reckoning, and smoothing must not hurt
    assert res["ate_ekf_localization_m"] < res["ate_dead_reckoning_m"]
    assert res["ate_rts_smoothed_m"] <= res["ate_ekf_localization_m"] * 1.05
    assert res["final_sigma_xy_m"] > 0


def test_demo_ekf_slam_beats_dead_reckoning(demo, landmark_run):
    _, res, _ = demo
    run = landmark_run
    truth = np.asarray(run.poses)
    dr = np.concatenate([truth[:1], _chain(truth[0], run.odometry)])
    ate_dr = np.sqrt(np.mean(np.sum((dr[:, :2] - truth[:, :2]) ** 2, axis=1)))
    assert res["ate_dead_reckoning_m"] == pytest.approx(ate_dr, rel=1e-9)
    err = np.linalg.norm(dr[-1, :2] - truth[-1, :2])  # the end error of the same chain
    assert res["final_position_error_m"] == pytest.approx(err, rel=1e-9)
    assert res["ate_ekf_slam_m"] < 0.6 * ate_dr
    assert res["ekf_slam_landmarks"] == 16  # one lap sees the whole 4 x 4 grid
    assert res["landmark_rmse_ekf_slam_m"] < 0.3
    assert 1.0 < res["ekf_slam_nis_mean"] < 3.5  # 2 when consistent (known, correct noise)


def test_demo_pose_graph_matches_gtsam(demo, landmark_run):
    """Rebuild the demo's graph (odometry + its loop closures) and optimise it with gtsam."""
    _, res, _ = demo
    run = landmark_run
    truth, Q = np.asarray(run.poses), np.asarray(run.odometry_cov)
    li, lj, lz = _loop_closures(truth, Q, jr.fold_in(jr.key(SEED), 1))
    assert res["pose_graph_loop_closures"] == li.size > 0
    T = truth.shape[0] - 1
    g = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Gaussian.Covariance(Q)
    edges = [(k, k + 1, u) for k, u in enumerate(np.asarray(run.odometry))]
    edges += list(zip(li.tolist(), lj.tolist(), lz))
    for a, b, z in edges:
        g.add(gtsam.BetweenFactorPose2(a, b, gtsam.Pose2(*map(float, z)), noise))
    init = gtsam.Values()
    for k, p in enumerate(np.concatenate([truth[:1], _chain(truth[0], run.odometry)])):
        init.insert(k, gtsam.Pose2(*map(float, p)))
    assert res["pose_graph_initial_error"] == pytest.approx(g.error(init), rel=1e-6)
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))
    g.add(gtsam.PriorFactorPose2(0, init.atPose2(0), prior))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    sol = gtsam.LevenbergMarquardtOptimizer(g, init, params).optimize()
    g_noprior = gtsam.NonlinearFactorGraph()
    for k in range(g.size() - 1):
        g_noprior.add(g.at(k))
    F_star = g_noprior.error(sol)
    assert res["pose_graph_converged"]
    assert res["pose_graph_final_error"] <= F_star * (1 + 1e-4)
    assert res["pose_graph_final_error"] >= F_star * (1 - 1e-4)
    assert res["ate_pose_graph_m"] < 0.75 * res["ate_pose_graph_initial_m"]
    assert res["ate_pose_graph_initial_m"] == pytest.approx(res["ate_dead_reckoning_m"], rel=1e-9)
    assert T == res["steps"]


def test_demo_fastslam_beats_odometry(demo):
    _, res, _ = demo
    run = sim.simulate_laser_run(sim.default_laser_config(), key=jr.fold_in(jr.key(SEED), 2))
    truth = np.asarray(run.poses[1:])
    odo = _chain(run.poses[0], run.odometry)
    ate_odo = np.sqrt(np.mean(np.sum((odo[:, :2] - truth[:, :2]) ** 2, axis=1)))
    assert res["ate_fastslam_odometry_m"] == pytest.approx(ate_odo, rel=1e-6)
    assert res["fastslam_scans"] == 200 and res["fastslam_map_fits"]
    assert res["ate_fastslam_m"] < ate_odo
