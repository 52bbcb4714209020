"""Noise fitting by gradients through EKF localization: gradients, loss curve, recovery of the
true noise from a 2.5x-off start on simulated data (after checking the filter is consistent); the
state-error, true-state NLL and EKF-SLAM losses: gradients, values, where their minima lie."""

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import filters, fitting, metrics, models, sim

TRUE_ODO = np.array([0.02, 0.01, 0.005])  # default_landmark_config's odometry σ (m, m, rad)
TRUE_RB = np.array([0.1, 0.02])  # its [range, bearing] σ (m, rad)
START = fitting.LocalizationNoise.from_sigmas(2.5 * TRUE_ODO, 2.5 * TRUE_RB)


def make_runs(num_runs, num_steps, seed):
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=num_steps)
    return jax.jit(jax.vmap(lambda k: sim.simulate(cfg, key=k)))(jr.split(jr.key(seed), num_runs))


def test_true_noise_matches_the_simulator():
    cfg = sim.default_landmark_config()
    true = fitting.LocalizationNoise.from_sigmas(TRUE_ODO, TRUE_RB)
    np.testing.assert_allclose(true.odometry_cov, cfg.odometry_cov, rtol=1e-12)
    np.testing.assert_allclose(true.measurement_cov, cfg.R, rtol=1e-12)


@pytest.fixture(scope="module")
def runs12():
    """3 runs x 12 steps, shared by the gradient and loss-curve tests (one simulation compile)."""
    return make_runs(3, 12, seed=4)


def test_gradient_equals_finite_differences(runs12):
    runs = runs12
    loss = jax.jit(fitting.localization_nll)
    g = jax.jit(jax.grad(fitting.localization_nll))(START, runs)
    flat, unravel = jax.flatten_util.ravel_pytree(START)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    eps = 1e-5
    for k in range(flat.size):
        e = jnp.zeros_like(flat).at[k].set(eps)
        fd = (loss(unravel(flat + e), runs) - loss(unravel(flat - e), runs)) / (2 * eps)
        np.testing.assert_allclose(gflat[k], fd, rtol=1e-5, atol=1e-6)


def test_gradient_descent_loss_curve_decreases(runs12):
    runs = runs12
    res = jax.jit(lambda p, d: fitting.gradient_descent(fitting.localization_nll, p, d, steps=40))(
        START, runs
    )
    losses = np.asarray(res.losses)
    assert losses.shape == (40,) and np.all(np.isfinite(losses))
    assert float(res.final_loss) < losses[0]
    # mostly downhill (Adam may wiggle): the curve's second half lies below its first value
    assert np.all(losses[20:] < losses[0])


@pytest.mark.slow
@pytest.mark.runtime_bound
def test_recovers_true_noise_within_10_percent():
    """Loss: NLL of the measurements (innovations). Data: 40 seeded runs x 150 steps of the
    default scenario (seed 0). Start: every σ 2.5x too large. Solver: optimistix BFGS."""
    runs = make_runs(40, 150, seed=0)

    # 1. the filter with the true noise must be consistent before fitting means anything
    def nees_nis(run):
        b0 = filters.Gaussian(mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8])))
        res = filters.localize(models.odometry_motion, b0, run.odometry, run.odometry_cov,
                               run.z, run.ids, run.valid, run.landmarks, run.R)  # fmt: skip
        m, P = res.filtered.mean[1:], res.filtered.cov[1:]
        return jax.vmap(metrics.nees)(run.poses[1:], m, P), res.nis, res.num_updates

    nees, nis, nup = jax.jit(jax.vmap(nees_nis))(runs)
    band = metrics.chi2_interval(40, 3)
    avg = np.asarray(jnp.mean(nees, axis=0))
    inside = np.mean((avg >= float(band.lower)) & (avg <= float(band.upper)))
    assert inside >= 0.8, f"filter not consistent at the true noise: {inside:.2f} of steps in band"
    nis_per_update = float(jnp.sum(nis)) / float(jnp.sum(nup))
    assert abs(nis_per_update - 2.0) < 0.1

    # 2. fit from 2.5x off
    res = jax.jit(lambda p, d: fitting.minimise(fitting.localization_nll, p, d))(START, runs)
    assert bool(res.converged)
    assert float(res.final_loss) < float(res.initial_loss)
    odo = np.exp(np.asarray(res.params.log_sigma_odometry))
    rb = np.exp(np.asarray(res.params.log_sigma_measurement))
    np.testing.assert_allclose(odo, TRUE_ODO, rtol=0.10)
    np.testing.assert_allclose(rb, TRUE_RB, rtol=0.10)


# ------------------------------------------------------- the other losses (state error, true-state
# NLL, EKF-SLAM measurement NLL): gradients, values against independent formulas, and where each
# loss puts its minimum


@pytest.mark.parametrize(
    "loss",
    [fitting.localization_state_error, fitting.localization_true_state_nll, fitting.ekfslam_nll],
    ids=["state_error", "true_state_nll", "ekfslam_nll"],
)
def test_other_losses_gradients_equal_finite_differences(runs12, loss):
    runs = runs12
    vg = jax.jit(jax.value_and_grad(loss))
    _, g = vg(START, runs)
    flat, unravel = jax.flatten_util.ravel_pytree(START)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    assert np.all(np.isfinite(gflat)) and np.any(np.abs(gflat) > 0)
    eps = 1e-5
    for k in range(flat.size):
        e = jnp.zeros_like(flat).at[k].set(eps)
        fd = (vg(unravel(flat + e), runs)[0] - vg(unravel(flat - e), runs)[0]) / (2 * eps)
        np.testing.assert_allclose(gflat[k], fd, rtol=1e-5, atol=1e-7)


def test_state_losses_against_scipy_and_where_they_are_smallest(runs12):
    from scipy.stats import multivariate_normal

    runs = runs12
    true = fitting.LocalizationNoise.from_sigmas(TRUE_ODO, TRUE_RB)
    mse = jax.jit(fitting.localization_state_error)
    nll = jax.jit(fitting.localization_true_state_nll)
    # values: the filter's output scored with NumPy / SciPy
    cov0 = jnp.diag(jnp.array([1e-6, 1e-6, 1e-8]))  # the losses' initial belief covariance
    want_mse, want_nll = 0.0, 0.0
    for r in range(runs.poses.shape[0]):
        run = jax.tree_util.tree_map(lambda a: a[r], runs)
        b0 = filters.Gaussian(mean=run.poses[0], cov=cov0)
        f = filters.localize(
            models.odometry_motion, b0, run.odometry, true.odometry_cov, run.z,
            run.ids, run.valid, run.landmarks, true.measurement_cov,
        ).filtered  # fmt: skip
        mu, cov, x = np.asarray(f.mean[1:]), np.asarray(f.cov[1:]), np.asarray(run.poses[1:])
        d = mu - x
        d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
        want_mse += np.mean(np.sum(d**2, axis=1))
        want_nll -= sum(multivariate_normal(np.zeros(3), c).logpdf(dt) for c, dt in zip(cov, d))
    np.testing.assert_allclose(mse(true, runs), want_mse, rtol=1e-10)
    np.testing.assert_allclose(nll(true, runs), want_nll, rtol=1e-10)
    # The state error sees the ratio of motion to measurement noise, not the scale: START (both
    # 2.5x) gives the truth's error to 1e-4 (only the fixed initial covariance breaks the
    # invariance), a wrong ratio a larger one. The true-state NLL sees the scale: 2.5x too much
    # and 2.5x too little noise are both worse than the truth.
    m_true = float(mse(true, runs))
    assert abs(float(mse(START, runs)) / m_true - 1.0) < 1e-4
    skew = fitting.LocalizationNoise.from_sigmas(2.5 * TRUE_ODO, TRUE_RB / 2.5)
    assert float(mse(skew, runs)) > 1.05 * m_true
    low = fitting.LocalizationNoise.from_sigmas(TRUE_ODO / 2.5, TRUE_RB / 2.5)
    assert float(nll(true, runs)) < min(float(nll(START, runs)), float(nll(low, runs)))
