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
(medians kept too). ``host_s``: the time spent in the host callbacks (assembly from the edges,
factorisations, solves) during the least-time call. Compile: the first call minus the least.
Accuracy: each copy's final F vs gtsam's on the same copy.

Run: ``python -m bench.posegraph_batch [--graphs FR079_P_toro.g2o,CSAIL_P_toro.g2o] [--batch 64]``.
Needs JAXSLAM_DATA (or --data). Writes ``bench/results/posegraph_batch.json``.

Latest (2026-12-21 04:10, the JSON; 2-core CPU; 5 interleaved rounds), 64 copies, float64: FR079
gtsam 1.44 s sequential vs jaxslam 0.159 s with the numba block Cholesky (9.1x; host 55 ms) and 0.39
s with the NumPy one (3.7x); CSAIL 2.16 s vs 0.193 s (11.2x; host 65 ms) and 0.57 s (3.8x); compile
3.0 / 2.2 s; 64/64 converged, per-copy F equal to gtsam's to 2.5e-8 (FR079) and 2.7e-7 (CSAIL)
relative. CPU time (all threads; ``time.process_time``): 6.4x / 7.3x (ours keeps about 1.5 cores
busy). The five runs before it with this code (03:52, 03:53, 03:54, 04:08, 04:09; the first three
before the assembly kernel's last refactor, the same speed in one process): FR079 13.7x / 12.9x /
12.0x / 12.7x / 13.1x, CSAIL 11.5x / 13.1x / 14.3x / 12.4x / 12.0x (gtsam 1.73-2.16 s and 1.96-2.94
s): the goal (>= 10x) met in 11 of 12 graph-runs, the miss with gtsam's fastest FR079 time yet. What
changed that session: with numba installed the loop hands the edges' residuals and Jacobian blocks
to the host callback, which sums the normal equations straight into the block Cholesky's storage
(``graph._edge_solve``; FR079 / CSAIL 1.45x / 1.33x faster in one process), and the whitening
``L·e`` is written by columns, which XLA fuses (10-23% faster in one process). Runs with the first
of the two changes only: 03:14 12.0x / 10.5x; 03:28 and 03:29 9.7x / 7.7x and 11.3x / 9.2x, with a
review's computations running on the same two cores. With the code before them (01:26 and earlier
that day): 7.9x / 6.6x, 10.0x / 9.7x, 6.4x / 9.6x, 11.1x / 13.1x, 8.5x / 12.9x (met in 5 of 10; the
machine's speed moved 3x between runs, gtsam's and ours not in step). The day before (2026-12-20
22:27, 22:48, 22:56): 9.7x / 14.3x, 9.6x / 7.6x, 11.8x / 11.8x. Since 2026-12-20 16:53: the host
skips the members that have stopped (CSAIL's copies take 4-7 steps: the loop runs 7 for the batch),
and factorises the rest in chunks of about 4 MB of factor storage (L3-resident; FR079, 64 systems on
2 threads: 6-9 ms against 11-12 ms). Where the time goes (FR079, 4 LM steps, about 0.13 s in a
profile after both changes): the host callback about half (the assembly, factorisation and solves of
the 64 systems on 2 threads, and the callback's own copies), the rest in XLA: the edge Jacobians
(two fusions), the residuals, gathers and selects. Before the changes (0.215 s): the host about 10
ms per step, the rest in XLA: the edge Jacobians (one fusion, 6 ms per step), the normal equations'
batched 3x3 products and gathers, and the whitening dots with their layout copies. Tried that
session and not kept: the Jacobian blocks as one (E, 3, 6) array for the host (no faster, in
alternating processes); the residuals carried from the cost of the accepted step into the next
linearisation (from 2% faster to 8% slower, in one process). Tried before and not kept: other forms
of the Jacobians (reverse mode, jax.linearize, an optimisation barrier on the primal values, a chain
through between(x_i, x_j), six jvps): none faster; sums over broadcast products instead of the
normal equations' 3x3 dots: 2x slower (the column form that helped the whitening, above, is a sum of
three products, not a broadcast); compacting the batch as members stop (a custom_vmap rule running
the loop on B, then B/2, then B/4 members): 0-16% faster but the compile doubled (11-15 s); the
batch as a ``lax.map`` over chunks of 32, 16 or 8 members (one compiled body, each chunk stopping at
its own slowest member): from 5% faster (CSAIL, chunks of 32) to 18% slower (chunks of 16;
2026-12-21, in one process); two independent halves: 6% / 16% faster (FR079 / CSAIL) in one run, 5%
faster / 12% slower in another, with a 15-47% longer first call; a work queue of B/2 slots refilled
as members stop, simulated on the step counts: no fewer member-steps for FR079, 13% fewer for CSAIL;
the residuals taken from the Jacobians' ``jacfwd`` (``has_aux``): 2-4% slower. On 2026-12-20 at
16:53: 9.1x / 8.7x (host 50 / 85 ms); with the normal equations assembled by ``segment_sum``
(XLA:CPU scatters; now gathers, ``_static_segment_sum``): 2.7x / 2.6x. A JAX block Cholesky (the
same level schedule, gathers and scatter-adds unrolled per level) was tried and was slower (0.31 s
to factorise, after 15-35 s of compilation)."""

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


def _cpu_stat():
    """The aggregate ``cpu`` line of ``/proc/stat`` (jiffies), or ``None`` off Linux."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def _steal_fraction(a, b):
    """The share of the machine's CPU time the hypervisor took (``steal``) between two
    :func:`_cpu_stat` readings: a noisy neighbour shows here."""
    if a is None or b is None or len(a) < 8:
        return None
    d = [y - x for x, y in zip(a, b)]
    return d[7] / sum(d) if sum(d) > 0 else None


def _pct(v):
    return "n/a" if v is None else f"{100 * v:.0f}%"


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
    from jaxslam.graph import _block_kernels, _edge_solve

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

        # the host's part of each step (assembly from the edges, factorisations, solves),
        # timed inside the callback (bench instrumentation)
        host_s = [0.0]
        inner = _edge_solve._host_solve

        def timed_host_solve(*a, **k):
            t = time.perf_counter()
            out = inner(*a, **k)
            host_s[0] += time.perf_counter() - t
            return out

        _edge_solve._host_solve = timed_host_solve
        backends = ["compiled", "numpy"] if _block_kernels.available() else ["numpy"]
        wall = {k: [] for k in ["gtsam", *backends]}
        cpu = {k: [] for k in ["gtsam", *backends]}  # CPU seconds of all the process's threads
        host = {k: [] for k in backends}
        stat0 = _cpu_stat()
        for _ in range(args.repeats):  # interleaved rounds; least time of each
            c0, t0 = time.process_time(), time.perf_counter()
            run_gtsam()
            wall["gtsam"].append(time.perf_counter() - t0)
            cpu["gtsam"].append(time.process_time() - c0)
            for k in backends:
                os.environ["JAXSLAM_BLOCK_CHOLESKY"] = "numpy" if k == "numpy" else ""
                host_s[0] = 0.0
                c0, t0 = time.process_time(), time.perf_counter()
                jax.block_until_ready(solve(graphs, starts))
                wall[k].append(time.perf_counter() - t0)
                cpu[k].append(time.process_time() - c0)
                host[k].append(host_s[0])
        steal = _steal_fraction(stat0, _cpu_stat())
        os.environ["JAXSLAM_BLOCK_CHOLESKY"] = env_saved
        _edge_solve._host_solve = inner
        t_gt = min(wall["gtsam"])
        js = {
            k: {
                "steady_s": min(wall[k]),
                "median_s": statistics.median(wall[k]),
                "cpu_s": min(cpu[k]),
                "host_s": host[k][int(np.argmin(wall[k]))],
            }
            for k in backends
        }
        best = js[backends[0]]
        ratio = t_gt / best["steady_s"]
        rec = {
            "num_poses": G.num_poses,
            "num_edges": G.num_edges,
            "batch": B,
            "block_cholesky_levels": pattern.block_cholesky().num_levels,
            "gtsam": {
                "steady_s": t_gt,
                "median_s": statistics.median(wall["gtsam"]),
                "cpu_s": min(cpu["gtsam"]),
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
            # gtsam's CPU time over ours (both cores' time counted for ours): the part of the
            # speed-up that does not come from the second core
            "cpu_ratio_gtsam_over_jaxslam": min(cpu["gtsam"]) / best["cpu_s"],
            "steal_fraction": steal,
        }
        out[name] = rec
        per = ", ".join(
            f"{k} {1e3 * v['steady_s']:.0f} ms (host {1e3 * v['host_s']:.0f} ms, "
            f"{t_gt / v['steady_s']:.1f}x)"
            for k, v in js.items()
        )
        print(
            f"{name} x{B}: gtsam {1e3 * t_gt:.0f} ms sequential | jaxslam vmap {per}; compile "
            f"{rec['jaxslam']['compile_s']:.1f} s, {rec['jaxslam']['converged']}/{B} converged | "
            f"F mean {F_gt.mean():.6g} vs {F_js.mean():.6g}, max rel diff {rel.max():.1e} | CPU "
            f"time gtsam {min(cpu['gtsam']):.2f} s vs {best['cpu_s']:.2f} s "
            f"({rec['cpu_ratio_gtsam_over_jaxslam']:.1f}x); steal {_pct(steal)}",
            flush=True,
        )
    path = write_result("posegraph_batch", {"graphs": out, "repeats": args.repeats})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
