"""Dead reckoning (EKF prediction only) of a distance-and-turn robot: jaxslam vs filterpy.

Anchor: filterpy 2.0 ``ExtendedKalmanFilter`` in a Python loop, with ``predict_x`` overridden by
the nonlinear model and ``F``/``Q`` set each step from the hand-derived Jacobians (the usual
filterpy recipe). jaxslam: ``filters.dead_reckon`` (Jacobians by jax.jacfwd, lax.scan, jit), one
run and a vmap over many runs. Both in float64; the final covariances are compared.

Run: ``python -m bench.dead_reckoning [--steps 2000] [--runs 1000]``. Writes
``bench/results/dead_reckoning.json``.
"""

from __future__ import annotations

import argparse

import numpy as np


def filterpy_dead_reckon(u, Q):
    from filterpy.kalman import ExtendedKalmanFilter

    class DR(ExtendedKalmanFilter):
        def predict_x(self, uk=0):
            th = self.x[2]
            self.x = self.x + np.array([uk[0] * np.cos(th), uk[0] * np.sin(th), uk[1]])

    f = DR(dim_x=3, dim_z=1)
    f.x = np.zeros(3)
    f.P = np.zeros((3, 3))
    for k in range(u.shape[0]):
        th = f.x[2]
        ud = u[k, 0]
        f.F = np.array([[1, 0, -ud * np.sin(th)], [0, 1, ud * np.cos(th)], [0, 0, 1.0]])
        W = np.array([[np.cos(th), -ud * np.sin(th)], [np.sin(th), ud * np.cos(th)], [0, 1.0]])
        f.Q = W @ Q @ W.T
        f.predict(u[k])
    return f.x, f.P


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=1000)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from bench._common import time_jax, time_python, write_result
    from jaxslam import filters, models

    T = args.steps
    rng = np.random.default_rng(0)
    u = np.stack([0.1 + 0.05 * rng.random(T), 0.05 * rng.standard_normal(T)], axis=1)
    Q = np.diag([1e-4, 1e-5])

    fp = time_python(filterpy_dead_reckon, u, Q)
    x_fp, P_fp = filterpy_dead_reckon(u, Q)

    b0 = filters.Gaussian(mean=jnp.zeros(3), cov=jnp.zeros((3, 3)))
    Qs = jnp.broadcast_to(jnp.asarray(Q), (T, 2, 2))
    one = jax.jit(lambda uu: filters.dead_reckon(models.distance_turn_motion, b0, uu, Qs))
    t_one = time_jax(one, jnp.asarray(u))
    out = one(jnp.asarray(u))
    max_diff = float(np.max(np.abs(np.asarray(out.cov[-1]) - P_fp)) / np.max(np.abs(P_fp)))

    R = args.runs
    ub = jnp.asarray(u)[None] + 0.01 * jnp.asarray(rng.standard_normal((R, T, 2)))
    many = jax.jit(
        jax.vmap(lambda uu: filters.dead_reckon(models.distance_turn_motion, b0, uu, Qs).cov[-1])
    )
    t_many = time_jax(many, ub, repeats=3)

    result = {
        "sizes": {"steps": T, "runs": R, "state_dim": 3},
        "filterpy": {**fp, "steps_per_s": T / fp["steady_s"]},
        "jaxslam_one_run": {**t_one, "steps_per_s": T / t_one["steady_s"]},
        "jaxslam_vmap": {**t_many, "run_steps_per_s": R * T / t_many["steady_s"]},
        "ratio_one_run_vs_filterpy": fp["steady_s"] / t_one["steady_s"],
        "ratio_vmap_per_run_vs_filterpy": fp["steady_s"] / (t_many["steady_s"] / R),
        "final_cov_max_rel_diff_vs_filterpy": max_diff,
    }
    path = write_result("dead_reckoning", result)
    print(
        f"filterpy {T / fp['steady_s']:.0f} steps/s; jaxslam {T / t_one['steady_s']:.0f} steps/s "
        f"(x{result['ratio_one_run_vs_filterpy']:.1f}); vmap {R} runs "
        f"{R * T / t_many['steady_s']:.0f} run-steps/s "
        f"(x{result['ratio_vmap_per_run_vs_filterpy']:.1f}); "
        f"final cov rel diff {max_diff:.1e}; wrote {path}"
    )


if __name__ == "__main__":
    main()
