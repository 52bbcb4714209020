"""EKF-SLAM (43-dim state: pose + 20 landmarks, 500 steps, 5 range-bearing updates per step,
known ids): filterpy's ExtendedKalmanFilter in a Python loop vs jaxslam.filters.run_ekf_slam.

Anchor: filterpy 2.0 ``ExtendedKalmanFilter`` with dense ``F``/``Q``/``H`` from hand-derived
Jacobians and the landmark augmentation done by hand (the usual recipe). jaxslam: structured
O(n) prediction and O(n²) Joseph updates (one fused rank-2 pass over ``P`` per measurement,
closed-form 2 × 2 innovation inverse, ``lax.cond`` between update and initialisation) in a
``lax.scan``, jit, and ``vmap`` over runs. Both are checked to agree (final mean and covariance,
float64, 1e-9).

Every timing is recorded twice: wall time (``steady_s``, the median of repeats) and process CPU
time (``cpu_steady_s``, the least of repeats; ``time.process_time``). On a shared, loaded machine
the wall time of a single-threaded computation includes the time spent waiting for a core, and
that wait differs between the filterpy and the jaxslam phases of one run; CPU time does not
count it, so ``ratios_vs_filterpy_cpu`` is the load-robust comparison (the two agree on a quiet
machine, where XLA and NumPy use one thread each at these sizes).

Run: ``python -m bench.ekf_slam [--runs 1000] [--chunk 64] [--chunks 32 128 250]``.
Writes ``bench/results/ekf_slam.json``. Latest numbers: see the JSON and the report of the run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def make_problem(num_landmarks: int, steps: int, per_step: int, seed: int = 0):
    """Landmarks on a ring, the robot on a circle inside it, each step ``per_step`` landmarks
    (cycling through the ids) observed with noise; odometry increments noisy."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, num_landmarks, endpoint=False)
    lms = np.stack([10 * np.cos(ang), 10 * np.sin(ang)], 1) + rng.normal(0, 0.5, (num_landmarks, 2))
    u = np.tile([0.1, 0.0, 2 * np.pi / steps], (steps, 1))
    Q = np.diag([0.01**2, 0.005**2, 0.002**2])
    R = np.diag([0.1**2, 0.01**2])
    x = np.array([5.0, 0.0, np.pi / 2])
    odo = u + rng.multivariate_normal(np.zeros(3), Q, steps)
    z = np.zeros((steps, per_step, 2))
    ids = np.zeros((steps, per_step), np.int32)
    for t in range(steps):
        c, s = np.cos(x[2]), np.sin(x[2])
        x = np.array([x[0] + c * u[t, 0] - s * u[t, 1], x[1] + s * u[t, 0] + c * u[t, 1], x[2]])
        x[2] += u[t, 2]
        for k in range(per_step):
            j = (t * per_step + k) % num_landmarks
            d = lms[j] - x[:2]
            z[t, k] = [np.hypot(*d), np.arctan2(d[1], d[0]) - x[2]]
            z[t, k] += rng.normal(0, np.sqrt(np.diag(R)))
            z[t, k, 1] = (z[t, k, 1] + np.pi) % (2 * np.pi) - np.pi
            ids[t, k] = j
    return dict(odo=odo, Q=Q, z=z, ids=ids, R=R, x0=np.array([5.0, 0.0, np.pi / 2]))


def filterpy_run(p, L):
    from filterpy.kalman import ExtendedKalmanFilter

    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi
    n = 3 + 2 * L
    f = ExtendedKalmanFilter(dim_x=n, dim_z=2)
    f.x = np.zeros(n)
    f.x[:3] = p["x0"]
    f.P = np.zeros((n, n))
    f.P[:3, :3] = 1e-6 * np.eye(3)
    f.R = p["R"]
    seen = np.zeros(L, bool)
    res = lambda a, b: np.array([a[0] - b[0], wrap(a[1] - b[1])])
    for t in range(p["odo"].shape[0]):
        dx, dy, dth = p["odo"][t]
        th = f.x[2]
        c, s = np.cos(th), np.sin(th)
        A = np.array([[1, 0, -s * dx - c * dy], [0, 1, c * dx - s * dy], [0, 0, 1.0]])
        W = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        F = np.eye(n)
        F[:3, :3] = A
        f.F = F
        f.Q = np.zeros((n, n))
        f.Q[:3, :3] = W @ p["Q"] @ W.T
        x = f.x.copy()
        x[:3] = [x[0] + c * dx - s * dy, x[1] + s * dx + c * dy, wrap(x[2] + dth)]
        f.P = F @ f.P @ F.T + f.Q
        f.x = x
        for k in range(p["z"].shape[1]):
            j = int(p["ids"][t, k])
            i0 = 3 + 2 * j
            r, b = p["z"][t, k]
            if not seen[j]:
                a = f.x[2] + b
                f.x[i0 : i0 + 2] = [f.x[0] + r * np.cos(a), f.x[1] + r * np.sin(a)]
                Gx = np.array([[1.0, 0.0, -r * np.sin(a)], [0.0, 1.0, r * np.cos(a)]])
                Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
                rows = Gx @ f.P[:3, :]
                rows[:, i0 : i0 + 2] = Gx @ f.P[:3, :3] @ Gx.T + Gz @ f.R @ Gz.T
                f.P[i0 : i0 + 2, :] = rows
                f.P[:, i0 : i0 + 2] = rows.T
                seen[j] = True
                continue

            def HJ(xx, j=j):
                d = xx[3 + 2 * j : 5 + 2 * j] - xx[:2]
                q = d @ d
                rr = np.sqrt(q)
                H = np.zeros((2, n))
                H[:, :3] = [[-d[0] / rr, -d[1] / rr, 0.0], [d[1] / q, -d[0] / q, -1.0]]
                H[:, 3 + 2 * j : 5 + 2 * j] = [[d[0] / rr, d[1] / rr], [-d[1] / q, d[0] / q]]
                return H

            def hx(xx, j=j):
                d = xx[3 + 2 * j : 5 + 2 * j] - xx[:2]
                return np.array([np.hypot(*d), wrap(np.arctan2(d[1], d[0]) - xx[2])])

            f.update(p["z"][t, k], HJ, hx, residual=res)
            f.x[2] = wrap(f.x[2])
    return f.x, f.P


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--landmarks", type=int, default=20)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--chunks", type=int, nargs="*", default=[], help="extra chunk sizes to time")
    ap.add_argument("--sweep", type=int, nargs="*", default=[20, 100, 400])
    ap.add_argument("--sweep-steps", type=int, default=100)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from bench._common import time_jax, time_python, write_result

    def cpu_time(fn, *a, repeats=3):
        """Least process CPU time of ``repeats`` calls (after the timed warm-up of time_jax)."""
        best = float("inf")
        for _ in range(repeats):
            c0 = time.process_time()
            jax.block_until_ready(fn(*a))
            best = min(best, time.process_time() - c0)
        return best

    from jaxslam import filters, models

    T, L, PER = args.steps, args.landmarks, 5
    p = make_problem(L, T, PER)
    # warm-up first: the first call also pays filterpy's (scipy's) import and NumPy's first-call
    # costs, which are not a per-step cost (timing it inflated the ratios of earlier versions)
    x_fp, P_fp = filterpy_run(p, L)
    fp = time_python(filterpy_run, p, L, repeats=3)
    best = float("inf")
    for _ in range(3):
        c0 = time.process_time()
        filterpy_run(p, L)
        best = min(best, time.process_time() - c0)
    fp["cpu_steady_s"] = best

    def make_run(dtype, Lc):
        def run(odo, z):
            b0 = filters.Gaussian(
                mean=jnp.asarray(p["x0"], dtype), cov=jnp.asarray(1e-6 * np.eye(3), dtype)
            )
            ids = jnp.asarray(p["ids"])
            valid = jnp.ones(ids.shape, bool)
            r = filters.run_ekf_slam(
                models.odometry_motion,
                b0,
                odo,
                jnp.asarray(p["Q"], dtype),
                z,
                ids,
                valid,
                jnp.asarray(p["R"], dtype),
                max_landmarks=Lc,
            )
            return r.final.mean, r.final.cov

        return run

    odo64, z64 = jnp.asarray(p["odo"]), jnp.asarray(p["z"])
    one = jax.jit(make_run(jnp.float64, L))
    t_one = time_jax(one, odo64, z64)
    t_one["cpu_steady_s"] = cpu_time(one, odo64, z64, repeats=5)
    m, P = one(odo64, z64)
    agree = {
        "max_abs_mean_diff": float(np.max(np.abs(np.asarray(m) - x_fp))),
        "max_abs_cov_diff": float(np.max(np.abs(np.asarray(P) - P_fp))),
    }
    agree["ok_1e-9"] = agree["max_abs_mean_diff"] < 1e-9 and agree["max_abs_cov_diff"] < 1e-9

    N = args.runs
    batch, chunk_sweep = {}, {}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        many = jax.jit(jax.vmap(make_run(dt, L)))
        for C in sorted({min(c, N) for c in [args.chunk, *args.chunks]}):
            rng = np.random.default_rng(1)
            odo_b = jnp.asarray(p["odo"][None] + 1e-3 * rng.standard_normal((C, T, 3)), dt)
            z_b = jnp.broadcast_to(jnp.asarray(p["z"], dt), (C, T, PER, 2))
            tm = time_jax(many, odo_b, z_b, repeats=2)
            tm["cpu_steady_s"] = cpu_time(many, odo_b, z_b, repeats=2)
            chunks = -(-N // C)
            total = tm["steady_s"] * chunks
            entry = {
                **tm,
                "runs": chunks * C,
                "chunk": C,
                "total_s": total,
                "run_steps_per_s": chunks * C * T / total,
                "cpu_run_steps_per_s": C * T / tm["cpu_steady_s"],
            }
            chunk_sweep.setdefault(name, {})[str(C)] = entry
            if C == min(args.chunk, N):
                batch[name] = entry

    sweep = {}
    for Ls in args.sweep:
        ps = make_problem(Ls, args.sweep_steps, PER, seed=2)
        # make_run reads p: rebind for this size
        p_saved = dict(p)
        p.update(ps)
        fn = jax.jit(make_run(jnp.float64, Ls))
        tt = time_jax(fn, jnp.asarray(ps["odo"]), jnp.asarray(ps["z"]), repeats=3)
        tt["cpu_steady_s"] = cpu_time(fn, jnp.asarray(ps["odo"]), jnp.asarray(ps["z"]))
        p.clear()
        p.update(p_saved)
        sweep[str(Ls)] = {
            **tt,
            "state_dim": 3 + 2 * Ls,
            "step_us": 1e6 * tt["steady_s"] / args.sweep_steps,
            "cpu_step_us": 1e6 * tt["cpu_steady_s"] / args.sweep_steps,
        }

    fp_sps = T / fp["steady_s"]
    result = {
        "sizes": {
            "steps": T,
            "landmarks": L,
            "state_dim": 3 + 2 * L,
            "updates_per_step": PER,
            "runs": N,
        },
        "filterpy": {**fp, "steps_per_s": fp_sps},
        "jaxslam_one_run": {**t_one, "steps_per_s": T / t_one["steady_s"]},
        "jaxslam_vmap": batch,
        "agreement_float64": agree,
        "ratios_vs_filterpy": {
            "one_run": (T / t_one["steady_s"]) / fp_sps,
            "vmap_float64": batch["float64"]["run_steps_per_s"] / fp_sps,
            "vmap_float32": batch["float32"]["run_steps_per_s"] / fp_sps,
        },
        "ratios_vs_filterpy_cpu": {
            "one_run": fp["cpu_steady_s"] / t_one["cpu_steady_s"],
            "vmap_float64": batch["float64"]["cpu_run_steps_per_s"] * fp["cpu_steady_s"] / T,
            "vmap_float32": batch["float32"]["cpu_run_steps_per_s"] * fp["cpu_steady_s"] / T,
        },
        "vmap_chunk_sweep": chunk_sweep,
        "step_cost_vs_landmarks": sweep,
    }
    path = write_result("ekf_slam", result)
    print(f"filterpy        {fp_sps:10.0f} steps/s")
    print(
        f"jaxslam 1 run   {T / t_one['steady_s']:10.0f} steps/s  compile {t_one['compile_s']:.2f} s"
    )
    for k, v in batch.items():
        print(f"jaxslam vmap {k} {v['run_steps_per_s']:10.0f} run-steps/s (chunk {v['chunk']})")
    print("ratios", {k: round(v, 1) for k, v in result["ratios_vs_filterpy"].items()})
    print("ratios (cpu)", {k: round(v, 1) for k, v in result["ratios_vs_filterpy_cpu"].items()})
    for k, v in chunk_sweep.items():
        print(k, {c: round(e["cpu_run_steps_per_s"]) for c, e in v.items()}, "cpu run-steps/s")
    print("agreement", agree)
    for k, v in sweep.items():
        print(f"L={k:>4}: {v['step_us']:.1f} us/step (cpu {v['cpu_step_us']:.1f})")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
