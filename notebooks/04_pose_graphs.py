# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Pose-graph optimisation: M3500, the hard INTEL graph, and a batch of small graphs
#
# The error is gtsam's, `F = ½ Σ_e ‖L_e Logmap(between(z_e, between(x_i, x_j)))‖²` (CONVENTIONS.md;
# the gauge is fixed while solving by a prior on pose 0). Three studies:
#
# 1. **M3500** (Olson's Manhattan world, 3500 poses, 5453 edges): sparse Gauss-Newton vs
#    Levenberg-Marquardt (`graph.solve_sparse`, block-sparse normal equations, host direct solve) vs
#    Gauss-Seidel relaxation (`graph.relax`), F per iteration and final F against gtsam's
#    68.95744 (`reference/posegraph.md`).
# 2. **INTEL** (Carlone's, 1228 poses, near-singular information matrices): from the file's
#    odometry start GN fails and LM makes little progress (as in gtsam); LAGO's orientation-first
#    initialiser (`graph.lago_initialize`) lets LM reach the best known F = 107.91906.
# 3. **A batch**: many small graphs with perturbed measurements solved at once by
#    `jax.vmap(graph.solve)` (dense optimistix Gauss-Newton, status per problem).
# 4. **Robust kernels** (`graph.Robust`: Huber, Cauchy, DCS) against injected outlier loop
#    closures.
#
# Real graphs come from `JAXSLAM_DATA`; without it a simulated graph stands in and the notebook
# says so. `JAXSLAM_SMOKE=1` uses prefixes of the graphs (the first poses and the edges among
# them) so that CI runs it in seconds.

# %%
import dataclasses
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxslam import geometry, graph, io, plot, sim

SMOKE = os.environ.get("JAXSLAM_SMOKE") == "1"
OUT = os.environ.get("JAXSLAM_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)
DATA = os.environ.get("JAXSLAM_DATA")
PG = pathlib.Path(DATA) / "posegraph" if DATA else None
HAVE_DATA = PG is not None and (PG / "input_M3500_g2o.g2o").is_file()
key = jr.key(0)


def prefix(g: io.PoseGraph2D, n: int) -> io.PoseGraph2D:
    """The first ``n`` poses of a graph and the edges among them."""
    keep = (g.i < n) & (g.j < n)
    return dataclasses.replace(
        g, pose_ids=g.pose_ids[:n], poses=g.poses[:n], i=g.i[keep], j=g.j[keep], z=g.z[keep],
        info=g.info[keep],
    )  # fmt: skip


def simulated_loop(num_steps: int, seed: int, stride: int = 1):
    """Edges of a simulated loop (the built-in landmark scenario's true path, every ``stride``-th
    pose): the odometry chain ``t → t+1`` plus loop closures between poses less than 1 m apart
    and 20+ steps apart. Returns the true poses, ``i``, ``j`` and the per-edge noise ``Q``."""
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps)
    truth = np.asarray(sim.simulate(cfg, key=jr.key(seed)).poses)[::stride]
    n = len(truth)
    dist = np.linalg.norm(truth[:, None, :2] - truth[None, :, :2], axis=-1)
    far = np.arange(n)[None, :] > np.arange(n)[:, None] + 20 // stride
    li, lj = np.nonzero((dist < 1.0) & far)
    i = np.concatenate([np.arange(n - 1), li[:: max(1, 5 // stride)]])
    j = np.concatenate([np.arange(1, n), lj[:: max(1, 5 // stride)]])
    return truth, i, j, np.asarray(cfg.odometry_cov)


def noisy_graph(truth, i, j, Q, key) -> tuple[graph.PoseGraph, jax.Array]:
    """``z_e = between(x_i, x_j) + v_e``, ``v_e ~ N(0, Q_e)`` (``Q``: one ``(3, 3)`` for all
    edges or ``(E, 3, 3)``), and the initial guess chaining the noisy odometry edges, which must
    be the first ``len(truth) − 1`` edges, ``k → k + 1``. Traceable: batch with ``jax.vmap``."""
    truth, i, j = jnp.asarray(truth), jnp.asarray(i), jnp.asarray(j)
    Q = jnp.broadcast_to(jnp.asarray(Q), (len(i), 3, 3))
    Lq = jnp.linalg.cholesky(Q)
    z = jax.vmap(geometry.between)(truth[i], truth[j])
    z = z + jnp.einsum("eab,eb->ea", Lq, jr.normal(key, z.shape))
    sqrt_info = jnp.swapaxes(jnp.linalg.cholesky(jnp.linalg.inv(Q)), 1, 2)
    G = graph.PoseGraph(i=i, j=j, z=z, sqrt_info=sqrt_info, mask=jnp.ones(len(i), bool),
                        pose_mask=jnp.ones(len(truth), bool))  # fmt: skip

    def chain(x, u):
        x = geometry.compose(x, u)
        return x, x

    _, rest = jax.lax.scan(chain, truth[0], z[: len(truth) - 1])
    return G, jnp.concatenate([truth[:1], rest])


# %% [markdown]
# ## 1. GN vs LM vs relaxation on M3500
# F after each iteration: `solve_sparse` with `max_steps = k` for k = 1, 2, … (``max_steps`` is
# traced, so this reuses one compilation; a GN/LM step is a linear solve). Relaxation sweeps once
# over the poses per iteration, each pose taking a local GN step with its neighbours fixed.

# %%
if HAVE_DATA:
    m3500 = io.read_g2o(PG / "input_M3500_g2o.g2o")
    name = "M3500"
    if SMOKE:
        m3500, name = prefix(m3500, 250), "M3500, first 250 poses"
    G, p0 = graph.from_io(m3500)
    F_ref = 68.95744 if not SMOKE else None  # gtsam GN, 5 iterations (reference/posegraph.md)
else:
    print("JAXSLAM_DATA is not set: a simulated loop graph stands in for M3500")
    truth, i_s, j_s, Q_s = simulated_loop(150, 0)
    G, p0 = noisy_graph(truth, i_s, j_s, Q_s, jr.key(1))
    name, F_ref = "simulated loop (no JAXSLAM_DATA)", None
i_np, j_np = np.asarray(G.i), np.asarray(G.j)
pattern = graph.sparse.BlockPattern(i_np, j_np, G.num_poses)
F0 = float(graph.error(G, p0))
print(f"{name}: {G.num_poses} poses, {G.num_edges} edges, F at the start {F0:.6g}")

curves, timings, finals = {}, {}, {}
for solver in ("gn", "lm"):
    hist = [F0]
    for k in range(1, 11):
        s_k = graph.solve_sparse(G, p0, solver=solver, max_steps=k, pattern=pattern)
        if int(s_k.num_accepted_steps) == len(hist):  # a new accepted iteration
            hist.append(float(s_k.final_error))
        if bool(s_k.converged):
            break
    t0 = time.perf_counter()
    sol = jax.block_until_ready(graph.solve_sparse(G, p0, solver=solver, pattern=pattern))
    timings[solver] = time.perf_counter() - t0
    curves[solver], finals[solver] = hist, sol
    print(f"{solver}: F {float(sol.final_error):.8g} after {int(sol.num_accepted_steps)} "
          f"iterations, converged={bool(sol.converged)}, "
          f"{timings[solver]:.2f} s (compiled)")  # fmt: skip
num_sweeps = 30 if SMOKE else 10  # full M3500: one sweep is O(poses · edges)
relax_fn = jax.jit(lambda G, p: graph.relax(G, p, num_sweeps=num_sweeps)).lower(G, p0).compile()
t0 = time.perf_counter()
rel = jax.block_until_ready(relax_fn(G, p0))
timings["relax"] = time.perf_counter() - t0
curves["relax"] = [F0, *np.asarray(rel.errors).tolist()]
print(f"relaxation: F {float(rel.final_error):.8g} after {num_sweeps} sweeps, "
      f"{timings['relax']:.2f} s")  # fmt: skip
F_gn, F_lm = float(finals["gn"].final_error), float(finals["lm"].final_error)
assert abs(F_gn - F_lm) <= 1e-5 * F_lm  # GN and LM reach the same optimum here
assert float(rel.final_error) >= F_lm * (1 - 1e-9)  # relaxation cannot beat the optimum
assert np.all(np.diff(curves["relax"]) <= 1e-9 * F0)  # and never increases F
if F_ref is not None:
    print(f"gtsam's F on M3500: {F_ref}; ours / gtsam − 1 = {F_lm / F_ref - 1:.1e}")
    assert F_lm <= F_ref * (1 + 1e-6)

# %% [markdown]
# ## 2. INTEL: the odometry start vs LAGO
# Carlone's INTEL graph has information entries up to 2.7e12 and eigenvalue ratios near 4e-12.
# From the file's (odometry) start, GN's linear systems are nearly singular and gtsam's LM makes
# no progress; LAGO first estimates all orientations by a linear least-squares problem, then the
# positions given them, and LM refines both (gtsam: F = 107.91906 from Dogleg+QR, or LAGO + LM).

# %%
intel = {}
if HAVE_DATA:
    ig = io.read_g2o(PG / "input_INTEL_g2o.g2o")
    iname = "INTEL"
    if SMOKE:
        ig, iname = prefix(ig, 300), "INTEL, first 300 poses"
    GI, pI = graph.from_io(ig)
    ipat = graph.sparse.BlockPattern(ig.i, ig.j, GI.num_poses)
    p_lago = jnp.asarray(graph.lago_initialize(ig), dtype=pI.dtype)
    runs = [("LM from odometry", pI, "lm"), ("LM from LAGO", p_lago, "lm")]
    if not SMOKE:  # one more compilation: GN's failure from the odometry start
        runs.insert(0, ("GN from odometry", pI, "gn"))
    for label, start, solver in runs:
        s_i = graph.solve_sparse(GI, start, solver=solver, pattern=ipat)
        intel[label] = (float(graph.error(GI, start)), s_i)
        print(f"{iname} {label:17s}: F {float(graph.error(GI, start)):.6g} -> "
              f"{float(s_i.final_error):.8g} ({int(s_i.num_accepted_steps)} iterations, "
              f"status {int(s_i.status)}, converged={bool(s_i.converged)})")  # fmt: skip
    F_lago = float(intel["LM from LAGO"][1].final_error)
    assert bool(intel["LM from LAGO"][1].converged)
    assert F_lago <= np.nanmin([float(s.final_error) for _, s in intel.values()]) * (1 + 1e-9)
    if not SMOKE:
        assert F_lago <= 107.91906 * (1 + 1e-6)
else:
    print("JAXSLAM_DATA is not set: the INTEL study is skipped")

# %% [markdown]
# ## 3. A batch of small graphs in one `vmap`
# `B` copies of a small graph, each with its own measurement noise `v_e ~ N(0, Q_e)` and its own
# odometry-chained start, solved together by `jax.vmap(graph.solve)` (dense optimistix
# Gauss-Newton; one compilation for the whole batch, a status per graph). A check with a closed
# form: at the optimum of a (nearly linear) least-squares problem with correct noise, `2F ~ χ²`
# with `3E − 3(P − 1)` degrees of freedom (residuals minus free parameters; the gauge is fixed),
# so the batch mean of `2F` should be near that number. The
# small graph: with data, the first poses of M3500 and the edges among them (the LM
# solution above as the truth, M3500's information matrices); without, a simulated loop.

# %%
B = 4 if SMOKE else 32
if HAVE_DATA:
    n_b = 40 if SMOKE else 60
    sel = (i_np < n_b) & (j_np < n_b)
    order = np.argsort(~(j_np[sel] == i_np[sel] + 1), kind="stable")  # odometry chain first
    i_b, j_b = i_np[sel][order], j_np[sel][order]
    L_b = np.asarray(G.sqrt_info)[sel][order]
    Q_b = np.linalg.inv(np.swapaxes(L_b, 1, 2) @ L_b)
    truth_b = np.asarray(finals["lm"].poses)[:n_b]
    assert np.all(j_b[: n_b - 1] == i_b[: n_b - 1] + 1)
else:
    truth_b, i_b, j_b, Q_b = simulated_loop(150, 3, stride=3)
keys = jr.split(jr.key(4), B)
Gs, p0s = jax.vmap(lambda k: noisy_graph(truth_b, i_b, j_b, Q_b, k))(keys)
batch_solve = (
    jax.jit(jax.vmap(lambda g, p: graph.solve(g, p, solver="gn"))).lower(Gs, p0s).compile()
)
t0 = time.perf_counter()
sols = jax.block_until_ready(batch_solve(Gs, p0s))
t_batch = time.perf_counter() - t0
E, P = len(i_b), len(truth_b)
dof = 3 * E - 3 * (P - 1)
chi2 = 2 * np.asarray(sols.final_error)
print(f"batch of {B} graphs ({P} poses, {E} edges each): {t_batch:.2f} s, "
      f"{int(np.sum(np.asarray(sols.converged)))}/{B} converged, GN steps "
      f"{int(np.min(sols.num_steps))}-{int(np.max(sols.num_steps))}")  # fmt: skip
print(f"2F at the optimum: mean {chi2.mean():.1f}, expected ≈ {dof} (χ² dof); "
      f"spread {chi2.std():.1f} vs √(2·dof) = {np.sqrt(2 * dof):.1f}")  # fmt: skip
assert np.all(np.asarray(sols.converged))
assert abs(chi2.mean() - dof) < 4 * np.sqrt(2 * dof / B)  # the mean of B χ²_dof values
if not SMOKE:  # an independent solver path on one member (one more compilation)
    G1 = jax.tree.map(lambda a: a[0], Gs)
    s1 = graph.solve_sparse(G1, p0s[0], solver="lm", rtol=1e-10, atol=1e-10)
    print(f"member 0: dense GN F {float(sols.final_error[0]):.10g}, "
          f"sparse LM {float(s1.final_error):.10g}")  # fmt: skip
    assert abs(float(s1.final_error) - float(sols.final_error[0])) <= 1e-6 * float(s1.final_error)

# %% [markdown]
# ## 4. Robust kernels against injected outlier loop closures
# Add `K` wrong loop closures to the graph of section 1 (random pose pairs more than 10 apart,
# measurements uniform in ±5 m, ±π, with the information of a regular edge) and solve from the
# same start with plain LM and with robust kernels (`graph.Robust`, gtsam's M-estimators, solved
# by IRLS inside `solve_sparse`; the threshold `k` is in whitened units, σ's of the edge; each
# kernel is one compilation, so smoke mode runs only plain LM and DCS). Scored against the clean
# solve of section 1: F of the **clean** edges at the solution, and the RMS position difference
# to the clean optimum (same gauge: pose 0 is held at its start).

# %%
K = 10 if SMOKE else 100
rng = np.random.default_rng(0)
n_p = G.num_poses
oi, oj = rng.integers(0, n_p, 4 * K), rng.integers(0, n_p, 4 * K)
far = np.abs(oi - oj) > 10
oi, oj = oi[far][:K], oj[far][:K]
oz = np.column_stack([rng.uniform(-5, 5, K), rng.uniform(-5, 5, K), rng.uniform(-np.pi, np.pi, K)])
L_reg = np.asarray(G.sqrt_info)[0]  # a regular (odometry) edge's square-root information
G_out = graph.PoseGraph(
    i=jnp.concatenate([G.i, jnp.asarray(oi)]),
    j=jnp.concatenate([G.j, jnp.asarray(oj)]),
    z=jnp.concatenate([G.z, jnp.asarray(oz, dtype=G.z.dtype)]),
    sqrt_info=jnp.concatenate([G.sqrt_info, jnp.broadcast_to(jnp.asarray(L_reg), (K, 3, 3))]),
    mask=jnp.ones(G.num_edges + K, bool),
    pose_mask=G.pose_mask,
)
out_pattern = graph.sparse.BlockPattern(np.asarray(G_out.i), np.asarray(G_out.j), n_p)
clean_poses = finals["lm"].poses
kernels = [None, graph.Robust("dcs", 1.0)]
if not SMOKE:
    kernels[1:1] = [graph.Robust("huber", 1.0), graph.Robust("cauchy", 1.0)]
robust_results = {}
for kernel in kernels:
    label = "plain LM" if kernel is None else f"{kernel.kind} (k = {kernel.threshold:g})"
    s_r = graph.solve_sparse(G_out, p0, solver="lm", pattern=out_pattern, robust=kernel,
                             max_steps=200)  # fmt: skip
    F_clean = float(graph.error(G, s_r.poses))
    diff = np.asarray(s_r.poses[:, :2] - clean_poses[:, :2])
    rms = float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))
    robust_results[label] = (s_r, F_clean, rms)
    print(f"{label:18s}: F of the clean edges {F_clean:.6g} (clean optimum {F_lm:.6g}), "
          f"RMS position difference {rms:.3f} m, "
          f"{int(s_r.num_accepted_steps)} iterations")  # fmt: skip
_, F_dcs, rms_dcs = robust_results["dcs (k = 1)"]
_, F_plain, rms_plain = robust_results["plain LM"]
assert rms_dcs < 0.1 * rms_plain and F_dcs < F_plain
assert F_dcs <= F_lm * 1.05  # DCS ignores the outliers: it lands (almost) on the clean optimum

# %%
fig, axes = plt.subplots(3, 2, figsize=(13, 16.5))
ax = axes[0, 0]
for label, color in (("gn", "C0"), ("lm", "C3"), ("relax", "C2")):
    c = curves[label]
    ax.semilogy(np.arange(len(c)), c, "o-" if label != "relax" else "-", color=color, ms=4,
                label=f"{label}: F {c[-1]:.6g}, {timings[label]:.2f} s")  # fmt: skip
if F_ref is not None:
    ax.axhline(F_ref, color="k", ls=":", lw=1, label=f"gtsam {F_ref}")
ax.set_xlabel("iteration (GN/LM step or relaxation sweep)")
ax.set_ylabel("F")
ax.set_title(f"{name}: F per iteration")
ax.legend(fontsize=8)
ax = axes[0, 1]
plot.pose_graph(np.asarray(finals["lm"].poses), i_np, j_np, ax=ax, show_vertices=False)
ax.set_title(f"{name} after LM (F {F_lm:.6g})")
for ax, label in zip(axes[1], ("LM from odometry", "LM from LAGO")):
    if intel:
        F_start, s_i = intel[label]
        plot.pose_graph(np.asarray(s_i.poses), ig.i, ig.j, ax=ax, show_vertices=False)
        ax.set_title(f"{iname}, {label}: F {F_start:.4g} → {float(s_i.final_error):.8g}")
    else:
        ax.axis("off")
if not intel:
    ax = axes[1, 0]
    ax.axis("on")
    ax.hist(chi2, bins=max(5, B // 8), color="C0", alpha=0.7)
    ax.axvline(dof, color="k", ls="--", label=f"χ² dof = {dof}")
    ax.set_xlabel("2F at the optimum")
    ax.set_title(f"batch of {B} perturbed graphs")
    ax.legend()
for ax, label in zip(axes[2], ("plain LM", "dcs (k = 1)")):
    s_r, F_clean, rms = robust_results[label]
    plot.pose_graph(np.asarray(s_r.poses), np.asarray(G_out.i), np.asarray(G_out.j), ax=ax,
                    show_vertices=False)  # fmt: skip
    ax.set_title(f"{name} + {K} outlier loop closures, {label}:\nF(clean edges) {F_clean:.5g}, "
                 f"{rms:.3f} m from the clean optimum")  # fmt: skip
fig.suptitle(f"pose graphs; batch of {B} graphs: mean 2F {chi2.mean():.1f} vs "
             f"{dof} dof, {t_batch:.2f} s for the batch")  # fmt: skip
fig.tight_layout(rect=(0, 0, 1, 0.98))
print("wrote", plot.save(fig, os.path.join(OUT, "04_pose_graphs.png")))
