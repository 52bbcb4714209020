"""Fitting grid FastSLAM's likelihood-field σ_hit through the filter (jaxslam.fitting.fastslam_*).

One simulated laser run (30 scans of the room, 31 beams, range σ 0.05 m, a 0.01 rad/step heading
bias on the odometry), 8 particles, 10 cm cells. Checked: the pathwise gradient (stop-gradient
resampling) against central differences; the score correction leaves the forward values alone;
the filter tracks where odometry drifts (the check before any fit); and gradient descent from 3x
off lands near the σ_hit that the same sensor model gets from the true poses (each scan scored
against the map of the scans before it, all at the true poses; a NumPy grid search over σ).
"""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import fastslam, fitting, geometry, grid, sim

SIGMA = 0.05  # simulated range noise, m
T = 30
N = 8
SPEC = grid.GridSpec(origin=np.array([-0.5, -0.5]), resolution=0.1, shape=(90, 110))


@pytest.fixture(scope="module")
def case():
    cfg = dataclasses.replace(sim.default_laser_config(), num_steps=T, n_beams=31)
    cfg = eqx.tree_at(lambda c: c.range_sigma, cfg, jnp.asarray(SIGMA))
    run = sim.simulate_laser_run(cfg, key=jr.key(1))
    # odometry that drifts: the filter has to match scans to stay on the path
    run = eqx.tree_at(lambda r: r.odometry, run, run.odometry + jnp.array([[0.0, 0.0, 0.01]]))
    params = fastslam.FastSlamParams(
        spec=SPEC,
        angles=run.beam_angles,
        odometry_cov=run.odometry_cov,
        mapping=grid.MappingParams(max_range=run.max_range),
        likelihood=grid.LikelihoodFieldParams(sigma_hit=0.1, max_range=run.max_range),
        num_iterations=8,
        match_range=8.0,
        max_distance=1.0,
        match_step=(0.05, 0.05, 0.05),
        scorer="field",
        likelihood_scale=0.1,
    )
    return run, params


def _value_and_grad(run, params):
    p0 = fastslam.init_particles(N, run.poses[0], SPEC, T)

    def f(ls):
        res = fitting.fastslam_log_likelihood(
            ls, p0, run.odometry, run.scans, key=jr.key(0), params=params
        )
        return res.log_likelihood, res

    return jax.jit(jax.value_and_grad(f, has_aux=True))


def test_bad_arguments_are_rejected(case):
    run, params = case
    p0 = fastslam.init_particles(2, run.poses[0], SPEC, T)
    kernel = dataclasses.replace(params, scorer="kernel")
    with pytest.raises(ValueError, match="scorer"):
        fitting.fastslam_log_likelihood(
            jnp.log(0.1), p0, run.odometry, run.scans, key=jr.key(0), params=kernel
        )
    with pytest.raises(ValueError, match="log_sigma_hit"):
        fitting.fastslam_log_likelihood(
            jnp.zeros(2), p0, run.odometry, run.scans, key=jr.key(0), params=params
        )
    with pytest.raises(TypeError, match="params"):
        fitting.fastslam_nll(jnp.log(0.1), (run, jr.key(0)), params=None, num_particles=2)


@pytest.mark.slow
@pytest.mark.runtime_bound
def test_fastslam_sigma_hit_gradient_and_fit(case):
    run, params = case
    start = jnp.log(3 * SIGMA)

    # 1. The pathwise gradient (no score correction) equals central differences: the matched
    # poses, maps and resampling decisions are piecewise constant in σ_hit, and a step of 1e-6
    # in log σ crosses none of their jumps here.
    plain = dataclasses.replace(params, score_correction=False)
    vg = _value_and_grad(run, plain)
    at = jnp.log(1.2 * SIGMA)
    (_, res0), g0 = vg(at)
    h = 1e-6
    (vp, _), _ = vg(at + h)
    (vm, _), _ = vg(at - h)
    np.testing.assert_allclose(g0, (vp - vm) / (2 * h), rtol=1e-6)
    assert int(res0.num_resamples) > 0  # resampling happens, so the correction has work to do
    (v0, _), _ = vg(start)

    # 2. The filter works before we fit anything: with the drifting odometry, dead reckoning is
    # off by 0.45 m, the best particle by less than half that.
    def dead(x, u):
        x = geometry.compose(x, u)
        return x, x

    dr = jax.lax.scan(dead, run.poses[0], run.odometry)[1]
    err_dead = np.linalg.norm(np.asarray(dr[:, :2] - run.poses[1:, :2]), axis=1).max()
    err_slam = np.linalg.norm(np.asarray(res0.trajectory[:, :2] - run.poses[1:, :2]), axis=1)
    assert err_dead > 0.4
    assert err_slam.max() < 0.5 * err_dead

    # 3. The oracle: the σ_hit that maximises the same sensor model's likelihood at the true
    # poses, each scan scored against the map of the scans before it (built at the true poses),
    # as the filter scores it. No particles, matching or gradients: the endpoint distances come
    # from the grid code; the 1-D maximisation is a NumPy grid search.
    mapping, lf = params.mapping, params.likelihood

    def dist(m, xs):
        x, z = xs
        D = grid.distance_transform(m > 0, resolution=SPEC.resolution, max_distance=1.0)
        phi = x[2] + run.beam_angles
        e = x[None, :2] + z[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
        d = grid.lookup_distance(D, SPEC, e, 1.0)
        return grid.integrate_scan(m, SPEC, x, z, run.beam_angles, mapping), d

    m0 = jnp.zeros(SPEC.shape)
    d = np.asarray(jax.jit(lambda: jax.lax.scan(dist, m0, (run.poses[1:], run.scans))[1])())
    z = np.asarray(run.scans)
    z_hit, z_rand, r_max = (float(v) for v in (lf.z_hit, lf.z_rand, run.max_range))
    hit = z < r_max

    def loglik(sig):
        p = z_hit * np.exp(-0.5 * (d[hit] / sig) ** 2) / (sig * np.sqrt(2 * np.pi))
        return np.sum(np.log(p + z_rand / r_max))

    grid_sigma = np.exp(np.linspace(np.log(0.01), np.log(0.3), 2001))
    sigma_known = float(grid_sigma[np.argmax([loglik(sg) for sg in grid_sigma])])
    # the map's 10 cm cells blur the distances: the model's σ is above the range noise
    assert SIGMA < sigma_known < 2 * SIGMA

    # 4. Fit from 3x the range noise: Adam on −log Ẑ with the score-corrected gradient.
    runs = jax.tree_util.tree_map(lambda x: x[None], run)
    loss = functools.partial(fitting.fastslam_nll, params=params, num_particles=N)
    fit = jax.jit(
        lambda s: fitting.gradient_descent(
            loss, s, (runs, jr.key(0)[None]), steps=15, learning_rate=0.15
        )  # fmt: skip
    )(start)
    # the same forward values with and without the correction (and the same key)
    np.testing.assert_allclose(fit.initial_loss, -v0, rtol=1e-12)
    sigma_fit = float(np.exp(fit.params))
    assert float(fit.final_loss) < float(fit.initial_loss) - 15.0
    # The scan-matched poses fit the scans a little better than the true ones (the matcher
    # maximises the same likelihood), so the fitted σ sits a little below the oracle's: -10 %
    # here. The bound is 20 %; the start was +105 %.
    assert abs(sigma_fit / sigma_known - 1.0) < 0.2, (sigma_fit, sigma_known)
