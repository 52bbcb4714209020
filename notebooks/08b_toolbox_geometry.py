# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Toolbox: RANSAC alignment, split-and-merge lines, topological routes
#
# Three small tools around the estimators. **RANSAC** aligns two point sets whose
# correspondences are unknown and half of whose points are outliers; the number of trials for
# a success probability `p` is `k = log(1 − p) / log(1 − w^s)`. **Split-and-merge** turns an
# ordered laser scan into wall segments in `(ρ, α)` form (host NumPy: recursive and
# data-dependent). A **topological map** links landmarks seen together and routes over it by
# fewest hops (BFS) or shortest distance (Dijkstra).
#
# Run as a script; `JAXSLAM_SMOKE=1` shrinks the sizes. The figure goes to
# `$JAXSLAM_NOTEBOOK_OUT` (default `notebook_out`).

# %%
import math
import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import alignment, features, geometry, plot, sim, topology

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## RANSAC with 50 % outliers
# 20 points seen twice (moved by a known SE(2) and 1 cm noise), plus 20 unrelated points in each
# set, shuffled. Trials: 2 source points, 1 target point, and a second target at a consistent
# distance; the best hypothesis is refitted on its inliers.

# %%
rng = np.random.default_rng(0)
n_in = n_out = 20
T_true = np.array([1.0, -2.0, 0.7])
src_in = rng.uniform(-5, 5, (n_in, 2))
R = np.asarray(geometry.rotation_matrix(jnp.asarray(T_true[2])))
tgt_in = src_in @ R.T + T_true[:2] + 0.01 * rng.normal(size=(n_in, 2))
src = np.vstack([src_in, rng.uniform(-5, 5, (n_out, 2))])
tgt = rng.permutation(np.vstack([tgt_in, rng.uniform(-6, 6, (n_out, 2))]))
res = alignment.ransac_align(
    src, tgt, key=jr.key(1), num_trials=500 if SMOKE else 2000, threshold=0.05
)
err_t = float(np.linalg.norm(np.asarray(res.pose)[:2] - T_true[:2]))
err_th = abs(float(res.pose[2]) - T_true[2])
print(f"RANSAC: {int(res.num_inliers)} inliers, |dt| = {err_t:.4f} m, |dθ| = {err_th:.5f} rad")
assert err_t < 0.05 and err_th < 0.01

print("trials for p = 0.99, s = 2:")
for w in (0.9, 0.7, 0.5, 0.3, 0.1):
    print(f"  inlier ratio {w:.1f}: k = {alignment.ransac_trials(0.99, w)}")

# %% [markdown]
# ## Split-and-merge on a simulated room
# A 6 m × 4 m room scanned over 360° with 5 mm range noise; `wrap=True` joins the wall cut by
# the scan's start.

# %%
walls = np.array(
    [
        [[-2.0, -1.5], [4.0, -1.5]],
        [[4.0, -1.5], [4.0, 2.5]],
        [[4.0, 2.5], [-2.0, 2.5]],
        [[-2.0, 2.5], [-2.0, -1.5]],
    ]
)
pose = jnp.array([0.3, 0.2, 0.4])
n_beams = 180 if SMOKE else 360
fov = 2 * math.pi * (n_beams - 1) / n_beams
ranges = np.asarray(sim.raycast_segments(pose, walls, n_beams=n_beams, fov=fov, max_range=20.0))
ranges = ranges + 0.005 * rng.normal(size=n_beams)
pts, ok = features.scan_to_points(ranges, np.asarray(sim.beam_angles(n_beams, fov)))
# jitted: one compilation instead of one per eager operation of the vmapped transform
world = np.asarray(jax.jit(jax.vmap(geometry.transform_from, (None, 0)))(pose, jnp.asarray(pts)))
segs = features.split_and_merge(world, ok, wrap=True)
for k in range(segs.num_segments):
    print(
        f"  line {k}: rho = {segs.rho[k]:.4f} m, alpha = {math.degrees(segs.alpha[k]):8.3f} deg,"
        f" {segs.num_points[k]} points, rms = {1000 * segs.rms[k]:.1f} mm"
    )
assert segs.num_segments == 4

# %% [markdown]
# ## A topological route
# Landmarks seen at the same step of a simulated run are mutually visible; the edge distance is
# the mean of the sighted distances. Route from landmark 0 to 15 by hops and by distance.

# %%
cfg = sim.default_landmark_config()
run = jax.jit(sim.simulate)(cfg, key=jr.key(2))
n_lm = cfg.landmarks.shape[0]
tmap = topology.visibility_graph(run.true_ids, run.valid, node_ids=jnp.arange(n_lm), z=run.z)
hops = topology.fewest_hops(tmap, jnp.asarray(0), jnp.asarray(n_lm - 1))
route = topology.shortest_path(tmap, jnp.asarray(0), jnp.asarray(n_lm - 1))
print(f"graph: {n_lm} nodes, {int(tmap.num_edges)} edges")
print(f"fewest hops: {np.asarray(hops.nodes)[: int(hops.length)]} ({float(hops.cost):.0f} hops)")
print(f"shortest:    {np.asarray(route.nodes)[: int(route.length)]} ({float(route.cost):.2f} m)")
straight = float(jnp.linalg.norm(cfg.landmarks[0] - cfg.landmarks[n_lm - 1]))
print(f"straight line 0 -> {n_lm - 1}: {straight:.2f} m (no route can be shorter)")
assert bool(route.found) and float(route.cost) >= straight - 0.1

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
alignment.plot_alignment(res, src, tgt, ax=axes[0])
axes[0].set_title(f"RANSAC: {int(res.num_inliers)} inliers of {len(src)}")
axes[0].legend(fontsize=7)
features.plot_lines(segs, world, ok, ax=axes[1], color="tab:orange")
axes[1].set_title(f"split-and-merge: {segs.num_segments} lines")
topology.plot_map(tmap, cfg.landmarks, route=route, ax=axes[2])
axes[2].set_title("visibility graph and shortest route")
plot.save(fig, os.path.join(OUT, "08b_toolbox_geometry.png"))
