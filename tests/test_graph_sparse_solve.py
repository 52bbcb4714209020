"""Tests of graph.solve_sparse: reference optima of real graphs (gtsam's numbers in
/work/shared/reference/posegraph.md), gtsam's poses, agreement with the dense optimistix solve,
PCG vs direct, padding, vmap, status reporting on hard files and bad input."""

import math

import equinox as eqx
import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxslam import graph, io
from jaxslam.io._posegraph import compose_np, wrap_angle_np

SUCCESS = int(optx.RESULTS.successful._value)
MAX_STEPS = int(optx.RESULTS.nonlinear_max_steps_reached._value)
DIVERGED = int(optx.RESULTS.nonlinear_divergence._value)
SINGULAR = int(optx.RESULTS.singular._value)
NONFINITE = int(optx.RESULTS.nonfinite._value)

# "best known F" and gtsam's LM iterations from /work/shared/reference/posegraph.md
REFERENCE = {
    "input_M3500_g2o.g2o": (68.95744, 5),
    "CSAIL_P_toro.g2o": (19.56407, 4),
    "FR079_P_toro.g2o": (18.78589, 3),
    "FRH_P_toro.g2o": (9.65684e-5, 2),
    "intel.g2o": (22.50212, 3),
    "CSAIL.g2o": (20.27544, 4),  # no vertices: io chains the edges in file order (gtsam's GN 4 it)
    "city10000.g2o": (255.9937, 6),
}
BIG = {"city10000.g2o"}


def _load(datasets, name):
    return graph.from_io(io.read_g2o(datasets / "posegraph" / name))


def _check_reaches(sol, F_star, it_gtsam):
    assert bool(sol.converged) and int(sol.status) == SUCCESS
    F = float(sol.final_error)
    # the reference is printed to 6-7 significant digits: allow its rounding below, 1e-6 above
    assert F_star * (1 - 1e-6) <= F <= F_star * (1 + 1e-6)
    assert 1 <= int(sol.num_accepted_steps) <= it_gtsam + 1
    assert int(sol.num_accepted_steps) <= int(sol.num_steps)
    assert bool(jnp.all(jnp.isfinite(sol.poses)))
    assert float(jnp.max(jnp.abs(sol.poses[:, 2]))) <= math.pi


# M3500's reference value is checked once, through GN (test_gn_reaches_reference_optimum_on_m3500):
# a second (LM) compile and solve of the same graph proved nothing more about the value.
LM_NAMES = sorted(n for n in REFERENCE if n != "input_M3500_g2o.g2o")


@pytest.fixture(scope="module")
def lm_solved():
    """Default-tolerance LM (direct) solves of the reference files, each solved once per module
    (test_pcg_and_direct_give_the_same_optimum reuses intel's)."""
    cache = {}

    def get(datasets, name):
        if name not in cache:
            G, poses0 = _load(datasets, name)
            cache[name] = (G, poses0, graph.solve_sparse(G, poses0))
        return cache[name]

    return get


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if n in BIG else n for n in LM_NAMES],
)
def test_lm_reaches_reference_optimum_from_file_start(name, datasets, lm_solved):
    G, poses0, sol = lm_solved(datasets, name)
    F_star, it = REFERENCE[name]
    _check_reaches(sol, F_star, it)
    assert float(sol.initial_error) == pytest.approx(float(graph.error(G, poses0)), rel=1e-12)


def test_gn_reaches_reference_optimum_on_m3500(datasets):
    G, poses0 = _load(datasets, "input_M3500_g2o.g2o")
    sol = graph.solve_sparse(G, poses0, solver="gn")
    _check_reaches(sol, *REFERENCE["input_M3500_g2o.g2o"])
    assert int(sol.num_steps) == int(sol.num_accepted_steps)  # GN rejects nothing here
    assert float(sol.initial_error) == pytest.approx(float(graph.error(G, poses0)), rel=1e-12)


def _gtsam_solve(path, lm=True, tol=1e-5):
    g, initial = gtsam.readG2o(str(path), False)
    with_prior = gtsam.NonlinearFactorGraph(g)
    sig = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    with_prior.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), sig))
    params = gtsam.LevenbergMarquardtParams() if lm else gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(tol)
    params.setAbsoluteErrorTol(tol)
    opt = (gtsam.LevenbergMarquardtOptimizer if lm else gtsam.GaussNewtonOptimizer)(
        with_prior, initial, params
    )
    res = opt.optimize()
    keys = sorted(res.keys())
    poses = np.array(
        [[res.atPose2(k).x(), res.atPose2(k).y(), res.atPose2(k).theta()] for k in keys]
    )
    return g.error(res), poses


def test_fr079_poses_match_gtsam_lm(datasets):
    path = datasets / "posegraph" / "FR079_P_toro.g2o"
    F_gt, poses_gt = _gtsam_solve(path, tol=1e-12)
    G, poses0 = graph.from_io(io.read_g2o(path))
    sol = graph.solve_sparse(G, poses0, rtol=1e-12, atol=1e-12)
    assert bool(sol.converged)
    assert float(sol.final_error) == pytest.approx(F_gt, rel=1e-9)
    d = np.asarray(sol.poses) - poses_gt
    d[:, 2] = wrap_angle_np(d[:, 2])
    np.testing.assert_allclose(d, 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# a small simulated loop graph (odometry chain start)


def _loop_graph(seed=0, n=12, noise=(0.05, 0.05, 0.03)):
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for k in range(1, n):
        turn = math.pi / 2 if k % (n // 4) == 0 else 0.0
        truth.append(compose_np(truth[-1], np.array([1.0, 0.0, turn])))
    truth = np.array(truth)
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (2, n - 3), (n // 2, 1)]

    def between(a, b):
        c, s = math.cos(a[2]), math.sin(a[2])
        R = np.array([[c, -s], [s, c]])
        return np.concatenate([R.T @ (b[:2] - a[:2]), [wrap_angle_np(b[2] - a[2])]])

    A = rng.normal(size=(len(pairs), 3, 3))
    info = np.einsum("eij,ekj->eik", A, A) + np.diag(1.0 / np.square(noise))
    z = np.array([between(truth[a], truth[b]) for a, b in pairs])
    z = z + rng.normal(size=z.shape) * np.array(noise)
    z[:, 2] = wrap_angle_np(z[:, 2])
    init = [np.zeros(3)]
    for k in range(n - 1):
        init.append(compose_np(init[-1], z[k]))
    i, j = np.array(pairs).T
    return io.PoseGraph2D(pose_ids=np.arange(n), poses=np.array(init), i=i, j=j, z=z, info=info)


@pytest.fixture(scope="module")
def loop():
    g = _loop_graph()
    G, poses0 = graph.from_io(g)
    return g, G, poses0


def _gtsam_loop_optimum(g):
    factors = gtsam.NonlinearFactorGraph()
    for a, b, z, info in zip(g.i, g.j, g.z, g.info):
        model = gtsam.noiseModel.Gaussian.Information(info)
        factors.add(gtsam.BetweenFactorPose2(int(a), int(b), gtsam.Pose2(*z), model))
    initial = gtsam.Values()
    for k, p in enumerate(g.poses):
        initial.insert(k, gtsam.Pose2(*p))
    with_prior = gtsam.NonlinearFactorGraph(factors)
    sig = gtsam.noiseModel.Diagonal.Sigmas(np.array(graph.PRIOR_SIGMAS))
    with_prior.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*g.poses[0]), sig))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    res = gtsam.LevenbergMarquardtOptimizer(with_prior, initial, params).optimize()
    poses = np.array(
        [
            [res.atPose2(k).x(), res.atPose2(k).y(), res.atPose2(k).theta()]
            for k in range(g.num_poses)
        ]
    )
    return factors.error(res), poses


TIGHT = dict(rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("solver", ["lm", "gn"])
def test_small_graph_agrees_with_dense_solve_and_gtsam(loop, solver):
    g, G, poses0 = loop
    F_gt, poses_gt = _gtsam_loop_optimum(g)
    if solver == "gn":
        # GN on the padded shape of test_gn_on_singular_system_reports_singular_and_lm_copes
        # (equal pattern: one GN compile for both); pad poses are held, so the real poses and F
        # are compared with gtsam as for LM
        G, poses0 = graph.from_io(g, num_edges=G.num_edges + 4, num_poses=G.num_poses + 3)
    sol = graph.solve_sparse(G, poses0, solver=solver, **TIGHT)
    assert bool(sol.converged)
    if solver == "gn":
        np.testing.assert_array_equal(np.asarray(sol.poses[g.num_poses :]), 0.0)  # held
        sol = eqx.tree_at(lambda s: s.poses, sol, sol.poses[: g.num_poses])
    assert float(sol.initial_error) > 10 * F_gt  # a real solve, not a start at the optimum
    # (the dense solve's agreement with gtsam on a loop graph is test_graph.py's
    # test_solve_reaches_gtsam_lm_optimum; both meeting gtsam's poses to 1e-8 is the agreement,
    # so this file compiles no dense optimistix solve of its own)
    np.testing.assert_allclose(np.asarray(sol.poses), poses_gt, atol=1e-8)
    assert float(sol.final_error) == pytest.approx(F_gt, rel=1e-10)


def test_padding_is_ignored_and_pad_poses_stay(loop):
    g, G, poses0 = loop
    Gp, p0 = graph.from_io(g, num_edges=G.num_edges + 4, num_poses=G.num_poses + 3)
    p0 = p0.at[-3:].set(jnp.array([1.0, 2.0, 0.5]))
    ref = graph.solve_sparse(G, poses0, **TIGHT)
    sol = graph.solve_sparse(Gp, p0, **TIGHT)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.poses[: G.num_poses]), ref.poses, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(sol.poses[-3:]), np.asarray(p0[-3:]))
    assert float(sol.final_error) == pytest.approx(float(ref.final_error), rel=1e-12)


def test_vmap_with_a_shared_pattern_equals_single_solves(loop, getkey):
    _, G, poses0 = loop
    pattern = graph.sparse.BlockPattern(np.asarray(G.i), np.asarray(G.j), G.num_poses)
    dz = 0.02 * jax.random.normal(getkey(), (3,) + G.z.shape)
    graphs = jax.vmap(lambda d: eqx.tree_at(lambda t: t.z, G, G.z + d))(dz)
    starts = jnp.broadcast_to(poses0, (3,) + poses0.shape)
    batched = jax.vmap(lambda gg, p: graph.solve_sparse(gg, p, pattern=pattern, **TIGHT))(
        graphs, starts
    )
    assert bool(jnp.all(batched.converged))
    Fs = set()
    for b in range(3):
        single = graph.solve_sparse(jax.tree.map(lambda x: x[b], graphs), poses0, **TIGHT)
        np.testing.assert_allclose(np.asarray(batched.poses[b]), single.poses, atol=1e-10)
        Fs.add(round(float(single.final_error), 8))
    assert len(Fs) == 3  # distinct problems


def test_max_steps_and_nan_are_reported_not_raised(loop):
    _, G, poses0 = loop
    one = graph.solve_sparse(G, poses0, max_steps=1)
    assert int(one.status) == MAX_STEPS and not bool(one.converged)
    assert int(one.num_steps) == 1
    assert float(one.final_error) < float(one.initial_error)  # the one step was taken
    bad = graph.solve_sparse(G, poses0.at[3, 1].set(jnp.nan))
    assert int(bad.status) == NONFINITE and not bool(bad.converged)
    assert int(bad.num_steps) == 0
    nan_z = eqx.tree_at(lambda t: t.z, G, G.z.at[2, 0].set(jnp.nan))
    s = graph.solve_sparse(nan_z, poses0)
    assert not bool(s.converged)


def test_gn_on_singular_system_reports_singular_and_lm_copes(loop):
    g, _, _ = loop
    # one extra pose that no edge touches: H has a zero block, GN cannot solve; LM's λI can
    g2 = io.PoseGraph2D(
        pose_ids=np.arange(g.num_poses + 1),
        poses=np.concatenate([g.poses, [[5.0, 5.0, 0.3]]]),
        i=g.i,
        j=g.j,
        z=g.z,
        info=g.info,
    )
    # padded like test_padding_is_ignored_and_pad_poses_stay: same pattern, one compile fewer
    G2, p2 = graph.from_io(g2, num_edges=g.num_edges + 4, num_poses=g.num_poses + 3)
    gn = graph.solve_sparse(G2, p2, solver="gn")
    assert int(gn.status) == SINGULAR and not bool(gn.converged)
    assert bool(jnp.all(jnp.isfinite(gn.poses)))
    np.testing.assert_array_equal(np.asarray(gn.poses), np.asarray(p2))  # nothing accepted
    lm = graph.solve_sparse(G2, p2, **TIGHT)
    assert bool(lm.converged)
    np.testing.assert_allclose(np.asarray(lm.poses[g.num_poses]), [5.0, 5.0, 0.3], atol=1e-12)


@pytest.mark.runtime_bound
def test_pcg_and_direct_give_the_same_optimum(datasets, lm_solved):
    # the direct solve is the reference test's (same default tolerances, solved once)
    G, poses0, direct = lm_solved(datasets, "intel.g2o")
    pcg = graph.solve_sparse(G, poses0, linear="pcg")
    assert bool(direct.converged) and bool(pcg.converged)
    assert float(pcg.final_error) == pytest.approx(float(direct.final_error), rel=1e-9)
    _check_reaches(pcg, *REFERENCE["intel.g2o"])
    d = np.asarray(pcg.poses) - np.asarray(direct.poses)
    d[:, 2] = wrap_angle_np(d[:, 2])
    np.testing.assert_allclose(d, 0.0, atol=1e-6)


# INTEL and MITb from the file start (solve_sparse with LM and GN, status without NaN): in
# tests/test_graph_init.py, beside the LM solves of the same graphs from LAGO, so each graph's LM
# solve compiles once.


def test_float32_solve_without_x64():
    g = _loop_graph()
    with jax.enable_x64(False):
        G, poses0 = graph.from_io(g)
        sol = graph.solve_sparse(G, poses0)
        assert sol.poses.dtype == jnp.float32
        assert bool(sol.converged)
        F32 = float(sol.final_error)
    F_gt, _ = _gtsam_loop_optimum(g)
    assert F32 == pytest.approx(F_gt, rel=1e-3)


def test_bad_input_names_the_argument(loop):
    _, G, poses0 = loop
    with pytest.raises(ValueError, match="solver"):
        graph.solve_sparse(G, poses0, solver="dogleg")
    with pytest.raises(ValueError, match="linear"):
        graph.solve_sparse(G, poses0, linear="qr")
    with pytest.raises(ValueError, match="max_steps"):
        graph.solve_sparse(G, poses0, max_steps=0)
    with pytest.raises(ValueError, match="rtol"):
        graph.solve_sparse(G, poses0, rtol=-1.0)
    with pytest.raises(ValueError, match="poses"):
        graph.solve_sparse(G, poses0[:-1])
    with pytest.raises(ValueError, match="prior_sigmas"):
        graph.solve_sparse(G, poses0, prior_sigmas=(1.0, 0.0, 1.0))
    with pytest.raises(TypeError, match="graph"):
        graph.solve_sparse(poses0, poses0)
    other = graph.sparse.BlockPattern(np.asarray(G.j), np.asarray(G.i), G.num_poses)
    with pytest.raises(ValueError, match="pattern"):
        graph.solve_sparse(G, poses0, pattern=other)
    with pytest.raises(ValueError, match="pattern"):
        jax.jit(graph.solve_sparse)(G, poses0)
