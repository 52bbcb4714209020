"""MCL tracking on the real Intel Research Lab log (GMapping-corrected) in a known-pose map.

Run: ``python -m bench.mcl [--particles 500] [--seeds 3]`` (JAXSLAM_DATA or ../shared/datasets).

The map is built with :func:`jaxslam.grid.build_map` from the EVEN scans of
``intel-corrected.log.gz`` at GMapping's corrected poses (10 cm, usable range 10 m); MCL then
tracks through ALL scans from the first corrected pose, fed odometry increments
``between(P[t-1], P[t])`` corrupted with N(0, Q) noise (the log's own ODOM lines are corrected
too, so the noise is ours), weighting with the likelihood field of 45 of the 180 beams (returns
beyond 10 m ignored). Reported: the error of the weighted mean to the corrected poses
(translation m, heading deg), over all scans and over the odd (held-out) scans, time per step
(steady state) and compile time, side by side with plain odometry integration of the same
noisy increments. The corrected poses are GMapping's estimate, a reference and not ground
truth, and the map comes from the same log: this measures tracking consistency, not accuracy.

Latest (2-core machine shared by ~8 sessions, load ~20; x64; all 910 scans, 500 particles, 45
beams, odometry noise sigmas 5 cm / 5 cm / 0.03 rad per scan, 3 seeds): translation error of the
weighted mean 6.2-6.5 cm mean, 0.32-0.41 m max (transients); heading 0.87-0.89° mean, 4.8° max;
the same noisy odometry integrated alone drifts 25-37 m. 3.7-7.8 ms per scan steady state,
compile ~17 s. Raw numbers in bench/results/mcl.json.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

from jaxslam import (  # noqa: E402
    geometry,
    grid,
    io,
    localization as loc,  # noqa: E402
)

from ._common import write_result  # noqa: E402


def _data() -> pathlib.Path:
    env = os.environ.get("JAXSLAM_DATA")
    if env:
        return pathlib.Path(env)
    return pathlib.Path(__file__).resolve().parents[2] / "shared" / "datasets"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--scans", type=int, default=0, help="use only the first K scans (0 = all)")
    args = ap.parse_args(argv)

    log = io.read_carmen(_data() / "laser" / "intel-corrected.log.gz")
    sc = log.front
    P = np.asarray(sc.pose, float)
    Z = np.asarray(sc.ranges, float)
    A = np.asarray(sc.angles[0], float)
    if args.scans:
        P, Z = P[: args.scans], Z[: args.scans]
    usable = 10.0
    res = 0.1
    t0 = time.perf_counter()
    spec = grid.spec_from_poses(P, resolution=res, max_range=usable)
    mp = grid.MappingParams(usable_range=usable, max_range=float(sc.max_range[0]))
    g = jax.block_until_ready(grid.build_map(spec, P[0::2], Z[0::2], A, mp))
    map_s = time.perf_counter() - t0
    m = loc.mcl_map_from_logodds(g, spec, max_distance=1.0)

    # odometry: corrected increments + noise Q (per scan, scans ~0.5 m apart)
    Q = np.diag([0.05, 0.05, 0.03]) ** 2
    inc = np.asarray(jax.vmap(geometry.between)(jnp.asarray(P[:-1]), jnp.asarray(P[1:])))
    zb = Z[1:, :: args.stride].copy()
    # beyond the mapped range: written as no-returns, whose likelihood-field probability
    # (z_max + z_rand / max_range) does not depend on the pose, i.e. ignored
    zb[zb > usable] = float(sc.max_range[0])
    params = loc.MclParams(
        angles=A[:: args.stride],
        odometry_cov=Q,
        model=grid.LikelihoodFieldParams(
            sigma_hit=0.2, z_hit=0.9, z_rand=0.1, z_max=0.0, max_range=float(sc.max_range[0])
        ),
        likelihood_scale=0.5,
        free_space_prior=False,  # cells next to walls are often unknown in a 10 cm map
    )
    run = lambda s, u, z, k: loc.mcl_run(s, u, z, key=k, known_map=m, params=params)
    rows = []
    for seed in range(args.seeds):
        rng = np.random.default_rng(seed)
        u = inc + rng.multivariate_normal(np.zeros(3), Q, size=len(inc))
        s0 = loc.gaussian_particles(
            P[0], np.diag([0.05, 0.05, 0.02]) ** 2, args.particles, key=jr.PRNGKey(seed)
        )
        zz = zb
        t1 = time.perf_counter()
        out = jax.block_until_ready(
            run(s0, jnp.asarray(u), jnp.asarray(zz), jr.PRNGKey(100 + seed))
        )
        first = time.perf_counter() - t1
        t1 = time.perf_counter()
        jax.block_until_ready(run(s0, jnp.asarray(u), jnp.asarray(zz), jr.PRNGKey(100 + seed)))
        steady = time.perf_counter() - t1
        mean = np.asarray(out.means)
        e = np.hypot(mean[:, 0] - P[1:, 0], mean[:, 1] - P[1:, 1])
        d = mean[:, 2] - P[1:, 2]
        dth = np.degrees(np.abs((d + np.pi) % (2 * np.pi) - np.pi))
        # dead reckoning of the same noisy increments
        x = P[0].copy()
        dr = []
        for dx, dy, dt in u:
            c, sn = np.cos(x[2]), np.sin(x[2])
            x = np.array([x[0] + c * dx - sn * dy, x[1] + sn * dx + c * dy, x[2] + dt])
            dr.append(x)
        dr = np.array(dr)
        e_dr = np.hypot(dr[:, 0] - P[1:, 0], dr[:, 1] - P[1:, 1])
        odd = np.arange(1, len(P)) % 2 == 1
        rows.append(
            {
                "seed": seed,
                "trans_mean_m": float(e.mean()),
                "trans_max_m": float(e.max()),
                "trans_mean_odd_m": float(e[odd].mean()),
                "rot_mean_deg": float(dth.mean()),
                "rot_max_deg": float(dth.max()),
                "dead_reckoning_trans_max_m": float(e_dr.max()),
                "first_call_s": first,
                "steady_s": steady,
                "steady_ms_per_step": 1e3 * steady / len(u),
                "compile_s": max(first - steady, 0.0),
                "resamples": int(out.state.num_resamples),
            }
        )
        print(rows[-1], flush=True)
    result = {
        "dataset": "intel-corrected.log.gz",
        "scans": int(len(P)),
        "beams_used": int(len(params.angles)),
        "particles": args.particles,
        "resolution_m": res,
        "usable_range_m": usable,
        "odometry_noise_sigmas": [0.05, 0.05, 0.03],
        "map_build_s": map_s,
        "runs": rows,
        "note": "machine shared by several sessions (loaded); timings are indicative only",
    }
    path = write_result("mcl", result)
    print(path)
    return result


if __name__ == "__main__":
    main()
