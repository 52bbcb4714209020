# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Fitting noise parameters by gradients through the estimators
#
# Noise levels are usually hand-tuned. jaxslam's estimators are differentiable JAX programs, so
# the noise can be fitted: `jax.grad` of a loss through an EKF, through a pose-graph solve
# (implicit differentiation at the optimum) or through a particle filter. This notebook
#
# 1. fits the odometry and range-bearing σ's of an EKF localization by the negative
#    log-likelihood of its innovations, from 2.5x too large, after checking that the filter with
#    the true noise is consistent (an inconsistent filter would fit the data "better" with wrong
#    noise);
# 2. fits the ratio of odometry to loop-closure noise of simulated pose graphs by the squared
#    error of the solved poses (which cannot see the absolute scale: multiplying every
#    information matrix by one factor does not move the optimum), and the absolute scales by the
#    likelihood of the measurements at the true poses.
#
# Run as a script (`python notebooks/06_noise_fitting.py`) or open it in Jupyter with jupytext.
# `JAXSLAM_SMOKE=1` shrinks the sizes (CI runs it that way; small sizes are not expected to land
# within 10 %).

# %%
import dataclasses
import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import filters, fitting, metrics, models, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## 1. EKF localization: simulate, check consistency, fit
# The default landmark scenario (a 4 x 4 landmark grid around an 8 m square loop) with odometry
# noise σ = (0.02 m, 0.01 m, 0.005 rad) per step and sensor noise σ = (0.1 m, 0.02 rad).

# %%
num_runs, num_steps = (4, 40) if SMOKE else (40, 150)
cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps)
runs = jax.jit(jax.vmap(lambda k: sim.simulate(cfg, key=k)))(jr.split(jr.key(0), num_runs))
true_odo, true_rb = np.array([0.02, 0.01, 0.005]), np.array([0.1, 0.02])


def nees_of(run):
    b0 = filters.Gaussian(mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
    res = filters.localize(models.odometry_motion, b0, run.odometry, run.odometry_cov,
                           run.z, run.ids, run.valid, run.landmarks, run.R)  # fmt: skip
    return jax.vmap(metrics.nees)(run.poses[1:], res.filtered.mean[1:], res.filtered.cov[1:])


nees = jax.jit(jax.vmap(nees_of))(runs)
band = metrics.chi2_interval(num_runs, 3)
avg = np.asarray(jnp.mean(nees, axis=0))
inside = float(np.mean((avg >= float(band.lower)) & (avg <= float(band.upper))))
print(f"true noise: average NEES inside its 95 % band at {inside:.0%} of the steps")

# %% [markdown]
# Adam on the log σ's (loss curve), then optimistix BFGS to the minimum.

# %%
start = fitting.LocalizationNoise.from_sigmas(2.5 * true_odo, 2.5 * true_rb)
adam_steps = 30 if SMOKE else 150
adam = jax.jit(
    lambda p, d: fitting.gradient_descent(fitting.localization_nll, p, d, steps=adam_steps)
)(start, runs)
# smoke mode skips the BFGS polish (one compile less); the full run polishes Adam's result
bfgs = (
    adam
    if SMOKE
    else jax.jit(lambda p, d: fitting.minimise(fitting.localization_nll, p, d))(adam.params, runs)
)
fit_odo = np.exp(np.asarray(bfgs.params.log_sigma_odometry))
fit_rb = np.exp(np.asarray(bfgs.params.log_sigma_measurement))
for name, f, t in zip(
    ("σ_dx", "σ_dy", "σ_dθ", "σ_range", "σ_bearing"),
    np.concatenate([fit_odo, fit_rb]),
    np.concatenate([true_odo, true_rb]),
):
    print(f"{name:10s} true {t:.4f}  start {2.5 * t:.4f}  fitted {f:.4f}  ({f / t - 1:+.1%})")
assert float(bfgs.final_loss) < float(adam.initial_loss)

# %% [markdown]
# ## 2. Pose graphs: the ratio by gradients through the solve
# A Manhattan ring: two laps of a square of 1 m steps, odometry edges and a loop closure from
# every pose to the same place one lap later, all measured from the true poses with
# σ_odometry = (0.05, 0.05, 0.02) and σ_loop = (0.1, 0.1, 0.05). The loss is the mean squared
# position error of the solved poses over a batch of seeded graphs.

# %%
SO, SL = np.array([0.05, 0.05, 0.02]), np.array([0.1, 0.1, 0.05])
true_pg = fitting.PoseGraphNoise.from_sigmas(SO, SL)
num_graphs, side = (8, 3) if SMOKE else (128, 4)
graphs = jax.jit(
    jax.vmap(
        lambda k: fitting.simulate_ring_graph(jnp.asarray(SO), jnp.asarray(SL), key=k, side=side)
    )
)(jr.split(jr.key(1), num_graphs))

loss_j = jax.jit(fitting.solved_pose_loss)
l_true, l_scaled = loss_j(true_pg, graphs), loss_j(true_pg.scaled(jnp.log(3.0)), graphs)
print(f"loss at the true noise {float(l_true):.6f} m², with every Ω / 9 {float(l_scaled):.6f} m²")

grid = np.linspace(-1.0, 1.0, 5 if SMOKE else 17)
curve = np.array([float(loss_j(true_pg.with_ratio(jnp.asarray(g)), graphs)) for g in grid])
ratio_fit = jax.jit(
    lambda p, d: fitting.minimise(
        lambda lr, dd: fitting.solved_pose_loss(true_pg.with_ratio(lr), dd),
        p, d, rtol=1e-6, atol=1e-6, max_steps=30,
    )
)(jnp.log(2.5), graphs)  # fmt: skip
fitted_ratio = float(np.exp(ratio_fit.params))
print(f"ratio σ_odometry/σ_loop: start 2.5x, fitted {fitted_ratio:.3f}x the truth "
      f"({num_graphs} graphs, {int(ratio_fit.num_steps)} BFGS steps)")  # fmt: skip

# %% [markdown]
# The absolute scales: the negative log-likelihood of the measurements at the true poses,
# `Σ ½ r̃ᵀΩr̃ − ½ log det Ω`. Its `log det` term is what a solved-pose loss lacks.

# %%
nll_fit = jax.jit(lambda p, d: fitting.minimise(fitting.true_pose_nll, p, d))(
    fitting.PoseGraphNoise.from_sigmas(2.5 * SO, SL / 2.5), graphs
)
print("σ_odometry fitted", np.exp(np.asarray(nll_fit.params.log_sigma_odometry)), "true", SO)
print("σ_loop     fitted", np.exp(np.asarray(nll_fit.params.log_sigma_loop)), "true", SL)

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
ax = axes[0]
ax.plot(np.asarray(adam.losses), label="Adam")
ax.axhline(float(bfgs.final_loss), color="k", ls="--", label="final")
ax.set_xlabel("step")
ax.set_ylabel("NLL of the innovations")
ax.set_title("EKF localization: loss curve")
ax.legend()
ax = axes[1]
names = ["σ_dx", "σ_dy", "σ_dθ", "σ_r", "σ_b"]
true_all = np.concatenate([true_odo, true_rb])
ax.bar(np.arange(5) - 0.2, np.full(5, 2.5), 0.4, color="0.8", label="start")
ax.bar(np.arange(5) + 0.2, np.concatenate([fit_odo, fit_rb]) / true_all, 0.4, label="fitted")
ax.axhline(1.0, color="k", lw=1)
ax.set_xticks(np.arange(5), names)
ax.set_ylabel("σ / true σ")
ax.set_title("recovered vs true")
ax.legend()
ax = axes[2]
ax.plot(np.exp(grid), curve, "o-")
ax.axvline(1.0, color="k", lw=1, label="true ratio")
ax.axvline(fitted_ratio, color="C3", ls="--", label=f"fitted {fitted_ratio:.2f}")
ax.set_xscale("log")
ax.set_xlabel("(σ_odometry/σ_loop) / true")
ax.set_ylabel("mean squared position error (m²)")
ax.set_title(f"pose graph ratio, {num_graphs} graphs")
ax.legend()
print("wrote", plot.save(fig, os.path.join(OUT, "06_noise_fitting.png")))
