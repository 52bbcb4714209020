"""Pose + landmark graphs: bearing-range factors, F, normal equations and the sparse LM.

Oracles: closed-form range/bearing in NumPy, gtsam's ``BearingRangeFactor2D`` / ``load2D`` graph
errors and linearisation (``GaussianFactorGraph.hessian``), central finite differences, and gtsam's
Levenberg-Marquardt from the same start on a Victoria Park prefix.
"""

import math

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import data_dir
from helpers import finite_difference_jacobian

from jaxslam import geometry, io
from jaxslam.graph._landmarks import (
    LandmarkGraph,
    bearing_range_residuals,
    landmark_error,
    landmark_graph_from_io,
)
from jaxslam.graph._landmarks_solve import (
    landmark_normal_equations,
    landmark_pattern,
    solve_landmarks,
)
from jaxslam.graph._solve import PRIOR_SIGMAS
from jaxslam.io._posegraph import compose_np, wrap_angle_np

VP = "landmark/victoria_park.txt"

# jitted once per module (eager dispatch of many small ops is slow); each new shape compiles once
residuals = jax.jit(bearing_range_residuals)
error = jax.jit(landmark_error)
normal_equations = jax.jit(landmark_normal_equations, static_argnames="pattern")
L = gtsam.symbol  # landmark keys of gtsam.load2D: symbol('l', id)


# ------------------------------------------------------------------------------------------
# a small random graph (poses on a loop, a few landmarks, non-diagonal noise)
# ------------------------------------------------------------------------------------------


def _small_graph(seed=0, n=6, nl=3):
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.column_stack([4 * np.cos(ang), 4 * np.sin(ang), wrap_angle_np(ang + np.pi / 2)])
    lms = rng.uniform(-3, 3, size=(nl, 2))
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (0, 3)]
    z = []
    for a, b in pairs:
        ca, sa = math.cos(truth[a, 2]), math.sin(truth[a, 2])
        t = truth[b, :2] - truth[a, :2]
        d = np.array([ca * t[0] + sa * t[1], -sa * t[0] + ca * t[1], truth[b, 2] - truth[a, 2]])
        d[2] = wrap_angle_np(d[2])
        z.append(d + rng.normal(size=3) * [0.05, 0.05, 0.02])
    z = np.array(z)
    z[:, 2] = wrap_angle_np(z[:, 2])
    A = rng.normal(size=(len(pairs), 3, 3))
    info = np.einsum("eij,ekj->eik", A, A) + np.diag([400.0, 400.0, 2500.0])
    obs_pose, obs_lm, obs_z = [], [], []
    for p in range(n):
        for m in range(nl):
            if (p + m) % 2 == 0 or p == 0:
                d = lms[m] - truth[p, :2]
                r = np.hypot(*d) + rng.normal() * 0.05
                b = wrap_angle_np(np.arctan2(d[1], d[0]) - truth[p, 2] + rng.normal() * 0.02)
                obs_pose.append(p)
                obs_lm.append(m)
                obs_z.append([r, b])
    M = len(obs_pose)
    B = rng.normal(size=(M, 2, 2)) * 0.3
    obs_info = np.einsum("eij,ekj->eik", B, B) + np.diag([100.0, 900.0])
    init = [truth[0]]
    for k in range(n - 1):
        init.append(compose_np(init[-1], z[k]))
    init = np.array(init)
    lm0 = lms + rng.normal(size=lms.shape) * 0.3
    i, j = np.array(pairs).T
    return io.PoseGraph2D(
        pose_ids=np.arange(n),
        poses=init,
        i=i,
        j=j,
        z=z,
        info=info,
        landmark_ids=np.arange(nl),
        landmarks=lm0,
        obs_pose=np.array(obs_pose),
        obs_landmark=np.array(obs_lm),
        obs_z=np.array(obs_z),
        obs_info=obs_info,
        obs_kind=np.full(M, io.OBS_RANGE_BEARING),
    )


def _gtsam_graph(g: io.PoseGraph2D, robust=None):
    """The same factors built directly in gtsam (BetweenFactorPose2, BearingRangeFactor2D);
    with ``robust`` (a ``graph.Robust``) every noise model is ``noiseModel.Robust``."""
    from test_graph_robust import GTSAM

    def noise(info):
        model = gtsam.noiseModel.Gaussian.Information(info)
        if robust is None:
            return model
        return gtsam.noiseModel.Robust.Create(GTSAM[robust.kind].Create(robust.threshold), model)

    fg = gtsam.NonlinearFactorGraph()
    for a, b, z, info in zip(g.i, g.j, g.z, g.info):
        fg.add(gtsam.BetweenFactorPose2(int(a), int(b), gtsam.Pose2(*z), noise(info)))
    perm = np.array([[0, 1], [1, 0]])  # ours [range, bearing] -> gtsam's [bearing, range]
    for p, m, z, info in zip(g.obs_pose, g.obs_landmark, g.obs_z, g.obs_info):
        model = noise(perm @ info @ perm)
        fg.add(gtsam.BearingRangeFactor2D(int(p), L("l", int(m)), gtsam.Rot2(z[1]), z[0], model))
    return fg


def _gtsam_values(poses, landmarks):
    v = gtsam.Values()
    for k, p in enumerate(np.asarray(poses)):
        v.insert(k, gtsam.Pose2(*p))
    for k, m in enumerate(np.asarray(landmarks)):
        v.insert(L("l", k), gtsam.Point2(*m))
    return v


@pytest.fixture(scope="module")
def small():
    g = _small_graph()
    G, p0, l0 = landmark_graph_from_io(g)
    return g, G, p0, l0, landmark_pattern(G)


# ------------------------------------------------------------------------------------------
# residuals and F
# ------------------------------------------------------------------------------------------


def test_residuals_closed_form(small):
    g, G, p0, l0, pat = small
    r = np.asarray(residuals(G, p0, l0))
    assert r.shape == (g.num_obs, 2)
    for k in range(g.num_obs):
        x = g.poses[g.obs_pose[k]]
        m = g.landmarks[g.obs_landmark[k]]
        d = m - x[:2]
        e = np.array(
            [
                g.obs_z[k, 0] - np.hypot(*d),
                wrap_angle_np(g.obs_z[k, 1] - (np.arctan2(d[1], d[0]) - x[2])),
            ]
        )
        Lk = np.linalg.cholesky(g.obs_info[k]).T
        np.testing.assert_allclose(r[k], Lk @ e, rtol=1e-12, atol=1e-12)


def test_bearing_is_wrapped():
    # measured bearing +π - 0.01, predicted -π + 0.01: the error is -0.02, not 2π - 0.02
    g = io.PoseGraph2D(
        pose_ids=np.arange(1),
        poses=np.zeros((1, 3)),
        i=np.zeros(0, int),
        j=np.zeros(0, int),
        z=np.zeros((0, 3)),
        info=np.zeros((0, 3, 3)),
        landmark_ids=np.arange(1),
        landmarks=np.array([[-5.0, -5.0 * math.tan(0.01)]]),
        obs_pose=np.array([0]),
        obs_landmark=np.array([0]),
        obs_z=np.array([[math.hypot(5.0, 5.0 * math.tan(0.01)), math.pi - 0.01]]),
        obs_info=np.eye(2)[None],
        obs_kind=np.array([io.OBS_RANGE_BEARING]),
    )
    G, p0, l0 = landmark_graph_from_io(g)
    r = np.asarray(residuals(G, p0, l0))[0]
    np.testing.assert_allclose(r, [0.0, -0.02], atol=1e-12)


def test_error_matches_gtsam_factor_by_factor(small):
    g, G, p0, l0, pat = small
    fg = _gtsam_graph(g)
    v = _gtsam_values(g.poses, g.landmarks)
    F = float(error(G, p0, l0))
    assert F == pytest.approx(fg.error(v), rel=1e-12)
    r = np.asarray(residuals(G, p0, l0))
    for k in range(g.num_obs):
        assert 0.5 * r[k] @ r[k] == pytest.approx(fg.at(g.num_edges + k).error(v), rel=1e-10)


def test_padding_is_inert(small):
    g, G, p0, l0, pat = small
    Gp, pp, lp = landmark_graph_from_io(
        g, num_edges=g.num_edges + 2, num_poses=g.num_poses + 1, num_obs=g.num_obs + 3,
        num_landmarks=g.num_landmarks + 2,
    )  # fmt: skip
    assert Gp.num_obs == g.num_obs + 3 and Gp.num_landmarks == g.num_landmarks + 2
    assert not bool(Gp.obs_mask[-1]) and not bool(Gp.landmark_mask[-1])
    assert float(error(Gp, pp, lp)) == pytest.approx(float(error(G, p0, l0)))
    r = np.asarray(residuals(Gp, pp, lp))
    assert np.all(r[g.num_obs :] == 0)


def test_float32(small):
    g, G, p0, l0, pat = small
    to32 = lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a
    G32 = jax.tree_util.tree_map(to32, G)
    F32 = error(G32, p0.astype(jnp.float32), l0.astype(jnp.float32))
    assert F32.dtype == jnp.float32
    assert float(F32) == pytest.approx(float(error(G, p0, l0)), rel=1e-4)
    H, xi = normal_equations(G32, p0.astype(jnp.float32), l0.astype(jnp.float32), pattern=pat)
    assert H.diag.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(xi)))


def test_errors_are_named(small):
    g, G, p0, l0, pat = small
    with pytest.raises(ValueError, match="landmarks"):
        error(G, p0, l0[:-1])
    with pytest.raises(ValueError, match="poses"):
        residuals(G, p0[:, :2], l0)
    with pytest.raises(TypeError, match="g: expected an io.PoseGraph2D"):
        landmark_graph_from_io(G)
    with pytest.raises(ValueError, match="num_obs"):
        landmark_graph_from_io(g, num_obs=1)
    with pytest.raises(ValueError, match="num_landmarks"):
        landmark_graph_from_io(g, num_landmarks=1)
    xy = io.PoseGraph2D(
        pose_ids=g.pose_ids, poses=g.poses, i=g.i, j=g.j, z=g.z, info=g.info,
        landmark_ids=g.landmark_ids, landmarks=g.landmarks, obs_pose=g.obs_pose,
        obs_landmark=g.obs_landmark, obs_z=g.obs_z, obs_info=g.obs_info,
        obs_kind=np.full(g.num_obs, io.OBS_XY),
    )  # fmt: skip
    with pytest.raises(ValueError, match="OBS_XY"):
        landmark_graph_from_io(xy)
    with pytest.raises(TypeError, match="graph: expected a LandmarkGraph"):
        solve_landmarks(G.between, p0, l0)
    with pytest.raises(ValueError, match="solver"):
        solve_landmarks(G, p0, l0, solver="newton")
    with pytest.raises(ValueError, match="landmarks0"):
        solve_landmarks(G, p0, l0.astype(jnp.float32))
    other = landmark_pattern(landmark_graph_from_io(_small_graph(seed=1, nl=4))[0])
    with pytest.raises(ValueError, match="pattern"):
        solve_landmarks(G, p0, l0, pattern=other)


# ------------------------------------------------------------------------------------------
# the linearisation
# ------------------------------------------------------------------------------------------


def _stacked_residual_local(G: LandmarkGraph, p0, l0):
    """All whitened residuals as a function of gtsam's local coordinates (poses: x ∘ Exp(δ);
    landmarks: l + δ), for a finite-difference oracle of the Jacobian."""
    from jaxslam.graph import edge_residuals

    P, nl = G.num_poses, G.num_landmarks

    def f(d):
        dp, dl = d[: 3 * P].reshape(P, 3), d[3 * P :].reshape(nl, 2)
        poses = jax.vmap(lambda x, d: geometry.compose(x, geometry.exp(d)))(p0, dp)
        lms = l0 + dl
        return jnp.concatenate(
            [
                edge_residuals(G.between, poses).ravel(),
                residuals(G, poses, lms).ravel(),
            ]
        )

    return jax.jit(f), 3 * P + 2 * nl


def _drop_dummy(P, nl):
    return np.concatenate(
        [np.arange(3 * P), 3 * P + (np.arange(3 * nl).reshape(nl, 3)[:, :2]).ravel()]
    )


def test_normal_equations_finite_differences(small):
    g, G, p0, l0, pat = small
    H, xi = normal_equations(G, p0, l0, pattern=pat)
    P, nl = G.num_poses, G.num_landmarks
    keep = _drop_dummy(P, nl)
    Hd = np.asarray(H.todense())
    f, n = _stacked_residual_local(G, p0, l0)
    J = np.asarray(finite_difference_jacobian(f, jnp.zeros(n)))
    r = np.asarray(f(jnp.zeros(n)))
    np.testing.assert_allclose(Hd[np.ix_(keep, keep)], J.T @ J, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(xi).ravel()[keep], J.T @ r, rtol=1e-6, atol=1e-6)
    # the dummy coordinate of a landmark node is untouched
    dummy = 3 * P + 3 * np.arange(nl) + 2
    assert np.all(Hd[dummy] == 0) and np.all(np.asarray(xi).ravel()[dummy] == 0)


def test_normal_equations_match_gtsam_hessian(small):
    g, G, p0, l0, pat = small
    P, nl = G.num_poses, G.num_landmarks
    fg = _gtsam_graph(g)
    v = _gtsam_values(g.poses, g.landmarks)
    order = gtsam.Ordering()
    for k in range(P):
        order.push_back(k)
    for k in range(nl):
        order.push_back(L("l", k))
    Hg, eta = fg.linearize(v).hessian(order)  # eta = -Jᵀr (gtsam's b = -error)
    H, xi = normal_equations(G, p0, l0, pattern=pat)
    keep = _drop_dummy(P, nl)
    np.testing.assert_allclose(
        np.asarray(H.todense())[np.ix_(keep, keep)], Hg, rtol=1e-9, atol=1e-8
    )
    np.testing.assert_allclose(np.asarray(xi).ravel()[keep], -eta, rtol=1e-9, atol=1e-8)


# ------------------------------------------------------------------------------------------
# Victoria Park
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vp():
    d = data_dir()
    if d is None:
        pytest.skip(
            "JAXSLAM_DATA is not set (point it at shared/datasets to run data-backed tests)"
        )
    path = d / VP
    g = io.read_load2d(path)
    fg, init = gtsam.load2D(str(path))
    return g, fg, init


def test_victoria_park_initial_error_matches_gtsam(vp):
    g, fg, init = vp
    G, p0, l0 = landmark_graph_from_io(g)
    assert (G.num_poses, G.num_edges, G.num_obs, G.num_landmarks) == (6969, 6968, 3640, 151)
    assert fg.size() == G.num_edges + G.num_obs
    # the initial values are gtsam's (odometry chain, landmarks from their first sighting)
    gp = np.array(
        [
            [init.atPose2(int(k)).x(), init.atPose2(int(k)).y(), init.atPose2(int(k)).theta()]
            for k in g.pose_ids
        ]
    )
    gl = np.array([init.atPoint2(L("l", int(k))) for k in g.landmark_ids])
    np.testing.assert_allclose(np.asarray(p0), gp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(l0), gl, rtol=0, atol=1e-9)
    F = float(error(G, p0, l0))
    assert F == pytest.approx(fg.error(init), rel=1e-9)
    assert F == pytest.approx(5.68e7, rel=1e-2)  # SOURCES.md / reference: F0 5.68e7


def _prefix(g: io.PoseGraph2D, n: int) -> io.PoseGraph2D:
    """The first ``n`` poses (index order), the edges among them, their sightings and the
    landmarks those see (initial values unchanged: first sightings lie in the prefix)."""
    ke = (g.i < n) & (g.j < n)
    ko = g.obs_pose < n
    used = np.unique(g.obs_landmark[ko])
    remap = np.full(g.num_landmarks, -1)
    remap[used] = np.arange(used.size)
    return io.PoseGraph2D(
        pose_ids=g.pose_ids[:n], poses=g.poses[:n], i=g.i[ke], j=g.j[ke], z=g.z[ke],
        info=g.info[ke], has_vertices=False, landmark_ids=g.landmark_ids[used],
        landmarks=g.landmarks[used], obs_pose=g.obs_pose[ko],
        obs_landmark=remap[g.obs_landmark[ko]], obs_z=g.obs_z[ko], obs_info=g.obs_info[ko],
        obs_kind=g.obs_kind[ko],
    )  # fmt: skip


def _gtsam_lm(fg, values, *, tight=False):
    with_prior = gtsam.NonlinearFactorGraph(fg)
    sig = gtsam.noiseModel.Diagonal.Sigmas(np.array(PRIOR_SIGMAS))
    with_prior.add(gtsam.PriorFactorPose2(0, values.atPose2(0), sig))
    params = gtsam.LevenbergMarquardtParams()
    if tight:
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(with_prior, values, params)
    res = opt.optimize()
    return fg.error(res), opt.iterations(), res


N_PREFIX = 1000


@pytest.fixture(scope="module")
def vp_prefix(vp):
    g, fg, init = vp
    sub = _prefix(g, N_PREFIX)
    G, p0, l0 = landmark_graph_from_io(sub)
    keys = {int(k) for k in sub.pose_ids} | {L("l", int(k)) for k in sub.landmark_ids}
    sub_fg = gtsam.NonlinearFactorGraph()
    for k in range(fg.size()):
        f = fg.at(k)
        if all(int(x) in keys for x in f.keys()):
            sub_fg.add(f)
    v = gtsam.Values()
    for k in sub.pose_ids:
        v.insert(int(k), init.atPose2(int(k)))
    for k in sub.landmark_ids:
        v.insert(L("l", int(k)), init.atPoint2(L("l", int(k))))
    return sub, G, p0, l0, sub_fg, v, landmark_pattern(G)


def test_victoria_park_prefix_lm_matches_gtsam(vp_prefix):
    sub, G, p0, l0, fg, v, pat = vp_prefix
    assert fg.size() == G.num_edges + G.num_obs
    assert float(error(G, p0, l0)) == pytest.approx(fg.error(v), rel=1e-9)
    F_gt, it_gt, _ = _gtsam_lm(fg, v)
    sol = solve_landmarks(G, p0, l0, pattern=pat)
    assert bool(sol.converged)
    assert float(sol.initial_error) == pytest.approx(fg.error(v), rel=1e-9)
    assert float(sol.final_error) <= F_gt * (1 + 1e-6)
    assert float(sol.final_error) == pytest.approx(F_gt, rel=1e-6)
    assert abs(int(sol.num_accepted_steps) - it_gt) <= 1


def test_victoria_park_prefix_tight_optimum(vp_prefix):
    """From a perturbed start near the optimum, LM with tight tolerances reaches gtsam's tight
    optimum (same compiled solve: only traced values change)."""
    sub, G, p0, l0, fg, v, pat = vp_prefix
    F_gt, _, res = _gtsam_lm(fg, v, tight=True)
    rng = np.random.default_rng(3)
    poses = np.array(
        [
            [res.atPose2(int(k)).x(), res.atPose2(int(k)).y(), res.atPose2(int(k)).theta()]
            for k in sub.pose_ids
        ]
    )
    lms = np.array([res.atPoint2(L("l", int(k))) for k in sub.landmark_ids])
    poses = poses + rng.normal(size=poses.shape) * [0.05, 0.05, 0.005]
    poses[0] = p0[0]  # the prior anchors pose 0 where gtsam anchored it
    lms = lms + rng.normal(size=lms.shape) * 0.2
    sol = solve_landmarks(
        G, jnp.asarray(poses), jnp.asarray(lms), pattern=pat, rtol=1e-12, atol=1e-12
    )
    assert float(sol.final_error) <= F_gt * (1 + 1e-6)
    assert float(sol.final_error) == pytest.approx(F_gt, rel=1e-6)


def test_vmap_float32_small_matches_gtsam():
    """Two small graphs of one topology solved in one vmapped float32 call: each reaches
    gtsam's float64 LM optimum from the same start (to float32 accuracy)."""
    gs = [_small_graph(seed=0), _small_graph(seed=5)]
    to32 = lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a
    built = [landmark_graph_from_io(g) for g in gs]
    pat = landmark_pattern(built[0][0])
    stack = lambda *xs: jnp.stack(xs)
    Gb, pb, lb = jax.tree_util.tree_map(to32, jax.tree_util.tree_map(stack, *built))
    sol = jax.vmap(lambda G, p, l: solve_landmarks(G, p, l, pattern=pat))(Gb, pb, lb)
    assert sol.poses.dtype == jnp.float32 and sol.final_error.shape == (2,)
    for b, g in enumerate(gs):
        F_gt, _, _ = _gtsam_lm(_gtsam_graph(g), _gtsam_values(g.poses, g.landmarks), tight=True)
        assert bool(sol.converged[b])
        assert float(sol.final_error[b]) == pytest.approx(F_gt, rel=1e-3)
        assert float(sol.initial_error[b]) > 10 * F_gt


def test_gn_pcg_padded_small_matches_gtsam(small):
    """Gauss-Newton with the in-JAX PCG solve on a padded graph: pad poses/landmarks stay put
    and F reaches gtsam's tight LM optimum."""
    g, G, p0, l0, pat = small
    Gp, pp, lp = landmark_graph_from_io(
        g, num_edges=g.num_edges + 1, num_poses=g.num_poses + 1, num_obs=g.num_obs + 2,
        num_landmarks=g.num_landmarks + 1,
    )  # fmt: skip
    pp = pp.at[-1].set(jnp.array([7.0, -2.0, 0.5]))
    lp = lp.at[-1].set(jnp.array([3.0, 4.0]))
    sol = solve_landmarks(Gp, pp, lp, solver="gn", linear="pcg", rtol=1e-12, atol=1e-12)
    F_gt, _, _ = _gtsam_lm(_gtsam_graph(g), _gtsam_values(g.poses, g.landmarks), tight=True)
    assert bool(sol.converged)
    assert float(sol.final_error) <= F_gt * (1 + 1e-6)
    np.testing.assert_array_equal(np.asarray(sol.poses[-1]), [7.0, -2.0, 0.5])
    np.testing.assert_array_equal(np.asarray(sol.landmarks[-1]), [3.0, 4.0])


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_robust_lm_matches_gtsam_with_outliers(kind):
    """A robust kernel on every between-edge and sighting, against gtsam's LM with
    ``noiseModel.Robust`` on the same factors, with a corrupted sighting and loop closure: Σρ at
    the start (exact) and at the tight optimum, and the estimate; the outliers weigh less than
    without the kernel."""
    import dataclasses

    from jaxslam.graph import Robust, landmark_robust_cost

    g = _small_graph(seed=1)
    z, zo = g.z.copy(), g.obs_z.copy()
    z[-1, :2] += [1.0, -0.5]  # the loop closure (0, 3)
    zo[2, 0] += 2.0  # a range 2 m off
    g = dataclasses.replace(g, z=z, obs_z=zo)
    G, p0, l0 = landmark_graph_from_io(g)
    pat = landmark_pattern(G)
    rb = Robust(kind, 1.0)
    fg = _gtsam_graph(g, robust=rb)
    v = _gtsam_values(g.poses, g.landmarks)
    sol = solve_landmarks(G, p0, l0, pattern=pat, robust=rb, rtol=1e-12, atol=1e-12)
    assert float(sol.initial_robust_cost) == pytest.approx(fg.error(v), rel=1e-9)
    assert float(landmark_robust_cost(G, p0, l0)) == pytest.approx(float(error(G, p0, l0)))
    rho_gt, _, res = _gtsam_lm(fg, v, tight=True)
    assert bool(sol.converged)
    assert float(sol.final_robust_cost) == pytest.approx(rho_gt, rel=1e-6)
    poses_gt = np.array([[res.atPose2(k).x(), res.atPose2(k).y(), res.atPose2(k).theta()]
                         for k in range(g.num_poses)])  # fmt: skip
    lms_gt = np.array([np.asarray(res.atPoint2(L("l", k))) for k in range(g.num_landmarks)])
    np.testing.assert_allclose(np.asarray(sol.poses), poses_gt, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sol.landmarks), lms_gt, atol=1e-5)
    # without the kernel the outlying range pulls harder: a larger whitened residual is left on
    # the good sightings of that landmark's other poses
    plain = solve_landmarks(G, p0, l0, pattern=pat, rtol=1e-12, atol=1e-12)
    r_rob = np.asarray(residuals(G, sol.poses, sol.landmarks))
    r_plain = np.asarray(residuals(G, plain.poses, plain.landmarks))
    others = np.flatnonzero(np.asarray(g.obs_landmark) == g.obs_landmark[2])
    others = others[others != 2]
    assert np.sum(r_rob[others] ** 2) < np.sum(r_plain[others] ** 2)
