"""Tests of the pose-graph initialisers: spanning-tree chaining and LAGO (orientation first)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxslam import graph, io

gtsam = pytest.importorskip("gtsam")

INITS = [graph.spanning_tree_initialize, graph.lago_initialize]
_error = jax.jit(graph.error)


# --- independent NumPy SE(2) oracle (not the library's geometry) ---
def _between(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]])


def _wrap(t):
    return np.angle(np.exp(1j * np.asarray(t)))


def _random_spd(rng, n):
    A = rng.normal(size=(n, n))
    M = A @ A.T + n * np.eye(n)
    return 0.5 * (M + M.T)


def _sim_graph(rng, num_poses=40, num_loops=25, noise=0.0):
    """A robot circling several times (θ accumulates ≈ 4 turns), odometry + loop closures in
    both directions, full (non-diagonal) information."""
    truth = np.zeros((num_poses, 3))
    for k in range(1, num_poses):
        th = truth[k - 1, 2]
        step = np.array([1.0 + 0.2 * rng.normal(), 0.1 * rng.normal()])
        truth[k, :2] = truth[k - 1, :2] + np.array(
            [
                np.cos(th) * step[0] - np.sin(th) * step[1],
                np.sin(th) * step[0] + np.cos(th) * step[1],
            ]
        )
        truth[k, 2] = th + 0.6 + 0.1 * rng.normal()  # unwrapped on purpose
    pairs = [(k, k + 1) for k in range(num_poses - 1)]
    while len(pairs) < num_poses - 1 + num_loops:
        a, b = rng.choice(num_poses, 2, replace=False)
        if abs(a - b) > 1:
            pairs.append((int(a), int(b)))  # a > b happens: reversed edges
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    z = np.stack([_between(truth[a], truth[b]) for a, b in pairs])
    z = z + noise * rng.normal(size=z.shape)
    z[:, 2] = _wrap(z[:, 2])
    info = np.stack([_random_spd(rng, 3) for _ in pairs])
    wrapped = truth.copy()
    wrapped[:, 2] = _wrap(truth[:, 2])
    g = io.PoseGraph2D(
        pose_ids=np.arange(num_poses), poses=np.zeros((num_poses, 3)), i=i, j=j, z=z, info=info
    )
    return g, truth


def _in_frame_of_first(truth):
    out = np.stack([_between(truth[0], x) for x in truth])
    out[:, 2] = _wrap(out[:, 2])
    return out


def _assert_poses_close(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[:, :2], b[:, :2], rtol=0, atol=atol)
    np.testing.assert_allclose(_wrap(a[:, 2] - b[:, 2]), 0.0, rtol=0, atol=atol)


@pytest.mark.parametrize("tree", ["bfs", "odometry"])
@pytest.mark.parametrize("init", INITS)
def test_exact_measurements_recover_truth(init, tree):
    g, truth = _sim_graph(np.random.default_rng(0))
    poses = init(g, tree=tree)
    assert isinstance(poses, np.ndarray) and poses.shape == (g.num_poses, 3)
    assert np.all(poses[:, 2] >= -np.pi) and np.all(poses[:, 2] < np.pi)
    _assert_poses_close(poses, _in_frame_of_first(truth), atol=1e-9)


def test_lago_orientations_unwrapped_on_exact_graph():
    g, truth = _sim_graph(np.random.default_rng(1))
    assert truth[-1, 2] - truth[0, 2] > 6 * np.pi  # θ accumulates several turns
    true = truth[:, 2] - truth[0, 2]
    # Along the odometry tree the chained (wrapped, |dθ| < π) increments give the unwrapped truth.
    th = graph.lago_orientations(g, tree="odometry")
    np.testing.assert_allclose(th, true, rtol=0, atol=1e-9)
    # Another tree unwraps differently: equal up to a whole number of turns per pose.
    th = graph.lago_orientations(g, tree="bfs")
    turns = (th - true) / (2 * np.pi)
    np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-9)
    assert np.any(np.round(turns) != 0)


def test_padded_posegraph_input_matches_io_input():
    g, truth = _sim_graph(np.random.default_rng(2), noise=0.05)
    pg, _ = graph.from_io(g, num_edges=g.num_edges + 7, num_poses=g.num_poses + 3)
    for init in INITS + [graph.lago_orientations]:
        a = init(g)
        b = init(pg)
        assert isinstance(b, jax.Array) and b.dtype == pg.z.dtype
        assert b.shape[0] == g.num_poses + 3
        np.testing.assert_allclose(np.asarray(b)[: g.num_poses], a, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(np.asarray(b)[g.num_poses :], 0.0)


def test_float32_posegraph_gives_float32():
    g, truth = _sim_graph(np.random.default_rng(3))
    pg, _ = graph.from_io(g)
    pg32 = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, pg
    )
    out = graph.lago_initialize(pg32)
    assert out.dtype == jnp.float32
    _assert_poses_close(out, _in_frame_of_first(truth), atol=1e-4)


def _gtsam_diag_graph(g):
    """g's between-factors in gtsam with diagonal models (gtsam's LAGO needs them): σ_θ² is the
    marginal Σ_θθ (so LAGO's rotational weights equal ours), σ_x, σ_y from the diagonal."""
    fg = gtsam.NonlinearFactorGraph()
    cov = np.linalg.inv(g.info)
    for k in range(g.num_edges):
        sig = np.sqrt([1 / g.info[k, 0, 0], 1 / g.info[k, 1, 1], cov[k, 2, 2]])
        model = gtsam.noiseModel.Diagonal.Sigmas(sig)
        fg.add(gtsam.BetweenFactorPose2(int(g.i[k]), int(g.j[k]), gtsam.Pose2(*g.z[k]), model))
    prior = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), prior))
    return fg


def _gtsam_values(poses):
    v = gtsam.Values()
    for k, p in enumerate(poses):
        v.insert(k, gtsam.Pose2(*p))
    return v


def _gtsam_lago(g):
    fg = _gtsam_diag_graph(g)
    o = gtsam.lago.initializeOrientations(fg)
    theta = np.array([o.at(int(k))[0] for k in range(g.num_poses)])
    v = gtsam.lago.initialize(fg)
    poses = np.array(
        [[v.atPose2(k).x(), v.atPose2(k).y(), v.atPose2(k).theta()] for k in range(g.num_poses)]
    )
    return theta, poses


def test_lago_orientations_match_gtsam_on_noisy_graph():
    # Both solve the same weighted linear LS once the k_e agree (same odometric tree), so the
    # difference is the sparse solvers' rounding: cond ≈ 1e3 here, 1e-10 rad is ample.
    g, _ = _sim_graph(np.random.default_rng(4), noise=0.05)
    theta_gtsam, _ = _gtsam_lago(g)
    theta = graph.lago_orientations(g, tree="odometry")
    np.testing.assert_allclose(theta, theta_gtsam, rtol=0, atol=1e-10)


def test_lago_positions_minimise_F_given_orientations():
    # Oracle: F is quadratic in the positions for fixed θ, so the autodiff gradient of the
    # library's F w.r.t. the positions vanishes at LAGO's positions (and not at a perturbation).
    g, _ = _sim_graph(np.random.default_rng(5), noise=0.05)
    pg, _ = graph.from_io(g)
    poses = jnp.asarray(graph.lago_initialize(g))
    grad = jax.jit(jax.grad(lambda p: graph.error(pg, p)))  # one compile, not op-by-op
    gt = np.asarray(grad(poses))[1:, :2]  # pose 0 is the gauge
    assert np.abs(gt).max() < 1e-8
    moved = poses.at[5, 0].add(0.1)
    assert np.abs(np.asarray(grad(moved))[1:, :2]).max() > 1e-2


# Tolerance for the real graphs: same LS and same k_e, so only solver rounding differs; INTEL's
# rotational weights span 4e2..1e4 over 1228 poses (cond of the Laplacian ~1e7), measured
# agreement 1.6e-11 rad — 1e-8 rad leaves room for other BLAS/SuperLU builds.
REAL = [
    # file, F at the file start (reference/posegraph.md)
    ("input_INTEL_g2o.g2o", 3.35017e6),
    ("input_MITb_g2o.g2o", 3.54866e9),
]


@pytest.fixture(scope="module")
def _real_cache():
    return {}


@pytest.mark.parametrize("name,F_start", REAL)
def test_real_graphs_against_gtsam_lago(datasets, name, F_start, _real_cache):
    g = io.read_g2o(datasets / "posegraph" / name)
    pg, poses0 = graph.from_io(g)
    F = lambda p: float(_error(pg, jnp.asarray(p)))
    np.testing.assert_allclose(F(poses0), F_start, rtol=1e-5)

    theta_gtsam, poses_gtsam = _gtsam_lago(g)
    theta = graph.lago_orientations(g, tree="odometry")
    np.testing.assert_allclose(_wrap(theta - theta_gtsam), 0.0, rtol=0, atol=1e-8)

    F_gtsam = F(poses_gtsam)
    F_lago = F(graph.lago_initialize(g))
    F_lago_odo = F(graph.lago_initialize(g, tree="odometry"))
    F_tree = F(graph.spanning_tree_initialize(g))
    # Measured: INTEL 110.34 (both trees) vs gtsam's LAGO 163.6; MITb 24.93 (bfs) / 606.7
    # (odometry) vs gtsam's 1307. gtsam's init uses only the diagonal of Ω.
    assert F_lago <= 1.5 * F_gtsam
    assert F_lago_odo <= 1.5 * F_gtsam
    assert F_lago < 1e-3 * F_start
    assert F_lago < 1e-3 * F_tree
    _real_cache[name] = F_lago


# (moved from test_graph_sparse_solve.py: same graphs, same LM compile as the test below)
SUCCESS = int(optx.RESULTS.successful._value)
MAX_STEPS = int(optx.RESULTS.nonlinear_max_steps_reached._value)
DIVERGED = int(optx.RESULTS.nonlinear_divergence._value)
SINGULAR = int(optx.RESULTS.singular._value)

# INTEL and MITb from the file start (reference: gtsam GN throws; LM makes no progress on INTEL
# and stops at a local minimum 385.1224 on MITb). What solve_sparse does: INTEL — LM lowers F
# from 3.35e6 to ~9e4 in 100 steps and stops with nonlinear_max_steps_reached; MITb — LM reaches
# the local minimum F ≈ 385.12 (best known 262.66) and reports success (it is a minimum). GN
# reports its failure (singular / divergence) without NaN. A LAGO start fixes both
# (test_lm_from_lago_reaches_intel_optimum_and_beats_mitb_reference).
HARD = {"input_INTEL_g2o.g2o": 107.91906, "input_MITb_g2o.g2o": 262.66397}


@pytest.mark.slow  # GN compiles of their own; LM shares test_lm_from_lago_...'s compiles
@pytest.mark.parametrize("name", sorted(HARD))
def test_hard_files_from_file_start_report_status_without_nan(name, datasets):
    G, poses0 = graph.from_io(io.read_g2o(datasets / "posegraph" / name))
    for solver in ("lm", "gn"):
        sol = graph.solve_sparse(G, poses0, solver=solver)
        assert bool(jnp.all(jnp.isfinite(sol.poses)))
        F = float(sol.final_error)
        assert math.isfinite(F) and F <= float(sol.initial_error)
        assert F >= HARD[name] * (1 - 1e-6)  # never below the best known optimum
        assert bool(sol.converged) == (int(sol.status) == SUCCESS)
        assert int(sol.status) in (SUCCESS, MAX_STEPS, DIVERGED, SINGULAR)
        if name == "input_MITb_g2o.g2o" and solver == "lm":
            assert bool(sol.converged) and F == pytest.approx(385.12, rel=1e-4)  # local minimum


@pytest.mark.slow
def test_lm_from_lago_reaches_intel_optimum_and_beats_mitb_reference(datasets):
    """From the LAGO start, sparse LM reaches INTEL's best known F (where gtsam's GN throws) and,
    on MITb, a far lower F than gtsam's LM from the file start (385.12, a local minimum)."""
    for name, bound in (
        ("input_INTEL_g2o.g2o", 107.91906 * (1 + 1e-6)),
        ("input_MITb_g2o.g2o", 21.0),
    ):
        g = io.read_g2o(datasets / "posegraph" / name)
        pg, _ = graph.from_io(g)
        poses = jnp.asarray(graph.lago_initialize(g))
        pattern = graph.sparse.BlockPattern(g.i, g.j, pg.num_poses)
        sol = graph.solve_sparse(pg, poses, solver="lm", max_steps=200, rtol=1e-9, atol=1e-9,
                                 pattern=pattern)  # fmt: skip
        assert bool(sol.converged), name
        assert float(sol.final_error) <= bound, (name, float(sol.final_error))
        if name == "input_MITb_g2o.g2o":
            # reference/posegraph.md lists 262.66397 as MITb's best known F; gtsam confirms the
            # lower optimum: its error at these poses is our F, and its own LM from the same
            # LAGO start (gtsam's protocol: a prior on pose 0) stops at the same F (measured
            # 20.603474, 15 iterations; gtsam's lago.initialize rejects MITb's full covariances)
            fg, _ = gtsam.readG2o(str(datasets / "posegraph" / name), False)
            vals = lambda P: _gtsam_values(np.asarray(P))
            F = float(sol.final_error)
            assert fg.error(vals(sol.poses)) == pytest.approx(F, rel=1e-9)
            wp = gtsam.NonlinearFactorGraph(fg)
            sig = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
            wp.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*np.asarray(poses[0])), sig))
            res = gtsam.LevenbergMarquardtOptimizer(wp, vals(poses)).optimize()
            assert fg.error(res) == pytest.approx(F, rel=1e-6)


# --- bad input ---
def test_disconnected_graph_is_named():
    g, _ = _sim_graph(np.random.default_rng(6), num_loops=0)
    keep = ~((g.i == 19) & (g.j == 20))
    cut = io.PoseGraph2D(
        pose_ids=g.pose_ids, poses=g.poses, i=g.i[keep], j=g.j[keep], z=g.z[keep], info=g.info[keep]
    )
    for init in INITS + [graph.lago_orientations]:
        with pytest.raises(ValueError, match="disconnected.*20 of 40 poses.*pose index 20"):
            init(cut)


def test_bad_arguments():
    g, _ = _sim_graph(np.random.default_rng(7))
    with pytest.raises(TypeError, match="g: expected"):
        graph.lago_initialize(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="tree: expected"):
        graph.lago_initialize(g, tree="mst")
    pg, _ = graph.from_io(g)
    bad = pg.__class__(
        i=pg.i,
        j=pg.j,
        z=pg.z,
        sqrt_info=pg.sqrt_info,
        mask=pg.mask,
        pose_mask=pg.pose_mask.at[0].set(False),
    )
    with pytest.raises(ValueError, match="pose 0"):
        graph.spanning_tree_initialize(bad)
    bad = pg.__class__(
        i=pg.i,
        j=pg.j,
        z=pg.z,
        sqrt_info=pg.sqrt_info,
        mask=pg.mask,
        pose_mask=pg.pose_mask.at[3].set(False),
    )
    with pytest.raises(ValueError, match="pad pose"):
        graph.lago_initialize(bad)
    bad = pg.__class__(
        i=pg.i,
        j=pg.j,
        z=pg.z.at[2, 0].set(jnp.nan),
        sqrt_info=pg.sqrt_info,
        mask=pg.mask,
        pose_mask=pg.pose_mask,
    )
    with pytest.raises(ValueError, match="non-finite"):
        graph.lago_initialize(bad)
