"""Particle-filter likelihood gradients (Ścibior & Wood 2021 score correction through
resampling): exact vs finite differences without resampling, unchanged forward pass, agreement
of the corrected estimator with the resampling-free one (and bias of plain stop-gradient), and
recovery of the bearing σ from 2x off with resampling on."""

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import fitting, sim

TRUE = np.log(np.array([0.1, 0.02]))  # default_landmark_config's [range, bearing] σ


def make_runs(num, steps, seed):
    cfg = dataclasses.replace(sim.default_landmark_config(), num_steps=steps)
    return jax.jit(jax.vmap(lambda k: sim.simulate(cfg, key=k)))(jr.split(jr.key(seed), num))


@pytest.fixture(scope="module")
def runs8():
    return make_runs(2, 8, seed=1)


def test_gradient_without_resampling_equals_finite_differences(runs8):
    runs, keys = runs8, jr.split(jr.key(2), 2)
    loss = lambda s: fitting.particle_nll(s, (runs, keys), num_particles=32, resample="never")
    p = jnp.log(jnp.array([0.2, 0.03]))
    g = jax.jit(jax.grad(loss))(p)
    f = jax.jit(loss)
    eps = 1e-6
    fd = [(f(p.at[k].add(eps)) - f(p.at[k].add(-eps))) / (2 * eps) for k in range(2)]
    np.testing.assert_allclose(g, np.array(fd), rtol=1e-6, atol=1e-6)


def test_bad_arguments_are_rejected(runs8):
    run = jax.tree_util.tree_map(lambda a: a[0], runs8)
    with pytest.raises(ValueError, match="resample"):
        fitting.particle_log_likelihood(jnp.asarray(TRUE), run, key=jr.key(0), resample="x")
    with pytest.raises(ValueError, match="log_sigma_measurement"):
        fitting.particle_log_likelihood(jnp.zeros(3), run, key=jr.key(0))


@pytest.mark.slow
def test_corrected_gradient_agrees_with_importance_sampling_and_stop_gradient_is_biased():
    """200 seeds, 8 steps. Reference: sequential importance sampling (no resampling, 256
    particles), whose ∇Ẑ is unbiased for ∇Z trivially. Both the resampled estimators (64
    particles, every step) are compared through the ratio estimator Σ_s ∇Ẑ_s / Σ_s Ẑ_s of ∇ log Z.
    The forward values with and without the correction are identical."""
    run = jax.tree_util.tree_map(lambda a: a[0], make_runs(1, 8, seed=3))
    keys = jr.split(jr.key(4), 200)
    p = jnp.log(jnp.array([0.15, 0.02]))

    def batch(resample, correction, n):
        def one(k):
            f = lambda s: (
                fitting.particle_log_likelihood(
                    s, run, key=k, num_particles=n, resample=resample, correction=correction
                ).log_likelihood
            )
            return jax.value_and_grad(f)(p)

        v, g = jax.jit(jax.vmap(one))(keys)
        w = jnp.exp(v - jnp.max(v))
        w = w / jnp.sum(w)
        est = jnp.sum(w[:, None] * g, 0)
        se = jnp.sqrt(jnp.sum(w[:, None] ** 2 * (g - est[None, :]) ** 2, 0))
        return v, np.asarray(est), np.asarray(se)

    _, ref, ref_se = batch("never", True, 256)
    v1, cor, cor_se = batch("always", True, 64)
    v0, raw, raw_se = batch("always", False, 64)
    np.testing.assert_array_equal(v0, v1)  # the correction does not change the forward pass
    tol = 4 * np.sqrt(ref_se**2 + cor_se**2)
    assert np.all(np.abs(cor - ref) < tol), (cor, ref, tol)
    # plain stop-gradient resampling drops the ancestors' score: visibly biased in the bearing σ
    assert abs(raw[1] - ref[1]) > 4 * np.sqrt(ref_se[1] ** 2 + raw_se[1] ** 2), (raw, ref)


@pytest.mark.slow
def test_fit_recovers_bearing_sigma_with_resampling():
    """NLL = −Σ log Ẑ over 8 runs x 40 steps, 64 particles resampled every step, fixed keys;
    Adam (lr 0.1, 40 steps) on log σ_bearing from 2x too large (range σ held at its truth)."""
    runs, keys = make_runs(8, 40, seed=10), jr.split(jr.key(11), 8)
    lsr = jnp.asarray(TRUE[0])

    def loss(lb, data):
        s = jnp.stack([lsr, lb])
        return fitting.particle_nll(s, data, num_particles=64, resample="always") / 320.0

    res = jax.jit(lambda p, d: fitting.gradient_descent(loss, p, d, steps=40, learning_rate=0.1))(
        jnp.log(0.04), (runs, keys)
    )
    assert float(res.final_loss) < float(res.initial_loss)
    sigma_b = float(jnp.exp(res.params))
    assert abs(sigma_b / 0.02 - 1.0) < 0.15, sigma_b
