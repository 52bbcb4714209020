"""EKF prediction and dead reckoning: closed forms, hand-derived Jacobians, Monte Carlo."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxslam import filters, geometry, models


def linear_motion(x, u, w):
    return x + u + w


def test_predict_linear_worked_example():
    # motion μ' = μ + u, σ'² = σ² + r²: μ=8, u=10, σ²=4, r²=6 gives 18, 10
    b = filters.Gaussian(mean=jnp.array([8.0]), cov=jnp.array([[4.0]]))
    out = filters.predict(linear_motion, b, jnp.array([10.0]), jnp.array([[6.0]]))
    np.testing.assert_allclose(out.mean, [18.0])
    np.testing.assert_allclose(out.cov, [[10.0]])


def test_predict_matches_hand_derived_distance_turn():
    th, ud = 0.6, 1.3
    P = jnp.diag(jnp.array([0.1, 0.2, 0.05]))
    Q = jnp.diag(jnp.array([0.01, 0.002]))
    b = filters.Gaussian(mean=jnp.array([1.0, -2.0, th]), cov=P)
    u = jnp.array([ud, 0.2])
    out = filters.predict(models.distance_turn_motion, b, u, Q)
    A = np.array([[1, 0, -ud * np.sin(th)], [0, 1, ud * np.cos(th)], [0, 0, 1]])
    W = np.array([[np.cos(th), -ud * np.sin(th)], [np.sin(th), ud * np.cos(th)], [0, 1]])
    np.testing.assert_allclose(
        out.cov, A @ np.asarray(P) @ A.T + W @ np.asarray(Q) @ W.T, atol=1e-12
    )
    np.testing.assert_allclose(out.mean, [1.0 + ud * np.cos(th), -2.0 + ud * np.sin(th), th + 0.2])


def test_dead_reckon_mean_chains_odometry_and_cov_matches_monte_carlo(getkey):
    T = 20
    u = jnp.tile(jnp.array([0.5, 0.0, 0.15]), (T, 1))
    Qs = jnp.tile(jnp.diag(jnp.array([1e-4, 4e-5, 2e-5])), (T, 1, 1))
    b0 = filters.Gaussian(mean=jnp.zeros(3), cov=jnp.zeros((3, 3)))
    dr = jax.jit(filters.dead_reckon, static_argnums=0)(models.odometry_motion, b0, u, Qs)
    assert dr.mean.shape == (T + 1, 3) and dr.cov.shape == (T + 1, 3, 3)
    x = jnp.zeros(3)
    for k in range(T):
        x = geometry.compose(x, u[k])
    np.testing.assert_allclose(dr.mean[-1], x, atol=1e-12)
    traces = np.trace(np.asarray(dr.cov), axis1=1, axis2=2)
    assert np.all(np.diff(traces) > 0), "dead-reckoning uncertainty must grow every step"

    # independent oracle: sample noisy increments, chain them, compare sample covariance
    n = 4000
    L = jnp.linalg.cholesky(Qs[0])
    noise = jr.normal(getkey(), (n, T, 3)) @ L.T

    def chain(ws):
        def step(x, w):
            x = models.odometry_motion(x, u[0], w)
            return x, None

        return jax.lax.scan(step, jnp.zeros(3), ws)[0]

    ends = np.asarray(jax.jit(jax.vmap(chain))(noise))
    emp = np.cov(ends.T)
    pred = np.asarray(dr.cov[-1])
    # sample covariance of n Gaussian draws: relative std error ~ sqrt(2/n) ≈ 2.2 %; the EKF's
    # linearisation error at these noise levels is far smaller. Allow 5 sigma + 1 % linearisation.
    tol = 5 * np.sqrt(2 / n) + 0.01
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=tol)


def test_dead_reckon_is_differentiable_and_vmappable():
    T = 5
    u = jnp.tile(jnp.array([0.3, 0.1]), (T, 1))

    def end_var(log_sigma):
        Q = jnp.tile(jnp.diag(jnp.exp(2 * log_sigma)), (T, 1, 1))
        b0 = filters.Gaussian(mean=jnp.zeros(3), cov=1e-6 * jnp.eye(3))
        return jnp.trace(filters.dead_reckon(models.distance_turn_motion, b0, u, Q).cov[-1])

    ls = jnp.log(jnp.array([0.05, 0.02]))
    g = jax.grad(end_var)(ls)
    eps = 1e-6
    fd = [(end_var(ls.at[k].add(eps)) - end_var(ls.at[k].add(-eps))) / (2 * eps) for k in range(2)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    batch = jax.vmap(end_var)(jnp.stack([ls, ls + 0.1]))
    np.testing.assert_allclose(batch[0], end_var(ls))
    assert float(batch[1]) > float(batch[0])
