"""Robust kernels for pose graphs: ρ and w against closed forms and gtsam's mEstimators, smoothness
at e = 0, and robust LM (dense optimistix and sparse IRLS) on a ring with outlier loop closures —
plain LM is pulled off, robust LM recovers the truth and reaches gtsam LM's robust error with the
same ``noiseModel.Robust`` factors."""

import math

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import graph, metrics
from jaxslam.io._posegraph import compose_np, wrap_angle_np

KINDS = ("huber", "cauchy", "gemanmcclure", "dcs")
GTSAM = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "gemanmcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
    "dcs": gtsam.noiseModel.mEstimator.DCS,
}


# --------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------


def _closed_form(kind, k, e):
    """ρ(e), w(e) written out by hand (gtsam 4.3's formulas)."""
    if kind == "huber":
        if e <= k:
            return 0.5 * e * e, 1.0
        return k * e - 0.5 * k * k, k / e
    if kind == "cauchy":
        return 0.5 * k * k * math.log1p(e * e / (k * k)), k * k / (k * k + e * e)
    if kind == "gemanmcclure":
        return 0.5 * k * k * e * e / (k * k + e * e), k**4 / (k * k + e * e) ** 2
    s = e * e
    if s <= k:
        return 0.5 * s, 1.0
    return k * (3 * s - k) / (2 * (k + s)), (2 * k / (k + s)) ** 2


ERRORS = [0.0, 1e-6, 0.3, 0.999, 1.0, 1.001, 1.2247, 1.2248, 2.7, 10.0, 1e3]
KERNELS = [graph.Robust(kind, k) for kind in KINDS for k in (1.0, 1.5)]


@jax.jit
def _all_kernels(e):
    """(ρ, w) of every kernel in KERNELS at e (one compile for all)."""
    return [(rb.loss(e), rb.weight(e)) for rb in KERNELS]


def test_kernel_matches_closed_form_and_gtsam():
    out = _all_kernels(jnp.asarray(ERRORS))
    for rb, (rho, w) in zip(KERNELS, out, strict=True):
        m = GTSAM[rb.kind].Create(rb.threshold)
        for n, ei in enumerate(ERRORS):
            rho_cf, w_cf = _closed_form(rb.kind, rb.threshold, ei)
            np.testing.assert_allclose(rho[n], rho_cf, rtol=1e-12, atol=1e-15, err_msg=str(rb))
            np.testing.assert_allclose(w[n], w_cf, rtol=1e-12, err_msg=str(rb))
            np.testing.assert_allclose(rho[n], m.loss(ei), rtol=1e-12, atol=1e-15, err_msg=str(rb))
            np.testing.assert_allclose(w[n], m.weight(ei), rtol=1e-12, err_msg=str(rb))


@jax.jit
def _derivatives(e, tiny):
    out = []
    for kind in KINDS:
        rb = graph.Robust(kind, 1.3)
        s, st = e * e, tiny
        grads0 = [jax.grad(f)(0.0) for f in (rb.loss, rb.weight, rb.loss_sq, rb.weight_sq,
                                             rb.ratio_sq)]  # fmt: skip
        J0 = jax.jacfwd(lambda r: jnp.sqrt(rb.ratio_sq(jnp.sum(r * r))) * r)(jnp.zeros(3))
        out.append(
            dict(
                drho=jax.vmap(jax.grad(rb.loss))(e),
                w=rb.weight(e),
                half_ratio=0.5 * s * rb.ratio_sq(s),
                rho=rb.loss_sq(s),
                half_ratio_tiny=0.5 * st * rb.ratio_sq(st),
                rho_tiny=rb.loss_sq(st),
                grads0=jnp.stack(grads0),
                J0=J0,
            )
        )
    return out


def test_kernel_weight_is_derivative_and_ratio_gives_loss():
    """w(e) = ρ'(e)/e (IRLS consistency), 2ρ/e² ·½e² = ρ, finite derivatives at e = 0."""
    e = jnp.array([0.05, 0.7, 1.2, 1.5, 3.0, 20.0])
    tiny = jnp.array([0.0, 1e-12, 1e-7, 2e-5])  # the Cauchy series branch, and 0
    for kind, d in zip(KINDS, _derivatives(e, tiny), strict=True):
        np.testing.assert_allclose(d["drho"] / e, d["w"], rtol=1e-10, err_msg=kind)
        np.testing.assert_allclose(d["half_ratio"], d["rho"], rtol=1e-12, err_msg=kind)
        np.testing.assert_allclose(d["half_ratio_tiny"], d["rho_tiny"], rtol=1e-12, err_msg=kind)
        assert np.all(np.isfinite(d["grads0"])), kind
        assert float(d["grads0"][0]) == 0.0, kind  # ρ'(0) = 0
        # the dense solve's residual scaling √ratio(‖r‖²)·r has Jacobian I at r = 0
        np.testing.assert_allclose(d["J0"], np.eye(3), atol=1e-12, err_msg=kind)


def test_kernel_float32():
    rb = graph.Robust("cauchy", 1.0)
    out = rb.loss(jnp.array([0.0, 0.5, 4.0], jnp.float32))
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, [0.0, 0.5 * math.log1p(0.25), 0.5 * math.log1p(16.0)], 1e-6)


def test_robust_validation_and_parse():
    assert graph.parse_robust("huber:1.0") == graph.Robust("huber", 1.0)
    assert graph.parse_robust("DCS:2") == graph.Robust("dcs", 2.0)
    assert hash(graph.Robust("cauchy", 1)) == hash(graph.Robust("cauchy", 1.0))
    assert str(graph.Robust("gemanmcclure", 0.5)) == "gemanmcclure:0.5"
    with pytest.raises(ValueError, match="kind"):
        graph.Robust("tukey", 1.0)
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "1", 1e25, 1e-25):
        with pytest.raises(ValueError, match="threshold"):
            graph.Robust("huber", bad)
    assert graph.Robust("cauchy", np.float32(2.0)) == graph.Robust("cauchy", 2.0)
    for spec, msg in (
        ("huber", "KIND:THRESHOLD"),
        ("huber:1:2", "KIND:THRESHOLD"),
        ("tukey:1", "unknown kind"),
        ("huber:abc", "not a number"),
        ("huber:-1", "> 0"),
        ("cauchy:nan", "> 0"),
    ):
        with pytest.raises(ValueError, match=msg):
            graph.parse_robust(spec)


# --------------------------------------------------------------------------------------------
# a ring with outlier loop closures
# --------------------------------------------------------------------------------------------

N = 24
SIGMAS = np.array([0.03, 0.03, 0.005])
K = 3.0  # kernel threshold (whitened units) of the ring tests
OUTLIERS = [(2, 14, (0.3, 0.0, 0.0)), (5, 19, (-1.0, 2.0, 1.0)), (9, 21, (0.0, 0.0, 3.0))]


def _between_np(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], wrap_angle_np(b[2] - a[2])])


def _ring():
    """Truth on a circle (radius 5 m), noisy odometry, 6 true loop closures, 3 outliers."""
    rng = np.random.default_rng(7)
    phi = 2 * np.pi * np.arange(N) / N
    truth = np.stack([5 * np.cos(phi), 5 * np.sin(phi), wrap_angle_np(phi + np.pi / 2)], 1)
    edges = [(k, k + 1) for k in range(N - 1)] + [(N - 1, 0)]
    edges += [(k, k + 8) for k in (0, 4, 8, 12)] + [(1, 13), (6, 18)]
    ii, jj, zz = [], [], []
    for i, j in edges:
        noise = rng.normal(size=3) * SIGMAS
        ii.append(i), jj.append(j), zz.append(compose_np(_between_np(truth[i], truth[j]), noise))
    for i, j, z in OUTLIERS:
        ii.append(i), jj.append(j), zz.append(np.array(z))
    ii, jj, zz = np.array(ii), np.array(jj), np.array(zz)
    # initial guess: chain the odometry edges
    x0 = [truth[0]]
    for k in range(N - 1):
        x0.append(compose_np(x0[-1], zz[k]))
    E = len(ii)
    L = np.tile(np.diag(1 / SIGMAS), (E, 1, 1))
    G = graph.PoseGraph(
        i=jnp.asarray(ii),
        j=jnp.asarray(jj),
        z=jnp.asarray(zz),
        sqrt_info=jnp.asarray(L),
        mask=jnp.ones(E, bool),
        pose_mask=jnp.ones(N, bool),
    )
    return G, jnp.asarray(np.array(x0)), truth


@pytest.fixture(scope="module")
def ring():
    return _ring()


def _gtsam_robust(G, poses0, rb):
    """gtsam LM with Robust(kernel, Gaussian) between-factors and graph.solve's gauge prior;
    returns (Σρ at its optimum, optimum poses)."""
    fg = gtsam.NonlinearFactorGraph()
    p0 = np.asarray(poses0)
    fg.add(
        gtsam.PriorFactorPose2(
            0, gtsam.Pose2(*p0[0]), gtsam.noiseModel.Diagonal.Sigmas(np.array(graph.PRIOR_SIGMAS))
        )
    )
    for i, j, z in zip(np.asarray(G.i), np.asarray(G.j), np.asarray(G.z), strict=True):
        base = gtsam.noiseModel.Diagonal.Sigmas(SIGMAS)
        nm = base if rb is None else gtsam.noiseModel.Robust.Create(
            GTSAM[rb.kind].Create(rb.threshold), base
        )  # fmt: skip
        fg.add(gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z), nm))
    v = gtsam.Values()
    for k, p in enumerate(p0):
        v.insert(k, gtsam.Pose2(*p))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    res = gtsam.LevenbergMarquardtOptimizer(fg, v, params).optimize()
    prior_err = fg.at(0).error(res)
    out = np.array(
        [[res.atPose2(k).x(), res.atPose2(k).y(), res.atPose2(k).theta()] for k in range(N)]
    )
    return fg.error(res) - prior_err, out


def _ate(poses, truth):
    return float(metrics.ate(jnp.asarray(poses), jnp.asarray(truth)).translation_rmse)


_robust_cost = jax.jit(graph.robust_cost, static_argnums=2)


@jax.jit
def _costs_at(G, poses, mask):
    Gm = graph.PoseGraph(G.i, G.j, G.z, G.sqrt_info, mask, G.pose_mask)
    return (
        [graph.robust_cost(G, poses, graph.Robust(kind, 1.0)) for kind in KINDS],
        graph.robust_cost(G, poses),
        graph.error(G, poses),
        graph.robust_cost(Gm, poses, graph.Robust("cauchy", 1.0)),
        graph.edge_residuals(G, poses),
    )


def test_robust_cost_matches_gtsam_graph_error(ring):
    G, poses0, _ = ring
    mask = G.mask.at[-3:].set(False)
    costs, plain, F, masked, r = _costs_at(G, poses0, mask)
    v = gtsam.Values()
    for k, p in enumerate(np.asarray(poses0)):
        v.insert(k, gtsam.Pose2(*p))
    for kind, cost in zip(KINDS, costs, strict=True):
        fg = gtsam.NonlinearFactorGraph()
        for i, j, z in zip(np.asarray(G.i), np.asarray(G.j), np.asarray(G.z), strict=True):
            nm = gtsam.noiseModel.Robust.Create(
                GTSAM[kind].Create(1.0), gtsam.noiseModel.Diagonal.Sigmas(SIGMAS)
            )
            fg.add(gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z), nm))
        np.testing.assert_allclose(cost, fg.error(v), rtol=1e-10, err_msg=kind)
    assert float(plain) == float(F)
    # masked edges contribute nothing: remove the last three edges' ρ (closed form) by hand
    e = np.linalg.norm(np.asarray(r)[-3:], axis=1)
    rho_out = sum(_closed_form("cauchy", 1.0, ei)[0] for ei in e)
    np.testing.assert_allclose(masked, float(costs[1]) - rho_out, rtol=1e-12)
    with pytest.raises(TypeError, match="robust"):
        graph.robust_cost(G, poses0, "huber")


@pytest.fixture(scope="module")
def plain(ring):
    G, poses0, truth = ring
    return graph.solve_sparse(G, poses0, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def inliers_ate(ring):
    """ATE to truth of the optimum without the outlier edges (the best a kernel can do)."""
    G, poses0, truth = ring
    m = jnp.arange(G.num_edges) < G.num_edges - len(OUTLIERS)
    Gi = graph.PoseGraph(G.i, G.j, G.z, G.sqrt_info, m, G.pose_mask)
    sol = graph.solve_sparse(Gi, poses0, rtol=1e-12, atol=1e-12)
    assert bool(sol.converged)
    return _ate(sol.poses, truth)


def test_outliers_pull_plain_lm_off(ring, plain, inliers_ate):
    _, _, truth = ring
    assert bool(plain.converged)
    assert inliers_ate < 0.04
    assert _ate(plain.poses, truth) > 1.0
    # without a kernel the robust costs are F
    assert float(plain.final_robust_cost) == float(plain.final_error)
    assert float(plain.initial_robust_cost) == float(plain.initial_error)


@pytest.mark.parametrize("kind", ["cauchy", "dcs"])  # huber: tests/test_cli_posegraph.py
def test_sparse_robust_lm_recovers_truth_and_matches_gtsam(ring, plain, inliers_ate, kind):
    G, poses0, truth = ring
    rb = graph.Robust(kind, K)
    sol = graph.solve_sparse(G, poses0, robust=rb, rtol=1e-12, atol=1e-12, max_steps=300)
    assert bool(sol.converged)
    rho_gtsam, poses_gtsam = _gtsam_robust(G, poses0, rb)
    F_rob = float(sol.final_robust_cost)
    np.testing.assert_allclose(F_rob, rho_gtsam, rtol=1e-7)
    np.testing.assert_allclose(F_rob, _robust_cost(G, sol.poses, rb), rtol=1e-12)
    np.testing.assert_allclose(sol.initial_robust_cost, _robust_cost(G, poses0, rb), rtol=1e-12)
    d = np.asarray(sol.poses) - poses_gtsam
    d[:, 2] = wrap_angle_np(d[:, 2])
    assert np.max(np.abs(d)) < 1e-5
    # the outliers' weights vanish: as good as without them
    assert _ate(sol.poses, truth) < 1.2 * inliers_ate
    # the robust optimum is not the Gaussian one: F there is larger than plain LM's F
    assert float(sol.final_error) > float(plain.final_error)


def test_dense_robust_solve_reaches_the_same_optimum(ring, inliers_ate):
    """The dense optimistix solve (√(2ρ/e²)-scaled residuals) reaches gtsam's IRLS optimum."""
    G, poses0, truth = ring
    rb = graph.Robust("gemanmcclure", K)
    dense = graph.solve(G, poses0, robust=rb, rtol=1e-10, atol=1e-10)
    assert bool(dense.converged)
    rho_gtsam, poses_gtsam = _gtsam_robust(G, poses0, rb)
    np.testing.assert_allclose(dense.final_robust_cost, rho_gtsam, rtol=1e-7)
    d = np.asarray(dense.poses) - poses_gtsam
    d[:, 2] = wrap_angle_np(d[:, 2])
    assert np.max(np.abs(d)) < 1e-5
    assert _ate(dense.poses, truth) < 1.2 * inliers_ate


def test_dense_plain_solve_has_robust_cost_fields(ring):
    """Shapes only (no compile): robust=None still fills the robust costs (with F, by
    robust_cost(…, None) = error, tested above)."""
    G, poses0, _ = ring
    sol = jax.eval_shape(lambda g, p: graph.solve(g, p), G, poses0)
    assert sol.final_robust_cost.shape == () and sol.initial_robust_cost.shape == ()


def test_robust_argument_validation(ring):
    G, poses0, _ = ring
    with pytest.raises(TypeError, match="robust"):
        graph.solve_sparse(G, poses0, robust="huber:1")
    with pytest.raises(TypeError, match="robust"):
        graph.solve(G, poses0, robust=("huber", 1.0))
