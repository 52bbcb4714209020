"""Tests of jaxslam.metrics against independent oracles (closed forms, NumPy, SciPy)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.stats
from helpers import finite_difference_jacobian
from hypothesis import given, settings, strategies as st

from jaxslam import geometry, metrics

# Bad input raises our ValueError naming the argument; under pytest's
# --jaxtyping-packages=jaxslam,... the shape annotations catch some cases first with a TypeError
# (jaxtyping.TypeCheckError) that also names the parameter.
BAD_INPUT = (ValueError, TypeError)

# ----------------------------------------------------------------------------- oracles


def np_rot(t):
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def np_wrap(t):
    return (np.asarray(t) + np.pi) % (2 * np.pi) - np.pi


def np_umeyama(src, dst, with_scale):
    """Umeyama (1991) via the SVD of the cross-covariance, in NumPy: an independent oracle."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    X, Y = src - mu_s, dst - mu_d
    C = Y.T @ X / len(src)
    U, D, Vt = np.linalg.svd(C)
    S = np.eye(2)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[1, 1] = -1
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (X**2).sum(1).mean() if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def random_traj(key, n=20, dtype=jnp.float64):
    k1, k2 = jr.split(key)
    steps = jnp.concatenate(
        [jnp.ones((n - 1, 1)), 0.2 * jr.normal(k1, (n - 1, 1)), 0.3 * jr.normal(k2, (n - 1, 1))],
        axis=1,
    )

    def body(p, d):
        q = geometry.compose(p, d)
        return q, q

    _, rest = jax.lax.scan(body, jnp.zeros(3), steps)
    return jnp.concatenate([jnp.zeros((1, 3)), rest]).astype(dtype)


# ----------------------------------------------------------------------------- alignment


@settings(max_examples=25, deadline=None)
@given(
    theta=st.floats(-np.pi, np.pi - 1e-9),
    tx=st.floats(-50, 50),
    ty=st.floats(-50, 50),
    scale=st.floats(0.2, 5.0),
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 12),
    collinear=st.booleans(),
)
def test_align_recovers_known_transform(theta, tx, ty, scale, seed, n, collinear):
    # n valid points padded to 12 rows (one compile), the padding filled with garbage.
    rng = np.random.default_rng(seed)
    if collinear:
        d = rng.normal(size=2)
        src = rng.normal(size=(1, 2)) + np.linspace(-3, 3, n)[:, None] * d / np.linalg.norm(d)
    else:
        src = rng.normal(scale=3.0, size=(n, 2))
    for with_scale, s in ((False, 1.0), (True, scale)):
        dst = s * src @ np_rot(theta).T + np.array([tx, ty])
        pad = rng.normal(scale=100.0, size=(12 - n, 2))
        valid = jnp.arange(12) < n
        A = metrics.align(
            np.vstack([src, pad]), np.vstack([dst, -pad]), valid, with_scale=with_scale
        )
        assert float(A.count) == n
        assert abs(np_wrap(float(A.pose[2]) - theta)) < 1e-9
        np.testing.assert_allclose(np.asarray(A.pose[:2]), [tx, ty], atol=1e-8)
        np.testing.assert_allclose(float(A.scale), s, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(metrics.apply_to_points(A, src)), dst, atol=1e-8)


@pytest.mark.parametrize("with_scale", [False, True])
def test_align_matches_umeyama_svd_on_noisy_points(with_scale):
    rng = np.random.default_rng(3)
    src = rng.normal(scale=2.0, size=(30, 2))
    dst = 1.3 * src @ np_rot(2.5).T + np.array([1.0, -4.0]) + 0.3 * rng.normal(size=(30, 2))
    R, t, s = np_umeyama(src, dst, with_scale)
    A = metrics.align(jnp.asarray(src), jnp.asarray(dst), with_scale=with_scale)
    np.testing.assert_allclose(np.asarray(geometry.rotation_matrix(A.pose[2])), R, atol=1e-12)
    np.testing.assert_allclose(np.asarray(A.pose[:2]), t, atol=1e-10)
    np.testing.assert_allclose(float(A.scale), s, rtol=1e-12)


def test_align_mask_ignores_padding_even_nan():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(8, 2))
    dst = src @ np_rot(0.7).T + np.array([2.0, 1.0]) + 0.05 * rng.normal(size=(8, 2))
    valid = np.array([True] * 5 + [False] * 3)
    src_pad, dst_pad = src.copy(), dst.copy()
    src_pad[5:] = np.nan
    dst_pad[5:] = 1e6
    A_mask = metrics.align(src_pad, dst_pad, jnp.asarray(valid))
    A_ref = metrics.align(src[:5], dst[:5])
    np.testing.assert_allclose(np.asarray(A_mask.pose), np.asarray(A_ref.pose), atol=1e-12)
    assert float(A_mask.count) == 5


def test_align_degenerate_inputs():
    # One valid point: rotation undetermined -> identity rotation, translation matches it.
    src = jnp.array([[1.0, 2.0], [5.0, 5.0]])
    dst = jnp.array([[4.0, -1.0], [0.0, 0.0]])
    A = metrics.align(src, dst, jnp.array([True, False]), with_scale=True)
    np.testing.assert_allclose(np.asarray(A.pose), [3.0, -3.0, 0.0], atol=1e-12)
    assert float(A.scale) == 1.0
    # No valid point: identity, count 0, finite.
    A0 = metrics.align(src, dst, jnp.array([False, False]))
    np.testing.assert_array_equal(np.asarray(A0.pose), [0.0, 0.0, 0.0])
    assert float(A0.count) == 0.0
    # Gradients finite at the degenerate point.
    g = jax.grad(lambda s: jnp.sum(metrics.align(s, dst, jnp.array([True, False])).pose))(src)
    assert np.all(np.isfinite(np.asarray(g)))


def test_align_bad_shapes_name_argument():
    with pytest.raises(BAD_INPUT, match="source"):
        metrics.align(jnp.zeros((4, 3)), jnp.zeros((4, 2)))
    with pytest.raises(BAD_INPUT, match="valid"):
        metrics.align(jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.ones(3, dtype=bool))
    with pytest.raises(BAD_INPUT, match="valid"):
        metrics.align(jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.ones(4))


# ----------------------------------------------------------------------------- ATE


def test_ate_of_transformed_copy(getkey):
    ref = random_traj(getkey())
    T = jnp.array([3.0, -2.0, 0.9])
    est = jax.vmap(geometry.compose, in_axes=(None, 0))(T, ref)  # ref moved rigidly
    r = metrics.ate(est, ref, align=True)
    assert float(r.translation_rmse) < 1e-10 and float(r.rotation_rmse) < 1e-10
    # The fitted alignment is the inverse motion.
    np.testing.assert_allclose(
        np.asarray(r.alignment.pose), np.asarray(geometry.inverse(T)), atol=1e-10
    )
    # Unaligned: closed form. est_k = R(φ) p_k + t, so the error is ‖(R(φ) − I) p_k + t‖ and the
    # heading error is exactly φ.
    phi = 0.9
    P = np.asarray(ref[:, :2])
    err = P @ (np_rot(phi) - np.eye(2)).T + np.array([3.0, -2.0])
    r0 = metrics.ate(est, ref, align=False)
    np.testing.assert_allclose(
        float(r0.translation_rmse), np.sqrt(np.mean(np.sum(err**2, 1))), rtol=1e-12
    )
    np.testing.assert_allclose(float(r0.rotation_rmse), phi, rtol=1e-12)


def test_ate_pure_rotation_about_origin_closed_form():
    # Points on a circle of radius rho rotated by phi: each error is 2 rho sin(phi / 2).
    rho, phi = 2.0, 0.6
    a = np.linspace(0, 2 * np.pi, 9)[:-1]
    ref = np.stack([rho * np.cos(a), rho * np.sin(a), np_wrap(a + np.pi / 2)], 1)
    est = np.stack([rho * np.cos(a + phi), rho * np.sin(a + phi), np_wrap(a + phi + np.pi / 2)], 1)
    r = metrics.ate(est, ref, align=False)
    np.testing.assert_allclose(float(r.translation_rmse), 2 * rho * np.sin(phi / 2), rtol=1e-12)
    np.testing.assert_allclose(float(r.rotation_rmse), phi, rtol=1e-12)


def test_ate_with_scale_and_mask(getkey):
    ref = random_traj(getkey(), n=15)
    est = ref.at[:, :2].multiply(0.5)
    assert float(metrics.ate(est, ref).translation_rmse) > 0.1
    r = metrics.ate(est, ref, with_scale=True)
    np.testing.assert_allclose(float(r.alignment.scale), 2.0, rtol=1e-12)
    assert float(r.translation_rmse) < 1e-10
    # Masked rows are ignored even when they hold garbage.
    valid = jnp.arange(15) < 10
    bad = jnp.where(valid[:, None], ref, jnp.nan)
    rm = metrics.ate(bad, ref, valid)
    assert float(rm.translation_rmse) < 1e-10 and float(rm.count) == 10


def test_ate_jit_vmap_grad(getkey):
    refs = jnp.stack([random_traj(getkey(), n=10) for _ in range(3)])
    ests = refs + 0.05 * jr.normal(getkey(), refs.shape)
    out = jax.jit(jax.vmap(metrics.ate))(ests, refs)
    for b in range(3):
        np.testing.assert_allclose(
            float(out.translation_rmse[b]), float(metrics.ate(ests[b], refs[b]).translation_rmse)
        )
    # Gradient: finite at zero error, and matches finite differences elsewhere.
    f = jax.jit(lambda e: metrics.ate(e, refs[0]).translation_rmse)
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(refs[0]))))
    g = jax.grad(f)(ests[0]).reshape(-1)
    fd = finite_difference_jacobian(lambda e: f(e.reshape(10, 3)), ests[0].reshape(-1))
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd).reshape(-1), atol=1e-6)


# ----------------------------------------------------------------------------- RPE, relations


def test_rpe_hand_computed():
    # Reference: unit steps along x. Estimate: steps of 1.1 along x, plus a heading offset of 0.2
    # rad on the last pose only.
    n = 5
    ref = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], 1)
    est = np.stack([1.1 * np.arange(n), np.zeros(n), np.zeros(n)], 1)
    est[-1, 2] = 0.2
    r1 = metrics.rpe(est, ref, 1)
    np.testing.assert_allclose(float(r1.translation_rmse), 0.1, rtol=1e-12)
    np.testing.assert_allclose(float(r1.translation_mean), 0.1, rtol=1e-12)
    # Only the last of the 4 pairs has a rotation error of 0.2.
    np.testing.assert_allclose(float(r1.rotation_rmse), np.sqrt(0.2**2 / 4), rtol=1e-12)
    np.testing.assert_allclose(float(r1.rotation_mean), 0.05, rtol=1e-12)
    r2 = metrics.rpe(est, ref, 2)
    np.testing.assert_allclose(float(r2.translation_rmse), 0.2, rtol=1e-12)
    assert float(r2.count) == 3
    # Invalidating pose 4 drops pairs (3,4) for delta 1; the rotation error disappears.
    r1m = metrics.rpe(est, ref, 1, jnp.array([True] * 4 + [False]))
    assert float(r1m.count) == 3 and float(r1m.rotation_rmse) == 0.0


def test_rpe_invariant_to_rigid_motion(getkey):
    ref = random_traj(getkey(), n=12)
    est = ref + 0.03 * jr.normal(getkey(), ref.shape)
    moved = jax.vmap(geometry.compose, in_axes=(None, 0))(jnp.array([5.0, 1.0, -2.0]), est)
    a, b = metrics.rpe(est, ref, 3), metrics.rpe(moved, ref, 3)
    np.testing.assert_allclose(float(a.translation_rmse), float(b.translation_rmse), rtol=1e-10)
    np.testing.assert_allclose(float(a.rotation_rmse), float(b.rotation_rmse), rtol=1e-10)
    with pytest.raises(BAD_INPUT, match="delta"):
        metrics.rpe(est, ref, 12)


def test_relation_error_hand_computed():
    poses = np.array(
        [[0.0, 0.0, 0.0], [1.0, 0.0, np.pi / 2], [1.0, 2.0, np.pi], [0.0, 3.0, -np.pi / 2]]
    )
    i = np.array([0, 1, 0, 2])
    j = np.array([1, 2, 3, 3])
    # Estimated relative poses by hand: between(x_i, x_j) = (R(θ_i)ᵀ (p_j − p_i), θ_j − θ_i).
    est_rel = []
    for a, b in zip(i, j):
        d = np_rot(poses[a, 2]).T @ (poses[b, :2] - poses[a, :2])
        est_rel.append([d[0], d[1], np_wrap(poses[b, 2] - poses[a, 2])])
    est_rel = np.array(est_rel)
    np.testing.assert_allclose(est_rel[0], [1.0, 0.0, np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(est_rel[1], [2.0, 0.0, np.pi / 2 - 2 * np.pi * 0], atol=1e-15)
    ref_rel = est_rel + np.array(
        [[0.1, 0.0, 0.05], [0.0, -0.2, 0.0], [0.3, 0.4, -0.1], [0.0, 0.0, 0.0]]
    )
    r = metrics.relation_error(poses, i, j, ref_rel)
    trans = np.array([0.1, 0.2, 0.5, 0.0])
    rot = np.array([0.05, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(np.asarray(r.per_relation), np.stack([trans, rot], 1), atol=1e-12)
    np.testing.assert_allclose(float(r.translation_mean), trans.mean(), rtol=1e-12)
    np.testing.assert_allclose(float(r.translation_std), trans.std(ddof=1), rtol=1e-12)
    np.testing.assert_allclose(float(r.translation_sq_mean), (trans**2).mean(), rtol=1e-12)
    np.testing.assert_allclose(float(r.translation_sq_std), (trans**2).std(ddof=1), rtol=1e-12)
    np.testing.assert_allclose(float(r.rotation_mean), rot.mean(), rtol=1e-12)
    np.testing.assert_allclose(float(r.rotation_std), rot.std(ddof=1), rtol=1e-12)
    np.testing.assert_allclose(float(r.rotation_sq_mean), (rot**2).mean(), rtol=1e-12)
    np.testing.assert_allclose(float(r.rotation_sq_std), (rot**2).std(ddof=1), rtol=1e-12)
    r0 = metrics.relation_error(poses, i, j, ref_rel, ddof=0)
    np.testing.assert_allclose(float(r0.translation_std), trans.std(), rtol=1e-12)
    # Padding: a masked relation with an out-of-range index and NaN is ignored.
    ip, jp = np.append(i, 99), np.append(j, -5)
    zp = np.vstack([ref_rel, np.full((1, 3), np.nan)])
    rp = jax.jit(metrics.relation_error)(poses, ip, jp, zp, jnp.array([True] * 4 + [False]))
    np.testing.assert_allclose(float(rp.translation_std), trans.std(ddof=1), rtol=1e-12)
    assert float(rp.count) == 4


def test_relation_error_rotation_wraps_and_bad_index():
    poses = np.array([[0.0, 0.0, 3.1], [0.0, 0.0, -3.1]])
    # Estimated relative heading wrap(-6.2) = 0.0832; reference 0.0 -> error 2π − 6.2.
    r = metrics.relation_error(poses, np.array([0]), np.array([1]), np.zeros((1, 3)))
    np.testing.assert_allclose(float(r.rotation_mean), 2 * np.pi - 6.2, rtol=1e-12)
    with pytest.raises(Exception, match="outside"):
        jax.jit(metrics.relation_error)(poses, jnp.array([0]), jnp.array([2]), jnp.zeros((1, 3)))
    with pytest.raises(BAD_INPUT, match="relative"):
        metrics.relation_error(poses, np.array([0]), np.array([1]), np.zeros((2, 3)))


def test_match_timestamps():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(
        metrics.match_timestamps(t, np.array([0.1004, 0.0, 0.2999])), [1, 0, 3]
    )
    with pytest.raises(ValueError, match=r"query\[1\]"):
        metrics.match_timestamps(t, np.array([0.1, 0.15]))
    with pytest.raises(ValueError, match="non-decreasing"):
        metrics.match_timestamps(t[::-1], np.array([0.1]))


# ----------------------------------------------------------------------------- RMSE, landmarks


def test_rmse_and_mask():
    e = jnp.array([[3.0, 4.0], [0.0, 0.0], [jnp.nan, 1.0]])
    np.testing.assert_allclose(
        float(metrics.rmse(e, jnp.array([True, True, False]))), np.sqrt(25 / 2)
    )
    np.testing.assert_allclose(float(metrics.rmse(jnp.array([1.0, -1.0, 2.0]))), np.sqrt(2.0))
    assert float(jax.grad(metrics.rmse)(jnp.zeros(3))[0]) == 0.0


def test_landmark_rmse_against_numpy(getkey):
    rng = np.random.default_rng(7)
    truth = rng.uniform(-10, 10, size=(12, 2))
    est = (truth - np.array([1.0, 2.0])) @ np_rot(-0.4).T + 0.1 * rng.normal(size=(12, 2))
    valid = np.ones(12, bool)
    valid[[3, 8]] = False
    est_pad = est.copy()
    est_pad[[3, 8]] = np.nan
    r = jax.jit(metrics.landmark_rmse)(est_pad, truth, jnp.asarray(valid))
    R, t, _ = np_umeyama(est[valid], truth[valid], False)
    moved = est[valid] @ R.T + t
    np.testing.assert_allclose(
        float(r.rmse), np.sqrt(np.mean(np.sum((moved - truth[valid]) ** 2, 1))), rtol=1e-10
    )
    assert float(r.count) == 10
    # Unaligned: plain RMSE.
    ru = metrics.landmark_rmse(est, truth, align=False)
    np.testing.assert_allclose(
        float(ru.rmse), np.sqrt(np.mean(np.sum((est - truth) ** 2, 1))), rtol=1e-12
    )


# ----------------------------------------------------------------------------- NEES / NIS / χ²


def test_nees_matches_numpy_and_wraps():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + 0.5 * np.eye(5)
    x = np.array([1.0, 2.0, 3.1, 0.5, -0.5])
    xh = np.array([1.2, 1.9, -3.1, 0.4, -0.2])
    e = x - xh
    e[2] = np_wrap(e[2])
    assert abs(e[2]) < 0.1  # the wrap matters here
    np.testing.assert_allclose(
        float(jax.jit(metrics.nees)(x, xh, P)), e @ np.linalg.solve(P, e), rtol=1e-10
    )
    e2 = x[:2] - xh[:2]
    np.testing.assert_allclose(
        float(metrics.nees(x[:2], xh[:2], P[:2, :2], angle_indices=())),
        e2 @ np.linalg.solve(P[:2, :2], e2),
        rtol=1e-10,
    )
    nu = np.array([0.3, -0.1])
    np.testing.assert_allclose(
        float(metrics.nis(nu, P[:2, :2])), nu @ np.linalg.solve(P[:2, :2], nu), rtol=1e-10
    )


def test_nees_of_gaussian_samples_averages_to_dim(getkey):
    # e ~ N(0, P) gives NEES ~ χ²_d with mean d and variance 2d, so the mean of M samples has
    # standard deviation √(2d/M): with d = 3, M = 4000 that is 0.039; we allow 5 of them (0.19),
    # a false-failure probability below 1e-6 (and the key is fixed, so the test is deterministic).
    d, M = 3, 4000
    P = jnp.array([[0.5, 0.1, 0.02], [0.1, 0.3, 0.01], [0.02, 0.01, 0.05]])  # σ_θ = 0.22 rad
    L = jnp.linalg.cholesky(P)
    e = jr.normal(getkey(), (M, d)) @ L.T
    x_hat = jnp.array([0.5, -1.0, 0.1])
    x_true = x_hat[None, :] + e  # the heading error stays well inside (-π, π), checked next
    assert float(jnp.max(jnp.abs(e[:, 2]))) < np.pi - 0.2
    batched_nees = jax.jit(jax.vmap(metrics.nees, in_axes=(0, None, None)))  # compiled once
    v = batched_nees(x_true, x_hat, P)
    assert abs(float(jnp.mean(v)) - d) < 5 * np.sqrt(2 * d / M)
    # A covariance twice too small doubles the average: clearly outside the χ² interval.
    ci = metrics.chi2_interval(M, d)
    v_over = batched_nees(x_true, x_hat, 0.5 * P)
    assert float(ci.lower) <= float(jnp.mean(v)) <= float(ci.upper)
    assert float(jnp.mean(v_over)) > float(ci.upper)


def test_nees_rejects_bad_covariance():
    with pytest.raises(Exception, match="positive definite"):
        jax.jit(metrics.nees)(jnp.zeros(3), jnp.ones(3), jnp.diag(jnp.array([1.0, -1.0, 1.0])))
    with pytest.raises(BAD_INPUT, match=r"\bP\b"):
        metrics.nees(jnp.zeros(3), jnp.ones(3), jnp.eye(2))
    with pytest.raises(ValueError, match="angle_indices"):
        metrics.nees(jnp.zeros(2), jnp.ones(2), jnp.eye(2))
    with pytest.raises(Exception, match="positive definite"):
        metrics.nis(jnp.ones(2), jnp.zeros((2, 2)))


def test_nees_grad_finite_difference():
    P = jnp.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.0], [0.1, 0.0, 0.5]])
    xh = jnp.array([0.1, 0.2, 0.3])
    x = jnp.array([0.5, -0.2, 1.0])
    g = jax.grad(metrics.nees)(x, xh, P)
    fd = finite_difference_jacobian(jax.jit(lambda y: metrics.nees(y, xh, P)), x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd).reshape(-1), rtol=1e-6)


def test_chi2_ppf_against_scipy_grid():
    dof = np.unique(np.round(np.logspace(0, 4, 40))).astype(float)
    assert dof[0] == 1 and dof[-1] == 10000
    ps = np.array(
        [1e-8, 1e-4, 0.005, 0.025, 0.05, 0.25, 0.5, 0.75, 0.95, 0.975, 0.995, 1 - 1e-4, 1 - 1e-8]
    )
    D, Pg = np.meshgrid(dof, ps)
    # jitted for every call: eager chi2_ppf dispatches (and compiles) op by op, ~3x the cost
    ppf = jax.jit(metrics.chi2_ppf)
    out = np.asarray(ppf(Pg, D))
    ref = scipy.stats.chi2.ppf(Pg, D)
    np.testing.assert_allclose(out, ref, rtol=1e-9)
    # float32 stays float32 and is accurate to its precision.
    # (1 − 1e-8 rounds to 1 in float32, so that row is left out.)
    out32 = ppf(jnp.asarray(Pg[:-1], jnp.float32), jnp.asarray(D[:-1], jnp.float32))
    assert out32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out32), ref[:-1], rtol=2e-4)
    # Edge values.
    np.testing.assert_array_equal(
        np.asarray(ppf(jnp.array([0.0, 1.0, -0.1, 0.5]), jnp.array([2.0, 2.0, 2.0, 0.0]))),
        [0.0, np.inf, np.nan, np.nan],
    )


@pytest.mark.parametrize(
    "N,d,alpha", [(1, 1, 0.05), (50, 3, 0.05), (100, 2, 0.01), (1000, 203, 0.05)]
)
def test_chi2_interval_against_scipy(N, d, alpha):
    ci = metrics.chi2_interval(N, d, alpha)
    np.testing.assert_allclose(
        float(ci.lower), scipy.stats.chi2.ppf(alpha / 2, N * d) / N, rtol=1e-9
    )
    np.testing.assert_allclose(
        float(ci.upper), scipy.stats.chi2.ppf(1 - alpha / 2, N * d) / N, rtol=1e-9
    )


def test_chi2_interval_bad_input_and_fraction_inside():
    with pytest.raises(ValueError, match="num_runs"):
        metrics.chi2_interval(0, 3)
    with pytest.raises(ValueError, match="alpha"):
        metrics.chi2_interval(10, 3, 1.5)
    ci = metrics.Chi2Interval(lower=jnp.asarray(1.0), upper=jnp.asarray(2.0))
    vals = jnp.array([0.5, 1.0, 1.5, 2.0, 3.0, jnp.nan])
    np.testing.assert_allclose(
        float(metrics.fraction_inside(vals, ci, jnp.array([True] * 5 + [False]))), 3 / 5
    )


def test_consistent_filter_fraction_inside_is_about_one_minus_alpha(getkey):
    # 200 steps of 30-run averages of χ²_2 draws: each step is inside with probability 0.95, so
    # the fraction is Binomial(200, 0.95)/200 with std 0.0154; we accept ±5 std.
    steps, runs, d = 200, 30, 2
    e = jr.normal(getkey(), (steps, runs, d))
    P = jnp.eye(d)
    v = jax.jit(jax.vmap(jax.vmap(lambda e_: metrics.nees(e_, jnp.zeros(d), P, angle_indices=()))))(
        e
    )
    frac = float(metrics.fraction_inside(jnp.mean(v, axis=1), metrics.chi2_interval(runs, d)))
    assert abs(frac - 0.95) < 5 * np.sqrt(0.95 * 0.05 / steps)


def test_float32_mode_dtypes():
    # Library code is dtype-generic: float32 inputs give float32 results.
    ref = jnp.asarray(random_traj(jr.key(1), n=8), jnp.float32)
    est = ref + jnp.float32(0.01)
    assert metrics.ate(est, ref).translation_rmse.dtype == jnp.float32
    assert metrics.rpe(est, ref, 2).translation_rmse.dtype == jnp.float32
    assert metrics.nees(est[0], ref[0], jnp.eye(3, dtype=jnp.float32)).dtype == jnp.float32
    r = metrics.relation_error(
        est, jnp.array([0, 1]), jnp.array([2, 3]), jnp.zeros((2, 3), jnp.float32)
    )
    assert r.translation_mean.dtype == jnp.float32
    assert isinstance(r, eqx.Module)
