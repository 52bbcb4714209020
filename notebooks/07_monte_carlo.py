# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Batched Monte Carlo evaluation: χ² consistency of EKF localization and EKF-SLAM
#
# A seeded run is a pure function `key -> RunStats`: simulate the built-in landmark scenario
# (a square loop among a 4 × 4 landmark grid), run the estimator, and reduce the run inside the
# compiled program to per-step pose NEES and NIS and a few per-run errors. `montecarlo.batch_fn`
# maps it over one PRNG key per run (a `vmap` per chunk, sharded over every device with
# `jax.shard_map`), so thousands of runs are one compiled call and no per-step covariance is
# ever stored.
#
# What this notebook shows:
# 1. A correctly tuned EKF localization is consistent: the average pose NEES over N runs lies in
#    its two-sided 95 % χ² band (N · NEES̄ ~ χ²(3N)), and mis-tuned filters (noise scaled by 0.25
#    or 4) leave the band on the side theory predicts.
# 2. EKF-SLAM with hidden landmark ids (nearest-neighbour association with a χ² gate): runs
#    whose association was correct are consistent; the failure rate counts the runs with a wrong
#    update or a duplicate landmark.
# 3. Throughput against batch size: what one vmap buys over running seeds one at a time.
#
# Run as a script (`python notebooks/07_monte_carlo.py`); `JAXSLAM_SMOKE=1` shrinks sizes.
# The full study of throughput (batch sizes up to 10,000, float32 vs float64, device counts) is
# `python -m bench.montecarlo`.

# %%
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import montecarlo as mc, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

runs = 40 if SMOKE else 1000
steps = 40 if SMOKE else 150
config = dataclasses.replace(sim.default_landmark_config(), num_steps=steps)
keys = jr.split(jr.key(0), runs)

# %% [markdown]
# ## 1. EKF localization: tuned and mis-tuned
# `q_scale` / `r_scale` multiply the noise the *filter* assumes; the simulation keeps the true
# values. They are traced arguments, so the three tunings share one compiled function.

# %%
loc = jax.jit(
    jax.vmap(lambda k, s: mc.localization_run(config, k, q_scale=s, r_scale=s), in_axes=(0, None))
)
summaries = {}
for scale in (1.0, 0.25, 4.0):
    s = mc.summarize(loc(keys, scale))
    summaries[scale] = s
    print(
        f"noise scale {scale:4}: average NEES {float(jnp.mean(s.nees_mean)):7.2f} (expected 3), "
        f"{float(s.nees_steps_in_band):4.0%} of steps in the 95 % band, "
        f"NIS per update {float(jnp.mean(s.nis_mean)):.2f} (expected 2), "
        f"{int(s.num_failures)} failures"
    )
tuned = summaries[1.0]
assert float(tuned.nees_steps_in_band) >= 0.8, "the tuned filter should be consistent"

# %% [markdown]
# ## 2. EKF-SLAM with hidden ids (nearest-neighbour data association)
# Landmarks are initialised from their first sighting (inverse observation model, linearised
# covariance with the pose cross terms). A run *fails* when anything diverges or when the
# association made a wrong update or created a duplicate landmark — scored inside the run
# against the simulator's true ids. The χ² averages keep the runs with association errors (only
# diverged runs are left out): that is the consistency a user of the filter sees.

# %%
slam_runs = 20 if SMOKE else 500
# chunk_size no larger than the batch: batch_fn pads the runs to a multiple of chunk_size, so a
# chunk of 250 would make the 20 smoke runs cost 250 (the full 500 runs are two chunks either way)
slam_fn = mc.batch_fn(
    lambda k: mc.ekfslam_run(config, k, association="nn"), chunk_size=min(250, slam_runs)
)
t0 = time.perf_counter()
slam = jax.block_until_ready(slam_fn(keys[:slam_runs]))
print(f"{slam_runs} EKF-SLAM runs in {time.perf_counter() - t0:.1f} s (compile included)")
ss = mc.summarize(slam)
print(
    f"association failures: {int(ss.num_association_failures)} of {slam_runs} runs, "
    f"{int(ss.num_diverged)} diverged; average pose NEES {float(jnp.mean(ss.nees_mean)):.2f}, "
    f"{float(ss.nees_in_band_fraction):.0%} of (run, step) pairs inside the χ²(3) 95 % interval; "
    f"median landmark RMSE {float(np.median(np.asarray(slam.landmark_rmse))):.3f} m"
)

# %% [markdown]
# ## 3. Throughput against batch size
# The same localization run at growing batch sizes (each size compiles once; the steady-state
# time is the second call). One seed at a time is the baseline.

# %%
sizes = [1, 40] if SMOKE else [1, 10, 100, 1000]
if SMOKE:
    print("smoke mode: timing the tuned `loc` of section 1 (its 40-run shape is already compiled; "
          "only batch 1 compiles), not batch_fn")  # fmt: skip
throughput = []
for n in sizes:
    if SMOKE:
        fn = lambda k: loc(k, 1.0)  # noqa: E731
    else:
        fn = mc.batch_fn(lambda k: mc.localization_run(config, k), chunk_size=min(n, 500))
    jax.block_until_ready(fn(keys[:n]))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(keys[:n]))
    throughput.append(n * steps / (time.perf_counter() - t0))
    speedup = throughput[-1] / throughput[0]
    print(f"batch {n:5d}: {throughput[-1]:10.0f} run-steps/s ({speedup:.1f}x)")

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4))
t = np.arange(1, steps + 1)
for scale, style in ((1.0, "-"), (0.25, "--"), (4.0, ":")):
    axes[0].semilogy(t, np.asarray(summaries[scale].nees_mean), style, label=f"noise × {scale}")
axes[0].fill_between(
    t, float(tuned.nees_band.lower), float(tuned.nees_band.upper), color="0.85", label="95 % band"
)
axes[0].set(xlabel="step", ylabel="average pose NEES", title=f"EKF localization, {runs} runs")
axes[0].legend(fontsize=8)
axes[1].plot(t, np.asarray(ss.nees_mean), label="EKF-SLAM (nn association)")
axes[1].axhspan(float(ss.nees_band.lower), float(ss.nees_band.upper), color="0.85")
axes[1].set(
    xlabel="step",
    ylabel="average pose NEES",
    title=f"{slam_runs} runs, {int(ss.num_association_failures)} with association errors",
)
axes[1].legend(fontsize=8)
axes[2].loglog(sizes, throughput, "o-")
axes[2].set(xlabel="runs per call", ylabel="run-steps / s", title="throughput vs batch size")
fig.tight_layout()
print("wrote", plot.save(fig, os.path.join(OUT, "07_monte_carlo.png")))
