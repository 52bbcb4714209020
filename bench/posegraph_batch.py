"""Batched sparse pose-graph LM: one ``jax.vmap`` of ``graph.solve_sparse`` over perturbed copies
of a real graph vs the same number of sequential gtsam LM solves, same process, float64.

Each copy has the file's topology (one shared :class:`graph.sparse.BlockPattern`) and its
measurements perturbed with seeded noise drawn from the edges' own covariances,
``z_b = z + L⁻¹ ε_b`` (``ε_b ~ N(0, I)``, ``L`` the square-root information), θ wrapped; every
copy starts from the file's vertices with gtsam's protocol (prior on pose 0, variances
(1e-6, 1e-6, 1e-8), default LM parameters). gtsam: the copies' factor graphs are built outside
the timing; one timed run is 64 ``LevenbergMarquardtOptimizer(...).optimize()`` calls in a loop.
jaxslam: ``jax.jit(jax.vmap(solve_sparse))`` with the direct solver; under vmap the host receives
the whole batch each iteration and factorises it with a block Cholesky vectorised across the
batch on the pattern's shared symbolic analysis (see ``graph.sparse.solve_direct``), compiled
with numba when it is installed (the ``fast`` extra), else NumPy; both are timed (the host
switches on ``JAXSLAM_BLOCK_CHOLESKY`` at every call, so one compiled solve serves both).
``--repeats`` rounds, each gtsam then jaxslam with either host backend; the least time of each
(medians kept too). ``host_block_cholesky_s``: the time spent in the host's batched
factorisations and solves during the least-time call. Compile: the first call minus the least.
Accuracy: each copy's final F vs gtsam's on the same copy.

Run: ``python -m bench.posegraph_batch [--graphs FR079_P_toro.g2o,CSAIL_P_toro.g2o] [--batch 64]``.
Needs JAXSLAM_DATA (or --data). Writes ``bench/results/posegraph_batch.json``.

Latest (2026-12-20 22:56, the JSON; 2-core CPU, no other jobs; 5 interleaved rounds), 64 copies,
float64: FR079 gtsam 3.23 s sequential vs jaxslam 0.275 s with the numba block Cholesky (11.8x;
host 49 ms) and 0.77 s with the NumPy one (4.2x); CSAIL 3.91 s vs 0.332 s (11.8x; host 57 ms) and
1.07 s (3.7x); compile 6.9 / 5.3 s; 64/64 converged, per-copy F equal to gtsam's to 2.5e-8
(FR079) and 2.7e-7 (CSAIL) relative. Two runs before it: 22:27 9.7x / 14.3x (gtsam 3.08 / 5.06
s), 22:48 9.6x / 7.6x (gtsam 2.43 / 2.39 s): gtsam's time moved 2x between runs, jaxslam's
by ±11% (FR079, 0.255-0.317 s) and ±6% (CSAIL, 0.314-0.353 s), so the goal (>= 10x) is met in 3
of 6. Since 16:53: the host skips the
members that have stopped (CSAIL's copies take 4-7 steps: the loop runs 7 for the batch), and
factorises the rest in chunks of about 4 MB of factor storage (L3-resident; FR079, 64 systems on
2 threads: 6-9 ms against 11-12 ms). Where the time goes (FR079, 4 LM steps, 0.215 s in a
profile): the host about 10 ms per step for the 64 systems, the rest in XLA: the edge Jacobians
(one fusion, 6 ms per step), the normal equations' batched 3x3 products and gathers. Tried and
not kept: other forms of the Jacobians (reverse mode, jax.linearize, an optimisation barrier on
the primal values, a chain through between(x_i, x_j), six jvps): none faster; elementwise
products instead of the 3x3 dots: 2x slower; compacting the batch as members stop (a custom_vmap
rule running the loop on B, then B/2, then B/4 members): 0-16% faster but the compile doubled
(11-15 s). Earlier, the same day at 16:53: 9.1x / 8.7x (host 50 / 85 ms); with the normal
equations assembled by ``segment_sum`` (XLA:CPU scatters; now gathers, ``_static_segment_sum``):
2.7x / 2.6x. A JAX block Cholesky (the same level schedule, gathers and scatter-adds unrolled per
level) was tried and was slower (0.31 s to factorise, after 15-35 s of compilation).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import time

import numpy as np


def _gtsam_graph(gtsam, i, j, z, info, pose0):
    g = gtsam.NonlinearFactorGraph()
    for a, b, zz, inf in zip(i, j, z, info):
        g.add(
            gtsam.BetweenFactorPose2(
                int(a), int(b), gtsam.Pose2(*zz), gtsam.noiseModel.Gaussian.Information(inf)
            )
        )
    with_prior = gtsam.NonlinearFactorGraph(g)
    sig = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    with_prior.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*pose0), sig))
    return g, with_prior


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graphs", default="FR079_P_toro.g2o,CSAIL_P_toro.g2o", type=str)
    ap.add_argument("--data", default=os.environ.get("JAXSLAM_DATA", ""))
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import gtsam
    import jax.numpy as jnp

    from bench._common import write_result
    from jaxslam import geometry, graph, io
    from jaxslam.graph import _block_kernels

    env_saved = os.environ.get("JAXSLAM_BLOCK_CHOLESKY", "")

    out = {}
    B = args.batch
    for name in args.graphs.split(","):
        path = pathlib.Path(args.data) / "posegraph" / name
        gf = io.read_g2o(path)
        G, poses0 = graph.from_io(gf)
        pattern = graph.sparse.BlockPattern(gf.i, gf.j, G.num_poses)
        rng = np.random.default_rng(args.seed)
        eps = rng.normal(size=(B,) + gf.z.shape)
        Linv = np.linalg.inv(np.asarray(gf.sqrt_info))
        zs = gf.z[None] + np.einsum("eij,bej->bei", Linv, eps)
        zs[..., 2] = np.asarray(geometry.wrap_angle(jnp.asarray(zs[..., 2])))
        graphs = jax.vmap(lambda z: eqx.tree_at(lambda t: t.z, G, z))(jnp.asarray(zs))
        starts = jnp.broadcast_to(poses0, (B,) + poses0.shape)

        # gtsam: B sequential LM solves
        problems = [_gtsam_graph(gtsam, gf.i, gf.j, zs[b], gf.info, gf.poses[0]) for b in range(B)]
        initial = gtsam.Values()
        for k, p in enumerate(gf.poses):
            initial.insert(k, gtsam.Pose2(*p))

        def run_gtsam():
            return [
                gtsam.LevenbergMarquardtOptimizer(
                    wp, initial, gtsam.LevenbergMarquardtParams()
                ).optimize()
                for _, wp in problems
            ]

        results = run_gtsam()
        F_gt = np.array([float(g.error(r)) for (g, _), r in zip(problems, results)])

        solve = jax.jit(jax.vmap(lambda g, p: graph.solve_sparse(g, p, pattern=pattern)))
        t0 = time.perf_counter()
        sol = jax.block_until_ready(solve(graphs, starts))
        first = time.perf_counter() - t0
        F_js = np.asarray(sol.final_error)
        rel = np.abs(F_js - F_gt) / F_gt

        # the host's batched block Cholesky, timed inside the callback (bench instrumentation)
        sym = pattern.block_cholesky()
        host_s = [0.0]
        inner = sym.solve_batch

        def timed_solve_batch(*a):
            t = time.perf_counter()
            out = inner(*a)
            host_s[0] += time.perf_counter() - t
            return out

        sym.solve_batch = timed_solve_batch
        backends = ["compiled", "numpy"] if _block_kernels.available() else ["numpy"]
        wall = {k: [] for k in ["gtsam", *backends]}
        host = {k: [] for k in backends}
        for _ in range(args.repeats):  # interleaved rounds; least time of each
            t0 = time.perf_counter()
            run_gtsam()
            wall["gtsam"].append(time.perf_counter() - t0)
            for k in backends:
                os.environ["JAXSLAM_BLOCK_CHOLESKY"] = "numpy" if k == "numpy" else ""
                host_s[0] = 0.0
                t0 = time.perf_counter()
                jax.block_until_ready(solve(graphs, starts))
                wall[k].append(time.perf_counter() - t0)
                host[k].append(host_s[0])
        os.environ["JAXSLAM_BLOCK_CHOLESKY"] = env_saved
        del sym.solve_batch
        t_gt = min(wall["gtsam"])
        js = {
            k: {
                "steady_s": min(wall[k]),
                "median_s": statistics.median(wall[k]),
                "host_block_cholesky_s": host[k][int(np.argmin(wall[k]))],
            }
            for k in backends
        }
        best = js[backends[0]]
        ratio = t_gt / best["steady_s"]
        rec = {
            "num_poses": G.num_poses,
            "num_edges": G.num_edges,
            "batch": B,
            "block_cholesky_levels": sym.num_levels,
            "gtsam": {
                "steady_s": t_gt,
                "median_s": statistics.median(wall["gtsam"]),
                "final_error_mean": float(F_gt.mean()),
            },
            "jaxslam": {
                "steady_s": best["steady_s"],
                "first_call_s": first,
                "compile_s": max(first - best["steady_s"], 0.0),
                "host_backend": backends[0],
                "by_host_backend": js,
                "final_error_mean": float(F_js.mean()),
                "converged": int(np.sum(np.asarray(sol.converged))),
                "iterations_max": int(np.max(np.asarray(sol.num_accepted_steps))),
                "steps_max": int(np.max(np.asarray(sol.num_steps))),
            },
            "final_error_max_rel_diff": float(rel.max()),
            "speedup_gtsam_over_jaxslam": ratio,
            "speedup_by_host_backend": {k: t_gt / v["steady_s"] for k, v in js.items()},
        }
        out[name] = rec
        per = ", ".join(
            f"{k} {1e3 * v['steady_s']:.0f} ms (host {1e3 * v['host_block_cholesky_s']:.0f} ms, "
            f"{t_gt / v['steady_s']:.1f}x)"
            for k, v in js.items()
        )
        print(
            f"{name} x{B}: gtsam {1e3 * t_gt:.0f} ms sequential | jaxslam vmap {per}; compile "
            f"{rec['jaxslam']['compile_s']:.1f} s, {rec['jaxslam']['converged']}/{B} converged | "
            f"F mean {F_gt.mean():.6g} vs {F_js.mean():.6g}, max rel diff {rel.max():.1e}",
            flush=True,
        )
    path = write_result("posegraph_batch", {"graphs": out, "repeats": args.repeats})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
