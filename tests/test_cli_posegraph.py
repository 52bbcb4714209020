"""``jaxslam posegraph --robust``: the robust optimum of a ring with outlier loop closures against
gtsam LM with the same ``noiseModel.Robust(Huber)`` factors, per-step progress on stderr,
``--quiet``, and bad ``--robust`` specs (exit 2)."""

import json
import re

import numpy as np
import pytest
from test_graph_robust import SIGMAS, K, _gtsam_robust, _ring

from jaxslam import graph
from jaxslam.cli import main


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def ring_file(tmp_path_factory):
    """The outlier ring of test_graph_robust as a g2o file (full precision)."""
    G, poses0, _ = _ring()
    info = np.diag(1.0 / SIGMAS**2)
    lines = [f"VERTEX_SE2 {k} {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}" for k, p in enumerate(poses0)]
    iu = [info[a, b] for a, b in zip(*np.triu_indices(3), strict=True)]
    for i, j, z in zip(np.asarray(G.i), np.asarray(G.j), np.asarray(G.z), strict=True):
        vals = " ".join(f"{v:.17g}" for v in (*z, *iu))
        lines.append(f"EDGE_SE2 {i} {j} {vals}")
    path = tmp_path_factory.mktemp("ring") / "ring.g2o"
    path.write_text("\n".join(lines) + "\n")
    return path, G, poses0


STEP = re.compile(
    r"^posegraph: step (\d+) iteration (\d+) cost (\S+) \(trial (\S+)\) lambda (\S+) "
    r"(accepted|rejected)$"
)


def test_posegraph_robust_matches_gtsam_and_logs_steps(ring_file, tmp_path, capsys):
    path, G, poses0 = ring_file
    out = tmp_path / "o"
    rc = main(["posegraph", str(path), "--out", str(out), "--json", "--robust", f"huber:{K}"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = _last_json(cap.out)
    # every existing key is still there, plus the robust ones
    for key in ("initial_error", "init_error", "final_error", "iterations", "steps", "converged",
                "compile_seconds", "solve_seconds", "chi2", "status"):  # fmt: skip
        assert key in res
    assert res["robust"] == f"huber:{K:g}"
    assert res["converged"]
    rho_gtsam, _ = _gtsam_robust(G, poses0, graph.Robust("huber", K))
    # default tolerances (gtsam's 1e-5 relative decrease): within 1e-4 of gtsam's tight optimum
    assert rho_gtsam * (1 - 1e-9) <= res["final_robust_cost"] <= rho_gtsam * (1 + 1e-4)
    assert res["init_robust_cost"] > res["final_robust_cost"]
    # Huber: ρ(e) ≤ e²/2, so the robust cost is below F at the same poses
    assert res["final_error"] > res["final_robust_cost"]
    # one stderr line per solver step, counting up, accepted ones numbering the iterations
    steps = [STEP.match(ln) for ln in cap.err.splitlines() if ln.startswith("posegraph: step ")]
    assert steps and all(steps), cap.err
    assert [int(m.group(1)) for m in steps] == list(range(1, res["steps"] + 1))
    assert int(steps[-1].group(2)) == res["iterations"]
    assert sum(m.group(6) == "accepted" for m in steps) == res["iterations"]
    costs = [float(m.group(3)) for m in steps]
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))  # accepted steps descend
    assert "huber:3" in cap.err

    # --quiet: nothing on stderr, same answer (same compiled solve)
    rc = main(["posegraph", str(path), "--out", str(tmp_path / "q"), "--json", "--quiet",
               "--robust", f"huber:{K}"])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 0 and cap.err == ""
    assert _last_json(cap.out)["final_robust_cost"] == res["final_robust_cost"]


@pytest.mark.parametrize(
    "spec, msg",
    [
        ("tukey:1", "unknown kind"),
        ("huber", "KIND:THRESHOLD"),
        ("huber:0", "> 0"),
        ("cauchy:x", "not a number"),
    ],
)
def test_posegraph_bad_robust_spec_is_a_usage_error(ring_file, tmp_path, capsys, spec, msg):
    path, _, _ = ring_file
    rc = main(["posegraph", str(path), "--out", str(tmp_path / "o"), "--robust", spec])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--robust" in err and msg in err and spec in err


@pytest.fixture(scope="module")
def landmark_run(tmp_path_factory):
    """One simulated load2D run (``jaxslam simulate --steps 40``, odometry + bearing-range
    sightings), shared by the landmark tests below (each CLI simulate call compiles anew)."""
    sim_out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(sim_out), "--steps", "40", "--quiet"]) == 0
    return sim_out / "run.txt"


def test_posegraph_with_landmarks_matches_gtsam(landmark_run, tmp_path, capsys):
    """A simulated load2D run (odometry + bearing-range sightings): joint LM over poses and
    landmarks from the file's start and from the EKF-SLAM estimate, against gtsam LM."""
    import gtsam

    from jaxslam import io

    run = landmark_run
    capsys.readouterr()
    results = {}
    for init in ("odometry", "ekfslam"):
        out = tmp_path / init
        quiet = ["--quiet"] if init == "ekfslam" else []
        rc = main(["posegraph", str(run), "--out", str(out), "--json", "--init", init, *quiet])
        cap = capsys.readouterr()
        assert rc == 0, cap.err
        results[init] = res = _last_json(cap.out)
        assert res["landmarks"] > 0 and res["sightings"] > 0 and res["converged"]
        assert res["final_error"] < res["init_error"]
        if not quiet:  # one stderr line per step of the joint solve, as for pose graphs
            lines = cap.err.splitlines()
            steps = [STEP.match(ln) for ln in lines if ln.startswith("posegraph: step ")]
            assert steps and all(steps), cap.err
            assert [int(m.group(1)) for m in steps] == list(range(1, res["steps"] + 1))
            assert int(steps[-1].group(2)) == res["iterations"]
            assert sum(m.group(6) == "accepted" for m in steps) == res["iterations"]
        back = io.read_g2o(out / "optimized.g2o")  # vertices + pose-pose edges
        assert back.num_poses == res["poses"] and back.num_landmarks == res["landmarks"]
    # gtsam: load2D graph, prior on the first pose as the solver's gauge, LM from the file start
    fg, values = gtsam.load2D(str(run))
    fg.add(gtsam.PriorFactorPose2(0, values.atPose2(0), gtsam.noiseModel.Diagonal.Sigmas(
        np.array([1e-3, 1e-3, 1e-4]))))  # fmt: skip
    assert results["odometry"]["initial_error"] == pytest.approx(
        fg.error(values), rel=1e-9
    )  # the prior is zero at the file's values
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params).optimize()
    f_gtsam = fg.error(opt)
    for init in ("odometry", "ekfslam"):
        assert results[init]["final_error"] == pytest.approx(f_gtsam, rel=1e-4)


def test_posegraph_landmark_options_errors_and_robust(ring_file, landmark_run, tmp_path, capsys):
    assert main(["posegraph", str(ring_file[0]), "--out", str(tmp_path / "c"), "--init",
                 "ekfslam"]) == 2  # fmt: skip
    assert "needs landmark sightings" in capsys.readouterr().err
    run = str(landmark_run)
    assert main(["posegraph", run, "--out", str(tmp_path / "a"), "--init", "lago"]) == 2
    assert "--init lago applies to pose-only graphs" in capsys.readouterr().err
    # --robust on a landmark file: the kernel on every edge and sighting (solve_landmarks's
    # robust=, checked against gtsam in test_graph_landmarks), reported as for pose graphs
    rc = main(["posegraph", run, "--out", str(tmp_path / "b"), "--json", "--robust", "huber:1"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = _last_json(cap.out)
    assert res["robust"] == "huber:1" and res["converged"]
    assert res["final_robust_cost"] < res["init_robust_cost"]
    assert res["final_robust_cost"] < res["final_error"]  # Huber: ρ(e) ≤ e²/2
    assert "robust kernel huber:1 on every edge and sighting" in cap.err
