"""Sparse pose-graph GN / LM: jaxslam ``graph.solve_sparse`` vs gtsam, same process, float64.

Protocol (/work/shared/reference/posegraph.md): start from the file's vertices, a prior on the
first pose with variances (1e-6, 1e-6, 1e-8), default parameters (relative and absolute error
decrease 1e-5; gtsam: multifrontal Cholesky, COLAMD; jaxslam: ``linear="direct"``, the host
sparse factorisation with its ordering computed once per pattern). F is reported without the
prior.
Timing: the graph, gtsam's values and the block pattern are built outside it; after the first
calls (jaxslam's compile: its first call minus its median), ``--repeats`` interleaved rounds of
one gtsam ``optimize()`` and one jaxslam solve per host backend, each ending in
``block_until_ready``; each figure is the least wall time over the rounds (``steady_s``; the
median is kept as ``median_s``), and the host factor cache is cleared before every call.

Host factorisation, selected with ``JAXSLAM_HOST_SOLVER`` in this one process: SciPy SuperLU
(``jaxslam`` keys) and, where the ``fast`` extra is installed, CHOLMOD (``jaxslam_cholespy``
keys) and the numba block Cholesky (``jaxslam_block`` keys), which is what ``graph.solve_sparse``
uses by default when numba is importable.

Latest (2026-12-21 03:55, the JSON; 2 cores, 5 interleaved rounds; ratio = jaxslam time / gtsam
time): M3500 LM gtsam 210 ms vs block Cholesky 36 ms (0.17) / CHOLMOD 124 ms (0.59) / SuperLU 146 ms
(0.69), GN 105 vs 24 (0.23); city10000 LM 765 vs 231 (0.30) / 697 (0.91) / 1041 (1.36), GN 622 vs
210 (0.34); compile (the default backend's first call, the pattern's symbolic analysis included) 2.6
/ 2.2 s (LM), 1.9 / 1.3 s (GN). Since 2026-12-21 ~03:00, with numba installed, the loop hands the
edges' residuals and Jacobian blocks to the host callback, which sums the normal equations as it
builds the factorisation (``graph._edge_solve``; unpacked into the pattern's layout for CHOLMOD and
SuperLU), and the whitening ``L·e`` is written by columns. Two earlier runs that session (03:17,
with a NumPy assembly for CHOLMOD and SuperLU, and 03:26): block Cholesky 0.23 / 0.16 (M3500) and
0.28 / 0.29 (city10000); CHOLMOD 0.98 / 1.55 and 0.96 / 1.33, SuperLU 0.99 / 1.39 and 1.22 / 1.40
(the host-only backends moved with the machine; in one process CHOLMOD's factorisation took about 20
ms of M3500's 21-28 ms host step, the assembly and its unpacking 1.3 ms). Earlier that day (01:02,
the normal equations in XLA): 0.14 / 0.31 with the block Cholesky, CHOLMOD 0.58 / 0.90, SuperLU 0.51
/ 1.23, compile 4.4 / 4.3 s. Four runs the day before (2026-12-20 23:17, 23:04, 22:50, 22:26): M3500
LM 0.20 / 0.23 / 0.20 / 0.22, city10000 LM 0.33 / 0.34 / 0.24 / 0.44 with the block Cholesky. Every
final F equals gtsam's (68.95744, 255.9937) and the iteration counts match; the rows differ only in
the host factorisation. Before the block backend (2026-12-20 15:43, CHOLMOD the default): M3500 LM
0.80, city10000 LM 1.07.

Run: ``python -m bench.posegraph [--graphs input_M3500_g2o.g2o,city10000.g2o]``. Needs
JAXSLAM_DATA (or --data). Writes ``bench/results/posegraph.json``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import time

import numpy as np


def _gtsam_problem(gtsam, path):
    g, initial = gtsam.readG2o(str(path), False)
    with_prior = gtsam.NonlinearFactorGraph(g)
    sig = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    with_prior.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), sig))
    return g, with_prior, initial


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graphs", default="input_M3500_g2o.g2o,city10000.g2o", type=str)
    ap.add_argument("--data", default=os.environ.get("JAXSLAM_DATA", ""))
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds")
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import gtsam

    from bench._common import write_result
    from jaxslam import graph, io
    from jaxslam.graph import _block_kernels, _sparse

    # the host factorisations of single systems (JAXSLAM_HOST_SOLVER): SciPy SuperLU always;
    # CHOLMOD (cholespy) and the numba block Cholesky where the `fast` extra is installed
    backends = ["superlu"]
    if _sparse._cholespy() is not None:
        backends.append("cholespy")
    if _block_kernels.available():
        backends.append("block")
    # the default first: its first call is the one timed as the compile (and pays the pattern's
    # symbolic analysis)
    default = os.environ.get("JAXSLAM_HOST_SOLVER") or _sparse._host_solver()
    backends.sort(key=lambda b: b != default)
    previous = os.environ.get("JAXSLAM_HOST_SOLVER")
    out = {}
    for name in args.graphs.split(","):
        path = pathlib.Path(args.data) / "posegraph" / name
        g_file = io.read_g2o(path)
        G, poses0 = graph.from_io(g_file)
        pattern = graph.sparse.BlockPattern(g_file.i, g_file.j, G.num_poses)
        factors, with_prior, initial = _gtsam_problem(gtsam, path)
        rec = {"num_poses": G.num_poses, "num_edges": G.num_edges}
        for solver in ("lm", "gn"):
            if solver == "lm":
                run_gtsam = lambda: gtsam.LevenbergMarquardtOptimizer(
                    with_prior, initial, gtsam.LevenbergMarquardtParams()
                ).optimize()
                opt = gtsam.LevenbergMarquardtOptimizer(
                    with_prior, initial, gtsam.LevenbergMarquardtParams()
                )
            else:
                run_gtsam = lambda: gtsam.GaussNewtonOptimizer(
                    with_prior, initial, gtsam.GaussNewtonParams()
                ).optimize()
                opt = gtsam.GaussNewtonOptimizer(with_prior, initial, gtsam.GaussNewtonParams())
            res = opt.optimize()
            gt = {"final_error": float(factors.error(res)), "iterations": int(opt.iterations())}
            fn = jax.jit(lambda G, p, s=solver: graph.solve_sparse(G, p, solver=s, pattern=pattern))

            def run_jax(backend):
                os.environ["JAXSLAM_HOST_SOLVER"] = backend
                pattern.host_direct()._last = None  # no factor reused across calls or backends
                return jax.block_until_ready(fn(G, poses0))

            # one first call (the compile, timed), a gtsam warm-up, then interleaved
            # rounds: gtsam, then each backend, so that all are exposed to the same drift
            t0 = time.perf_counter()
            run_jax(backends[0])
            first = time.perf_counter() - t0
            run_gtsam()
            wall = {k: [] for k in ["gtsam", *backends]}
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                run_gtsam()
                wall["gtsam"].append(time.perf_counter() - t0)
                for backend in backends:
                    t0 = time.perf_counter()
                    run_jax(backend)
                    wall[backend].append(time.perf_counter() - t0)
            tm = lambda k: {"steady_s": min(wall[k]), "median_s": statistics.median(wall[k])}
            gt.update(tm("gtsam"))
            rec[solver] = {"gtsam": gt}
            for backend in backends:
                sol = run_jax(backend)
                js = {
                    "host_solver": backend,
                    "initial_error": float(sol.initial_error),
                    "final_error": float(sol.final_error),
                    "iterations": int(sol.num_accepted_steps),
                    "steps": int(sol.num_steps),
                    "converged": bool(sol.converged),
                    "status": int(sol.status),
                    **tm(backend),
                }
                if backend == backends[0]:
                    js["compile_s"] = max(first - js["median_s"], 0.0)
                ratio = js["steady_s"] / gt["steady_s"]
                key = "jaxslam" if backend == "superlu" else f"jaxslam_{backend}"
                rec[solver][key] = js
                rkey = "time_ratio_jaxslam_over_gtsam"
                rec[solver][rkey if backend == "superlu" else f"{rkey}_{backend}"] = ratio
                print(
                    f"{name} {solver.upper()}: gtsam F {gt['final_error']:.7g} "
                    f"({gt['iterations']} it) {1e3 * gt['steady_s']:.0f} ms | jaxslam[{backend}]"
                    f" F {js['final_error']:.7g} ({js['iterations']} it, {js['steps']} steps, "
                    f"converged {js['converged']}) {1e3 * js['steady_s']:.0f} ms | ratio "
                    f"{ratio:.2f}",
                    flush=True,
                )
        out[name] = rec
    if previous is None:
        os.environ.pop("JAXSLAM_HOST_SOLVER", None)
    else:
        os.environ["JAXSLAM_HOST_SOLVER"] = previous
    path = write_result(
        "posegraph", {"graphs": out, "repeats": args.repeats, "host_solvers": backends}
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
