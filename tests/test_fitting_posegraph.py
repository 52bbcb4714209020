"""Pose-graph noise fitting: scale invariance of the optimum, gradients through the solve vs
finite differences, the odometry/loop σ ratio by gradients through the solve, absolute σ's by the
true-pose likelihood (closed-form oracle: per-component RMS of the true-pose residuals)."""

import jax
import jax.flatten_util
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import fitting, geometry

SO = np.array([0.05, 0.05, 0.02])  # true odometry σ (m, m, rad)
SL = np.array([0.1, 0.1, 0.05])  # true loop-closure σ
TRUE = fitting.PoseGraphNoise.from_sigmas(SO, SL)


def make(num, seed, side=3, laps=2):
    f = lambda k: fitting.simulate_ring_graph(
        jnp.asarray(SO), jnp.asarray(SL), key=k, side=side, laps=laps
    )
    return jax.jit(jax.vmap(f))(jr.split(jr.key(seed), num))


@pytest.fixture(scope="module")
def small():
    return make(3, seed=7)


@pytest.fixture(scope="module")
def solve_one():
    return jax.jit(lambda d, n: fitting.solve_with_noise(d, n))


def test_simulator_structure_and_noise(small):
    d = jax.tree_util.tree_map(lambda a: a[0], small)
    n = 4 * 3
    assert d.true_poses.shape == (2 * n + 1, 3)
    assert int(jnp.sum(d.is_loop)) == n + 1 and int(jnp.sum(~d.is_loop)) == 2 * n
    # loop closures join the same place one lap apart
    gi, gj = (
        np.asarray(d.graph.i)[np.asarray(d.is_loop)],
        np.asarray(d.graph.j)[np.asarray(d.is_loop)],
    )
    np.testing.assert_array_equal(gj - gi, n)
    np.testing.assert_allclose(d.true_poses[gi], d.true_poses[gj], atol=1e-12)
    # the graph carries the true noise, and apply_noise(TRUE) reproduces it
    np.testing.assert_allclose(
        fitting.apply_noise(d, TRUE).sqrt_info, d.graph.sqrt_info, rtol=1e-12
    )
    np.testing.assert_allclose(d.poses0[0], d.true_poses[0])


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="laps"):
        fitting.simulate_ring_graph(jnp.asarray(SO), jnp.asarray(SL), key=jr.key(0), laps=1)
    with pytest.raises(ValueError, match="sigma_loop"):
        fitting.simulate_ring_graph(jnp.asarray(SO), jnp.ones(2), key=jr.key(0))


def test_scaling_every_information_does_not_move_the_optimum(small, solve_one):
    d = jax.tree_util.tree_map(lambda a: a[1], small)
    a = solve_one(d, TRUE)
    b = solve_one(d, TRUE.scaled(jnp.log(3.0)))  # every Ω divided by 9
    assert bool(a.converged) and bool(b.converged)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-8)
    np.testing.assert_allclose(b.final_error * 9.0, a.final_error, rtol=1e-8)
    # ...but the ratio does move it
    c = solve_one(d, TRUE.with_ratio(jnp.log(3.0)))
    assert float(jnp.max(jnp.abs(c.poses - a.poses))) > 1e-3


def test_gradient_through_the_solve_matches_finite_differences(small):
    loss = jax.jit(fitting.solved_pose_loss)
    p0 = TRUE.with_ratio(jnp.log(2.0))
    g = jax.jit(jax.grad(fitting.solved_pose_loss))(p0, small)
    flat, unravel = jax.flatten_util.ravel_pytree(p0)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    eps = 1e-5
    fd = np.array(
        [
            (loss(unravel(flat.at[k].add(eps)), small) - loss(unravel(flat.at[k].add(-eps)), small))
            / (2 * eps)
            for k in range(flat.size)
        ]
    )
    np.testing.assert_allclose(gflat, fd, rtol=1e-4, atol=1e-7)
    # scale invariance in the gradient: d loss / d (common log scale) = Σ of all six components = 0
    assert abs(float(jnp.sum(gflat))) < 1e-6 * float(jnp.sum(jnp.abs(gflat)))


@pytest.mark.slow
@pytest.mark.runtime_bound
def test_ratio_fit_through_the_solve_recovers_the_ratio():
    """Loss: mean squared position error of the solved poses over 128 seeded 33-pose graphs
    (seed 0); BFGS on log(σ_odometry/σ_loop) from 2.5x too large; gradients through the GN solve
    by optimistix's ImplicitAdjoint."""
    data = make(128, seed=0, side=4)
    loss = lambda lr, d: fitting.solved_pose_loss(TRUE.with_ratio(lr), d)
    res = jax.jit(lambda p, d: fitting.minimise(loss, p, d, rtol=1e-6, atol=1e-6, max_steps=30))(
        jnp.log(2.5), data
    )
    assert bool(res.converged) and float(res.final_loss) < float(res.initial_loss)
    ratio = float(jnp.exp(res.params))  # fitted / true ratio
    assert abs(ratio - 1.0) < 0.10, ratio


def true_pose_residuals(d):
    g = d.graph
    return jax.vmap(lambda a, b, z: geometry.log(geometry.between(z, geometry.between(a, b))))(
        d.true_poses[g.i], d.true_poses[g.j], g.z
    )


def test_true_pose_nll_fit_recovers_both_scales():
    data = make(16, seed=3, side=4)
    # float64 finite-difference check of the gradient (closed form: d/dlogσ = n − Σ r²/σ²)
    start = fitting.PoseGraphNoise.from_sigmas(2.5 * SO, SL / 2.5)
    g = jax.jit(jax.grad(fitting.true_pose_nll))(start, data)
    r = jax.vmap(true_pose_residuals)(data)
    loop = np.asarray(data.is_loop)
    r, so0, sl0 = np.asarray(r), 2.5 * SO, SL / 2.5
    odo_r, loop_r = r[~loop], r[loop]
    np.testing.assert_allclose(
        g.log_sigma_odometry, odo_r.shape[0] - np.sum(odo_r**2, 0) / so0**2, rtol=1e-9
    )
    np.testing.assert_allclose(
        g.log_sigma_loop, loop_r.shape[0] - np.sum(loop_r**2, 0) / sl0**2, rtol=1e-9
    )
    res = jax.jit(lambda p, d: fitting.minimise(fitting.true_pose_nll, p, d))(start, data)
    assert bool(res.converged)
    fo, fl = np.exp(res.params.log_sigma_odometry), np.exp(res.params.log_sigma_loop)
    # the closed-form maximiser (numpy, independent of the library's loss) ...
    np.testing.assert_allclose(fo, np.sqrt(np.mean(odo_r**2, 0)), rtol=1e-5)
    np.testing.assert_allclose(fl, np.sqrt(np.mean(loop_r**2, 0)), rtol=1e-5)
    # ... and the truth: 16 graphs x 64 odometry / 17 loop edges
    np.testing.assert_allclose(fo, SO, rtol=0.10)
    np.testing.assert_allclose(fl, SL, rtol=0.10)
