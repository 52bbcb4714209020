# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Models and autodiff Jacobians
#
# jaxslam's motion and observation models are pure functions `x' = f(x, u, w)` and `z = h(x, p)`.
# The EKF needs `A = ∂f/∂x`, `W = ∂f/∂w` and `H = ∂h/∂(x, p)`; jaxslam never writes them by
# hand — they come from `jax.jacfwd`. This notebook checks them against the textbook forms
# (Probabilistic Robotics; the distance-and-turn model of the mapping courses), shows that the
# velocity model's noise grows with the motion rather than with the number of steps, and ends
# with a figure of the covariance a 1,000-step drive accumulates at two command rates.
#
# Run as a script (`python notebooks/01_models_and_jacobians.py`) or open it in Jupyter with
# jupytext. `JAXSLAM_SMOKE=1` shrinks the sizes (CI runs it that way).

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

from jaxslam import filters, models, plot

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
key = jr.key(0)

# %% [markdown]
# ## Distance-and-turn model
# `x' = x + (u_d + w_d) cos(θ + w_θ)`, `y' = y + (u_d + w_d) sin(θ + w_θ)`, `θ' = θ + u_θ + w_θ`.
# At zero noise the hand-derived Jacobians are
# `A = [[1, 0, −u_d sin θ], [0, 1, u_d cos θ], [0, 0, 1]]` and
# `W = [[cos θ, −u_d sin θ], [sin θ, u_d cos θ], [0, 1]]`.

# %%
n_points = 20 if SMOKE else 500
k1, k2, key = jr.split(key, 3)
xs = jr.normal(k1, (n_points, 3))
us = jnp.abs(jr.normal(k2, (n_points, 2)))
w0 = jnp.zeros(2)


@jax.jit  # the cell is one compilation instead of one per eager operation
def distance_turn_errors(xs, us):
    A, W = jax.vmap(lambda x, u: models.jacobians(models.distance_turn_motion, x, u, w0))(xs, us)
    th, ud = xs[:, 2], us[:, 0]
    A_hand = jnp.stack(
        [
            jnp.stack([jnp.ones_like(th), jnp.zeros_like(th), -ud * jnp.sin(th)], -1),
            jnp.stack([jnp.zeros_like(th), jnp.ones_like(th), ud * jnp.cos(th)], -1),
            jnp.stack([jnp.zeros_like(th), jnp.zeros_like(th), jnp.ones_like(th)], -1),
        ],
        1,
    )
    W_hand = jnp.stack(
        [
            jnp.stack([jnp.cos(th), -ud * jnp.sin(th)], -1),
            jnp.stack([jnp.sin(th), ud * jnp.cos(th)], -1),
            jnp.stack([jnp.zeros_like(th), jnp.ones_like(th)], -1),
        ],
        1,
    )
    return jnp.max(jnp.abs(A - A_hand)), jnp.max(jnp.abs(W - W_hand))


err_A, err_W = (float(e) for e in distance_turn_errors(xs, us))
print(f"distance-turn: max |A_autodiff - A_hand| = {err_A:.1e}, max |W - W_hand| = {err_W:.1e}")
assert err_A < 1e-12 and err_W < 1e-12

# %% [markdown]
# ## Range-bearing observation
# `z = [√(d_x² + d_y²), atan2(d_y, d_x) − θ_r]` with `d = p − t_r`; over `(x_r, y_r, θ_r, x_f, y_f)`
# `H = [[−d_x/d, −d_y/d, 0, d_x/d, d_y/d], [d_y/d², −d_x/d², −1, −d_y/d², d_x/d²]]`.

# %%
k1, k2, key = jr.split(key, 3)
poses = jr.normal(k1, (n_points, 3))
points = 3.0 * jr.normal(k2, (n_points, 2))


@jax.jit
def range_bearing_error(poses, points):
    Hx, Hp = jax.vmap(jax.jacfwd(models.range_bearing, argnums=(0, 1)))(poses, points)
    H = jnp.concatenate([Hx, Hp], axis=-1)
    dx, dy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    d2 = dx**2 + dy**2
    d = jnp.sqrt(d2)
    z0 = jnp.zeros_like(d)
    H_hand = jnp.stack(
        [
            jnp.stack([-dx / d, -dy / d, z0, dx / d, dy / d], -1),
            jnp.stack([dy / d2, -dx / d2, z0 - 1.0, -dy / d2, dx / d2], -1),
        ],
        1,
    )
    return jnp.max(jnp.abs(H - H_hand))


err_H = float(range_bearing_error(poses, points))
print(f"range-bearing: max |H_autodiff - H_hand| = {err_H:.1e}")
assert err_H < 1e-9

# %% [markdown]
# ## Velocity-model noise grows with the motion, not with the step count
# Drive the same arc (v = 1 m/s, ω = 0.2 rad/s for 10 s) at 10 Hz and at 100 Hz, propagating the
# pose covariance with `Σ' = A Σ Aᵀ + W Q Wᵀ` and `Q = velocity_noise_cov(u, alphas)`. Because the
# variances are proportional to the distance and angle of each step, both rates end with nearly
# the same covariance. A constant per-step `Q` on the increments makes the total depend on the
# command rate instead (ten times the steps, ten times the variance); a constant `Q` on the
# velocities would do the opposite and vanish at high rates.

# %%
alphas = jnp.array([0.01, 0.001, 0.0005, 0.01])
b0 = filters.Gaussian(mean=jnp.zeros(3), cov=jnp.zeros((3, 3)))
results = {}


@jax.jit  # one compilation per command rate (the step count is the array shape)
def drive(u):
    n = u.shape[0]
    Qs = jax.vmap(lambda uu: models.velocity_noise_cov(uu, alphas))(u)
    Qc = jnp.broadcast_to(jnp.diag(jnp.array([1e-4, 1e-5])), (n, 2, 2))
    return (
        filters.dead_reckon(models.velocity_motion, b0, u, Qs),
        filters.dead_reckon(models.velocity_motion, b0, u, Qc),
    )


for hz in (10, 100):
    n = 10 * hz
    u = jnp.broadcast_to(jnp.array([1.0, 0.2, 1.0 / hz]), (n, 3))
    results[hz] = drive(u)
for hz, (prop, const) in results.items():
    s_prop = float(jnp.sqrt(jnp.trace(prop.cov[-1][:2, :2])))
    s_const = float(jnp.sqrt(jnp.trace(const.cov[-1][:2, :2])))
    print(f"{hz:4d} Hz: σ_xy {s_prop:.3f} m (noise ∝ motion), {s_const:.3f} m (constant per step)")
ratio = float(jnp.trace(results[100][0].cov[-1]) / jnp.trace(results[10][0].cov[-1]))
print(f"trace ratio 100 Hz / 10 Hz (motion-proportional): {ratio:.3f}")
assert 0.8 < ratio < 1.25

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 5))
for ax, (name, idx) in zip(
    axes, (("noise ∝ motion (velocity_noise_cov)", 0), ("constant per-step Q", 1))
):
    for hz, color in ((10, "C0"), (100, "C3")):
        b = results[hz][idx]
        m, P = np.asarray(b.mean), np.asarray(b.cov)
        ax.plot(m[:, 0], m[:, 1], color=color, lw=1, label=f"{hz} Hz")
        for k in np.linspace(len(m) // 5, len(m) - 1, 5).astype(int):
            plot.covariance_ellipse(m[k, :2], P[k, :2, :2], n_sigma=2.0, ax=ax, edgecolor=color)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(name)
    ax.legend()
fig.suptitle("the same 10 s arc at two command rates: 2σ ellipses")
print("wrote", plot.save(fig, os.path.join(OUT, "01_velocity_noise.png")))
