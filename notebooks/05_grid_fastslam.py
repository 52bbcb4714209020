# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Grid FastSLAM on the raw Intel log: map, trajectory against GMapping, proposal matters
#
# `fastslam.run` is a Rao-Blackwellised particle filter with one log-odds occupancy grid per
# particle: sample the odometry increment, optionally refine it by scan matching against the
# particle's own map (GMapping's proposal: hill climbing on a likelihood field of a local
# distance map), weight by the likelihood field, integrate the scan, resample when
# `N_eff < N/2`. This notebook runs it on a prefix of the Intel Research Lab log with **raw**
# odometry (`intel-mrpt-raw.log.gz`), shows the best particle's map, and scores its trajectory
# with the relation error of Kümmerle et al. (2009) against GMapping's poses at the scans that
# also appear in GMapping's corrected log (`intel-mrpt-raw_gfs_matches.txt`; GMapping is a
# reference, not ground truth). Then the same filter with the plain odometry proposal
# (`num_iterations = 0`), which with few particles cannot keep the map consistent. Last, with the
# `jaxslam fastslam` command's GMapping-style configuration, the success rate over seeds against
# the number of particles for both proposals.
#
# Real data come from `JAXSLAM_DATA`; without it a simulated laser run in the built-in room is
# used (scored against its true poses) and the notebook says so. `JAXSLAM_SMOKE=1` uses 80 scans,
# 4 particles and a 10 cm grid, and runs only the scan-matched proposal.

# %%
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import itertools

import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import fastslam, geometry, grid, io, metrics, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
DATA = os.environ.get("JAXSLAM_DATA")
LASER = pathlib.Path(DATA) / "laser" if DATA else None
HAVE_DATA = LASER is not None and (LASER / "intel-mrpt-raw.log.gz").is_file()

# %% [markdown]
# ## Data
# The odometry increment ending at scan `t` is `between(odom[t−1], odom[t])` of the FLASER
# lines' odometry poses (zero for the first scan). Reference relations: for every pair of
# matched scans `(a, b)` in the prefix, GMapping's relative pose `between(g_a, g_b)`.

# %%
if HAVE_DATA:
    S = 80 if SMOKE else 600
    num_particles = 4 if SMOKE else 20
    log = io.read_carmen(LASER / "intel-mrpt-raw.log.gz")
    gm = io.read_gfs_matches(LASER / "intel-mrpt-raw_gfs_matches.txt")
    fr = log.front
    odo_pose = np.asarray(fr.odom_pose[:S])
    scans = jnp.asarray(fr.ranges[:S])
    angles = jnp.asarray(fr.angles[0])
    r_max = float(fr.max_range[0])
    sel = gm.raw_index < S
    ref_index, ref_pose = gm.raw_index[sel], gm.pose[sel]
    source = f"Intel raw log, first {S} scans"
    odo_cov = np.diag([0.02, 0.02, 0.01]) ** 2  # the CLI's default, not tuned on this log
    usable = 10.0
else:
    print("JAXSLAM_DATA is not set: a simulated laser run in the built-in room replaces Intel")
    S, num_particles = (80, 4) if SMOKE else (200, 20)
    run = sim.simulate_laser_run(sim.default_laser_config(), key=jr.key(3))
    truth = np.asarray(run.poses[1 : S + 1])
    odo_pose = np.asarray(
        jax.lax.scan(lambda x, u: (geometry.compose(x, u),) * 2, run.poses[0], run.odometry[:S])[1]
    )
    scans, angles, r_max = run.scans[:S], run.beam_angles, float(run.max_range)
    ref_index = np.arange(0, S, 10)
    ref_pose = truth[ref_index]
    source = f"simulated room, {S} scans (no JAXSLAM_DATA)"
    odo_cov = np.asarray(run.odometry_cov)
    usable = 8.0
prev = np.concatenate([odo_pose[:1], odo_pose[:-1]])
inc = jax.vmap(geometry.between)(jnp.asarray(prev), jnp.asarray(odo_pose))
pairs = np.array(list(itertools.combinations(range(len(ref_index)), 2)))
rel_i, rel_j = ref_index[pairs[:, 0]], ref_index[pairs[:, 1]]
rel = jax.vmap(geometry.between)(
    jnp.asarray(ref_pose[pairs[:, 0]]), jnp.asarray(ref_pose[pairs[:, 1]])
)
print(f"{source}: {len(ref_index)} reference poses, {len(pairs)} relations")
assert len(pairs) >= 3

# %% [markdown]
# ## Grid FastSLAM with the scan-matched proposal, and with the odometry proposal
# Same particles, seed and weighting; only `num_iterations` (static: each variant is one
# compilation) differs. `likelihood_scale = 0.1` tempers the independent-beam likelihood (as
# GMapping's `lskip`/`ogain` do).

# %%
spec = grid.spec_from_poses(
    odo_pose, resolution=0.1, max_range=usable, margin=3.0 if SMOKE else 5.0
)


def params(iterations):
    return fastslam.FastSlamParams(
        spec=spec,
        angles=angles,
        odometry_cov=odo_cov,
        mapping=grid.MappingParams(max_range=r_max, usable_range=usable),
        likelihood=grid.LikelihoodFieldParams(sigma_hit=0.1, max_range=r_max),
        num_iterations=iterations,
        match_range=8.0,
        max_distance=1.0,
        likelihood_scale=0.1,
    )


p0 = fastslam.init_particles(num_particles, jnp.asarray(odo_pose[0]), spec, S)
results, scores, seconds = {}, {}, {}
# Each variant is a separate compilation of the whole filter (most of a smoke run's cost), so
# smoke mode runs only the scan-matched proposal and checks it against raw odometry; the
# comparison with the odometry proposal runs at full size.
variants = (("scan-matched", 10),) if SMOKE else (("scan-matched", 10), ("odometry", 0))
if SMOKE:
    print("smoke mode: the odometry-proposal variant is skipped (full size runs it)")
for label, iterations in variants:
    t0 = time.perf_counter()
    res = fastslam.run(p0, inc, scans, key=jr.key(0), params=params(iterations))
    jax.block_until_ready(res)
    seconds[label] = time.perf_counter() - t0
    traj = res.trajectory
    assert np.all(np.isfinite(np.asarray(traj))) and bool(res.fits)
    results[label] = res
    scores[label] = metrics.relation_error(traj, jnp.asarray(rel_i), jnp.asarray(rel_j), rel)
scores["raw odometry"] = metrics.relation_error(
    jnp.asarray(odo_pose), jnp.asarray(rel_i), jnp.asarray(rel_j), rel
)
for label, e in scores.items():
    extra = f", {seconds[label]:.1f} s incl. compilation" if label in seconds else ""
    print(f"{label:13s}: relation error {float(e.translation_mean):.3f} m, "
          f"{np.degrees(float(e.rotation_mean)):.2f}°{extra}")  # fmt: skip
e_sm, e_odo = scores["scan-matched"], scores["raw odometry"]
assert float(e_sm.translation_mean) < 0.5 * float(e_odo.translation_mean)
if "odometry" in scores:
    assert float(e_sm.translation_mean) <= float(scores["odometry"].translation_mean)
n_res = int(np.sum(np.asarray(results["scan-matched"].resampled)))
print(f"scan-matched run: {n_res} resampling steps in {S} scans, final N_eff "
      f"{float(results['scan-matched'].n_eff[-1]):.1f} of {num_particles}")  # fmt: skip

# %% [markdown]
# ## Figure
# The best particle's map for each proposal, its trajectory, and the reference poses placed in
# the estimate's frame (an SE(2) alignment of the reference positions onto the scan-matched
# trajectory at the matched scans, only for drawing; the relation error needs no alignment).

# %%
traj_sm = np.asarray(results["scan-matched"].trajectory)
al = metrics.align(jnp.asarray(ref_pose[:, :2]), jnp.asarray(traj_sm[ref_index, :2]))
ref_in_est = np.asarray(metrics.apply_to_poses(al, jnp.asarray(ref_pose)))
origin, res_m = np.asarray(spec.origin), float(spec.resolution)
shown = [label for label in ("scan-matched", "odometry") if label in results]
fig, axes = plt.subplots(1, len(shown), figsize=(7 * len(shown), 7), squeeze=False)
for ax, label in zip(axes[0], shown):
    r = results[label]
    plot.occupancy_grid(np.asarray(r.map), origin=origin, resolution=res_m, ax=ax)
    t = np.asarray(r.trajectory)
    ax.plot(t[:, 0], t[:, 1], "-", color="C0", lw=1, label="best particle's path")
    ax.plot(odo_pose[:, 0], odo_pose[:, 1], ":", color="C1", lw=1, label="raw odometry")
    ax.plot(ref_in_est[:, 0], ref_in_est[:, 1], "o", mfc="none", color="C3", ms=7,
            label="GMapping poses (aligned)" if HAVE_DATA else "true poses (aligned)")  # fmt: skip
    e = scores[label]
    ax.set_title(f"{label} proposal, {num_particles} particles: relation error "
                 f"{float(e.translation_mean):.3f} m / "
                 f"{np.degrees(float(e.rotation_mean)):.2f}°")  # fmt: skip
    ax.legend(fontsize=8, loc="lower left")
fig.suptitle(f"grid FastSLAM, {source}; raw odometry: {float(e_odo.translation_mean):.3f} m / "
             f"{np.degrees(float(e_odo.rotation_mean)):.2f}°")  # fmt: skip
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "05_grid_fastslam.png")))

# %% [markdown]
# ## Success rate against the number of particles, for both proposals
# The `jaxslam fastslam` command's filter settings, written out here: GMapping's kernel score,
# map updates after 0.5 m / 0.25 rad of odometry (matching also in between), motion-proportional
# sampling noise, weights `l / (3 N)`, 25 hill-climbing iterations (0 for the odometry proposal;
# the command's `--refinements none`: its default since 2026-12-20 stops the climb GMapping's
# way, after 5 step halvings, which on the whole log gave 10/10 seeds with 30 particles too,
# `bench/results/fastslam_study_r5.json`), float32 maps, and the command's 5 cm cells with
# 30 m of usable range (smoke mode keeps this notebook's 10 cm and 10 m). Measured at full
# size (2026-12-18, 600 scans, 5 seeds):
# scan-matched 5/5, 5/5, 4/5 successes with 5, 10, 30 particles (relation error 0.065-0.086,
# 0.054-0.080, 0.062-0.105 m: the one failure misses by 5 mm); odometry proposal 0/5 at every
# count (0.16-0.25 m). With this notebook's 10 cm cells and 10 m of usable range instead (the
# earlier version of this study), the scan-matched counts were 0/5, 2/5, 2/5. The whole log with
# the command's settings gives 10/10 with 30 particles (0.058-0.079 m). A run succeeds when its
# relation error meets the
# issue's bound (0.10 m and 2°), measured as the issue and `bench/fastslam.py` do: over
# consecutive reference scans only (the figures above use every pair of reference scans, which
# weighs long-range drift). Seeds change the sampling noise and resampling. The study the issue
# asks for (10 seeds, 30 particles, the whole log) is `python -m bench.fastslam --study`; its
# result is in `bench/results/fastslam_study.json`. Smoke mode: 4 particles, 2 seeds,
# scan-matched only.

# %%
counts = (4,) if SMOKE else (5, 10, 30)
seeds = range(2 if SMOKE else 5)
proposals = (("scan-matched", 25),) if SMOKE else (("scan-matched", 25), ("odometry", 0))
z32 = jnp.asarray(scans, jnp.float32)
inc32 = jnp.asarray(inc, jnp.float32)
con_i, con_j = jnp.asarray(ref_index[:-1]), jnp.asarray(ref_index[1:])
con_rel = jax.vmap(geometry.between)(jnp.asarray(ref_pose[:-1]), jnp.asarray(ref_pose[1:]))


# The command's 5 cm cells and 30 m of usable range (smoke mode, and the simulated room: this
# notebook's 10 cm and the first section's range). The estimate leaves the raw odometry's
# extent: the grid reaches 7 m beyond the usable range around it, as in bench/fastslam.py.
full = HAVE_DATA and not SMOKE
study_res, study_usable = (0.05, 30.0) if full else (0.1, usable)
study_spec = grid.spec_from_poses(odo_pose, resolution=study_res, max_range=study_usable,
                                  margin=7.0)  # fmt: skip


def gmapping_params(n, iterations):
    return fastslam.FastSlamParams(
        spec=study_spec,
        angles=angles,
        odometry_cov=np.diag([0.01, 0.01, 0.005]) ** 2,
        mapping=grid.MappingParams(max_range=r_max, usable_range=study_usable),
        num_iterations=iterations,
        match_range=15.0,
        match_step=(0.1, 0.1, 0.1),
        likelihood_scale=1.0 / (3.0 * n),
        scorer="kernel",
        motion_noise=(0.1, 0.2, 0.1, 0.2),
        update_distance=0.5,
        update_angle=0.25,
        match_between_updates=True,
    )


success = {}
for (label, iterations), n in itertools.product(proposals, counts):
    prm = gmapping_params(n, iterations)
    start = fastslam.init_particles(n, jnp.asarray(odo_pose[0], jnp.float32), study_spec, S)
    ok, err, t0 = [], [], time.perf_counter()
    for seed in seeds:
        r = fastslam.run(start, inc32, z32, key=jr.key(seed), params=prm)
        e = metrics.relation_error(r.trajectory, con_i, con_j, con_rel)
        et, er = float(e.translation_mean), float(np.degrees(float(e.rotation_mean)))
        ok.append(et <= 0.10 and er <= 2.0)
        err.append(et)
    success[label, n] = float(np.mean(ok))
    print(f"{label:13s} {n:3d} particles: success {sum(ok)}/{len(ok)}, relation error "
          f"{min(err):.3f}-{max(err):.3f} m ({time.perf_counter() - t0:.1f} s incl. "
          "compilation)")  # fmt: skip
assert all(0.0 <= v <= 1.0 for v in success.values())
if not SMOKE:  # the scan-matched proposal with the most particles must be the most reliable
    assert success["scan-matched", counts[-1]] >= success["odometry", counts[-1]]

fig, ax = plt.subplots(figsize=(6, 4))
for label, _ in proposals:
    ax.plot(counts, [success[label, n] for n in counts], "o-", label=f"{label} proposal")
ax.set_xscale("log")
ax.minorticks_off()
ax.set_xticks(counts, [str(n) for n in counts])
ax.set_ylim(-0.05, 1.05)
ax.set_xlabel("particles")
ax.set_ylabel(f"success rate over {len(seeds)} seeds")
ax.set_title(f"grid FastSLAM, {source}: relation error ≤ 0.10 m and ≤ 2°")
ax.legend()
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "05_success_rate.png")))
