"""Scaling sweep of sparse pose-graph Gauss-Newton: time per iteration vs number of poses,
jaxslam ``graph.solve_sparse`` vs gtsam, same process, float64.

Graphs: prefixes of city10000 (the first ``n`` poses with the file's vertex values and every
edge between two of them; every prefix is connected through the odometry chain), ``n`` from
100 to 10,000. Protocol as ``bench/posegraph.py``: start from the file's vertices, a prior on
pose 0 with variances (1e-6, 1e-6, 1e-8), GN with default tolerances (1e-5 relative/absolute
decrease). Time per iteration = the median steady solve time / the number of linear solves
(jaxslam ``num_steps``; gtsam ``iterations()`` — both count every linearise + solve); jaxslam
compile time is reported apart. The block pattern is built outside the timing. jaxslam's
linear solver is the host direct solve (``linear="direct"``, the default; the numba block
Cholesky where the ``fast`` extra is installed, else CHOLMOD or SuperLU).

Run: ``python -m bench.posegraph_scaling [--sizes 100,300,1000,3000,10000]``. Needs JAXSLAM_DATA
(or --data). Writes ``bench/results/posegraph_scaling.json``.

Latest (2026-12-20 22:52, 2 cores, no other jobs, the numba block Cholesky; ms per iteration,
gtsam vs jaxslam, ratio jaxslam/gtsam): n=100: 0.65 vs 1.73 (2.66; jaxslam's floor is a host
callback and a while-loop step); n=300: 1.76 vs 1.76 (1.00); n=1000: 8.77 vs 2.81 (0.32);
n=3000: 41.3 vs 6.85 (0.17); n=10000: 183 vs 65.9 (0.36). Same final F at every size; compile
2.6-5.8 s (the block Cholesky's symbolic analysis included: 2.9 s at 10,000 poses in this run,
0.9 s since it is vectorised).
"""

from __future__ import annotations

import argparse
import os
import pathlib


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,300,1000,3000,10000", type=str)
    ap.add_argument("--graph", default="city10000.g2o", type=str)
    ap.add_argument("--data", default=os.environ.get("JAXSLAM_DATA", ""))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import gtsam

    from bench._common import time_jax, time_python, write_result
    from bench.posegraph_batch import _gtsam_graph
    from jaxslam import graph, io

    full = io.read_g2o(pathlib.Path(args.data) / "posegraph" / args.graph)
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        n = min(n, full.num_poses)
        keep = (full.i < n) & (full.j < n)
        g = io.PoseGraph2D(
            pose_ids=full.pose_ids[:n],
            poses=full.poses[:n],
            i=full.i[keep],
            j=full.j[keep],
            z=full.z[keep],
            info=full.info[keep],
        )
        G, poses0 = graph.from_io(g)
        pattern = graph.sparse.BlockPattern(g.i, g.j, n)
        factors, with_prior = _gtsam_graph(gtsam, g.i, g.j, g.z, g.info, g.poses[0])
        initial = gtsam.Values()
        for k, p in enumerate(g.poses):
            initial.insert(k, gtsam.Pose2(*p))
        run_gtsam = lambda: gtsam.GaussNewtonOptimizer(
            with_prior, initial, gtsam.GaussNewtonParams()
        ).optimize()
        opt = gtsam.GaussNewtonOptimizer(with_prior, initial, gtsam.GaussNewtonParams())
        res = opt.optimize()
        it_gt = max(int(opt.iterations()), 1)
        t_gt = time_python(run_gtsam, repeats=args.repeats)
        fn = lambda G, p: graph.solve_sparse(G, p, solver="gn", pattern=pattern)
        t_js = time_jax(fn, G, poses0, repeats=args.repeats)
        sol = fn(G, poses0)
        steps = max(int(sol.num_steps), 1)
        row = {
            "num_poses": n,
            "num_edges": int(keep.sum()),
            "gtsam": {
                "iterations": it_gt,
                "final_error": float(factors.error(res)),
                "steady_s": t_gt["steady_s"],
                "per_iteration_s": t_gt["steady_s"] / it_gt,
            },
            "jaxslam": {
                "steps": steps,
                "final_error": float(sol.final_error),
                "converged": bool(sol.converged),
                "compile_s": t_js["compile_s"],
                "steady_s": t_js["steady_s"],
                "per_iteration_s": t_js["steady_s"] / steps,
            },
        }
        row["per_iteration_ratio_jaxslam_over_gtsam"] = (
            row["jaxslam"]["per_iteration_s"] / row["gtsam"]["per_iteration_s"]
        )
        rows.append(row)
        print(
            f"n={n:5d} E={row['num_edges']:5d}: gtsam {1e3 * row['gtsam']['per_iteration_s']:.2f}"
            f" ms/it ({it_gt} it, F {row['gtsam']['final_error']:.6g}) | jaxslam "
            f"{1e3 * row['jaxslam']['per_iteration_s']:.2f} ms/it ({steps} steps, F "
            f"{row['jaxslam']['final_error']:.6g}, compile {t_js['compile_s']:.1f} s) | ratio "
            f"{row['per_iteration_ratio_jaxslam_over_gtsam']:.2f}",
            flush=True,
        )
    path = write_result(
        "posegraph_scaling", {"graph": args.graph, "sizes": rows, "repeats": args.repeats}
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
