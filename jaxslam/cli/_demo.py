"""``jaxslam demo``: the built-in default scenario, end to end, one figure per estimator.

A simulated robot drives a loop among landmarks (``sim.default_landmark_config``, PRNG key
``jr.key(seed)``); on that one run:

- dead reckoning integrates its noisy odometry with :func:`jaxslam.filters.dead_reckon`
  (``dead_reckoning.png``, ``uncertainty.png``);
- EKF localization on the known map and the RTS smoother (``ekf_localization.png``);
- EKF-SLAM with known ids, :func:`jaxslam.filters.run_ekf_slam` (``ekf_slam.png``: the map with
  3σ ellipses, the path, the true landmarks);
- pose-graph LM, :func:`jaxslam.graph.solve_sparse`, on a graph of the run's odometry edges plus
  loop closures between poses less than 1 m apart and at least 20 steps apart (every 5th such
  pair), each the true relative pose plus ``N(0, odometry_cov)`` noise drawn with
  ``jr.fold_in(jr.key(seed), 1)``; the initial guess is the dead-reckoned chain
  (``pose_graph.png``: before and after);
- grid FastSLAM, :func:`jaxslam.fastslam.run`, on a laser run in the simulated room
  (``sim.simulate_laser_run(default_laser_config())`` with ``num_steps`` = ``--steps`` or 200,
  key ``jr.fold_in(jr.key(seed), 2)``; 8 particles, a 10 cm grid, scan-matched proposal, filter
  key ``jr.fold_in(jr.key(seed), 3)``) (``fastslam.png``: the best particle's map and path).

``compile_seconds`` is XLA's compile time (the jitted landmark pipeline, explicitly; the later
stages through ``jax.monitoring``), ``seconds`` the rest of the estimators' time.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    num_landmarks = int(config.landmarks.shape[0])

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
        # EKF-SLAM with known ids on the same run (one slot per landmark of the scenario)
        slam = filters.run_ekf_slam(
            models.odometry_motion, b0, run.odometry, run.odometry_cov,
            run.z, run.ids, run.valid, run.R, max_landmarks=num_landmarks,
        )  # fmt: skip
        return run, dr, loc.filtered, smoothed, slam

    ctx.log(
        f"demo: simulating {config.num_steps} steps (seed {args.seed}); dead reckoning, "
        "EKF localization, RTS smoothing, EKF-SLAM"
    )
    key = jr.key(args.seed)
    t0 = time.perf_counter()
    compiled = pipeline.lower(key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run, dr, ekf, rts, slam = jax.block_until_ready(compiled(key))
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

    # the later stages: XLA compile time through jax.monitoring, the rest is estimator time
    compile_later = [0.0]

    def listener(event, duration, **kwargs):
        if "backend_compile" in event:
            compile_later[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        t_later = time.perf_counter()
        f4, slam_out = _ekf_slam_figure(ctx, run, slam, est, poses, lm, step)
        ctx.log("demo: pose-graph LM on odometry + loop closures")
        f5, pg_out = _pose_graph_figure(ctx, run, est, poses, jr.fold_in(key, 1))
        ctx.log("demo: grid FastSLAM in the simulated room")
        f6, fs_out = _fastslam_figure(ctx, args, jr.fold_in(key, 2), jr.fold_in(key, 3))
        later = time.perf_counter() - t_later
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    compile_s += min(compile_later[0], later)
    seconds += later - min(compile_later[0], later)
    ctx.log(f"demo: wrote {f4}, {f5} and {f6}")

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
        **slam_out,
        **pg_out,
        **fs_out,
        "figures": [f1.name, f2.name, f3.name, f4.name, f5.name, f6.name],
        "seconds": seconds,
        "compile_seconds": compile_s,
    }


def _ekf_slam_figure(ctx, run, slam, est, poses, lm, step):
    """``ekf_slam.png``: EKF-SLAM's map (3σ ellipses) and path against the truth."""
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    from .. import metrics, plot

    m_slam = np.asarray(slam.pose.mean)
    seen = np.asarray(slam.final.seen)
    lm_est, P = np.asarray(slam.final.landmarks), np.asarray(slam.final.cov)
    ate_slam = float(
        metrics.ate(jnp.asarray(m_slam), jnp.asarray(poses), align=False).translation_rmse
    )
    idx = np.nonzero(seen)[0]  # known ids: slot k is landmark k
    lm_rmse = (
        float(
            metrics.landmark_rmse(jnp.asarray(lm_est[idx]), jnp.asarray(lm[idx]), align=False).rmse
        )
        if idx.size
        else None  # a very short run may see no landmark (JSON null, never NaN)
    )
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.scatter(lm[:, 0], lm[:, 1], s=60, facecolors="none", edgecolors="k", label="true landmarks")
    ax.plot(poses[:, 0], poses[:, 1], "-", color="0.35", lw=1.5, label="truth")
    ax.plot(est[:, 0], est[:, 1], ":", color="C1", lw=1, label="dead reckoning")
    ax.plot(m_slam[:, 0], m_slam[:, 1], "-", color="C0", lw=1, label=f"EKF-SLAM ({ate_slam:.3f} m)")
    ax.scatter(lm_est[idx, 0], lm_est[idx, 1], marker="+", s=50, color="C3",
               label=f"landmarks ({lm_rmse or 0.0:.3f} m RMSE)")  # fmt: skip
    for k in idx:
        s = 3 + 2 * int(k)
        plot.covariance_ellipse(lm_est[k], P[s : s + 2, s : s + 2], n_sigma=3.0, ax=ax,
                                edgecolor="C3", alpha=0.7)  # fmt: skip
    Pp = np.asarray(slam.pose.cov)
    for k in range(step, len(m_slam), step):
        plot.covariance_ellipse(m_slam[k, :2], Pp[k, :2, :2], n_sigma=3.0, ax=ax,
                                edgecolor="C0", alpha=0.5)  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"EKF-SLAM (known ids): {idx.size} landmarks, 3σ ellipses;\n"
                 "RMSE (unaligned) in the legend")  # fmt: skip
    ax.legend(loc="upper left", fontsize=8)
    path = plot.save(fig, ctx.path("ekf_slam.png"))
    nis = np.asarray(slam.nis)
    nup = np.asarray(slam.num_updates)
    return path, {
        "ate_ekf_slam_m": ate_slam,
        "landmark_rmse_ekf_slam_m": lm_rmse,
        "ekf_slam_landmarks": int(idx.size),
        "ekf_slam_nis_mean": float(nis.sum()) / max(int(nup.sum()), 1),
    }


def _loop_closures(poses, odometry_cov, key):
    """Pairs ``(i, j)`` of poses < 1 m apart and >= 20 steps apart (every 5th pair) and their
    measurements: the true ``between(x_i, x_j)`` plus ``N(0, odometry_cov)`` noise."""
    import jax
    import jax.numpy as jnp
    import jax.random as jr
    import numpy as np

    from .. import geometry

    n = poses.shape[0]
    dist = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
    far = np.arange(n)[None, :] >= np.arange(n)[:, None] + 20
    i, j = np.nonzero((dist < 1.0) & far)
    i, j = i[::5], j[::5]
    z = np.asarray(jax.vmap(geometry.between)(jnp.asarray(poses[i]), jnp.asarray(poses[j])))
    L = np.linalg.cholesky(np.asarray(odometry_cov))
    z = z + np.asarray(jr.normal(key, z.shape, dtype=jnp.asarray(poses).dtype)) @ L.T
    return i, j, z


def _pose_graph_figure(ctx, run, est, poses, key):
    """``pose_graph.png``: LM on the run's odometry edges + simulated loop closures."""
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    from .. import graph, metrics, plot

    Q = np.asarray(run.odometry_cov)
    T = poses.shape[0] - 1
    li, lj, lz = _loop_closures(poses, Q, key)
    i = np.concatenate([np.arange(T), li]).astype(np.int64)
    j = np.concatenate([np.arange(1, T + 1), lj]).astype(np.int64)
    z = np.concatenate([np.asarray(run.odometry), lz])
    sqrt_info = np.broadcast_to(np.linalg.cholesky(np.linalg.inv(Q)).T, (i.size, 3, 3))
    dtype = jnp.asarray(run.odometry).dtype
    G = graph.PoseGraph(
        i=jnp.asarray(i, dtype=int), j=jnp.asarray(j, dtype=int), z=jnp.asarray(z, dtype=dtype),
        sqrt_info=jnp.asarray(sqrt_info, dtype=dtype), mask=jnp.ones(i.size, bool),
        pose_mask=jnp.ones(T + 1, bool),
    )  # fmt: skip
    p0 = jnp.asarray(est, dtype=dtype)  # the dead-reckoned chain of the same odometry
    sol = graph.solve_sparse(G, p0, solver="lm")
    after = np.asarray(sol.poses)
    ate0 = float(metrics.ate(p0, jnp.asarray(poses), align=False).translation_rmse)
    ate1 = float(metrics.ate(jnp.asarray(after), jnp.asarray(poses), align=False).translation_rmse)
    F0, F1 = float(sol.initial_error), float(sol.final_error)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, p, title in (
        (axes[0], est, f"before: dead reckoning, F {F0:.4g}, ATE {ate0:.3f} m"),
        (axes[1], after, f"after LM ({int(sol.num_accepted_steps)} it.): F {F1:.4g}, "
                         f"ATE {ate1:.3f} m"),
    ):  # fmt: skip
        ax.plot(poses[:, 0], poses[:, 1], "-", color="C2", lw=3, alpha=0.4, label="truth")
        plot.pose_graph(p, i, j, ax=ax, show_vertices=False)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    fig.suptitle(f"pose graph: {T} odometry edges + {li.size} loop closures (simulated)")
    path = plot.save(fig, ctx.path("pose_graph.png"))
    return path, {
        "pose_graph_loop_closures": int(li.size),
        "pose_graph_initial_error": F0,
        "pose_graph_final_error": F1,
        "pose_graph_iterations": int(sol.num_accepted_steps),
        "pose_graph_converged": bool(sol.converged),
        "ate_pose_graph_initial_m": ate0,
        "ate_pose_graph_m": ate1,
    }


FASTSLAM_PARTICLES = 8


def _fastslam_figure(ctx, args, sim_key, filter_key):
    """``fastslam.png``: grid FastSLAM on a simulated laser run in the room."""
    import jax
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    from .. import fastslam, geometry, grid, metrics, plot, sim

    cfg = sim.default_laser_config()
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, num_steps=args.steps)
    run = sim.simulate_laser_run(cfg, key=sim_key)
    spec = grid.GridSpec(origin=np.array([-0.5, -0.5]), resolution=0.1, shape=(90, 110))
    params = fastslam.FastSlamParams(
        spec=spec,
        angles=run.beam_angles,
        odometry_cov=run.odometry_cov,
        mapping=grid.MappingParams(max_range=run.max_range, usable_range=8.0),
        likelihood=grid.LikelihoodFieldParams(sigma_hit=0.05, max_range=run.max_range),
    )
    p0 = fastslam.init_particles(FASTSLAM_PARTICLES, run.poses[0], spec, cfg.num_steps)
    res = fastslam.run(p0, run.odometry, run.scans, key=filter_key, params=params)
    traj = np.asarray(res.trajectory)  # pose at scan t = poses[t + 1]
    truth = np.asarray(run.poses[1:])
    _, odo = jax.lax.scan(lambda x, u: (geometry.compose(x, u),) * 2, run.poses[0], run.odometry)
    odo = np.asarray(odo)
    ate = float(metrics.ate(jnp.asarray(traj), jnp.asarray(truth), align=False).translation_rmse)
    ate_odo = float(metrics.ate(jnp.asarray(odo), jnp.asarray(truth), align=False).translation_rmse)
    fig, ax = plt.subplots(figsize=(8, 6.5))
    plot.occupancy_grid(np.asarray(res.map), origin=np.asarray(spec.origin),
                        resolution=float(spec.resolution), ax=ax)  # fmt: skip
    for w in np.asarray(cfg.walls):
        ax.plot(w[:, 0], w[:, 1], "-", color="C2", lw=0.6, alpha=0.8)
    ax.plot(truth[:, 0], truth[:, 1], "-", color="0.3", lw=1.5, label="truth")
    ax.plot(odo[:, 0], odo[:, 1], ":", color="C1", lw=1.2, label=f"odometry ({ate_odo:.3f} m)")
    ax.plot(traj[:, 0], traj[:, 1], "-", color="C0", lw=1, label=f"FastSLAM ({ate:.3f} m)")
    ax.set_title(f"grid FastSLAM, {FASTSLAM_PARTICLES} particles, {cfg.num_steps} scans: best "
                 "particle's map\n(true walls in green; ATE unaligned in the legend)")  # fmt: skip
    ax.legend(loc="upper right", fontsize=8)
    path = plot.save(fig, ctx.path("fastslam.png"))
    return path, {
        "fastslam_particles": FASTSLAM_PARTICLES,
        "fastslam_scans": int(cfg.num_steps),
        "ate_fastslam_m": ate,
        "ate_fastslam_odometry_m": ate_odo,
        "fastslam_map_fits": bool(res.fits),
    }


COMMAND = Command(
    name="demo",
    help="simulate the built-in landmark scenario and write one figure per estimator into --out",
    add_arguments=_add_arguments,
    run=_run,
    takes_input=False,
)
