"""Victoria Park (poses + landmarks): jaxslam ``solve_landmarks`` vs gtsam LM in one process.

Protocol: gtsam's ``load2D`` graph of ``landmark/victoria_park.txt`` (6969 poses, 151 landmarks,
6968 odometry + 3640 bearing-range factors), a prior on the first pose with sigmas (1e-3, 1e-3,
1e-4), default LM parameters (λ₀ 1e-5, relative/absolute decrease 1e-5); F without the prior.
Two starts:

1. the file's initial values (odometry chain, landmarks from first sighting; F0 5.68e7);
2. the EKF-SLAM estimate: ``jaxslam ekfslam victoria_park.txt`` (known association, run here
   in-process) — its ``trajectory.tum`` (filtered pose per pose id) and ``landmarks.csv``.

From each, gtsam LM and jaxslam LM (one compiled solve, reused: only values change), then a tight
polish (tolerances 1e-10) from each solver's own result. gtsam: one ``optimize()`` (graph and
values built outside the timing); jaxslam: compile (first call minus steady) and one steady call.

Linear system (why the landmarks are not Schur-complemented): the full system (poses and
landmarks as 3-coordinate nodes, landmark third coordinate a dummy) factorised by SuperLU with a
minimum-degree ordering, vs the pose-only Schur complement ``S = Hpp − Hpl Hll⁻¹ Hlp`` (a landmark
seen from k poses couples all k² pose pairs) factorised the same way; numbers at the EKF start.

Run: ``python -m bench.victoria_park [--data DIR]``. Writes ``bench/results/victoria_park.json``.

Latest (2026-12-20 22:54, 2 cores, no other jobs, float64; jaxslam's host solve the numba block
Cholesky). From odometry both stall in a poor local minimum: gtsam F 105330.13 (64 iterations,
11.5 s), jaxslam F 105126.37 (73 accepted of 149 steps, 2.67 s; same λ schedule, the
ill-conditioned path drifts apart by rounding). From the EKF-SLAM estimate (F 1.259e7): gtsam F
2339.2196204132 in 7 iterations (0.72 s), jaxslam F 2339.2196204123 in 7 iterations (0.114 s;
compile at most 12.8 s); tight polish: 2339.2195422484 (gtsam) and 2339.2195422483 (jaxslam),
4 iterations each (0.45 s against 0.071 s). Linear system at the EKF start (SuperLU, the
comparison's fixed tool): full (21209 unknowns, 232 k non-zeros) LU fill 430 k, factor 0.09 s;
Schur complement (20907 unknowns, 2.05 M non-zeros) fill 2.83 M, factor 0.39 s plus 0.12 s to
form: the full system is 4.3x cheaper to factorise (5.6x with the forming), so the solver keeps
the landmarks in the system. (Before the block backend, under load: gtsam 1.33 s against
jaxslam 1.22 s from the EKF start.)
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import numpy as np


def _gtsam_lm(gtsam, fg, values, prior_sigmas, tol=None):
    with_prior = gtsam.NonlinearFactorGraph(fg)
    sig = gtsam.noiseModel.Diagonal.Sigmas(np.array(prior_sigmas))
    with_prior.add(gtsam.PriorFactorPose2(0, values.atPose2(0), sig))
    params = gtsam.LevenbergMarquardtParams()
    if tol is not None:
        params.setRelativeErrorTol(tol)
        params.setAbsoluteErrorTol(tol)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(with_prior, values, params)
    res = opt.optimize()
    dt = time.perf_counter() - t0
    return {"final_error": fg.error(res), "iterations": int(opt.iterations()), "seconds": dt}, res


def _values(gtsam, g, poses, landmarks):
    v = gtsam.Values()
    for k, p in zip(g.pose_ids, np.asarray(poses)):
        v.insert(int(k), gtsam.Pose2(*p))
    for k, m in zip(g.landmark_ids, np.asarray(landmarks)):
        v.insert(gtsam.symbol("l", int(k)), gtsam.Point2(*m))
    return v


def _ours(solve, *args, **kw):
    import jax

    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve(*args, **kw))
    dt = time.perf_counter() - t0
    return sol, {
        "initial_error": float(sol.initial_error),
        "final_error": float(sol.final_error),
        "iterations": int(sol.num_accepted_steps),
        "steps": int(sol.num_steps),
        "status": int(sol.status),
        "seconds": dt,
    }


def _ekf_start(path, g):
    from jaxslam.cli._main import main as cli_main

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rc = cli_main(["ekfslam", str(path), "--out", d, "--json"])
        dt = time.perf_counter() - t0
        if rc != 0:
            raise RuntimeError(f"jaxslam ekfslam failed with exit code {rc}")
        tum = np.loadtxt(os.path.join(d, "trajectory.tum"))
        lm = np.loadtxt(os.path.join(d, "landmarks.csv"), delimiter=",", skiprows=1, ndmin=2)
    if tum.shape[0] != g.num_poses:
        raise RuntimeError(f"trajectory.tum has {tum.shape[0]} rows, expected {g.num_poses}")
    poses = np.column_stack([tum[:, 1], tum[:, 2], 2 * np.arctan2(tum[:, 6], tum[:, 7])])
    landmarks = np.array(g.landmarks)  # unseen landmarks (none here) keep the file's value
    idx = np.searchsorted(g.landmark_ids, lm[:, 0].astype(np.int64))
    landmarks[idx] = lm[:, 1:3]
    return poses, landmarks, dt


def _linear_systems(G, poses, landmarks, pattern):
    """Fill and factor times: the full system vs the pose-only Schur complement (host SciPy)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from jaxslam.graph._landmarks_solve import landmark_normal_equations

    H, _ = landmark_normal_equations(G, poses, landmarks, pattern=pattern)
    diag, off = np.asarray(H.diag), np.asarray(H.off)
    P, nl = G.num_poses, G.num_landmarks
    n = P + nl
    rows = np.concatenate([np.arange(n), pattern.rows, pattern.cols])
    cols = np.concatenate([np.arange(n), pattern.cols, pattern.rows])
    blocks = np.concatenate([diag, off, np.swapaxes(off, 1, 2)])
    # scalar COO of the block matrix
    k3 = np.arange(3)
    R = (3 * rows[:, None, None] + k3[None, :, None]) + 0 * k3[None, None, :]
    C = (3 * cols[:, None, None] + k3[None, None, :]) + 0 * k3[None, :, None]
    A = sp.csc_matrix((blocks.ravel(), (R.ravel(), C.ravel())), shape=(3 * n, 3 * n))
    A = A + sp.diags(np.where(np.arange(3 * n) >= 3 * P, (np.arange(3 * n) % 3 == 2) * 1.0, 0.0))
    A = A + sp.csc_matrix(
        (np.array([1e6, 1e6, 1e8]), (np.arange(3), np.arange(3))), shape=(3 * n, 3 * n)
    )  # the gauge prior (sigmas 1e-3, 1e-3, 1e-4)
    A = A.tocsc()
    out = {}

    def factor(M, name):
        t0 = time.perf_counter()
        lu = spla.splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})  # fmt: skip
        dt = time.perf_counter() - t0
        out[name] = {"unknowns": M.shape[0], "nnz": int(M.nnz), "fill_LU": int(lu.L.nnz + lu.U.nnz),
                     "factor_seconds": dt}  # fmt: skip

    keep = np.concatenate([np.arange(3 * P), 3 * P + (3 * np.arange(nl)[:, None] + [0, 1]).ravel()])
    Af = A[keep][:, keep]
    factor(Af, "full")
    t0 = time.perf_counter()
    pp = np.arange(3 * P)
    ll = np.arange(3 * P, 3 * P + 2 * nl)
    Hpp, Hpl, Hll = Af[pp][:, pp], Af[pp][:, ll], Af[ll][:, ll]
    Hll_inv = sp.csc_matrix(
        sp.block_diag(
            [np.linalg.inv(Hll[2 * k : 2 * k + 2, 2 * k : 2 * k + 2].toarray()) for k in range(nl)]
        )  # fmt: skip
    )
    S = (Hpp - Hpl @ Hll_inv @ Hpl.T).tocsc()
    form = time.perf_counter() - t0
    factor(S, "schur")
    out["schur"]["form_seconds"] = form
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("JAXSLAM_DATA"), type=str)
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data")
    import jax

    jax.config.update("jax_enable_x64", True)
    import gtsam
    import jax.numpy as jnp

    from bench._common import write_result
    from jaxslam import io
    from jaxslam.graph._landmarks import landmark_graph_from_io
    from jaxslam.graph._landmarks_solve import landmark_pattern, solve_landmarks
    from jaxslam.graph._solve import PRIOR_SIGMAS

    path = pathlib.Path(args.data) / "landmark" / "victoria_park.txt"
    g = io.read_load2d(path)
    G, p0, l0 = landmark_graph_from_io(g)
    fg, init = gtsam.load2D(str(path))
    t0 = time.perf_counter()
    pattern = landmark_pattern(G)
    pattern.host_direct()
    analyse = time.perf_counter() - t0
    result = {
        "sizes": {
            "poses": G.num_poses,
            "landmarks": G.num_landmarks,
            "edges": G.num_edges,
            "sightings": G.num_obs,
        },  # fmt: skip
        "pattern_analyse_seconds": analyse,
        "initial_error_gtsam": fg.error(init),
    }

    # compile once (one step), then every solve below reuses it
    t0 = time.perf_counter()
    jax.block_until_ready(solve_landmarks(G, p0, l0, pattern=pattern, max_steps=1))
    result["compile_seconds_upper_bound"] = time.perf_counter() - t0

    print("from odometry ...", flush=True)
    r_gt, _ = _gtsam_lm(gtsam, fg, init, PRIOR_SIGMAS)
    # max_steps counts every linear solve (gtsam's 100 counts outer iterations only)
    _, r_me = _ours(solve_landmarks, G, p0, l0, pattern=pattern, max_steps=500)
    result["from_odometry"] = {"gtsam": r_gt, "jaxslam": r_me}
    print(result["from_odometry"], flush=True)

    print("EKF-SLAM start ...", flush=True)
    pe, le, ekf_s = _ekf_start(path, g)
    pe, le = jnp.asarray(pe), jnp.asarray(le)
    v_ekf = _values(gtsam, g, pe, le)
    r_gt, res_gt = _gtsam_lm(gtsam, fg, v_ekf, PRIOR_SIGMAS)
    sol, r_me = _ours(solve_landmarks, G, pe, le, pattern=pattern)
    r_gt_t, _ = _gtsam_lm(gtsam, fg, res_gt, PRIOR_SIGMAS, tol=1e-10)
    _, r_me_t = _ours(solve_landmarks, G, sol.poses, sol.landmarks, pattern=pattern,
                      rtol=1e-10, atol=1e-10)  # fmt: skip
    result["from_ekf_slam"] = {
        "ekf_slam_seconds_incl_compile": ekf_s,
        "initial_error_gtsam": fg.error(v_ekf),
        "gtsam": r_gt,
        "jaxslam": r_me,
        "polish_gtsam": r_gt_t,
        "polish_jaxslam": r_me_t,
        "best_known": 2339.22,
    }
    print(result["from_ekf_slam"], flush=True)

    print("linear systems ...", flush=True)
    result["linear_system_at_ekf_start"] = _linear_systems(G, pe, le, pattern)
    print(result["linear_system_at_ekf_start"], flush=True)
    out = write_result("victoria_park", result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
