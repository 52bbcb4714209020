# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # EKF-SLAM: UTIAS MRCLAM robot 1, and consistency with hidden-id data association
#
# Part 1 runs `filters.run_ekf_slam` (known ids) on robot 1 of UTIAS MRCLAM Dataset 1: velocity
# commands at ~67 Hz drive `models.velocity_motion` with noise growing with the motion, and
# barcode sightings give [range, bearing] updates of 15 landmarks. The noise is set a priori
# (the `jaxslam ekfslam` command's values; no tuning on the ground truth). We check the
# normalised innovation squared (NIS, `νᵀ S⁻¹ ν ~ χ²₂` per update when the noise model is right)
# against its χ² band, and score the landmark map against `Landmark_Groundtruth.dat` after an
# SE(2) alignment, with the ground truth of subjects 11 and 17 swapped back (the dataset's
# labels of those two are exchanged; see `datasets/SOURCES.md`). Robot ground truth is not in the
# stored copy, so the trajectory itself is not scored.
#
# Part 2 hides the landmark ids in a batch of simulated runs (`jax.vmap` over seeds) and lets the
# filter associate by nearest neighbour (`association="nn"`, χ² gating) and, for one run, by
# joint compatibility (JCBB). It compares the pose NEES (`~ χ²₃` when consistent) averaged over
# runs with the Monte Carlo χ² band and counts association errors against the simulator's ids.
#
# Real data come from `JAXSLAM_DATA` (the shared datasets directory); without it Part 1 runs on a
# simulated run instead and says so. `JAXSLAM_SMOKE=1` uses a prefix of the log and fewer runs.

# %%
import dataclasses
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import filters, geometry, io, metrics, models, plot, sim
from jaxslam.cli._ekfslam import MRCLAM_ALPHAS, MRCLAM_R_SIGMAS, _pad_obs

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
DATA = os.environ.get("JAXSLAM_DATA")
MRCLAM = pathlib.Path(DATA) / "landmark" / "MRCLAM_Dataset1" if DATA else None
key = jr.key(0)

# %% [markdown]
# ## Part 1: MRCLAM robot 1
# Each odometry record `(t, v, ω)` is one prediction over `dt` = the time to the next record;
# each sighting goes to the step whose interval holds its time (the CLI's preparation, reused
# here: `_pad_obs` groups sightings into padded `(T, max_obs)` arrays with a `valid` mask).
# Noise: range σ 0.15 m, bearing σ 0.07 rad, velocity-model alphas `(0.01, 0.001, 0.01, 0.01)`.

# %%
if MRCLAM is not None and MRCLAM.is_dir():
    source = "MRCLAM robot 1"
    d = io.read_mrclam(MRCLAM, robot=1)
    T = 6000 if SMOKE else d.odometry_time.size  # smoke: the first ~90 s of ~1490 s
    t = d.odometry_time[:T]
    dt = np.diff(t, append=t[-1])
    controls = np.column_stack([d.odometry[:T, 0], d.odometry[:T, 1], dt])
    step_of = np.searchsorted(t, d.measurement_time, side="right") - 1
    keep = (step_of >= 0) & (d.measurement_time <= t[-1])
    Z, I, V = _pad_obs(step_of[keep], d.measurement[keep], d.measurement_subject[keep] - 6, T)
    R = np.diag(np.square(MRCLAM_R_SIGMAS))
    Q = np.asarray(
        jax.vmap(models.velocity_noise_cov, in_axes=(0, None))(
            jnp.asarray(controls), jnp.asarray(MRCLAM_ALPHAS)
        )
    )
    motion, L, x0 = models.velocity_motion, 15, np.zeros(3)
    truth_d = io.swap_mrclam_landmarks(d)  # subjects 11 and 17 swapped back for scoring
    truth_lm = {int(s): xy for s, xy in zip(truth_d.landmark_subject, truth_d.landmark)}
    print(f"{source}: {T} odometry records ({t[-1] - t[0]:.0f} s), {int(V.sum())} sightings")
else:
    source = "simulated run (JAXSLAM_DATA unset: MRCLAM not available)"
    print("JAXSLAM_DATA is not set: Part 1 runs on a simulated landmark run instead of MRCLAM")
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=300)
    k1, key = jr.split(key)
    srun = sim.simulate(cfg, key=k1)
    controls, Q = np.asarray(srun.odometry), np.asarray(srun.odometry_cov)
    Z, I, V, R = (np.asarray(a) for a in (srun.z, srun.ids, srun.valid, srun.R))
    I = np.where(V, I, 0)
    T, motion, L, x0 = controls.shape[0], models.odometry_motion, 16, np.asarray(srun.poses[0])
    truth_lm = {k + 6: xy for k, xy in enumerate(np.asarray(srun.landmarks))}  # "subjects" 6..

CHUNK = 2048 if not SMOKE else 6000  # fixed-size chunks: one compilation for the whole log
chunk = min(CHUNK, T)
n_chunks = -(-T // chunk)
pad = n_chunks * chunk - T


def padded(a, fill=0):
    a = np.asarray(a)
    return np.concatenate([a, np.full((pad, *a.shape[1:]), fill, a.dtype)]) if pad else a


Q_all = np.broadcast_to(Q, (T, *np.shape(Q)[-2:])) if np.ndim(Q) == 2 else Q
arrays = [padded(controls), padded(Q_all), padded(Z, 1.0), padded(I), padded(V, False)]


@jax.jit
def slam_chunk(state, u, q, z, ids, valid, R):
    return filters.run_ekf_slam(motion, state, u, q, z, ids, valid, R)


def run_log(R):
    """The whole (prefix of the) log in chunks; R is traced, so a new R does not recompile."""
    b0 = filters.Gaussian(mean=jnp.asarray(x0, float), cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
    state = filters.init_slam_state(b0, L)
    poses, nis, nup = [], [], []
    for c in range(n_chunks):
        sl = slice(c * chunk, (c + 1) * chunk)
        res = slam_chunk(state, *(jnp.asarray(a[sl]) for a in arrays), jnp.asarray(R))
        state = res.final
        poses.append(np.asarray(res.pose.mean[1:]))
        nis.append(np.asarray(res.nis))
        nup.append(np.asarray(res.num_updates))
    poses = np.concatenate([np.asarray(x0)[None], np.concatenate(poses)[:T]])
    return state, poses, np.concatenate(nis)[:T], np.concatenate(nup)[:T]


state, poses, nis, nup = run_log(R)
print(f"{int(nup.sum())} updates, {int(state.seen.sum())} landmarks initialised")

# %% [markdown]
# ### NIS against the χ² band
# The per-step NIS of `k` sequential updates is a sum of `k` independent `χ²₂` values. Over a
# window of `N` updates the mean NIS lies in `chi2_interval(N, 2)` (95 %) when the filter is
# consistent. Single updates are compared with the 95 % quantile of `χ²₂` (5.99).

# %%
upd = nup > 0
per_update = nis[upd] / nup[upd]  # steps with one update dominate; this is their NIS
window = 25 if SMOKE else 100
cum_nis, cum_n = np.cumsum(nis[upd]), np.cumsum(nup[upd])
ends = np.searchsorted(cum_n, np.arange(window, cum_n[-1] + 1, window))
win_nis = np.diff(np.concatenate([[0.0], cum_nis[ends]])) / np.diff(
    np.concatenate([[0], cum_n[ends]])
)
band = metrics.chi2_interval(window, 2, 0.05)
q95 = float(metrics.chi2_ppf(0.95, 2.0))
nis_mean = float(nis.sum() / nup.sum())
frac_win = float(np.mean((win_nis >= float(band.lower)) & (win_nis <= float(band.upper))))
frac_single = float(np.mean(per_update[nup[upd] == 1] <= q95))
print(f"mean NIS per update {nis_mean:.2f} (2 when consistent); windows of {window} updates "
      f"inside the 95 % band [{float(band.lower):.2f}, {float(band.upper):.2f}]: {frac_win:.0%}; "
      f"single updates below χ²₂(0.95) = {q95:.2f}: {frac_single:.1%}")  # fmt: skip
assert np.isfinite(nis_mean) and nis_mean > 0

# %% [markdown]
# On MRCLAM the a priori measurement noise turns out pessimistic: a mean NIS well below 2 says
# the innovations are smaller than the filter expects. As a study (not a tuning used elsewhere),
# the same log with the measurement σ divided by 3 — `R / 9`, one more run of the same compiled
# function:

# %%
if source.startswith("MRCLAM") and SMOKE:
    print("smoke mode: the R / 9 study (a second pass over the log) is skipped")
elif source.startswith("MRCLAM"):
    state_t, poses_t, nis_t, nup_t = run_log(R / 9.0)
    nis_mean_t = float(nis_t.sum() / nup_t.sum())
    idx_t = np.array([k for k in np.nonzero(np.asarray(state_t.seen))[0] if int(k) + 6 in truth_lm])
    rmse_t = float(
        metrics.landmark_rmse(
            state_t.landmarks[idx_t], jnp.asarray(np.stack([truth_lm[int(k) + 6] for k in idx_t]))
        ).rmse
    )
    print(f"σ/3: mean NIS {nis_mean_t:.2f} per update (a priori σ: {nis_mean:.2f}); "
          f"map RMSE {rmse_t:.3f} m")  # fmt: skip

# %% [markdown]
# ### The map against the ground truth
# Landmark slot `k` is subject `k + 6`. `metrics.landmark_rmse` fits the SE(2) alignment of the
# estimate onto the truth (least squares) and reports the RMSE after it; the figure draws the
# truth in the estimate's frame.

# %%
seen = np.asarray(state.seen)
lm_est = np.asarray(state.landmarks)
lm_cov = np.asarray(state.cov)
idx = np.array([k for k in np.nonzero(seen)[0] if int(k) + 6 in truth_lm])
est, tru = lm_est[idx], np.stack([truth_lm[int(k) + 6] for k in idx])
score = metrics.landmark_rmse(jnp.asarray(est), jnp.asarray(tru))
rmse = float(score.rmse)
print(f"{source}: {len(idx)} landmarks, RMSE {rmse:.3f} m after SE(2) alignment")
if source.startswith("MRCLAM"):
    d_unswapped = {int(s): xy for s, xy in zip(d.landmark_subject, d.landmark)}
    tru_u = np.stack([d_unswapped[int(k) + 6] for k in idx])
    rmse_u = float(metrics.landmark_rmse(jnp.asarray(est), jnp.asarray(tru_u)).rmse)
    print(f"  (with the published labels of subjects 11 and 17: {rmse_u:.3f} m)")
    # the CLI's full run reaches 0.105 m; a 90 s prefix has seen each landmark only a few times
    assert rmse < (0.5 if SMOKE else 0.2)
inv = geometry.inverse(score.alignment.pose)
tru_est = np.asarray(jax.vmap(geometry.transform_from, in_axes=(None, 0))(inv, jnp.asarray(tru)))

fig, (ax, ax2) = plt.subplots(1, 2, figsize=(14, 6.5), gridspec_kw={"width_ratios": [1, 1.2]})
ax.plot(poses[:, 0], poses[:, 1], lw=0.5, color="C0", label="EKF-SLAM trajectory")
ax.scatter(est[:, 0], est[:, 1], marker="+", color="C3", s=50, label="landmarks (estimate)")
for k in idx:
    s = 3 + 2 * int(k)
    plot.covariance_ellipse(lm_est[k], lm_cov[s : s + 2, s : s + 2], n_sigma=3.0, ax=ax,
                            edgecolor="C3", alpha=0.7)  # fmt: skip
ax.scatter(tru_est[:, 0], tru_est[:, 1], s=70, facecolors="none", edgecolors="k",
           label="ground truth (aligned)")  # fmt: skip
ax.set_aspect("equal", adjustable="datalim")
ax.set_xlabel("x [m]")
ax.set_ylabel("y [m]")
ax.set_title(f"{source.split(' (')[0]}: map RMSE {rmse:.3f} m (aligned), 3σ ellipses")
ax.legend(fontsize=8, loc="best")
steps_upd = np.nonzero(upd)[0]
ax2.semilogy(steps_upd, np.maximum(per_update, 1e-4), ".", ms=2, color="C0", alpha=0.5,
             label="NIS per update")  # fmt: skip
ax2.axhline(q95, color="C1", ls="--", label="χ²₂ 95 % quantile")
win_steps = steps_upd[ends]
ax2.plot(win_steps, win_nis, "-", color="C3", lw=1.5, label=f"mean over {window} updates")
ax2.axhline(float(band.lower), color="C3", ls=":", lw=1)
ax2.axhline(float(band.upper), color="C3", ls=":", lw=1, label=f"95 % band of a {window}-mean")
ax2.set_xlabel("step (odometry record)")
ax2.set_ylabel("NIS")
ax2.set_title(f"NIS: mean {nis_mean:.2f} per update (2 if consistent)")
ax2.legend(fontsize=8, loc="lower right")
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "03_mrclam_map_nis.png")))

# %% [markdown]
# ## Part 2: NEES with hidden ids on simulated runs
# The built-in scenario with `known_ids=False`: the filter sees only [range, bearing]. Each run
# of the batch is one `run_ekf_slam(..., association="nn")` under `jax.vmap` over seeds (the
# same call with `association="known"` is the reference). With `N` runs the run-averaged NEES
# at each step lies in `chi2_interval(N, 3)` (95 %) when the filter is consistent.
# `filters.association_errors` counts updates of the wrong landmark and duplicated landmarks
# against the simulator's true ids.

# %%
num_runs = 8 if SMOKE else 64
# smoke mode compiles only the NN variant (each variant of the filter is one XLA compilation)
ASSOCIATIONS = ("nn",) if SMOKE else ("known", "nn")
num_steps = 150 if SMOKE else 300
cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps, known_ids=False)
L2 = 16 + 4  # a few spare slots for spurious landmarks


def one_run(k, association):
    r = sim.simulate(cfg, key=k)
    b = filters.Gaussian(mean=r.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
    ids = jnp.where(r.valid, r.true_ids, 0)  # read only by association="known"
    out = filters.run_ekf_slam(models.odometry_motion, b, r.odometry, r.odometry_cov, r.z, ids,
                               r.valid, r.R, max_landmarks=L2, association=association)  # fmt: skip
    e = jax.vmap(metrics.nees)(r.poses[1:], out.pose.mean[1:], out.pose.cov[1:])
    return e, out.slot, out.event, r.true_ids, r.valid


keys = jr.split(jr.key(1), num_runs)
batch = {a: jax.jit(jax.vmap(lambda k, a=a: one_run(k, a)))(keys) for a in ASSOCIATIONS}
band3 = metrics.chi2_interval(num_runs, 3, 0.05)
summary = {}
for a, (e, slot, event, tid, val) in batch.items():
    e = np.asarray(e)
    scores = [
        filters.association_errors(slot[r], event[r], tid[r], val[r], L2) for r in range(num_runs)
    ]
    wrong = sum(s.wrong for s in scores)
    dup = sum(s.duplicates for s in scores)
    n = sum(s.num_measurements for s in scores)
    mean_nees = e.mean(axis=0)
    inside = float(np.mean((mean_nees >= float(band3.lower)) & (mean_nees <= float(band3.upper))))
    summary[a] = dict(nees=mean_nees, inside=inside, wrong=wrong, dup=dup, n=n)
    print(f"{a:5s}: run-averaged NEES inside the 95 % band at {inside:.0%} of steps "
          f"(mean {mean_nees.mean():.2f}); association: {wrong} wrong updates, {dup} duplicate "
          f"landmarks in {n} measurements")  # fmt: skip
if "known" in summary:
    assert summary["known"]["wrong"] == 0 and summary["known"]["dup"] == 0
assert (summary["nn"]["wrong"] + summary["nn"]["dup"]) / summary["nn"]["n"] < 0.05

# %% [markdown]
# JCBB (joint compatibility branch and bound, a host search through `jax.pure_callback`) on the
# first run of the batch (full mode only). On this map, with landmarks 4 m apart, it should do
# about as well as nearest neighbour.

# %%
if not SMOKE:
    e_j, slot_j, event_j, tid_j, val_j = jax.jit(lambda k: one_run(k, "jcbb"))(keys[0])
    sj = filters.association_errors(slot_j, event_j, tid_j, val_j, L2)
    print(f"jcbb (run 0): {sj.wrong} wrong updates, {sj.duplicates} duplicates in "
          f"{sj.num_measurements} measurements; mean NEES {float(np.mean(e_j)):.2f}")  # fmt: skip
    assert (sj.wrong + sj.duplicates) / sj.num_measurements < 0.05

# %%
fig, ax = plt.subplots(figsize=(9, 4.5))
t = np.arange(1, num_steps + 1)
for a, color in zip(ASSOCIATIONS, ("C0", "C3")):
    s = summary[a]
    ax.semilogy(
        t,
        s["nees"],
        color=color,
        lw=1,
        label=f"{a} ids: inside {s['inside']:.0%}, {s['wrong'] + s['dup']} assoc. errors",
    )
ax.axhline(float(band3.lower), color="0.4", ls=":")
ax.axhline(float(band3.upper), color="0.4", ls=":", label=f"95 % band, {num_runs} runs")
ax.axhline(3.0, color="0.6", lw=0.8)
ax.set_xlabel("step")
ax.set_ylabel(f"pose NEES averaged over {num_runs} runs")
ax.set_title("EKF-SLAM consistency with known and hidden (nearest-neighbour) data association")
ax.legend(fontsize=8)
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "03_nees_hidden_ids.png")))
