# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Kalman basics: from the worked 1-D examples to EKF localization with a smoother
#
# The Kalman filter in one dimension is two rules. A measurement update fuses two Gaussians,
# `μ = (σ_z² μ₀ + σ₀² z) / (σ₀² + σ_z²)`, `σ² = σ₀² σ_z² / (σ₀² + σ_z²)`; a motion update adds
# them, `μ' = μ + u`, `σ'² = σ² + σ_u²`. jaxslam's `filters.kf_update` / `filters.kf_predict` are
# the matrix form of these rules (Joseph-form covariance, Cholesky solve). This notebook checks
# them on the worked examples of the mapping courses, runs a 1-D tracker, and then goes to the
# non-linear case: EKF localization of a simulated robot on a known landmark map
# (`filters.localize`, range-bearing updates, `jax.jacfwd` Jacobians) followed by the
# Rauch–Tung–Striebel smoother (`filters.smooth_localization`). It ends with the trajectory and
# its covariance ellipses and with the per-axis errors against their ±3σ bands.
#
# Run as a script (`python notebooks/02_kalman_basics.py`) or open it in Jupyter with jupytext.
# `JAXSLAM_SMOKE=1` shrinks the sizes (CI runs it that way).

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import dataclasses

import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import filters, geometry, metrics, models, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
key = jr.key(0)


def gauss1(mean, var):
    """A 1-D Gaussian belief as a jaxslam ``filters.Gaussian``."""
    return filters.Gaussian(mean=jnp.array([float(mean)]), cov=jnp.array([[float(var)]]))


H1, I1 = jnp.eye(1), jnp.eye(1)
# One compiled update and one compiled predict serve every 1-D example (same shapes), instead of
# dispatching each of their small operations eagerly (each eager op is its own compilation).
kf_update = jax.jit(filters.kf_update)
kf_predict = jax.jit(filters.kf_predict)

# %% [markdown]
# ## Worked example 1: fusing two measurements
# A belief `N(2, 2)` fused with a measurement `z = 0` of variance 1 gives
# `μ = (1·2 + 2·0)/3 = 2/3` and `σ² = 2·1/3 = 2/3`. The posterior is more certain than either.

# %%
post, info = kf_update(gauss1(2.0, 2.0), jnp.array([0.0]), H1, jnp.array([[1.0]]))
print(f"N(2, 2) ⊕ N(0, 1) -> mean {float(post.mean[0]):.6f}, var {float(post.cov[0, 0]):.6f}")
assert np.allclose([post.mean[0], post.cov[0, 0]], [2 / 3, 2 / 3], atol=1e-12)

# %% [markdown]
# ## Worked example 2: prior 10 (variance 8), measurement 13 (variance 2)
# The gain is `K = 8 / (8 + 2) = 0.8`: `μ = 10 + 0.8 (13 − 10) = 12.4`, `σ² = (1 − 0.8) 8 = 1.6`.
# The innovation `ν = 3` with `S = 10` has NIS `ν²/S = 0.9`.

# %%
post, info = kf_update(gauss1(10.0, 8.0), jnp.array([13.0]), H1, jnp.array([[2.0]]))
print(
    f"N(10, 8) ⊕ N(13, 2) -> mean {float(post.mean[0]):.6f}, var {float(post.cov[0, 0]):.6f}, "
    f"NIS {float(info.nis):.3f}"
)
assert np.allclose([post.mean[0], post.cov[0, 0], info.nis], [12.4, 1.6, 0.9], atol=1e-12)

# %% [markdown]
# ## Worked example 3: motion adds uncertainty
# `N(8, 4)` moved by `u = 10` with motion variance 6 is `N(18, 10)`: `kf_predict` with `F = 1`,
# `B = 1`, `Q = 6`.

# %%
pred = kf_predict(gauss1(8.0, 4.0), I1, jnp.array([[6.0]]), B=I1, u=jnp.array([10.0]))
print(f"N(8, 4) + N(10, 6) -> mean {float(pred.mean[0]):.6f}, var {float(pred.cov[0, 0]):.6f}")
assert np.allclose([pred.mean[0], pred.cov[0, 0]], [18.0, 10.0], atol=1e-12)

# %% [markdown]
# ## A 1-D tracker: the variance converges to the Riccati fixed point
# Move by `u = 1` (variance `q`) and measure the position (variance `r`) every step. The
# posterior variance `p` settles where predict-then-update maps it to itself:
# `p = (p + q) r / (p + q + r)`, i.e. `p² + q p − q r = 0`, `p* = (−q + √(q² + 4 q r)) / 2`.
# `filters.kalman_filter` runs the recursion as one `lax.scan`.

# %%
q, r = 0.5, 2.0
n_track = 40 if SMOKE else 200
k1, k2, key = jr.split(key, 3)


@jax.jit
def tracker(k1, k2):
    true_x = jnp.cumsum(1.0 + jnp.sqrt(q) * jr.normal(k1, (n_track,)))
    zs = (true_x + jnp.sqrt(r) * jr.normal(k2, (n_track,)))[:, None]
    track = filters.kalman_filter(
        gauss1(0.0, 100.0),
        zs,
        I1,
        H1,
        jnp.array([[q]]),
        jnp.array([[r]]),
        B=I1,
        controls=jnp.ones((n_track, 1)),
    )
    rmse_kf = jnp.sqrt(jnp.mean((track.filtered.mean[1:, 0] - true_x) ** 2))
    rmse_z = jnp.sqrt(jnp.mean((zs[:, 0] - true_x) ** 2))
    return track, rmse_kf, rmse_z


track, rmse_kf, rmse_z = tracker(k1, k2)
p_star = (-q + np.sqrt(q**2 + 4 * q * r)) / 2
p_end = float(track.filtered.cov[-1, 0, 0])
print(f"tracker: final variance {p_end:.6f}, Riccati fixed point {p_star:.6f}")
assert abs(p_end - p_star) < 1e-9
rmse_kf, rmse_z = float(rmse_kf), float(rmse_z)
print(f"tracker RMSE {rmse_kf:.3f} vs raw measurements {rmse_z:.3f} (σ_z = {np.sqrt(r):.3f})")

# %% [markdown]
# ## EKF localization on a known map, then the RTS smoother
# The built-in scenario: a robot drives an 8 m square loop among a 4 × 4 grid of landmarks,
# measures [range, bearing] to those within 6 m in front of it (ids known) and reports noisy
# odometry increments. The EKF predicts with `models.odometry_motion`
# (`Σ' = A Σ Aᵀ + W Q Wᵀ`, `A`, `W` by `jax.jacfwd`) and updates with
# `models.range_bearing` (bearing innovation wrapped). The RTS smoother then runs backwards,
# `G_t = P_t A_tᵀ (P⁻_{t+1})⁻¹`, `μˢ_t = μ_t + G_t (μˢ_{t+1} − μ⁻_{t+1})`, so every pose uses
# all measurements. Consistency: the pose NEES `(x − μ)ᵀ Σ⁻¹ (x − μ)` is χ²₃ when the filter is
# right; its mean over the run should be near 3.

# %%
num_steps = 150 if SMOKE else 600
config = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps)


@jax.jit  # simulation, filter, smoother and scores: one compilation for the cell
def localize_and_smooth(key):
    k1, key = jr.split(key)
    run = sim.simulate(config, key=k1)
    b0 = filters.Gaussian(mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
    loc = filters.localize(
        models.odometry_motion, b0, run.odometry, run.odometry_cov,
        run.z, run.ids, run.valid, run.landmarks, run.R,
    )  # fmt: skip
    rts = filters.smooth_localization(models.odometry_motion, loc, run.odometry, run.odometry_cov)
    Q = jnp.broadcast_to(run.odometry_cov, (run.odometry.shape[0], 3, 3))
    dr = filters.dead_reckon(models.odometry_motion, b0, run.odometry, Q)
    results = {"dead reckoning": dr, "EKF": loc.filtered, "RTS": rts}
    # the scores are computed in the same compiled function (one compilation for the cell)
    nees = {
        name: jax.vmap(metrics.nees)(run.poses[1:], g.mean[1:], g.cov[1:])
        for name, g in results.items()
    }  # index 0 is the (almost exact) initial belief
    ate = {
        name: metrics.ate(g.mean, run.poses, align=False).translation_rmse
        for name, g in results.items()
    }
    nis_mean = jnp.sum(loc.nis) / jnp.sum(loc.num_updates)
    wrapped = {
        name: geometry.wrap_angle(g.mean[:, 2] - run.poses[:, 2]) for name, g in results.items()
    }
    return run, loc, rts, dr, nees, ate, nis_mean, wrapped


run, loc, rts, dr, nees, ate, nis_mean, wrapped = localize_and_smooth(key)
truth = np.asarray(run.poses)
results = {"dead reckoning": dr, "EKF": loc.filtered, "RTS": rts}
nees = {name: np.asarray(v) for name, v in nees.items()}
ate = {name: float(v) for name, v in ate.items()}
for name in results:
    print(f"{name:15s}: position RMSE {ate[name]:.3f} m, mean NEES {nees[name].mean():.2f}")
nis_mean = float(nis_mean)
print(f"EKF mean NIS per [range, bearing] update: {nis_mean:.2f} (2 when consistent)")
band = metrics.chi2_interval(num_steps, 3, 0.05)
print(f"95 % band of the run-mean of {num_steps} χ²₃: [{float(band.lower):.2f}, "
      f"{float(band.upper):.2f}]")  # fmt: skip
assert ate["EKF"] < ate["dead reckoning"] and ate["RTS"] <= ate["EKF"]
# NEES values of one run are correlated in time, so the band is only indicative; ask for the
# filter to be roughly consistent (mean NEES within a factor 2 of 3) and the NIS near 2
assert 1.5 < nees["EKF"].mean() < 6.0 and 1.2 < nis_mean < 3.0

# %%
m_ekf, P_ekf = np.asarray(loc.filtered.mean), np.asarray(loc.filtered.cov)
m_rts, P_rts = np.asarray(rts.mean), np.asarray(rts.cov)


def pose_errors(est, dtheta):
    """Per-axis errors (x, y in metres, θ in radians wrapped to [−π, π), computed in the jit)."""
    return np.column_stack([est[:, :2] - truth[:, :2], np.asarray(dtheta)])


err_ekf, err_rts = pose_errors(m_ekf, wrapped["EKF"]), pose_errors(m_rts, wrapped["RTS"])
sig_ekf = np.sqrt(np.diagonal(P_ekf, axis1=1, axis2=2))
sig_rts = np.sqrt(np.diagonal(P_rts, axis1=1, axis2=2))
inside = float(np.mean(np.abs(err_ekf[1:]) <= 3 * sig_ekf[1:]))
inside_rts = float(np.mean(np.abs(err_rts[1:]) <= 3 * sig_rts[1:]))
print(f"errors inside ±3σ: EKF {inside:.1%}, RTS {inside_rts:.1%} (99.7 % if Gaussian)")
assert inside > 0.9 and inside_rts > 0.9

# %%
fig = plt.figure(figsize=(13, 7))
ax = fig.add_subplot(1, 2, 1)
lm = np.asarray(run.landmarks)
ax.scatter(lm[:, 0], lm[:, 1], s=50, marker="s", facecolors="none", edgecolors="k",
           label="known landmarks")  # fmt: skip
ax.plot(truth[:, 0], truth[:, 1], "-", color="0.3", lw=1.5, label="truth")
m_dr = np.asarray(dr.mean)
ax.plot(
    m_dr[:, 0], m_dr[:, 1], ":", color="C1", label=f"dead reckoning ({ate['dead reckoning']:.2f} m)"
)
ax.plot(m_ekf[:, 0], m_ekf[:, 1], "-", color="C0", lw=1, label=f"EKF ({ate['EKF']:.3f} m)")
ax.plot(m_rts[:, 0], m_rts[:, 1], "-", color="C2", lw=1, label=f"RTS ({ate['RTS']:.3f} m)")
step = max(1, num_steps // 20)
for k in range(step, num_steps + 1, step):
    plot.covariance_ellipse(m_ekf[k, :2], 25.0 * P_ekf[k, :2, :2], n_sigma=3.0, ax=ax,
                            edgecolor="C0", alpha=0.7)  # fmt: skip
    plot.covariance_ellipse(m_rts[k, :2], 25.0 * P_rts[k, :2, :2], n_sigma=3.0, ax=ax,
                            edgecolor="C2", alpha=0.7)  # fmt: skip
ax.set_aspect("equal", adjustable="datalim")
ax.set_xlabel("x [m]")
ax.set_ylabel("y [m]")
ax.set_title("EKF localization and RTS smoothing (RMSE in legend)\n"
             "ellipses: 3σ of 25·Σ (5× magnified)")  # fmt: skip
ax.legend(fontsize=8, loc="upper left")
t = np.arange(num_steps + 1)
for row, (name, unit) in enumerate((("x", "m"), ("y", "m"), ("θ", "rad"))):
    a = fig.add_subplot(3, 2, 2 * row + 2)
    a.plot(t, err_ekf[:, row], color="C0", lw=0.8, label="EKF error")
    a.fill_between(t, -3 * sig_ekf[:, row], 3 * sig_ekf[:, row], color="C0", alpha=0.15,
                   label="EKF ±3σ")  # fmt: skip
    a.plot(t, err_rts[:, row], color="C2", lw=0.8, label="RTS error")
    a.plot(t, 3 * sig_rts[:, row], "--", color="C2", lw=0.6, label="RTS ±3σ")
    a.plot(t, -3 * sig_rts[:, row], "--", color="C2", lw=0.6)
    a.set_ylabel(f"{name} error [{unit}]")
    if row == 0:
        a.legend(fontsize=7, ncol=2, loc="upper right")
a.set_xlabel("step")
fig.suptitle(f"simulated landmark run, {num_steps} steps: errors inside ±3σ "
             f"{inside:.0%} (EKF), {inside_rts:.0%} (RTS)")  # fmt: skip
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "02_ekf_localization.png")))
