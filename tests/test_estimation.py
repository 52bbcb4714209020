"""Robust recursive mean / variance: numpy oracles, the rejection rule, outliers, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError
from scipy.stats import norm

from jaxslam import estimation


def test_recursion_equals_numpy_population_variance_on_clean_data():
    x = np.random.default_rng(0).normal(5.0, 0.3, 200)
    t = estimation.robust_mean_var(jnp.asarray(x), p_reject=0.0)
    assert bool(t.accepted.all())
    n = np.arange(1, 201)
    np.testing.assert_allclose(t.mean, np.cumsum(x) / n, rtol=1e-12)
    prefix_var = np.array([np.var(x[:k]) for k in n])  # ddof = 0
    np.testing.assert_allclose(t.var, prefix_var, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(t.count, n)
    final = estimation.RunningStats(count=t.count[-1], mean=t.mean[-1], var=t.var[-1])
    np.testing.assert_allclose(final.sample_var, np.var(x, ddof=1), rtol=1e-9)


def test_two_samples_by_hand():
    # [0, 1]: x(2) = 0.5 and σ²(2) = 1/2·0 + (1 − 0.5)²/(2 − 1) = 0.25 = np.var([0, 1]); the
    # variant with /i instead of /(i − 1) would give 0.125 (neither ddof 0 nor ddof 1)
    t = estimation.robust_mean_var(jnp.array([0.0, 1.0]), p_reject=0.0)
    np.testing.assert_allclose(t.mean, [0.0, 0.5])
    np.testing.assert_allclose(t.var, [0.0, 0.25])


def sequential_oracle(x, p_reject, min_samples):
    """Batch numpy mean/var of the accepted samples so far and scipy's normal tail."""
    acc = []
    flags = []
    for r in x:
        if len(acc) >= min_samples:
            m, s = np.mean(acc), np.std(acc)
            p = 2 * norm.sf(abs(r - m) / s)
            ok = p >= p_reject
        else:
            ok = True
        flags.append(ok)
        if ok:
            acc.append(r)
    return np.array(flags), np.array(acc)


def test_rejection_rule_matches_oracle_and_numpy_on_accepted(getkey):
    x = 10.0 + 0.1 * np.asarray(jax.random.normal(getkey(), (300,)))
    x[50::37] += 3.0  # a few outliers
    t = estimation.robust_mean_var(jnp.asarray(x), p_reject=0.01, min_samples=10)
    flags, acc = sequential_oracle(x, 0.01, 10)
    np.testing.assert_array_equal(t.accepted, flags)
    assert not flags[50::37].any()
    np.testing.assert_allclose(t.mean[-1], np.mean(acc), rtol=1e-12)
    np.testing.assert_allclose(t.var[-1], np.var(acc), rtol=1e-9)
    # rejected samples have p < 1 %, accepted ones p ≥ 1 % (gate active after 10 samples)
    p = np.asarray(t.p_value)
    assert np.all(p[~flags] < 0.01) and np.all(p[flags] >= 0.01) and np.all(p[:10] == 1)


def test_gross_outliers_robust_vs_naive(getkey):
    # 1D range series: truth 4.0 m, σ = 0.05 m, 10 % gross outliers (multipath / max-range
    # returns) uniform in [6, 20] m. The naive mean is biased by ~0.1 · 9 = 0.9 m; the robust
    # estimate must stay within 0.05 m (≈ 14 standard errors). σ is the spread of the accepted
    # samples, which keeps any early outlier accepted before the gate tightened (no forgetting):
    # it must be far below the naive spread, and equal numpy's on the accepted samples.
    n = 1000
    k1, k2, k3 = jax.random.split(getkey(), 3)
    clean = 4.0 + 0.05 * jax.random.normal(k1, (n,))
    bad = jax.random.uniform(k2, (n,)) < 0.1
    outl = jax.random.uniform(k3, (n,), minval=6.0, maxval=20.0)
    r = jnp.where(bad, outl, clean)
    t = jax.jit(lambda s: estimation.robust_mean_var(s, p_reject=0.01, min_samples=10))(r)
    naive = float(jnp.mean(r))
    assert abs(naive - 4.0) > 0.5
    assert abs(float(t.mean[-1]) - 4.0) < 0.05
    assert float(jnp.sqrt(t.var[-1])) < 0.2 < 0.1 * float(jnp.std(r))
    np.testing.assert_allclose(t.var[-1], np.var(np.asarray(r)[np.asarray(t.accepted)]), rtol=1e-9)
    # nearly all outliers rejected, nearly all inliers kept
    acc = np.asarray(t.accepted)
    b = np.asarray(bad)
    assert acc[b].mean() < 0.05 and acc[~b].mean() > 0.95


def test_valid_mask_vmap_and_float32():
    x = jnp.array([1.0, 2.0, 100.0, 3.0, 4.0])
    valid = jnp.array([True, True, False, True, True])
    t = estimation.robust_mean_var(x, p_reject=0.0, valid=valid)
    np.testing.assert_allclose(t.mean[-1], 2.5)
    np.testing.assert_allclose(t.var[-1], np.var([1.0, 2.0, 3.0, 4.0]))
    assert not bool(t.accepted[2])
    batch = jax.vmap(lambda s: estimation.robust_mean_var(s, p_reject=0.0).mean[-1])(
        jnp.stack([x, 2 * x])
    )
    np.testing.assert_allclose(batch, [np.mean(x), 2 * np.mean(x)], rtol=1e-12)
    t32 = estimation.robust_mean_var(x.astype(jnp.float32), p_reject=0.0)
    assert t32.mean.dtype == jnp.float32
    np.testing.assert_allclose(t32.var[-1], np.var(np.asarray(x)), rtol=1e-5)
    # one on-line step from the empty state
    s, acc, p = estimation.update_stats(estimation.init_stats(), jnp.asarray(3.0))
    assert bool(acc) and float(s.mean) == 3.0 and float(s.var) == 0.0 and float(p) == 1.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="p_reject"):
        estimation.robust_mean_var(jnp.ones(5), p_reject=1.5)
    with pytest.raises(ValueError, match="min_samples"):
        estimation.robust_mean_var(jnp.ones(5), min_samples=1)
    with pytest.raises((ValueError, TypeCheckError), match="samples must have shape|'samples'"):
        estimation.robust_mean_var(jnp.ones((5, 2)))
    with pytest.raises((ValueError, TypeCheckError), match="valid must be a boolean|'valid'"):
        estimation.robust_mean_var(jnp.ones(5), valid=jnp.ones(5))
    with pytest.raises((ValueError, TypeCheckError), match="sample must be a scalar|'sample'"):
        estimation.update_stats(estimation.init_stats(), jnp.ones(2))


def test_gradient_of_recursive_variance_matches_closed_form():
    # d np.var(x) / d x_k = 2 (x_k − mean) / n, through the lax.scan recursion
    x = jnp.array([1.0, 2.0, 4.0, -0.5, 3.0])
    g = jax.grad(lambda s: estimation.robust_mean_var(s, p_reject=0.0).var[-1])(x)
    np.testing.assert_allclose(g, 2 * (x - jnp.mean(x)) / x.size, rtol=1e-10)
