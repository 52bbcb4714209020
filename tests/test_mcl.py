"""jaxslam.localization MCL: initialisation, estimate, resampling rule, augmented injection,
global localization and tracking in a simulated occupancy world, vmap over runs, beam model."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from jaxtyping import TypeCheckError

from jaxslam import grid, localization as loc, sim

RES = 0.1
# the walls lie on integer coordinates: with half a cell more padding they run through cell
# centres (one cell thick, z* within ±RES/2) instead of along cell boundaries, where the raster
# marks both sides (two cells thick, z* short by up to one cell)
PAD = 0.55
SPEC = grid.GridSpec(
    origin=jnp.asarray([-PAD, -PAD]),
    resolution=RES,
    shape=(round((8 + 2 * PAD) / RES), round((10 + 2 * PAD) / RES)),
)
# The default room is nearly symmetric under a 180° turn of its west part about (3, 4) (plain MCL
# with 1000 particles converged to that mirror pose in 5 of 8 seeds): three extra walls break it.
EXTRA_WALLS = np.array(
    [[[4.5, 0.0], [4.5, 0.6]], [[0.0, 3.2], [0.8, 4.0]], [[9.3, 8.0], [10.0, 7.3]]]
)
NUM_PARTICLES = 1000
STRIDE = 2  # 31 of the 61 beams
ODO_COV = np.diag([0.02, 0.02, 0.01]) ** 2


def _distance_to_walls(points, walls):
    a, b = walls[None, :, 0], walls[None, :, 1]
    p = points[:, None]
    t = np.clip(np.sum((p - a) * (b - a), -1) / np.sum((b - a) ** 2, -1), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1), axis=1)


def _errors(means, poses):
    e = np.hypot(*(np.asarray(means)[..., :2] - np.asarray(poses)[..., :2]).T[:2])
    d = np.asarray(means)[..., 2] - np.asarray(poses)[..., 2]
    return e.T, np.degrees(np.abs((d + np.pi) % (2 * np.pi) - np.pi))


@pytest.fixture(scope="module")
def world():
    cfg = sim.default_laser_config()
    walls = jnp.concatenate([cfg.walls, jnp.asarray(EXTRA_WALLS)])
    cfg = dataclasses.replace(cfg, walls=walls)

    @jax.jit
    def build(key):
        run = sim.simulate_laser_run(cfg, key=key)
        occ = sim.rasterize_walls(walls, resolution=RES, origin=SPEC.origin, shape=SPEC.shape)
        return run, occ

    run, occ = build(jr.PRNGKey(0))
    # the path keeps clear of the extra walls (the vehicle steers by waypoints only)
    assert _distance_to_walls(np.asarray(run.poses[:, :2]), EXTRA_WALLS).min() > 0.3
    rows, cols = np.meshgrid(np.arange(SPEC.shape[0]), np.arange(SPEC.shape[1]), indexing="ij")
    cx = -PAD + (cols + 0.5) * RES
    cy = -PAD + (rows + 0.5) * RES
    inside = (cx > 0) & (cx < 10) & (cy > 0) & (cy < 8)
    m = loc.make_mcl_map(occ, SPEC, free=jnp.asarray(inside) & ~occ, max_distance=1.0)
    params = loc.MclParams(
        angles=run.beam_angles[::STRIDE],
        odometry_cov=ODO_COV,
        model=grid.LikelihoodFieldParams(
            sigma_hit=0.3, z_hit=0.9, z_rand=0.1, z_max=0.05, max_range=8.0
        ),
        likelihood_scale=0.2,
        augmented=True,
        alpha_slow=0.05,  # Thrun's 0.001 recovers too slowly for a 200-step run
    )
    return run, m, params


@pytest.fixture(scope="module")
def runs(world):
    """A global-localization run and a tracking run, same shapes: one compilation."""
    run, m, params = world
    g0 = loc.uniform_particles(m, NUM_PARTICLES, key=jr.PRNGKey(11))
    t0 = loc.gaussian_particles(
        run.poses[0], np.diag([0.05, 0.05, 0.02]) ** 2, NUM_PARTICLES, key=jr.PRNGKey(12)
    )
    keys = jnp.stack([jr.PRNGKey(21), jr.PRNGKey(22)])
    odo, scans = run.odometry, run.scans[:, ::STRIDE]
    # tracking is fed much noisier odometry than the simulator's: the filter's Q per step
    noise = np.random.default_rng(13).normal(size=odo.shape) * np.sqrt(np.diag(ODO_COV))[None]
    odo_noisy = jnp.asarray(np.asarray(odo) + noise)
    out_g = loc.mcl_run(g0, odo, scans, key=keys[0], known_map=m, params=params)
    # tracking needs no tempering: a sharper model (array fields only, so no recompilation)
    p_track = eqx.tree_at(
        lambda q: (q.likelihood_scale, q.model.sigma_hit),
        params,
        (jnp.asarray(1.0, params.angles.dtype), jnp.asarray(0.15, params.angles.dtype)),
    )
    out_t = loc.mcl_run(t0, odo_noisy, scans, key=keys[1], known_map=m, params=p_track)
    return (g0, t0, keys, odo_noisy, p_track), out_g, out_t


def test_global_localization_converges(world, runs):
    """Measured with this configuration (N = 1000, 31 beams, likelihood field sigma 0.3
    tempered by 0.2, augmented MCL with alpha_slow 0.05 / alpha_fast 0.1), 8 filter seeds each:
    simulation seed 0, 8/8 within 0.2 m / 5° from step 64 at the latest to the end; seed 3,
    8/8 from step 71. Final error 1-4 cm, < 1°. With Thrun's alpha_slow = 0.001, seed 3 gave
    7/8 in 200 steps; without augmentation only 3/8 (seed 0) converged, the other 5 stayed in
    the 180°-turned mode; in the plain default room (no extra walls) augmented MCL
    (alpha_slow 0.001) gave 7/8.
    """
    run, _, _ = world
    _, out, _ = runs
    e, dth = _errors(out.means, run.poses[1:])
    assert e[0] > 0.5  # it really started lost
    ok = (e < 0.2) & (dth < 5.0)
    last_bad = int(np.nonzero(~ok)[0].max()) if (~ok).any() else -1
    assert last_bad < 150, (last_bad, e[-5:], dth[-5:])
    assert e[-50:].max() < 0.1 and dth[-50:].max() < 2.0
    assert np.all(np.isfinite(np.asarray(out.n_eff)))
    # the spread has collapsed onto the true pose
    assert np.sqrt(np.trace(np.asarray(out.covs[-1])[:2, :2])) < 0.2


def _dead_reckoning(x0, odo):
    x = np.array(x0, float)
    out = []
    for dx, dy, dth in np.asarray(odo):
        c, s = math.cos(x[2]), math.sin(x[2])
        x = np.array([x[0] + c * dx - s * dy, x[1] + s * dx + c * dy, x[2] + dth])
        out.append(x)
    return np.array(out)


def test_tracking_stays_close(world, runs):
    run, _, _ = world
    (_, _, _, odo_noisy, _), _, out = runs
    e, dth = _errors(out.means, run.poses[1:])
    assert e.max() < 0.15 and dth.max() < 3.0, (e.max(), dth.max())
    assert e.mean() < 0.05, e.mean()
    dr = _dead_reckoning(run.poses[0], odo_noisy)
    e_dr, _ = _errors(dr, run.poses[1:])
    assert e_dr.max() > 3 * e.max(), (e_dr.max(), e.max())  # it beats the odometry it is fed


@pytest.mark.slow
def test_vmap_over_runs_equals_single_runs(world, runs):
    run, m, params = world
    (g0, t0, keys, odo_noisy, p_track), out_g, out_t = runs
    stack = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), a, b)
    states = stack(g0, t0)
    odo = jnp.stack([run.odometry, odo_noisy])
    scans = run.scans[:, ::STRIDE]
    # params batched too: their array fields differ between the two runs
    batched = jax.vmap(
        lambda s, o, k, p: loc.mcl_run(s, o, scans, key=k, known_map=m, params=p),
    )(states, odo, keys, stack(params, p_track))
    for i, single in enumerate((out_g, out_t)):
        np.testing.assert_allclose(batched.means[i], single.means, atol=1e-9)
        np.testing.assert_array_equal(batched.resampled[i], single.resampled)


@pytest.mark.slow
def test_beam_model_tracking(world):
    run, m, params = world
    T, n = 40, 200
    p = eqx.tree_at(
        lambda q: q.model,
        params,
        grid.BeamModelParams(sigma_hit=0.1, z_hit=0.8, z_short=0.05, z_max=0.05, z_rand=0.1),
    )
    s0 = loc.gaussian_particles(
        run.poses[0], np.diag([0.05, 0.05, 0.02]) ** 2, n, key=jr.PRNGKey(3)
    )
    out = loc.mcl_run(
        s0, run.odometry[:T], run.scans[:T, ::STRIDE], key=jr.PRNGKey(4), known_map=m, params=p
    )
    e, dth = _errors(out.means, run.poses[1 : T + 1])
    assert e.max() < 0.1 and dth.max() < 3.0, (e.max(), dth.max())


# --------------------------------------------------------------------------------------------
# pieces
# --------------------------------------------------------------------------------------------


def test_uniform_particles_cover_the_free_cells(world):
    _, m, _ = world
    n = 20_000
    s = jax.jit(lambda k: loc.uniform_particles(m, n, key=k))(jr.PRNGKey(5))
    p = np.asarray(s.poses)
    col = np.floor((p[:, 0] + PAD) / RES).astype(int)
    row = np.floor((p[:, 1] + PAD) / RES).astype(int)
    assert np.asarray(m.free)[row, col].all()
    free = np.asarray(m.free)
    cols = np.arange(SPEC.shape[1])
    east = free[:, -PAD + (cols + 0.5) * RES > 6.0].sum() / free.sum()
    frac = np.mean(p[:, 0] > 6.0)
    assert abs(frac - east) < 4 * math.sqrt(east * (1 - east) / n)
    assert np.all((p[:, 2] >= -np.pi) & (p[:, 2] <= np.pi))
    assert abs(np.mean(np.cos(p[:, 2]))) < 0.03 and abs(np.mean(np.sin(p[:, 2]))) < 0.03
    np.testing.assert_allclose(np.exp(np.asarray(s.log_weights)).sum(), 1.0)


def test_gaussian_particles_and_estimate():
    mean = np.array([1.0, -2.0, 3.1])  # near +pi: the estimate must wrap
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])
    s = jax.jit(lambda k: loc.gaussian_particles(mean, cov, 40_000, key=k))(jr.PRNGKey(6))
    p = np.asarray(s.poses)
    assert np.all(np.abs(p[:, 2]) <= np.pi)
    estimate = jax.jit(loc.mcl_estimate)
    m, c = (np.asarray(v) for v in estimate(s))
    # NumPy oracle: circular mean and wrapped deviations
    th = math.atan2(np.sin(p[:, 2]).mean(), np.cos(p[:, 2]).mean())
    d = p - np.array([p[:, 0].mean(), p[:, 1].mean(), th])
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(m, [p[:, 0].mean(), p[:, 1].mean(), th], atol=1e-12)
    np.testing.assert_allclose(c, d.T @ d / len(p), atol=1e-12)
    np.testing.assert_allclose(m, mean, atol=0.01)
    np.testing.assert_allclose(c, cov, atol=0.004)
    # weights matter: all the weight on one particle gives that particle and zero spread
    lw = jnp.asarray(np.where(np.arange(len(p)) == 7, 0.0, -np.inf))
    m1, c1 = estimate(loc.MclState(s.poses, lw, s.log_w_slow, s.log_w_fast, s.num_resamples))
    np.testing.assert_allclose(np.asarray(m1), p[7], atol=1e-12)
    np.testing.assert_allclose(np.asarray(c1), 0.0, atol=1e-12)


def test_resampling_rule_and_injection(world):
    run, m, params = world
    n = 400
    step = eqx.filter_jit(eqx.debug.assert_max_traces(loc.mcl_step, max_traces=1))
    p0 = eqx.tree_at(
        lambda q: (q.likelihood_scale, q.odometry_cov),
        params,
        (jnp.zeros((), params.angles.dtype), jnp.zeros((3, 3), params.angles.dtype)),
    )
    s = loc.uniform_particles(m, n, key=jr.PRNGKey(8))
    u, z = jnp.zeros(3), run.scans[0, ::STRIDE]
    # uniform weights, a flat likelihood: N_eff = N, no resampling, weights unchanged
    s1, info = step(s, u, z, key=jr.PRNGKey(9), known_map=m, params=p0)
    assert not bool(info.resampled) and float(info.n_eff) == pytest.approx(n)
    np.testing.assert_allclose(s1.poses, s.poses)
    assert int(s1.num_resamples) == 0
    # skewed weights, N_eff < N/2: systematic resampling, uniform weights afterwards
    lw = jnp.where(jnp.arange(n) < 100, 0.0, -jnp.inf).astype(s.log_weights.dtype)
    skew = dataclasses.replace(s, log_weights=lw - jax.nn.logsumexp(lw))
    s2, info = step(skew, u, z, key=jr.PRNGKey(9), known_map=m, params=p0)
    assert bool(info.resampled) and float(info.n_eff) == pytest.approx(100)
    assert int(s2.num_resamples) == 1
    np.testing.assert_allclose(np.asarray(s2.log_weights), -math.log(n))
    kept = np.asarray(s.poses)[:100]
    idx = [np.flatnonzero(np.all(kept == q, axis=1)) for q in np.asarray(s2.poses)]
    counts = np.bincount([int(i[0]) for i in idx], minlength=100)
    assert all(len(i) == 1 for i in idx) and counts.min() == counts.max() == 4  # exactly N w_j
    # augmented MCL: w_fast well below w_slow -> inject with p = max(0, 1 - w_fast' / w_slow')
    f64 = s.poses.dtype  # same dtypes, no weak types: the jitted step is traced once
    lost = dataclasses.replace(
        s, log_w_slow=jnp.asarray(0.0, f64), log_w_fast=jnp.asarray(math.log(0.2), f64)
    )
    s3, info = step(lost, u, z, key=jr.PRNGKey(10), known_map=m, params=p0)
    ev = float(info.log_evidence)
    assert ev == pytest.approx(0.0, abs=1e-12)  # flat likelihood, all particles on free cells
    w_fast = 0.9 * 0.2 + 0.1 * math.exp(ev)
    w_slow = 0.95 * 1.0 + 0.05 * math.exp(ev)
    assert float(info.inject_prob) == pytest.approx(1 - w_fast / w_slow, rel=1e-9)
    assert bool(info.resampled)
    old = np.asarray(s.poses)
    new = np.asarray(s3.poses)
    replaced = np.mean([not np.any(np.all(old == q, axis=1)) for q in new])
    assert abs(replaced - (1 - w_fast / w_slow)) < 0.1


def test_bad_input(world):
    run, m, params = world
    s = loc.MclState(
        poses=jnp.zeros((8, 3)),
        log_weights=jnp.asarray(np.full(8, -math.log(8))),
        log_w_slow=jnp.asarray(-np.inf),
        log_w_fast=jnp.asarray(-np.inf),
        num_resamples=jnp.asarray(0, jnp.int32),
    )
    scans = np.array(run.scans[:3, ::STRIDE])
    scans[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"scans\[1, 4\]"):
        loc.mcl_run(s, run.odometry[:3], scans, key=jr.PRNGKey(0), known_map=m, params=params)
    with pytest.raises((ValueError, TypeCheckError), match="odometry must have shape|'odometry'"):
        loc.mcl_run(s, run.odometry[:2], scans, key=jr.PRNGKey(0), known_map=m, params=params)
    with pytest.raises(ValueError, match="scans must have shape"):
        loc.mcl_run(
            s, run.odometry[:3], scans[:, :-1], key=jr.PRNGKey(0), known_map=m, params=params
        )
    with pytest.raises((ValueError, TypeCheckError), match="model must be|'model'"):
        loc.MclParams(angles=params.angles, odometry_cov=ODO_COV, model=grid.MappingParams())
    with pytest.raises(ValueError, match="alpha_slow"):
        loc.MclParams(angles=params.angles, odometry_cov=ODO_COV, alpha_slow=0.5, alpha_fast=0.1)
    with pytest.raises(ValueError, match="odometry_cov"):
        loc.MclParams(angles=params.angles, odometry_cov=-np.eye(3))
    with pytest.raises(ValueError, match="free must be True"):
        loc.make_mcl_map(m.occupied, SPEC, free=jnp.zeros(SPEC.shape, bool))
    with pytest.raises(ValueError, match="occupied must be a boolean"):
        loc.make_mcl_map(m.occupied[:-1], SPEC)
    with pytest.raises(ValueError, match="num_particles"):
        loc.uniform_particles(m, 0, key=jr.PRNGKey(0))
    with pytest.raises(ValueError, match="cov"):
        loc.gaussian_particles(run.poses[0], -np.eye(3), 4, key=jr.PRNGKey(0))
