"""Batched sparse pose-graph LM: one ``jax.vmap`` of ``graph.solve_sparse`` over perturbed copies
of a real graph vs the same number of sequential gtsam LM solves, same process, float64.

Each copy has the file's topology (one shared :class:`graph.sparse.BlockPattern`) and its
measurements perturbed with seeded noise drawn from the edges' own covariances,
``z_b = z + L⁻¹ ε_b`` (``ε_b ~ N(0, I)``, ``L`` the square-root information), θ wrapped; every
copy starts from the file's vertices with gtsam's protocol (prior on pose 0, variances
(1e-6, 1e-6, 1e-8), default LM parameters). gtsam: the copies' factor graphs are built outside
the timing; one timed run is 64 ``LevenbergMarquardtOptimizer(...).optimize()`` calls in a loop
(median of ``--repeats``). jaxslam: ``jax.jit(jax.vmap(solve_sparse))`` with the direct solver;
under vmap the host receives the whole batch each iteration and factorises it with a block
Cholesky vectorised across the batch on the pattern's shared symbolic analysis (see
``graph.sparse.solve_direct``). Compile (first call minus steady) and the median steady call.
Accuracy: each copy's final F vs gtsam's on the same copy.

Run: ``python -m bench.posegraph_batch [--graphs FR079_P_toro.g2o,CSAIL_P_toro.g2o] [--batch 64]``.
Needs JAXSLAM_DATA (or --data). Writes ``bench/results/posegraph_batch.json``.

Latest (2026-12-20, 2-core CPU, no other jobs; the ratio is measured side by side in one
process), 64 copies, float64: FR079 gtsam 2.32 s sequential vs jaxslam vmap 0.87 s (2.7x;
compile 3.0 s), CSAIL 2.82 s vs 1.07 s (2.6x; compile 2.2 s); 64/64 converged, per-copy F equal
to gtsam's to 2.5e-8 (FR079) and 2.7e-7 (CSAIL) relative (both stop at their own 1e-5 decrease
tests). Goal >= 10x: not reached. The ratio moves with the machine's state: 2.8x / 2.3x on
2026-12-18, and an FR079-only run an hour earlier on 2026-12-20 gave 4.0x (gtsam 3.64 s).
Where the time goes (2026-12-20, FR079, 4 LM steps): the host's batched block Cholesky is 0.71
s of the 0.91 s solve, 0.18 s per step for the 64 systems: factorisation 70 ms, triangular
solves 31 ms, the backward-error check (block matvec and column sums) 66 ms. The arithmetic is
~10 MFlop (74 levels, 2,433 off-diagonal blocks of L); the rest is per-level NumPy call
overhead. The same level schedule written in JAX (gathers and scatter-adds unrolled per level)
computed the same solution (3e-16) but took 0.31 s to factorise and 0.37 s to factorise and
solve, after 15-35 s of compilation: XLA:CPU's scatters are slower still.
"""

from __future__ import annotations

import argparse
import os
import pathlib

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
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import gtsam
    import jax.numpy as jnp

    from bench._common import time_jax, time_python, write_result
    from jaxslam import geometry, graph, io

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
        t_gt = time_python(run_gtsam, repeats=args.repeats)

        solve = jax.jit(jax.vmap(lambda g, p: graph.solve_sparse(g, p, pattern=pattern)))
        t_js = time_jax(solve, graphs, starts, repeats=args.repeats)
        sol = solve(graphs, starts)
        F_js = np.asarray(sol.final_error)
        rel = np.abs(F_js - F_gt) / F_gt
        ratio = t_gt["steady_s"] / t_js["steady_s"]
        rec = {
            "num_poses": G.num_poses,
            "num_edges": G.num_edges,
            "batch": B,
            "block_cholesky_levels": pattern.block_cholesky().num_levels,
            "gtsam": {"steady_s": t_gt["steady_s"], "final_error_mean": float(F_gt.mean())},
            "jaxslam": {
                **t_js,
                "final_error_mean": float(F_js.mean()),
                "converged": int(np.sum(np.asarray(sol.converged))),
                "iterations_max": int(np.max(np.asarray(sol.num_accepted_steps))),
                "steps_max": int(np.max(np.asarray(sol.num_steps))),
            },
            "final_error_max_rel_diff": float(rel.max()),
            "speedup_gtsam_over_jaxslam": ratio,
        }
        out[name] = rec
        print(
            f"{name} x{B}: gtsam {1e3 * t_gt['steady_s']:.0f} ms sequential | jaxslam vmap "
            f"{1e3 * t_js['steady_s']:.0f} ms (compile {t_js['compile_s']:.1f} s, "
            f"{rec['jaxslam']['converged']}/{B} converged) | speed-up {ratio:.1f}x | "
            f"F mean {F_gt.mean():.6g} vs {F_js.mean():.6g}, max rel diff {rel.max():.1e}",
            flush=True,
        )
    path = write_result("posegraph_batch", {"graphs": out, "repeats": args.repeats})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
