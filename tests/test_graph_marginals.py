"""graph.marginals: sparse block-column solves against a dense NumPy inverse of JᵀWJ (Jacobian by
jax.jacfwd of the stacked residuals, independently of the block assembly), the body-frame form
against gtsam.Marginals, robust IRLS weights against gtsam's mEstimator weights, bad input."""

import math

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import geometry, graph
from jaxslam.io._posegraph import compose_np

N = 8
EDGES = [(k, k + 1) for k in range(N - 1)] + [(0, 4), (2, 7), (N - 1, 0)]


def _between_np(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], b[2] - a[2]])


def _problem():
    """Noise-free measurements of a truth path, a random SPD information matrix per edge."""
    rng = np.random.default_rng(3)
    truth = [np.array([0.5, -0.2, 0.3])]
    for _ in range(N - 1):
        truth.append(compose_np(truth[-1], np.array([1.0, 0.1, 0.7]) + 0.1 * rng.normal(size=3)))
    truth = np.array(truth)
    z, L, infos = [], [], []
    for i, j in EDGES:
        z.append(_between_np(truth[i], truth[j]))
        A = rng.normal(size=(3, 3))
        info = A @ A.T + np.diag([50.0, 80.0, 300.0])
        infos.append(info)
        L.append(np.linalg.cholesky(info).T)  # upper, LᵀL = info
    ii, jj = np.array(EDGES).T
    G = graph.PoseGraph(
        i=jnp.asarray(ii),
        j=jnp.asarray(jj),
        z=jnp.asarray(np.array(z)),
        sqrt_info=jnp.asarray(np.array(L)),
        mask=jnp.ones(len(EDGES), bool),
        pose_mask=jnp.ones(N, bool),
    )
    return G, truth, infos


@pytest.fixture(scope="module")
def problem():
    return _problem()


def _A(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@jax.jit
def _stacked_jacobian(G, poses, anchor):
    """Jacobian of [edge residuals; gauge prior] w.r.t. the flattened poses, and the residuals."""
    W = 1.0 / jnp.asarray(graph.PRIOR_SIGMAS)

    def res(flat):
        P = flat.reshape(N, 3)
        rp = W * geometry.log(geometry.between(anchor, P[0]))
        return jnp.concatenate([graph.edge_residuals(G, P).reshape(-1), rp])

    flat = poses.reshape(-1)
    return jax.jacfwd(res)(flat), graph.edge_residuals(G, poses)


def _dense_oracle(G, poses, weights=None):
    J, r = _stacked_jacobian(G, jnp.asarray(poses), jnp.asarray(poses[0]))
    J = np.array(J)  # writable copy
    if weights is not None:
        J[: 3 * len(EDGES)] *= np.repeat(np.sqrt(weights), 3)[:, None]
    cov = np.linalg.inv(J.T @ J).reshape(N, 3, N, 3)
    return np.stack([cov[k, :, k, :] for k in range(N)]), np.asarray(r)


IDX = [0, 3, 5, 7]


def test_sparse_and_dense_match_dense_inverse(problem):
    G, truth, _ = problem
    rng = np.random.default_rng(11)
    poses = truth + 0.05 * rng.normal(size=truth.shape)  # away from the optimum: r ≠ 0
    want, _ = _dense_oracle(G, poses)
    got = graph.marginals(G, jnp.asarray(poses), IDX)
    assert got.shape == (len(IDX), 3, 3)
    np.testing.assert_allclose(got, want[IDX], rtol=1e-8, atol=1e-14)
    got_dense = graph.marginals(G, jnp.asarray(poses), IDX, method="dense")
    np.testing.assert_allclose(got_dense, want[IDX], rtol=1e-8, atol=1e-14)
    # body frame: Σ_b = A⁻¹ Σ A⁻ᵀ, A = blockdiag(R(θ), 1)
    body = graph.marginals(G, jnp.asarray(poses), IDX, frame="body")
    for n, k in enumerate(IDX):
        Ai = np.linalg.inv(_A(poses[k, 2]))
        np.testing.assert_allclose(body[n], Ai @ want[k] @ Ai.T, rtol=1e-8, atol=1e-14)
    # pose 0 is pinned by the gauge prior to about its σ's; later poses are less certain
    assert np.all(np.diag(np.asarray(got[0])) < 1.01 * np.array(graph.PRIOR_SIGMAS) ** 2)
    assert np.trace(np.asarray(got[-1])) > np.trace(np.asarray(got[0]))


def test_sparse_marginals_factorise_once(problem, monkeypatch):
    """The 3m block columns are solved against one factorisation of H: the batched (per-member
    factorisation) host path must not run, and the host factorises once."""
    from jaxslam.graph import _sparse

    G, truth, _ = problem
    poses = jnp.asarray(truth + 0.01)

    def no_batch(*a, **k):
        raise AssertionError("marginals factorised H once per right-hand side")

    monkeypatch.setattr(_sparse._BlockCholesky, "solve_batch", no_batch)
    calls = []
    factor = _sparse._HostDirect.factor

    def counting(self, diag, off):
        fresh = self._last is None or not np.array_equal(
            self._last[0], np.concatenate([diag.reshape(-1), off.reshape(-1)])
        )
        calls.append(fresh)
        return factor(self, diag, off)

    monkeypatch.setattr(_sparse._HostDirect, "factor", counting)
    got = jax.block_until_ready(graph.marginals(G, poses, IDX))
    assert len(calls) == 1 and sum(calls) <= 1  # one host factor call for all 3m columns
    want, _ = _dense_oracle(G, np.asarray(poses))
    np.testing.assert_allclose(got, want[IDX], rtol=1e-8, atol=1e-14)


def test_robust_marginals_use_gtsam_irls_weights(problem):
    G, truth, _ = problem
    rng = np.random.default_rng(5)
    poses = truth + 0.05 * rng.normal(size=truth.shape)
    _, r = _dense_oracle(G, poses)
    m = gtsam.noiseModel.mEstimator.Cauchy.Create(2.0)
    w = np.array([m.weight(float(np.linalg.norm(re))) for re in r])
    assert w.min() < 0.5  # the kernel really reweights here
    want, _ = _dense_oracle(G, poses, w)
    got = graph.marginals(G, jnp.asarray(poses), IDX, robust=graph.Robust("cauchy", 2.0))
    np.testing.assert_allclose(got, want[IDX], rtol=1e-8, atol=1e-14)


def test_body_frame_matches_gtsam_marginals(problem):
    """At the noise-free optimum (all residuals 0, where gtsam's BetweenFactor Jacobian — it
    omits Logmap's derivative — is exact too)."""
    G, truth, infos = problem
    fg = gtsam.NonlinearFactorGraph()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array(graph.PRIOR_SIGMAS))
    fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*truth[0]), prior))
    for (i, j), info in zip(EDGES, infos, strict=True):
        z = _between_np(truth[i], truth[j])
        nm = gtsam.noiseModel.Gaussian.Information(info)
        fg.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*z), nm))
    v = gtsam.Values()
    for k, p in enumerate(truth):
        v.insert(k, gtsam.Pose2(*p))
    assert fg.error(v) < 1e-20
    marg = gtsam.Marginals(fg, v)
    body = graph.marginals(G, jnp.asarray(truth), IDX, frame="body")
    world = graph.marginals(G, jnp.asarray(truth), IDX)
    for n, k in enumerate(IDX):
        cg = marg.marginalCovariance(k)
        np.testing.assert_allclose(body[n], cg, rtol=1e-7, atol=1e-16, err_msg=f"pose {k}")
        A = _A(truth[k, 2])
        np.testing.assert_allclose(world[n], A @ cg @ A.T, rtol=1e-7, atol=1e-16)


def test_marginals_bad_input_and_singular_graph(problem):
    G, truth, _ = problem
    P = jnp.asarray(truth)
    with pytest.raises(ValueError, match="indices: 8 is not a pose index"):
        graph.marginals(G, P, [1, 8])
    with pytest.raises(ValueError, match="indices"):
        graph.marginals(G, P, [])
    with pytest.raises(ValueError, match="indices"):
        graph.marginals(G, P, [0.5])
    with pytest.raises(ValueError, match="frame"):
        graph.marginals(G, P, [1], frame="local")
    with pytest.raises(ValueError, match="method"):
        graph.marginals(G, P, [1], method="qr")
    with pytest.raises(ValueError, match="poses"):
        graph.marginals(G, P[:-1], [1])
    Gp = graph.PoseGraph(G.i, G.j, G.z, G.sqrt_info, G.mask, G.pose_mask.at[6].set(False))
    with pytest.raises(ValueError, match="pad pose"):
        graph.marginals(Gp, P, [6])
    # pose 6 left unconstrained (its edges masked out; same pattern, so no recompile)
    touches = (np.asarray(G.i) == 6) | (np.asarray(G.j) == 6)
    Gs = graph.PoseGraph(G.i, G.j, G.z, G.sqrt_info, jnp.asarray(~touches), G.pose_mask)
    with pytest.raises(Exception, match="singular"):
        jax.block_until_ready(graph.marginals(Gs, P, IDX))
