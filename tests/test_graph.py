"""Tests of jaxslam.graph: F vs gtsam and the reference table, optimistix GN/LM vs gtsam LM and
lstsq, padding, jit/vmap, gradients, Gauss-Seidel relaxation, bad input."""

import math

import equinox as eqx
import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import finite_difference_jvp

from jaxslam import graph, io
from jaxslam.io._posegraph import compose_np, wrap_angle_np

# "F at file start" of /work/shared/reference/posegraph.md (printed to 6 significant digits).
REFERENCE_F0 = {
    "input_M3500_g2o.g2o": 1.31736e6,
    "CSAIL_P_toro.g2o": 669960.0,
    "FR079_P_toro.g2o": 4253.99,
    "FRH_P_toro.g2o": 0.340977,
    "intel.g2o": 276.998,
    "CSAIL.g2o": 1.07215e6,
    "city10000.g2o": 3.59231e8,
    "input_INTEL_g2o.g2o": 3.35017e6,
    "input_MITb_g2o.g2o": 3.54866e9,
    "input_M3500b_g2o.g2o": 2.62303e7,
}

_error = jax.jit(graph.error)
# every real file is padded to city10000's size (the largest), so _error compiles once for all
# thirteen files instead of once per shape; F of a padded graph equals the unpadded F (pad edges
# are masked), so the reference and gtsam comparisons are unchanged
PAD = dict(num_poses=10000, num_edges=20687)


@pytest.mark.parametrize("name", sorted(REFERENCE_F0))
def test_error_at_file_start_matches_reference_and_gtsam(name, datasets):
    path = datasets / "posegraph" / name
    G, poses0 = graph.from_io(io.read_g2o(path), **PAD)
    F = float(_error(G, poses0))
    assert F == pytest.approx(REFERENCE_F0[name], rel=5e-6)  # the table's 6 digits
    g_gtsam, initial = gtsam.readG2o(str(path), False)
    assert F == pytest.approx(g_gtsam.error(initial), rel=1e-9)


@pytest.mark.parametrize("name", ["CSAIL_P_toro.graph", "FR079_P_toro.graph", "FRH_P_toro.graph"])
def test_error_of_toro_files_matches_gtsam_load2d(name, datasets):
    path = datasets / "posegraph" / name
    G, poses0 = graph.from_io(io.read_toro(path), **PAD)
    g_gtsam, initial = gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    assert float(_error(G, poses0)) == pytest.approx(g_gtsam.error(initial), rel=1e-9)


def _logmap_np(p):
    """SE(2) Logmap in closed form (NumPy): v = V(θ)⁻¹ t, V = [[s/θ, -(1-c)/θ], [(1-c)/θ, s/θ]]."""
    x, y, t = p
    V = np.array([[math.sin(t), -(1 - math.cos(t))], [1 - math.cos(t), math.sin(t)]]) / t
    return np.concatenate([np.linalg.solve(V, [x, y]), [t]])


def _between_np(a, b):
    Ra = np.array([[math.cos(a[2]), -math.sin(a[2])], [math.sin(a[2]), math.cos(a[2])]])
    return np.concatenate([Ra.T @ (b[:2] - a[:2]), [wrap_angle_np(b[2] - a[2])]])


def test_edge_residual_matches_closed_form_and_padding_is_zero():
    xi, xj = np.array([0.3, -1.0, 0.4]), np.array([2.0, 0.5, 1.9])
    z = np.array([1.5, 1.0, 1.2])
    info = np.array([[40.0, 2.0, 1.0], [2.0, 30.0, -1.5], [1.0, -1.5, 90.0]])
    g = io.PoseGraph2D(pose_ids=[0, 1], poses=[xi, xj], i=[0], j=[1], z=[z], info=[info])
    G, poses0 = graph.from_io(g, num_edges=3)
    r = np.asarray(graph.edge_residuals(G, poses0))
    L = np.linalg.cholesky(info).T
    expected = L @ _logmap_np(_between_np(z, _between_np(xi, xj)))
    np.testing.assert_allclose(r[0], expected, rtol=1e-12)
    np.testing.assert_array_equal(r[1:], 0.0)
    assert float(graph.error(G, poses0)) == pytest.approx(0.5 * expected @ expected, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# a small simulated loop graph


def _loop_graph(seed=0, n=16, noise=(0.05, 0.05, 0.03)):
    """A square loop of n poses: odometry edges plus loop closures, noisy; odometry chain init."""
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    side = n // 4
    for k in range(1, n):
        turn = math.pi / 2 if k % side == 0 else 0.0
        truth.append(compose_np(truth[-1], np.array([1.0, 0.0, turn])))
    truth = np.array(truth)
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (1, n - 2), (side, 3 * side)]
    A = rng.normal(size=(len(pairs), 3, 3))
    info = np.einsum("eij,ekj->eik", A, A) + np.diag(1.0 / np.square(noise))
    z = np.array([_between_np(truth[a], truth[b]) for a, b in pairs])
    z = z + rng.normal(size=z.shape) * np.array(noise)
    z[:, 2] = wrap_angle_np(z[:, 2])
    init = [np.zeros(3)]
    for k in range(n - 1):  # chain the (noisy) odometry
        init.append(compose_np(init[-1], z[k]))
    i, j = np.array(pairs).T
    return io.PoseGraph2D(pose_ids=np.arange(n), poses=np.array(init), i=i, j=j, z=z, info=info)


def _gtsam_optimum(g: io.PoseGraph2D, *, lm=True):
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
    if lm:
        params = gtsam.LevenbergMarquardtParams()
    else:
        params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    opt = (gtsam.LevenbergMarquardtOptimizer if lm else gtsam.GaussNewtonOptimizer)(
        with_prior, initial, params
    )
    result = opt.optimize()
    poses = np.array(
        [
            [result.atPose2(k).x(), result.atPose2(k).y(), result.atPose2(k).theta()]
            for k in range(g.num_poses)
        ]
    )
    return factors.error(result), poses


_solve = jax.jit(graph.solve, static_argnames=("solver", "max_steps"))


@pytest.fixture(scope="module")
def loop():
    g = _loop_graph()
    G, poses0 = graph.from_io(g)
    F_star, poses_star = _gtsam_optimum(g)
    return g, G, poses0, F_star, poses_star


@pytest.mark.parametrize("solver", ["lm", "gn"])
def test_solve_reaches_gtsam_lm_optimum(loop, solver):
    g, G, poses0, F_star, poses_star = loop
    sol = _solve(G, poses0, solver=solver)
    assert bool(sol.converged) and int(sol.status) == 0
    assert float(sol.initial_error) == pytest.approx(float(graph.error(G, poses0)), rel=1e-12)
    assert float(sol.initial_error) > 10 * F_star  # the odometry start is far from the optimum
    assert float(sol.final_error) <= F_star * (1 + 1e-6)
    assert float(sol.final_error) >= F_star * (1 - 1e-6)  # same optimum, not a lower one
    np.testing.assert_allclose(np.asarray(sol.poses), poses_star, atol=1e-6)
    assert 0 < int(sol.num_accepted_steps) <= int(sol.num_steps)


def test_lm_on_padded_linear_problem_equals_lstsq(loop):
    # Coincident positions and zero translations: the translation residuals vanish at the
    # optimum and the rotation residuals are linear, √ω_e (θ_j - θ_i - zθ_e): plain weighted
    # least squares in θ, with the gauge prior θ_0 = θ_0⁰ (weight 1/σθ). The graph is padded
    # to the loop graph's size, with garbage in the pad slots: padding must not change it.
    rng = np.random.default_rng(1)
    n = 6
    pairs = [(k, k + 1) for k in range(n - 1)] + [(0, 3), (2, 5), (1, 4)]
    i, j = np.array(pairs).T
    zt = rng.uniform(-0.5, 0.5, size=len(pairs))
    w = rng.uniform(5.0, 50.0, size=len(pairs))
    info = np.array([np.diag([10.0, 10.0, wk]) for wk in w])
    z = np.stack([np.zeros_like(zt), np.zeros_like(zt), zt], axis=-1)
    poses0 = np.zeros((n, 3))
    poses0[1:, :2] = rng.normal(scale=0.3, size=(n - 1, 2))  # start off the optimum
    poses0[1:, 2] = rng.normal(scale=0.2, size=n - 1)
    g = io.PoseGraph2D(pose_ids=np.arange(n), poses=poses0, i=i, j=j, z=z, info=info)
    big = loop[1]
    G, p0 = graph.from_io(g, num_edges=big.num_edges, num_poses=big.num_poses)
    ne = len(pairs)
    G = eqx.tree_at(lambda t: t.z, G, G.z.at[ne:].set(7.0))
    G = eqx.tree_at(lambda t: t.j, G, G.j.at[ne:].set(n + 1))
    p0 = p0.at[n:].set(3.0)
    sol = _solve(G, p0, solver="lm")  # same shapes as the loop graph: no recompilation

    A = np.zeros((ne, n))
    A[np.arange(ne), j] = 1.0
    A[np.arange(ne), i] = -1.0
    sw = np.sqrt(w)
    A_w = np.vstack([A * sw[:, None], np.eye(1, n) / graph.PRIOR_SIGMAS[2]])
    b_w = np.concatenate([zt * sw, [0.0]])
    theta, *_ = np.linalg.lstsq(A_w, b_w, rcond=None)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.poses[:n, 2]), theta, atol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.poses[:n, :2]), 0.0, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(sol.poses[n:]), 3.0)  # pad poses held
    resid = A_w[:-1] @ theta - b_w[:-1]
    assert float(sol.final_error) == pytest.approx(0.5 * resid @ resid, rel=1e-8)
    F_unpadded = graph.error(*graph.from_io(g))
    assert float(sol.initial_error) == pytest.approx(float(F_unpadded), rel=1e-12)


def test_vmap_of_solve_equals_single_solves_and_isolates_failures(loop, getkey):
    g, G, poses0, _, _ = loop
    keys = jax.random.split(getkey(), 8)
    dz = jax.vmap(lambda k: 0.02 * jax.random.normal(k, G.z.shape))(keys)
    graphs = jax.vmap(lambda d: eqx.tree_at(lambda t: t.z, G, G.z + d))(dz)
    bad = eqx.tree_at(lambda t: t.z, G, G.z.at[3, 0].set(jnp.nan))  # one broken problem
    graphs9 = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), graphs, bad)
    starts = jnp.broadcast_to(poses0, (9,) + poses0.shape)
    batched_solve = jax.jit(
        eqx.debug.assert_max_traces(jax.vmap(lambda gg, p: graph.solve(gg, p)), max_traces=1)
    )
    batched = batched_solve(graphs9, starts)
    assert batched.poses.shape == (9,) + poses0.shape
    assert bool(jnp.all(batched.converged[:8])) and not bool(batched.converged[8])
    for b in range(8):
        single = _solve(jax.tree.map(lambda x: x[b], graphs), poses0, solver="lm")
        np.testing.assert_allclose(np.asarray(batched.poses[b]), single.poses, atol=1e-9)
        assert float(batched.final_error[b]) == pytest.approx(float(single.final_error), rel=1e-9)
    assert len({round(float(f), 6) for f in batched.final_error[:8]}) == 8  # distinct problems
    # the broken problem, solved alone, is reported the same way (no exception)
    alone = _solve(bad, poses0, solver="lm")
    assert not bool(alone.converged)


@pytest.mark.slow  # a compile of its own (max_steps is static)
def test_max_steps_reached_is_reported_not_raised(loop):
    _, G, poses0, _, _ = loop
    sol = _solve(G, poses0, solver="lm", max_steps=1)
    assert not bool(sol.converged)
    assert int(sol.status) == int(optx.RESULTS.nonlinear_max_steps_reached._value)
    assert np.all(np.isfinite(np.asarray(sol.poses)))


def test_grad_through_solve_matches_finite_differences(loop, getkey):
    # optimistix's default ImplicitAdjoint differentiates the optimality condition at the
    # solution (implicit function theorem), not the unrolled iterations.
    _, G, poses0, _, _ = loop
    target = jnp.linspace(-1.0, 1.0, poses0.size).reshape(poses0.shape)

    def loss(sol):
        return jnp.sum((sol.poses[:, :2] - target[:, :2]) ** 2)

    def loss_of_z(z):
        return loss(graph.solve(eqx.tree_at(lambda t: t.z, G, z), poses0))

    grad = jax.jit(jax.grad(loss_of_z))(G.z)
    assert np.all(np.isfinite(np.asarray(grad)))
    assert float(jnp.max(jnp.abs(grad))) > 0
    v = jax.random.normal(getkey(), G.z.shape)
    f = lambda z: loss(_solve(eqx.tree_at(lambda t: t.z, G, z), poses0, solver="lm"))
    fd = finite_difference_jvp(f, G.z, v, eps=1e-5)
    assert float(jnp.vdot(grad, v)) == pytest.approx(float(fd), rel=1e-4)


def test_float32_error_without_x64(loop):
    g, G64, p64 = loop[0], loop[1], loop[2]
    with jax.enable_x64(False):
        G, poses0 = graph.from_io(g)
        assert poses0.dtype == jnp.float32 and G.sqrt_info.dtype == jnp.float32
        r = graph.edge_residuals(G, poses0)
        assert r.dtype == jnp.float32
        F32 = float(graph.error(G, poses0))
    assert F32 == pytest.approx(float(graph.error(G64, p64)), rel=1e-5)


@pytest.mark.slow  # a float32 compile of the whole solve
def test_float32_solve_without_x64(loop):
    g = loop[0]
    with jax.enable_x64(False):
        G, poses0 = graph.from_io(g)
        sol = jax.jit(graph.solve)(G, poses0)
        assert sol.poses.dtype == jnp.float32
        assert bool(sol.converged)
        F32 = float(sol.final_error)
    assert F32 == pytest.approx(loop[3], rel=1e-3)


# ---------------------------------------------------------------------------------------------
# Gauss-Seidel relaxation


def test_relaxation_decreases_f_and_approaches_the_optimum(loop):
    _, G, poses0, F_star, _ = loop
    res = jax.jit(graph.relax, static_argnames="num_sweeps")(G, poses0, num_sweeps=100)
    errors = np.asarray(res.errors)
    assert np.all(np.diff(errors) <= 1e-12 * errors[:-1])  # never increases
    assert float(res.initial_error) > errors[0]
    assert float(res.final_error) == pytest.approx(errors[-1], rel=1e-12)
    assert float(res.final_error) < F_star * 1.05  # slow but on its way to the optimum
    np.testing.assert_array_equal(np.asarray(res.poses[0]), np.asarray(poses0[0]))  # gauge


# ---------------------------------------------------------------------------------------------
# real data: the first 300 poses of FR079 (900 unknowns, 65 loop closures) in the dense solver.
# The whole FR079 (2967 unknowns) reaches the published F through the sparse path
# (test_graph_sparse_solve.py); dense normal equations are for small graphs, and the full file
# here cost ~40 s of CPU, almost all of it dense factorisations.


@pytest.mark.slow
def test_gauss_newton_on_fr079_prefix_reaches_gtsam(datasets):
    g = io.read_g2o(datasets / "posegraph" / "FR079_P_toro.g2o")
    n = 300
    assert np.array_equal(g.pose_ids, np.arange(g.num_poses))  # index = id, so a prefix is ids < n
    keep = (g.i < n) & (g.j < n)
    sub = io.PoseGraph2D(
        pose_ids=g.pose_ids[:n],
        poses=g.poses[:n],
        i=g.i[keep],
        j=g.j[keep],
        z=g.z[keep],
        info=g.info[keep],
    )
    assert np.sum(np.abs(sub.j - sub.i) > 1) > 50  # loop closures, not just an odometry chain
    F_star, poses_star = _gtsam_optimum(sub, lm=False)
    G, poses0 = graph.from_io(sub)
    sol = graph.solve(G, poses0, solver="gn", rtol=1e-6, atol=1e-6, max_steps=10)
    assert bool(sol.converged)
    assert float(sol.initial_error) > 10 * F_star
    assert float(sol.final_error) <= F_star * (1 + 1e-6)
    assert float(sol.final_error) >= F_star * (1 - 1e-6)
    d = np.asarray(sol.poses) - poses_star
    d[:, 2] = wrap_angle_np(d[:, 2])
    np.testing.assert_allclose(d, 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# bad input


def test_bad_input_names_the_argument(loop):
    g, G, poses0, _, _ = loop
    with pytest.raises(ValueError, match="num_edges"):
        graph.from_io(g, num_edges=3)
    with pytest.raises(ValueError, match="num_poses"):
        graph.from_io(g, num_poses=2)
    with pytest.raises(TypeError, match="g: expected an io.PoseGraph2D"):
        graph.from_io(G)
    with pytest.raises(ValueError, match="poses"):
        graph.error(G, poses0[:-1])
    with pytest.raises(ValueError, match="solver"):
        graph.solve(G, poses0, solver="dogleg")
    with pytest.raises(ValueError, match="prior_sigmas"):
        graph.solve(G, poses0, prior_sigmas=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="num_sweeps"):
        graph.relax(G, poses0, num_sweeps=0)
