"""Dead reckoning with error growth, the forgetful local map, and zero-velocity updates."""

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import deadreckoning as dr, filters


def test_integrate_matches_textbook_sums():
    rng = np.random.default_rng(1)
    d, dth = rng.uniform(0, 1, 30), rng.normal(0, 0.3, 30)
    out = np.asarray(
        dr.integrate_odometry(jnp.asarray(d), jnp.asarray(dth), jnp.array([1.0, 2.0, 0.5]))
    )
    x, y, th = 1.0, 2.0, 0.5  # plain-Python loop: turn, then drive
    for k in range(30):
        th += dth[k]
        x += d[k] * math.cos(th)
        y += d[k] * math.sin(th)
        assert out[k + 1, 0] == pytest.approx(x, abs=1e-12)
        assert out[k + 1, 1] == pytest.approx(y, abs=1e-12)
        assert math.cos(out[k + 1, 2] - th) == pytest.approx(1.0, abs=1e-12)


def test_straight_drive_covariance_closed_form():
    # N steps of length d straight ahead, noise per metre: Var x = σ_d² d N, Var θ = σ_θ² d N,
    # Var y = σ_θ² d³ N(N+1)(2N+1)/6 (heading errors accumulate into lateral error)
    N, d, sd, st = 40, 0.25, 0.05, 0.02
    res = dr.dead_reckon_odometry(jnp.full(N, d), jnp.zeros(N), sd, st)
    np.testing.assert_allclose(res.mean[-1], [N * d, 0.0, 0.0], atol=1e-12)
    P = np.asarray(res.cov[-1])
    assert P[0, 0] == pytest.approx(sd**2 * d * N, rel=1e-10)
    assert P[2, 2] == pytest.approx(st**2 * d * N, rel=1e-10)
    assert P[1, 1] == pytest.approx(st**2 * d**3 * N * (N + 1) * (2 * N + 1) / 6, rel=1e-10)
    # per-metre noise: the same path in 4x more, 4x shorter steps ends with the same Var x, Var θ
    fine = dr.dead_reckon_odometry(jnp.full(4 * N, d / 4), jnp.zeros(4 * N), sd, st)
    np.testing.assert_allclose(np.diag(fine.cov[-1])[[0, 2]], np.diag(P)[[0, 2]], rtol=1e-10)


def test_covariance_matches_monte_carlo(getkey):
    N, n = 25, 4000
    d, dth = jnp.full(N, 0.4), jnp.full(N, 0.1)
    res = dr.dead_reckon_odometry(d, dth, 0.03, 0.01)
    sig = jnp.sqrt(jnp.array([0.03**2 * 0.4, 0.01**2 * 0.4]))
    w = jr.normal(getkey(), (n, N, 2)) * sig[None, None]

    def chain(ws):
        def step(x, k):
            return dr.turn_drive_motion(x, jnp.stack([d[k], dth[k]]), ws[k]), None

        return jax.lax.scan(step, jnp.zeros(3), jnp.arange(N))[0]

    ends = np.asarray(jax.jit(jax.vmap(chain))(w))
    # sample variances of n draws: relative standard error sqrt(2/n) ≈ 2.2 %
    np.testing.assert_allclose(
        np.var(ends, axis=0), np.diag(res.cov[-1]), rtol=5 * np.sqrt(2 / n) + 0.02
    )


def hand_J(x, p):
    """∂ transform_to(x, p)/∂x for q = R(θ)ᵀ (p − t), derived by hand."""
    c, s = math.cos(x[2]), math.sin(x[2])
    dx, dy = p[0] - x[0], p[1] - x[1]
    return np.array([[-c, -s, -s * dx + c * dy], [s, -c, -c * dx - s * dy]])


def test_local_map_tracks_relative_uncertainty_and_forgets():
    sd, st = 0.05, 0.1  # per √m
    m = dr.local_map_init(4)
    x = jnp.array([0.0, 0.0, 0.3])
    m = dr.local_map_add(m, x, jnp.array([5.0, 0.2]))
    m = dr.local_map_add(m, x, jnp.array([2.0, -1.0]), valid=False)  # padded: a no-op
    assert int(m.valid.sum()) == 1 and int(m.next_slot) == 1
    p0 = np.asarray(m.points[0])
    np.testing.assert_allclose(p0, [5 * math.cos(0.5), 5 * math.sin(0.5)], atol=1e-12)

    steps = 80
    u = jnp.array([0.5, 0.03])
    Q = jnp.diag(jnp.array([sd**2 * 0.5, st**2 * 0.5]))
    start = filters.Gaussian(mean=x, cov=jnp.zeros((3, 3)))
    ref = dr.dead_reckon_odometry(
        jnp.full(steps, 0.5), jnp.full(steps, 0.03), sd, st, initial=start
    )
    predict = jax.jit(dr.local_map_predict)
    query = jax.jit(dr.local_map_query)
    was_usable, forgot_at = True, None
    for k in range(steps):
        m = predict(m, ref.mean[k], u, Q)
        # the slot's covariance is dead reckoning's covariance since the sighting
        np.testing.assert_allclose(m.cov[0], ref.cov[k + 1], rtol=1e-9, atol=1e-15)
        q = query(m, ref.mean[k + 1])
        xk = np.asarray(ref.mean[k + 1])
        J = hand_J(xk, p0)
        P = np.asarray(ref.cov[k + 1])
        r = np.linalg.norm(np.asarray(q.relative[0]))
        e = math.sqrt(np.trace(J @ P @ J.T))
        ok = math.sqrt(P[2, 2]) < math.radians(30) and e < 0.3 * r
        assert q.distance_error[0] == pytest.approx(e, rel=1e-9)
        assert bool(q.usable[0]) == (ok and was_usable)  # a forgotten slot stays forgotten
        if was_usable and not ok:
            forgot_at = k
        was_usable = was_usable and ok
        m = dr.local_map_forget(m, q)
        assert bool(m.valid[0]) == was_usable
    assert forgot_at is not None and forgot_at > 0, (
        "the sighting must become unusable on this drive"
    )


def test_local_map_ring_buffer_overwrites_oldest():
    m = dr.local_map_init(2)
    for r in (1.0, 2.0, 3.0):
        m = dr.local_map_add(m, jnp.zeros(3), jnp.array([r, 0.0]))
    np.testing.assert_allclose(m.points[:, 0], [3.0, 2.0])
    assert int(m.next_slot) == 1


def zupt_run(us, zupt, P0_bias=0.05**2):
    b0 = filters.Gaussian(mean=jnp.zeros(4), cov=jnp.diag(jnp.array([1e-9, 1e-9, 1e-9, P0_bias])))

    def step(b, u):
        b = dr.zupt_step(b, u, sigma_d=0.02, sigma_g=0.01, sigma_b=0.0, zupt=zupt)
        return b, b

    return jax.lax.scan(step, b0, us)[1]


def test_zupt_bias_variance_closed_form_and_flat_heading():
    N, dt = 50, 0.1
    us = jnp.tile(jnp.array([0.0, 0.02, dt, 1.0]), (N, 1))  # stationary, gyro reads the bias
    out = jax.jit(zupt_run, static_argnums=1)(us, True)
    # N scalar measurements of b with variance σ_g²/dt each: 1/P = 1/P0 + N dt/σ_g²
    expected = 1.0 / (1.0 / 0.05**2 + N * dt / 0.01**2)
    assert float(out.cov[-1, 3, 3]) == pytest.approx(expected, rel=1e-9)
    # the estimate is the precision-weighted mean of prior 0 and the readings 0.02
    assert float(out.mean[-1, 3]) == pytest.approx(0.02 * (N * dt / 0.01**2) * expected, rel=1e-9)
    np.testing.assert_allclose(out.cov[:, 2, 2], 1e-9, rtol=1e-6)  # heading does not drift
    no = jax.jit(zupt_run, static_argnums=1)(us, False)
    assert np.all(np.diff(np.asarray(no.cov[:, 2, 2])) > 0)  # without ZUPT it grows every step


def test_zupt_learns_the_bias_and_stops_heading_drift():
    bias, dt = 0.02, 0.1
    still = jnp.tile(jnp.array([0.0, bias, dt, 1.0]), (100, 1))  # 10 s stationary
    drive = jnp.tile(jnp.array([0.1, bias, dt, 0.0]), (300, 1))  # then 30 s straight (true ω = 0)
    us = jnp.concatenate([still, drive])
    run = jax.jit(zupt_run, static_argnums=1)
    err_zupt = abs(float(run(us, True).mean[-1, 2]))
    err_none = abs(float(run(us, False).mean[-1, 2]))
    assert err_none == pytest.approx(bias * 40 * dt * 10, rel=0.05)  # the whole bias integrated
    assert err_zupt < 0.1 * err_none
