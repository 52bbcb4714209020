# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Toolbox, part 1: A* planning, histogram localization, robust recursive estimation
#
# Three small estimators of the mapping courses, in jaxslam's style: A* on an occupancy grid
# rasterised from the simulated room and inflated by the robot radius; a histogram (discrete
# Bayes) filter whose belief is bimodal in a symmetric corridor until an asymmetric landmark is
# seen; and an on-line mean / variance that rejects unlikely range readings.
#
# Run as a script (`python notebooks/08a_toolbox_planning.py`); `JAXSLAM_SMOKE=1` shrinks sizes.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import estimation, localization, planning, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
key = jr.key(0)

# %% [markdown]
# ## A* in the simulated room
# The default room (10 m × 8 m, a partition with a 1.2 m door, a stub wall and a pillar) is
# rasterised on demand, obstacles are inflated by the robot radius `r = 0.3 m` (a cell is blocked
# when its centre is closer than `r` to an occupied cell), and A* (8-connected, octile heuristic,
# diagonals `√2 · res`) plans through the door. The straight-line distance is a lower bound.

# %%
res = 0.1 if SMOKE else 0.05
origin = np.array([-0.5, -0.5])
shape = (int(9.0 / res), int(11.0 / res))
pillar_landmarks = jnp.array([[8.0, 2.0], [8.0, 6.0]])  # two round posts in the east room
grid = planning.rasterize_map(
    walls=sim.default_walls(),
    landmarks=pillar_landmarks,
    landmark_radius=0.25,
    resolution=res,
    origin=origin,
    shape=shape,
)
start, goal = (1.5, 1.5), (8.5, 6.8)
radius = 0.3
path = planning.plan(grid, start, goal, resolution=res, origin=origin, robot_radius=radius)
inflated = planning.inflate(grid, radius, resolution=res)
straight = float(np.linalg.norm(path.points[-1] - path.points[0]))
print(f"A*: cost {path.cost:.2f} m (straight line {straight:.2f} m), {path.num_expanded} cells")
assert path.found and path.cost >= straight
blocked = planning.plan(grid, start, goal, resolution=res, origin=origin, robot_radius=0.65)
print("radius 0.65 m (door 1.2 m wide): path found?", blocked.found)
assert not blocked.found

# %% [markdown]
# ## Histogram filter: a symmetric corridor
# A circular corridor of 40 cells with doors at 5 and 25 (symmetric under a shift of 20) and a
# window at 15 only. Seeing a door gives two equal peaks; after moving 10 cells the window
# measurement keeps only one.

# %%
n = 40
DOOR, WINDOW = 1, 2
world = np.zeros(n, dtype=int)
world[[5, 25]] = DOOR
world[15] = WINDOW
world = jnp.asarray(world)
kernel = jnp.array([0.05, 0.1, 0.7, 0.1, 0.05])
Ls = jnp.stack(
    [
        localization.match_likelihood(world, DOOR, 0.9, 0.05),
        jnp.ones(n),
        localization.match_likelihood(world, WINDOW, 0.9, 0.05),
    ]
)
run = localization.histogram_filter(jnp.full(n, 1.0 / n), kernel, jnp.array([0, 10, 0]), Ls)
b0, b1, b2 = (np.asarray(b) for b in run.beliefs)
print(f"after the door: P(5) = {b0[5]:.3f}, P(25) = {b0[25]:.3f}")
print(f"after the window: P(15) = {b2[15]:.3f}, P(35) = {b2[35]:.3f}")
assert np.isclose(b0[5], b0[25]) and np.argmax(b2) == 15

# %% [markdown]
# ## Robust recursive mean and variance
# A range of 4 m measured with σ = 5 cm, 10 % of the readings gross outliers (6–20 m). The
# recursion `x(i) = x(i−1)(i−1)/i + r/i`, `σ²(i) = (i−1)/i σ²(i−1) + (r − x(i))²/(i−1)` (the
# population variance of the accepted readings) rejects a reading when its two-sided p-value
# under `N(x, σ²)` is below 1 % once 10 readings are in. The gate trusts those first readings:
# with this seed two of the first ten are outliers, σ starts metres wide and lets further
# outliers in, so the estimate only recovers as inliers accumulate (no forgetting) — still far
# closer to the truth than the naive mean.

# %%
m = 200 if SMOKE else 2000
k1, k2, k3 = jr.split(key, 3)
bad = jr.uniform(k2, (m,)) < 0.1
ranges = jnp.where(
    bad, jr.uniform(k3, (m,), minval=6.0, maxval=20.0), 4.0 + 0.05 * jr.normal(k1, (m,))
)
robust = estimation.robust_mean_var(ranges, p_reject=0.01, min_samples=10)
naive = jnp.cumsum(ranges) / jnp.arange(1, m + 1)
print(f"final: robust {float(robust.mean[-1]):.3f} m, naive {float(naive[-1]):.3f} m (truth 4)")
assert abs(float(robust.mean[-1]) - 4.0) < 0.25 * abs(float(naive[-1]) - 4.0)

# %%
fig, axes = plt.subplots(1, 3, figsize=(17, 5))
ax = axes[0]
plot.occupancy_grid(
    np.where(np.asarray(grid), 1.0, np.where(np.asarray(inflated), 0.35, 0.0)),
    origin=origin,
    resolution=res,
    log_odds=False,
    ax=ax,
)
ax.plot(path.points[:, 0], path.points[:, 1], "C3-", lw=2, label=f"A*, {path.cost:.2f} m")
ax.plot(*start, "go", label="start")
ax.plot(*goal, "r*", ms=12, label="goal")
ax.set_title(f"A* with obstacles inflated by {radius} m (grey)")
ax.legend(loc="upper left", fontsize=8)
ax = axes[1]
cells = np.arange(n)
for b, lab in ((b0, "after 'door'"), (b1, "after moving 10"), (b2, "after 'window'")):
    ax.step(cells, b, where="mid", label=lab)
ax.set_xlabel("cell")
ax.set_ylabel("belief")
ax.set_title("histogram filter: bimodal, then resolved")
ax.legend()
ax = axes[2]
ax.plot(np.asarray(ranges), ".", ms=2, color="0.6", label="readings")
ax.plot(np.asarray(naive), "C1", label="naive running mean")
ax.plot(np.asarray(robust.mean), "C0", label="robust recursive mean")
ax.set_ylim(3.5, 12.0)
ax.set_xlabel("sample")
ax.set_ylabel("range [m]")
ax.set_title("robust vs naive recursive mean")
ax.legend()
print("wrote", plot.save(fig, os.path.join(OUT, "08a_toolbox_planning.png")))

# %% [markdown]
# ## Dead reckoning: error growth, a forgetful local map, and zero-velocity updates
# Odometry `(d, Δθ)` integrates to `x = Σ dᵢ cos θᵢ`, `y = Σ dᵢ sin θᵢ`, `θᵢ = Σ Δθ_k`; its
# covariance grows with the distance driven. A sighting stays in the local map only while the
# heading σ since it is below 30° and the predicted position error below 30 % of its range. A
# biased gyro makes the heading drift; while the robot stands still a zero-velocity update (ZUPT)
# stops the drift and learns the bias.

# %%
from jaxslam import (
    deadreckoning as dr,  # noqa: E402
    filters,  # noqa: E402
)

n_steps = 60 if SMOKE else 200
dist = jnp.full(n_steps, 0.25)
turn = jnp.full(n_steps, 0.02)
belief = dr.dead_reckon_odometry(dist, turn, 0.05, 0.1)
lmap = dr.local_map_init(8)
lmap = dr.local_map_add(lmap, belief.mean[0], jnp.array([4.0, 0.6]))
Qk = jnp.diag(jnp.array([0.05**2 * 0.25, 0.1**2 * 0.25]))  # per-metre noise of 0.25 m steps


@jax.jit  # one compiled step reused by every iteration (not one eager dispatch per operation)
def local_map_step(lmap, pose, next_pose):
    lmap = dr.local_map_predict(lmap, pose, jnp.array([0.25, 0.02]), Qk)
    q = dr.local_map_query(lmap, next_pose)
    return dr.local_map_forget(lmap, q), q.usable[0]


usable = []
for k in range(n_steps):
    lmap, ok = local_map_step(lmap, belief.mean[k], belief.mean[k + 1])
    usable.append(bool(ok))
forget_step = usable.index(False) if False in usable else None
print(f"the sighting is forgotten after {forget_step} steps ({0.25 * (forget_step or 0):.1f} m)")
assert forget_step is not None

bias, dt = 0.02, 0.1
us = jnp.concatenate([jnp.tile(jnp.array([0.0, bias, dt, 1.0]), (100, 1)),
                      jnp.tile(jnp.array([0.1, bias, dt, 0.0]), (n_steps, 1))])  # fmt: skip
b0 = filters.Gaussian(mean=jnp.zeros(4), cov=jnp.diag(jnp.array([1e-9, 1e-9, 1e-9, 0.05**2])))


@jax.jit  # both variants in one compilation
def headings(b0, us):
    out = {}
    for flag in (True, False):

        def step(b, u, flag=flag):
            b = dr.zupt_step(b, u, sigma_d=0.02, sigma_g=0.01, sigma_b=1e-4, zupt=flag)
            return b, b

        out[flag] = jax.lax.scan(step, b0, us)[1]
    return out


heading = headings(b0, us)

fig2, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
m, P = np.asarray(belief.mean), np.asarray(belief.cov)
a1.plot(m[:, 0], m[:, 1], "C0-", label="dead reckoning")
for k in range(10, n_steps + 1, 20):
    plot.covariance_ellipse(m[k, :2], P[k, :2, :2], n_sigma=2.0, ax=a1, edgecolor="C0")
p0 = np.asarray(lmap.points[0])
a1.plot(*p0, "k*", ms=10, label=f"sighting (forgotten after {forget_step} steps)")
a1.set_aspect("equal", adjustable="datalim")
a1.legend(fontsize=8)
a1.set_title("error growth and the forgetful local map")
t = np.arange(us.shape[0]) * dt
for flag, lab in ((True, "with ZUPT"), (False, "without ZUPT")):
    a2.plot(t, np.degrees(np.asarray(heading[flag].mean[:, 2])), label=f"heading error, {lab}")
a2.axvline(10.0, color="0.6", ls=":", label="starts moving")
a2.set_xlabel("time [s]")
a2.set_ylabel("deg")
a2.legend(fontsize=8)
a2.set_title("gyro bias 0.02 rad/s: ZUPT while standing still")
print("wrote", plot.save(fig2, os.path.join(OUT, "08a_dead_reckoning.png")))
