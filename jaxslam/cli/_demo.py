"""``jaxslam demo``: the built-in default scenario, end to end, as figures.

For now: a simulated robot drives a loop among landmarks; dead reckoning integrates its noisy
odometry with :func:`jaxslam.filters.dead_reckon` (covariance growing every step); the figures
show the trajectory against the truth with covariance ellipses, the landmarks as seen from the
dead-reckoned poses, and the growth of the uncertainty against the actual error. Later estimator
work adds one figure per estimator.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from ._common import Command, Context
from ._scenario import add_scenario_arguments, scenario_config


def _add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    import jax.random as jr
    import numpy as np

    from .. import filters, metrics, models, plot, sim

    config = scenario_config(args)

    @jax.jit
    def pipeline(key):
        run = sim.simulate(config, key=key)
        b0 = filters.Gaussian(mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
        Q = jnp.broadcast_to(run.odometry_cov, (run.odometry.shape[0], 3, 3))
        dr = filters.dead_reckon(models.odometry_motion, b0, run.odometry, Q)
        # EKF localization on the known landmark map (known ids), then the RTS smoother
        loc = filters.localize(
            models.odometry_motion, b0, run.odometry, run.odometry_cov,
            run.z, run.ids, run.valid, run.landmarks, run.R,
        )  # fmt: skip
        smoothed = filters.smooth_localization(models.odometry_motion, loc, run.odometry, Q)
        return run, dr, loc.filtered, smoothed

    ctx.log(
        f"demo: simulating {config.num_steps} steps (seed {args.seed}); dead reckoning, "
        "EKF localization, RTS smoothing"
    )
    key = jr.key(args.seed)
    t0 = time.perf_counter()
    compiled = pipeline.lower(key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run, dr, ekf, rts = jax.block_until_ready(compiled(key))
    seconds = time.perf_counter() - t0

    poses, est, cov = np.asarray(run.poses), np.asarray(dr.mean), np.asarray(dr.cov)
    ate = metrics.ate(jnp.asarray(est), jnp.asarray(poses), align=False)
    err = np.linalg.norm(est[:, :2] - poses[:, :2], axis=1)
    sigma_xy = np.sqrt(np.trace(cov[:, :2, :2], axis1=1, axis2=2))
    nees = np.asarray(
        jax.vmap(lambda x, m, P: metrics.nees(x, m, P))(
            jnp.asarray(poses[1:]), jnp.asarray(est[1:]), jnp.asarray(cov[1:])
        )
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # figure 1: trajectory vs truth, 2σ ellipses, landmarks, and sightings placed by dead reckoning
    fig, ax = plt.subplots(figsize=(7, 7))
    valid = np.asarray(run.valid)
    t_idx, s_idx = np.nonzero(valid)
    seen_from_dr = np.asarray(
        jax.vmap(models.inverse_range_bearing)(
            jnp.asarray(est[t_idx + 1]), jnp.asarray(np.asarray(run.z)[t_idx, s_idx])
        )
    )
    ax.scatter(
        seen_from_dr[:, 0],
        seen_from_dr[:, 1],
        s=3,
        color="C1",
        alpha=0.25,
        label="sightings placed from dead reckoning",
    )
    lm = np.asarray(run.landmarks)
    ax.scatter(lm[:, 0], lm[:, 1], s=40, facecolors="none", edgecolors="k", label="true landmarks")
    plot.trajectories(est, poses, ax=ax, labels=("dead reckoning", "truth"))
    step = max(1, len(est) // 15)
    for k in range(step, len(est), step):
        plot.covariance_ellipse(
            est[k, :2], cov[k, :2, :2], n_sigma=2.0, ax=ax, edgecolor="C0", alpha=0.6
        )
    ax.set_title(
        f"dead reckoning, {config.num_steps} steps: ATE (unaligned) "
        f"{float(ate.translation_rmse):.2f} m; 2σ ellipses"
    )
    ax.legend(loc="upper left", fontsize=8)
    f1 = plot.save(fig, ctx.path("dead_reckoning.png"))

    # figure 2: predicted uncertainty against the actual error
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a1.plot(err, label="position error |x̂ − x| [m]")
    a1.plot(sigma_xy, label="predicted σ_xy = √tr Σ_xy [m]")
    a1.plot(2 * sigma_xy, "--", color="C1", alpha=0.6, label="2σ")
    a1.legend(fontsize=8)
    a1.set_ylabel("m")
    band = metrics.chi2_interval(1, 3, 0.05)
    a2.semilogy(np.arange(1, len(est)), nees, label="NEES (3-D pose)")
    a2.axhline(float(band.lower), color="0.5", ls=":", label="95 % χ² band (one run)")
    a2.axhline(float(band.upper), color="0.5", ls=":")
    a2.set_xlabel("step")
    a2.legend(fontsize=8)
    fig.suptitle("dead reckoning: covariance grows with the distance driven")
    f2 = plot.save(fig, ctx.path("uncertainty.png"))

    # figure 3: EKF localization on the known map and the RTS smoother
    m_ekf, P_ekf, m_rts = np.asarray(ekf.mean), np.asarray(ekf.cov), np.asarray(rts.mean)
    ate_ekf = float(
        metrics.ate(jnp.asarray(m_ekf), jnp.asarray(poses), align=False).translation_rmse
    )
    ate_rts = float(
        metrics.ate(jnp.asarray(m_rts), jnp.asarray(poses), align=False).translation_rmse
    )
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.scatter(lm[:, 0], lm[:, 1], s=40, marker="s", facecolors="none", edgecolors="k",
               label="known landmarks")  # fmt: skip
    ax.plot(poses[:, 0], poses[:, 1], "-", color="0.35", lw=1.5, label="truth")
    ax.plot(est[:, 0], est[:, 1], ":", color="C1", lw=1, label="dead reckoning")
    ax.plot(m_ekf[:, 0], m_ekf[:, 1], "-", color="C0", lw=1, label=f"EKF ({ate_ekf:.3f} m)")
    ax.plot(
        m_rts[:, 0], m_rts[:, 1], "-", color="C2", lw=1, label=f"RTS smoothed ({ate_rts:.3f} m)"
    )
    for k in range(step, len(m_ekf), step):
        plot.covariance_ellipse(m_ekf[k, :2], 10.0 * P_ekf[k, :2, :2], n_sigma=2.0,
                                ax=ax, edgecolor="C0", alpha=0.6)  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("EKF localization (range-bearing, known map); RMSE in legend;\n"
                 "ellipses: 2σ of 10·Σ (magnified to be visible)")  # fmt: skip
    ax.legend(loc="upper left", fontsize=8)
    f3 = plot.save(fig, ctx.path("ekf_localization.png"))
    ctx.log(f"demo: wrote {f1}, {f2} and {f3}")

    inside = float(np.mean((nees >= float(band.lower)) & (nees <= float(band.upper))))
    return {
        "steps": int(config.num_steps),
        "seed": int(args.seed),
        "ate_dead_reckoning_m": float(ate.translation_rmse),
        "final_position_error_m": float(err[-1]),
        "final_sigma_xy_m": float(sigma_xy[-1]),
        "nees_fraction_inside_95": inside,
        "ate_ekf_localization_m": ate_ekf,
        "ate_rts_smoothed_m": ate_rts,
        "figures": [f1.name, f2.name, f3.name],
        "seconds": seconds,
        "compile_seconds": compile_s,
    }


COMMAND = Command(
    name="demo",
    help="simulate the built-in landmark scenario and write one figure per estimator into --out",
    add_arguments=_add_arguments,
    run=_run,
    takes_input=False,
)
