"""EKF update, linear KF, EKF localization and the RTS smoother, against independent oracles:
closed-form worked examples, NumPy/SciPy formulas, filterpy, a batch information-form solve,
finite differences and χ² consistency over seeded Monte Carlo runs."""

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from jaxtyping import TypeCheckError

from jaxslam import filters, metrics, models, sim

G = filters.Gaussian


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------- worked examples


def test_fusing_two_measurements_worked_example():
    # x = 2 (σ² = 2) fused with x = 0 (σ² = 1): x = 2/3, σ² = 2/3
    prior = G(mean=jnp.array([2.0]), cov=jnp.array([[2.0]]))
    post, info = filters.kf_update(prior, jnp.array([0.0]), jnp.eye(1), jnp.array([[1.0]]))
    np.testing.assert_allclose(post.mean, [2 / 3], rtol=1e-14)
    np.testing.assert_allclose(post.cov, [[2 / 3]], rtol=1e-14)
    post2, _ = filters.update(lambda x: x, prior, jnp.array([0.0]), jnp.array([[1.0]]))
    np.testing.assert_allclose(post2.mean, [2 / 3], rtol=1e-14)
    np.testing.assert_allclose(post2.cov, [[2 / 3]], rtol=1e-14)


def test_update_worked_example():
    # prior μ = 10, σ² = 8, measurement 13 with r² = 2: μ' = 12.4, σ'² = 1.6
    prior = G(mean=jnp.array([10.0]), cov=jnp.array([[8.0]]))
    post, info = filters.kf_update(prior, jnp.array([13.0]), jnp.eye(1), jnp.array([[2.0]]))
    np.testing.assert_allclose(post.mean, [12.4], rtol=1e-14)
    np.testing.assert_allclose(post.cov, [[1.6]], rtol=1e-14)
    # ν = 3, S = 10: NIS 0.9 and log N(3; 0, 10)
    np.testing.assert_allclose(info.innovation, [3.0])
    np.testing.assert_allclose(info.S, [[10.0]])
    np.testing.assert_allclose(info.nis, 0.9)
    ll = scipy.stats.norm.logpdf(3.0, scale=np.sqrt(10.0))
    np.testing.assert_allclose(info.log_likelihood, ll, rtol=1e-14)


def test_motion_worked_example():
    # μ' = μ + u, σ'² = σ² + r²: μ = 8, u = 10, σ² = 4, r² = 6 gives 18, 10
    b = G(mean=jnp.array([8.0]), cov=jnp.array([[4.0]]))
    out = filters.kf_predict(b, jnp.eye(1), jnp.array([[6.0]]), B=jnp.eye(1), u=jnp.array([10.0]))
    np.testing.assert_allclose(out.mean, [18.0])
    np.testing.assert_allclose(out.cov, [[10.0]])


# --------------------------------------------------------------------------- generic update


def rb_jacobian_np(x, p):
    """Hand-derived ∂[range, bearing]/∂(x, y, θ)."""
    dx, dy = p[0] - x[0], p[1] - x[1]
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])


def rb_np(x, p):
    dx, dy = p[0] - x[0], p[1] - x[1]
    return np.array([np.hypot(dx, dy), wrap(np.arctan2(dy, dx) - x[2])])


def rb_residual_np(a, b):
    return np.array([a[0] - b[0], wrap(a[1] - b[1])])


def test_range_bearing_update_matches_numpy_textbook_formulas(getkey):
    x = np.array([1.0, -0.5, 0.4])
    A = np.asarray(jr.normal(getkey(), (3, 3)))
    P = 0.05 * A @ A.T + 0.01 * np.eye(3)
    p = np.array([4.0, 2.0])
    R = np.diag([0.1**2, 0.03**2])
    z = rb_np(x, p) + np.array([0.15, -0.04])
    post, info = filters.range_bearing_update(G(mean=jnp.asarray(x), cov=jnp.asarray(P)), z, p, R)

    H = rb_jacobian_np(x, p)
    nu = rb_residual_np(z, rb_np(x, p))
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    mean = x + K @ nu
    mean[2] = wrap(mean[2])
    cov_std = (np.eye(3) - K @ H) @ P  # standard form equals Joseph's for the optimal gain
    np.testing.assert_allclose(post.mean, mean, atol=1e-12)
    np.testing.assert_allclose(post.cov, cov_std, atol=1e-12)
    np.testing.assert_allclose(info.innovation, nu, atol=1e-14)
    np.testing.assert_allclose(info.S, S, atol=1e-14)
    np.testing.assert_allclose(info.nis, nu @ np.linalg.solve(S, nu), rtol=1e-12)
    ll = scipy.stats.multivariate_normal(mean=np.zeros(2), cov=S).logpdf(nu)
    np.testing.assert_allclose(info.log_likelihood, ll, rtol=1e-12)
    assert np.allclose(post.cov, post.cov.T, atol=0)


def test_joseph_form_keeps_cov_psd_for_near_exact_measurement():
    # A nearly-exact measurement (tiny R) of a wide prior: Joseph form keeps P' symmetric PSD.
    P = jnp.diag(jnp.array([1e4, 1e4, 1.0]))
    prior = G(mean=jnp.array([0.0, 0.0, 0.0]), cov=P)
    H = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    post, _ = filters.kf_update(prior, jnp.array([1.0, 2.0]), H, 1e-10 * jnp.eye(2))
    assert np.all(np.linalg.eigvalsh(np.asarray(post.cov)) > -1e-12)
    np.testing.assert_allclose(post.mean[:2], [1.0, 2.0], atol=1e-8)


def test_bearing_innovation_is_wrapped():
    x = jnp.array([0.0, 0.0, 0.0])
    p = jnp.array([-5.0, 1e-3])  # predicted bearing just below +π
    z = jnp.array([5.0, -np.pi + 1e-3])  # measured just above −π: a small real difference
    prior = G(mean=x, cov=0.01 * jnp.eye(3))
    R = jnp.diag(jnp.array([0.1**2, 0.02**2]))
    _, info = filters.range_bearing_update(prior, z, p, R)
    expected = wrap(-np.pi + 1e-3 - np.arctan2(1e-3, -5.0))
    assert abs(expected) < 1e-2
    np.testing.assert_allclose(info.innovation[1], expected, atol=1e-12)


def test_masked_update_is_exact_noop_under_jit_and_vmap(getkey):
    R = jnp.diag(jnp.array([0.1**2, 0.02**2]))
    means = jnp.array([[0.0, 0.0, 0.1], [1.0, 1.0, -0.3], [2.0, -1.0, 2.0]])
    covs = jnp.tile(0.02 * jnp.eye(3), (3, 1, 1))
    zs = jnp.array([[3.0, 0.2], [jnp.nan, jnp.nan], [2.0, -0.1]])  # padded slot holds NaN
    ok = jnp.array([True, False, True])
    p = jnp.array([3.0, 0.5])
    one = lambda m, c, z, v: filters.range_bearing_update(G(mean=m, cov=c), z, p, R, valid=v)
    f = jax.jit(jax.vmap(one))
    post, info = f(means, covs, zs, ok)
    np.testing.assert_array_equal(post.mean[1], means[1])
    np.testing.assert_array_equal(post.cov[1], covs[1])
    assert float(info.log_likelihood[1]) == 0.0 and float(info.nis[1]) == 0.0
    assert not np.allclose(post.mean[0], means[0])
    assert np.all(np.isfinite(info.log_likelihood))

    # and no NaN reaches the gradient through the masked branch
    def total_ll(m):
        return jnp.sum(f(m, covs, zs, ok)[1].log_likelihood)

    g = jax.grad(total_ll)(means)
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[1], np.zeros(3))


def test_update_rejects_bad_input():
    prior = G(mean=jnp.zeros(2), cov=jnp.eye(2))
    with pytest.raises(ValueError, match="R"):
        filters.update(lambda x: x, prior, jnp.zeros(2), jnp.array([[1.0, 0.0], [0.0, -1.0]]))
    with pytest.raises(ValueError, match="R"):
        filters.update(lambda x: x, prior, jnp.zeros(2), jnp.array([[1.0, 0.5], [0.0, 1.0]]))
    # shape errors: our ValueError, or jaxtyping's when run with --jaxtyping-packages
    with pytest.raises((ValueError, TypeCheckError), match="z must have shape|parameter 'R'"):
        filters.update(lambda x: x, prior, jnp.zeros(3), jnp.eye(2))
    with pytest.raises((ValueError, TypeCheckError), match="R must have shape|parameter 'R'"):
        filters.update(lambda x: x, prior, jnp.zeros(2), jnp.eye(3))
    with pytest.raises((ValueError, TypeCheckError), match="valid"):
        filters.update(lambda x: x, prior, jnp.zeros(2), jnp.eye(2), valid=jnp.array([True, False]))


# --------------------------------------------------------------------------- linear KF reduction


def _linear_problem(key, T=12):
    dt = 0.5
    F = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    B = np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    Q = 0.01 * np.eye(4) + 0.002
    R = np.array([[0.09, 0.02], [0.02, 0.04]])
    k1, k2 = jr.split(key)
    us = np.asarray(jr.normal(k1, (T, 2)))
    zs = np.asarray(3.0 * jr.normal(k2, (T, 2))) + np.arange(T)[:, None]
    m0 = np.array([0.5, -1.0, 1.0, 0.2])
    P0 = np.diag([1.0, 2.0, 0.5, 0.5])
    valid = np.ones(T, dtype=bool)
    valid[[3, 7]] = False
    return dict(F=F, B=B, H=H, Q=Q, R=R, us=us, zs=zs, m0=m0, P0=P0, valid=valid)


def test_ekf_on_linear_model_equals_kf_and_filterpy(getkey):
    pr = _linear_problem(getkey())
    F, B, H, Q, R = (jnp.asarray(pr[k]) for k in "FBHQR")
    b0 = G(mean=jnp.asarray(pr["m0"]), cov=jnp.asarray(pr["P0"]))
    kf = filters.kalman_filter(b0, pr["zs"], F, H, Q, R, B=B, controls=pr["us"], valid=pr["valid"])

    # the EKF path: jacfwd Jacobians of the linear functions
    motion = lambda x, u, w: F @ x + B @ u + w
    obs = lambda x: H @ x

    def step(b, xs):
        u, z, ok = xs
        pred = filters.predict(motion, b, u, Q)
        post, info = filters.update(obs, pred, z, R, valid=ok)
        return post, (post, info.log_likelihood)

    _, (ekf_post, ekf_ll) = jax.lax.scan(step, b0, (pr["us"], pr["zs"], pr["valid"]))
    np.testing.assert_allclose(ekf_post.mean, kf.filtered.mean[1:], atol=1e-12)
    np.testing.assert_allclose(ekf_post.cov, kf.filtered.cov[1:], atol=1e-12)
    np.testing.assert_allclose(ekf_ll, kf.log_likelihood, atol=1e-12)

    # independent oracle: filterpy
    fk = KalmanFilter(dim_x=4, dim_z=2, dim_u=2)
    fk.x, fk.P = pr["m0"].copy(), pr["P0"].copy()
    fk.F, fk.B, fk.H, fk.Q, fk.R = pr["F"], pr["B"], pr["H"], pr["Q"], pr["R"]
    for t in range(len(pr["zs"])):
        fk.predict(u=pr["us"][t])
        np.testing.assert_allclose(kf.predicted.mean[t], fk.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(kf.predicted.cov[t], fk.P, rtol=1e-10, atol=1e-10)
        if pr["valid"][t]:
            fk.update(pr["zs"][t])
            np.testing.assert_allclose(kf.log_likelihood[t], fk.log_likelihood, rtol=1e-10)
        else:
            assert float(kf.log_likelihood[t]) == 0.0
        np.testing.assert_allclose(kf.filtered.mean[t + 1], fk.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(kf.filtered.cov[t + 1], fk.P, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(kf.num_updates, pr["valid"].astype(int))


def test_rts_on_linear_model_equals_batch_information_solution(getkey):
    pr = _linear_problem(getkey(), T=10)
    F, B, H, Q, R = (pr[k] for k in "FBHQR")
    T, n = len(pr["zs"]), 4
    b0 = G(mean=jnp.asarray(pr["m0"]), cov=jnp.asarray(pr["P0"]))
    kf = filters.kalman_filter(b0, pr["zs"], F, H, Q, R, B=B, controls=pr["us"], valid=pr["valid"])
    sm = filters.rts_smooth(kf.filtered, kf.predicted, jnp.broadcast_to(jnp.asarray(F), (T, n, n)))

    # oracle: the joint Gaussian over x_0..x_T in information form, solved densely with NumPy
    N = n * (T + 1)
    Lam, eta = np.zeros((N, N)), np.zeros(N)
    blk = lambda t: slice(n * t, n * (t + 1))
    P0i, Qi, Ri = np.linalg.inv(pr["P0"]), np.linalg.inv(Q), np.linalg.inv(R)
    Lam[blk(0), blk(0)] += P0i
    eta[blk(0)] += P0i @ pr["m0"]
    for t in range(T):
        # residual x_{t+1} − F x_t − B u_t, as J [x_t; x_{t+1}] − B u_t with J = [−F, I]
        J = np.hstack([-F, np.eye(n)])
        idx = np.r_[n * t : n * (t + 2)]
        Lam[np.ix_(idx, idx)] += J.T @ Qi @ J
        eta[idx] += J.T @ Qi @ (B @ pr["us"][t])
        if pr["valid"][t]:
            Lam[blk(t + 1), blk(t + 1)] += H.T @ Ri @ H
            eta[blk(t + 1)] += H.T @ Ri @ pr["zs"][t]
    Sigma = np.linalg.inv(Lam)
    mu = Sigma @ eta
    for t in range(T + 1):
        np.testing.assert_allclose(sm.mean[t], mu[blk(t)], atol=1e-9)
        np.testing.assert_allclose(sm.cov[t], Sigma[blk(t), blk(t)], atol=1e-9)


# --------------------------------------------------------------------------- localization


def _short_run(key, num_steps):
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps)
    return cfg, jax.jit(lambda k: sim.simulate(cfg, key=k))(key)


SHORT = 20


@pytest.fixture(scope="module")
def short_run():
    """One 20-step simulated run shared by the filterpy, bad-input, gradient and float32 tests."""
    return _short_run(jr.key(3), SHORT)[1]


# one compiled localize (odometry model) shared across tests with the same shapes
_localize_odo = jax.jit(lambda b0, *a: filters.localize(models.odometry_motion, b0, *a))


def _odometry_np(x, u):
    c, s = np.cos(x[2]), np.sin(x[2])
    A = np.array(
        [[1.0, 0.0, -s * u[0] - c * u[1]], [0.0, 1.0, c * u[0] - s * u[1]], [0.0, 0.0, 1.0]]
    )
    W = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    xn = np.array([x[0] + c * u[0] - s * u[1], x[1] + s * u[0] + c * u[1], wrap(x[2] + u[2])])
    return xn, A, W


class _OdometryEKF(ExtendedKalmanFilter):
    def predict_x(self, u=0):
        self.x = _odometry_np(self.x, u)[0]


def test_localization_equals_filterpy_extended_kalman_filter(short_run):
    run = short_run
    r = jax.tree_util.tree_map(np.asarray, run)
    m0, P0 = r.poses[0] + np.array([0.05, -0.03, 0.02]), np.diag([0.01, 0.01, 0.004])
    res = _localize_odo(
        G(mean=jnp.asarray(m0), cov=jnp.asarray(P0)),
        run.odometry,
        run.odometry_cov,
        run.z,
        run.ids,
        run.valid,
        run.landmarks,
        run.R,
    )
    ekf = _OdometryEKF(dim_x=3, dim_z=2)
    ekf.x, ekf.P = m0.copy(), P0.copy()
    assert r.valid.sum() > 40
    for t in range(r.odometry.shape[0]):
        _, A, W = _odometry_np(ekf.x, r.odometry[t])
        ekf.F, ekf.Q = A, W @ r.odometry_cov @ W.T
        ekf.predict(u=r.odometry[t])
        np.testing.assert_allclose(res.predicted.mean[t], ekf.x, atol=1e-9)
        np.testing.assert_allclose(res.predicted.cov[t], ekf.P, atol=1e-9)
        ll = nis = 0.0
        for k in np.nonzero(r.valid[t])[0]:
            p = r.landmarks[r.ids[t, k]]
            ekf.update(
                r.z[t, k],
                rb_jacobian_np,
                rb_np,
                R=r.R,
                args=(p,),
                hx_args=(p,),
                residual=rb_residual_np,
            )
            ekf.x[2] = wrap(ekf.x[2])
            ll += ekf.log_likelihood
            nis += ekf.y @ np.linalg.solve(ekf.S, ekf.y)
        np.testing.assert_allclose(res.filtered.mean[t + 1], ekf.x, atol=1e-9)
        np.testing.assert_allclose(res.filtered.cov[t + 1], ekf.P, atol=1e-9)
        np.testing.assert_allclose(res.log_likelihood[t], ll, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.nis[t], nis, rtol=1e-9, atol=1e-9)
        assert int(res.num_updates[t]) == int(r.valid[t].sum())


NUM_RUNS, NUM_STEPS = 60, 60


@pytest.fixture(scope="module")
def monte_carlo():
    """One jitted, vmapped batch: simulate, localize (odometry model), smooth, dead-reckon."""
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=NUM_STEPS)
    b0 = G(mean=cfg.x0, cov=1e-6 * jnp.eye(3))

    def one(key):
        r = sim.simulate(cfg, key=key)
        res = filters.localize(
            models.odometry_motion,
            b0,
            r.odometry,
            r.odometry_cov,
            r.z,
            r.ids,
            r.valid,
            r.landmarks,
            r.R,
        )
        sm = filters.smooth_localization(models.odometry_motion, res, r.odometry, r.odometry_cov)
        Qs = jnp.broadcast_to(r.odometry_cov, (NUM_STEPS, 3, 3))
        dr = filters.dead_reckon(models.odometry_motion, b0, r.odometry, Qs)
        return r.poses, res, sm, dr

    return jax.jit(jax.vmap(one))(jr.split(jr.key(2024), NUM_RUNS))


def _rmse(est, truth):
    d = np.asarray(est[..., :2]) - np.asarray(truth[..., :2])
    return float(np.sqrt(np.mean(np.sum(d**2, -1))))


def test_localization_is_consistent_nees_and_nis(monte_carlo):
    poses, res, _, _ = monte_carlo
    # NEES of the filtered pose per run and step (θ wrapped), averaged over the runs per step.
    f = res.filtered
    nees = jax.vmap(jax.vmap(metrics.nees))(poses[:, 1:], f.mean[:, 1:], f.cov[:, 1:])
    anees = jnp.mean(nees, axis=0)
    frac = float(metrics.fraction_inside(anees, metrics.chi2_interval(NUM_RUNS, 3, 0.05)))
    # A consistent filter has ≈95 % of steps inside the 95 % band (measured here: 0.93 for NEES
    # and NIS). Steps are correlated (one trajectory shape, a shared world), so the count is
    # noisier than binomial, and linearisation adds a small bias: hence 0.85, not 0.95. The
    # threshold still has power: the band is about ±23 % wide at N = 60, d = 3, and a covariance
    # off by 30 % either way puts well under 0.85 of the steps inside (checked below).
    assert frac >= 0.85, f"NEES inside the 95% band for only {frac:.2f} of the steps"
    assert 2.7 < float(jnp.mean(anees)) < 3.3
    # NIS: per step, the sum over runs of the per-step NIS sums is χ² with 2 × (total updates)
    # degrees of freedom (sequential innovations are independent).
    dof = 2 * jnp.sum(res.num_updates, axis=0)
    assert int(jnp.min(dof)) > 0
    nis_tot = jnp.sum(res.nis, axis=0)
    band = jax.vmap(lambda d: metrics.chi2_interval(1, d, 0.05))(dof)  # per-step dof
    frac_nis = float(metrics.fraction_inside(nis_tot, band))
    assert frac_nis >= 0.85, f"NIS inside the 95% band for only {frac_nis:.2f} of the steps"
    mean_nis_per_dof = float(jnp.sum(nis_tot) / jnp.sum(dof).astype(nis_tot.dtype))
    np.testing.assert_allclose(mean_nis_per_dof, 1.0, atol=0.05)
    # power: covariances reported 30 % too small / too large fail the same thresholds
    for scale in (1.3, 1 / 1.3):
        off = jnp.mean(scale * nees, axis=0)
        assert float(metrics.fraction_inside(off, metrics.chi2_interval(NUM_RUNS, 3, 0.05))) < 0.85
        assert float(metrics.fraction_inside(scale * nis_tot, band)) < 0.85


def test_localization_beats_dead_reckoning_and_smoother_beats_filter(monte_carlo):
    poses, res, sm, dr = monte_carlo
    rm_f, rm_s, rm_d = _rmse(res.filtered.mean, poses), _rmse(sm.mean, poses), _rmse(dr.mean, poses)
    assert rm_f < 0.06, rm_f  # sensor σ_r = 0.1 m, several landmarks per step
    assert rm_f < 0.5 * rm_d, (rm_f, rm_d)
    assert rm_s <= rm_f, (rm_s, rm_f)
    # the smoother's covariance is never larger than the filter's (Pˢ ≼ P, checked on the trace)
    tr = lambda c: np.trace(np.asarray(c), axis1=-2, axis2=-1)
    assert np.all(tr(sm.cov) <= tr(res.filtered.cov) + 1e-12)
    np.testing.assert_array_equal(sm.mean[:, -1], res.filtered.mean[:, -1])


def test_localization_with_velocity_model():
    cfg, run = _short_run(jr.key(11), 60)
    noise_cov = jax.vmap(models.velocity_noise_cov, in_axes=(0, None, None))
    Qs = noise_cov(run.controls, run.velocity_alphas, run.velocity_floor)
    b0 = G(mean=cfg.x0, cov=1e-6 * jnp.eye(3))
    res = filters.localize(
        models.velocity_motion,
        b0,
        run.controls,
        Qs,
        run.z,
        run.ids,
        run.valid,
        run.landmarks,
        run.R,
    )
    dr = filters.dead_reckon(models.velocity_motion, b0, run.controls, Qs)
    assert np.all(np.isfinite(res.filtered.cov))
    assert _rmse(res.filtered.mean, run.poses) < 0.5 * _rmse(dr.mean, run.poses)
    assert _rmse(res.filtered.mean, run.poses) < 0.1


def test_localize_rejects_bad_input(short_run):
    run = short_run
    b0 = G(mean=jnp.zeros(3), cov=1e-4 * jnp.eye(3))
    args = dict(z=run.z, ids=run.ids, valid=run.valid, landmarks=run.landmarks, R=run.R)
    call = lambda **kw: filters.localize(
        models.odometry_motion, b0, run.odometry, run.odometry_cov, **{**args, **kw}
    )
    k = int(np.argmax(np.asarray(run.valid[0])))
    with pytest.raises(ValueError, match="ids"):
        call(ids=run.ids.at[0, k].set(run.landmarks.shape[0]))
    with pytest.raises(ValueError, match="range >= 0"):
        call(z=run.z.at[0, k, 0].set(-1.0))
    with pytest.raises(ValueError, match="finite"):
        call(z=run.z.at[0, k, 1].set(jnp.nan))
    with pytest.raises(ValueError, match="R"):
        call(R=-run.R)
    with pytest.raises((ValueError, TypeCheckError), match="z must be|parameter 'z'"):
        call(z=run.z[:, :, :1])
    # padded slots may hold anything
    z_pad = jnp.where(run.valid[..., None], run.z, jnp.nan)
    ids_pad = jnp.where(run.valid, run.ids, 999)
    out = _localize_odo(
        b0, run.odometry, run.odometry_cov, z_pad, ids_pad, run.valid, run.landmarks, run.R
    )
    assert np.all(np.isfinite(out.filtered.mean))


def test_grad_of_log_likelihood_matches_finite_differences(short_run):
    run = short_run
    m0 = run.poses[0] + jnp.array([0.03, -0.02, 0.01])

    def total_ll(theta):
        ls_odo, ls_rb, mu0 = theta[:3], theta[3:5], theta[5:]
        Q = jnp.diag(jnp.exp(2.0 * ls_odo))
        R = jnp.diag(jnp.exp(2.0 * ls_rb))
        b0 = G(mean=mu0, cov=jnp.diag(jnp.array([0.01, 0.01, 0.003])))
        res = filters.localize(
            models.odometry_motion,
            b0,
            run.odometry,
            Q,
            run.z,
            run.ids,
            run.valid,
            run.landmarks,
            R,
        )
        return res.total_log_likelihood

    log_sig = jnp.log(jnp.array([0.03, 0.015, 0.008, 0.12, 0.025]))
    theta = jnp.concatenate([log_sig, m0])
    # one compilation for both the gradient and the finite-difference evaluations
    vg = jax.jit(jax.value_and_grad(total_ll))
    f = lambda t: vg(t)[0]
    g = vg(theta)[1]
    assert np.all(np.isfinite(g))
    eps = 1e-6
    fd = np.array(
        [
            (f(theta.at[k].add(eps)) - f(theta.at[k].add(-eps))) / (2 * eps)
            for k in range(theta.size)
        ]
    )
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)))
    assert np.all(np.abs(g) > 1e-3)  # every parameter actually influences the likelihood


def test_localization_runs_in_float32(short_run):
    run64 = short_run
    r = run64
    args = (r.odometry, r.odometry_cov, r.z, r.ids, r.valid, r.landmarks, r.R)
    b0 = G(mean=run64.poses[0], cov=1e-6 * jnp.eye(3))
    ref = _localize_odo(b0, *args)
    with jax.enable_x64(False):

        def cast(a):
            a = np.asarray(a)
            if np.issubdtype(a.dtype, np.floating):
                return jnp.asarray(a.astype(np.float32))
            return jnp.asarray(a.astype(np.int32) if np.issubdtype(a.dtype, np.integer) else a)

        a32 = [cast(a) for a in args]
        b32 = G(mean=cast(b0.mean), cov=cast(b0.cov))

        # one float32 compile instead of op-by-op dispatch of every float32 primitive
        @jax.jit
        def run32(b, *a):
            out = filters.localize(models.odometry_motion, b, *a)
            return out, filters.smooth_localization(models.odometry_motion, out, a[0], a[1])

        out, sm = run32(b32, *a32)
        assert out.filtered.mean.dtype == jnp.float32 and sm.mean.dtype == jnp.float32
        mean32, sm32 = np.asarray(out.filtered.mean, np.float64), np.asarray(sm.mean, np.float64)
        ll32 = np.asarray(out.log_likelihood, np.float64)
    assert np.all(np.isfinite(sm32))
    np.testing.assert_allclose(mean32[:, :2], ref.filtered.mean[:, :2], atol=1e-4)
    np.testing.assert_allclose(ll32, ref.log_likelihood, rtol=1e-3, atol=1e-2)
