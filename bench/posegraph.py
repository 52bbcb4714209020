"""Sparse pose-graph GN / LM: jaxslam ``graph.solve_sparse`` vs gtsam, same process, float64.

Protocol (/work/shared/reference/posegraph.md): start from the file's vertices, a prior on the
first pose with variances (1e-6, 1e-6, 1e-8), default parameters (relative and absolute error
decrease 1e-5; gtsam: multifrontal Cholesky, COLAMD; jaxslam: host SuperLU with a minimum-degree
ordering computed once per pattern, ``linear="direct"``). F is reported without the prior. gtsam:
median of 3 ``optimize()`` calls (graph and values built outside the timing). jaxslam: compile
(first call minus steady) and the median of 3 steady calls of the one compiled solve, each
ending in ``block_until_ready``; the block pattern is built once outside the timing.

Host factorisation: SciPy SuperLU (the default, ``jaxslam`` keys) and, when the optional
``cholespy`` package (CHOLMOD) is importable, CHOLMOD as well (``jaxslam_cholespy`` keys), each
selected with ``JAXSLAM_HOST_SOLVER`` in this one process.

Run: ``python -m bench.posegraph [--graphs input_M3500_g2o.g2o,city10000.g2o]``. Needs
JAXSLAM_DATA (or --data). Writes ``bench/results/posegraph.json``.

Latest (2-core CPU shared with ~6 other jobs, float64, steady state; ratio = jaxslam / gtsam):
M3500 LM gtsam 244 ms (5 it) vs jaxslam 559 ms (5 it), ratio 2.3, compile 4.1 s; M3500 GN 284
vs 377 ms (1.3), compile 4.3 s; city10000 LM 1740 vs 2135 ms (1.2), compile 3.5 s; city10000 GN
1490 vs 2413 ms (1.6), compile 4.5 s. Every final F equals gtsam's (68.95744, 255.9937) and the
iteration counts match.

With the optional CHOLMOD backend (``cholespy`` 2.2.0 on PYTHONPATH, not installed in the
project venv; machine under a load average of ~20, so absolute times are ~20-30x the quiet
numbers, ratios side by side): city10000 LM gtsam 19.2 s | SuperLU 20.2 s (1.05) | CHOLMOD
12.5 s (0.65); city10000 GN 14.3 s | 15.3 s (1.07) | 9.7 s (0.68); M3500 LM 2.74 s | 2.01 s
(0.73) | 1.99 s (0.73); M3500 GN 3.82 s | 2.82 s (0.74) | 3.08 s (0.81). Same F and
iterations with both backends.
"""

from __future__ import annotations

import argparse
import os
import pathlib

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
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import gtsam

    from bench._common import time_jax, time_python, write_result
    from jaxslam import graph, io

    try:  # the optional CHOLMOD host backend (graph.sparse.solve_direct uses it if importable)
        import cholespy  # noqa: F401

        backends = ["superlu", "cholespy"]
    except ImportError:
        backends = ["superlu"]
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
            gt = {
                "final_error": float(factors.error(res)),
                "iterations": int(opt.iterations()),
                **time_python(run_gtsam, repeats=args.repeats),
            }
            fn = lambda G, p, s=solver: graph.solve_sparse(G, p, solver=s, pattern=pattern)
            rec[solver] = {"gtsam": gt}
            for backend in backends:
                os.environ["JAXSLAM_HOST_SOLVER"] = backend
                pattern.host_direct()._last = None  # no factor reused across backends
                t = time_jax(fn, G, poses0, repeats=args.repeats)
                sol = fn(G, poses0)
                js = {
                    "host_solver": backend,
                    "initial_error": float(sol.initial_error),
                    "final_error": float(sol.final_error),
                    "iterations": int(sol.num_accepted_steps),
                    "steps": int(sol.num_steps),
                    "converged": bool(sol.converged),
                    "status": int(sol.status),
                    "compile_s": t["compile_s"],
                    "steady_s": t["steady_s"],
                }
                ratio = js["steady_s"] / gt["steady_s"]
                key = "jaxslam" if backend == "superlu" else f"jaxslam_{backend}"
                rec[solver][key] = js
                rkey = "time_ratio_jaxslam_over_gtsam"
                rec[solver][rkey if backend == "superlu" else f"{rkey}_{backend}"] = ratio
                print(
                    f"{name} {solver.upper()}: gtsam F {gt['final_error']:.7g} "
                    f"({gt['iterations']} it) {1e3 * gt['steady_s']:.0f} ms | jaxslam[{backend}]"
                    f" F {js['final_error']:.7g} ({js['iterations']} it, {js['steps']} steps, "
                    f"converged {js['converged']}) {1e3 * js['steady_s']:.0f} ms, compile "
                    f"{js['compile_s']:.2f} s | ratio {ratio:.2f}",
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
