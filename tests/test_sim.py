"""jaxslam.sim landmark simulator: closed-form trajectories, noise statistics, masks, ids, batching.

Statistical tolerances: with n independent Gaussian samples, a sample mean has standard error
sigma / sqrt(n) and a sample covariance entry S_ij has standard error
sqrt((S_ii S_jj + S_ij^2) / n); every check allows 5 standard errors (a false alarm about 6e-7 per
entry), and the keys are fixed, so the tests are deterministic.
"""

import dataclasses

import gtsam
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import models, sim

# ------------------------------------------------------------- shared small scenario, jitted once
SMALL = dataclasses.replace(sim.default_landmark_config(), num_steps=40)


@jax.jit
def _simulate_batch(keys):
    return jax.vmap(lambda k: sim.simulate(SMALL, key=k))(keys)


@pytest.fixture(scope="module")
def batch():
    """Three runs of the small scenario (vmap over keys), computed once."""
    keys = jr.split(jr.key(42), 3)
    return keys, _simulate_batch(keys)


def _cov_within(samples: np.ndarray, cov: np.ndarray, k: float = 5.0) -> None:
    """Sample mean ~ 0 and sample covariance ~ cov, each entry within k standard errors."""
    n = samples.shape[0]
    mean = samples.mean(axis=0)
    se_mean = np.sqrt(np.diag(cov) / n)
    np.testing.assert_array_less(np.abs(mean), k * se_mean)
    S = samples.T @ samples / n  # the mean is known to be 0
    se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov**2) / n)
    assert np.all(np.abs(S - cov) <= k * se), (S, cov, se)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- trajectories: closed forms
def test_straight_line_ends_at_v_times_t():
    v, dt, T = 1.5, 0.1, 50
    controls = jnp.tile(jnp.array([v, 0.0, dt]), (T, 1))
    poses = sim.integrate_velocity(jnp.array([1.0, 2.0, 0.0]), controls)
    assert poses.shape == (T + 1, 3)
    np.testing.assert_allclose(poses[-1], [1.0 + v * T * dt, 2.0, 0.0], atol=1e-12)
    # the waypoint follower on a straight route: a far waypoint dead ahead
    traj = sim.follow_waypoints(
        jnp.zeros(3), jnp.array([[100.0, 0.0]]), speed=v, dt=dt, max_turn_rate=1.0,
        waypoint_radius=0.5, num_steps=T,
    )  # fmt: skip
    np.testing.assert_allclose(traj.poses[:, 0], v * dt * np.arange(T + 1), atol=1e-12)
    np.testing.assert_allclose(traj.poses[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.increments, np.tile([v * dt, 0.0, 0.0], (T, 1)), atol=1e-12)
    np.testing.assert_allclose(traj.controls, np.tile([v, 0.0, dt], (T, 1)), atol=1e-15)


def test_circle_with_constant_turn_rate_returns_to_start():
    v, T, dt = 2.0, 64, 0.05
    omega = 2 * np.pi / (T * dt)
    r = v / omega
    controls = jnp.tile(jnp.array([v, omega, dt]), (T, 1))
    poses = np.asarray(sim.integrate_velocity(jnp.array([0.0, 0.0, 0.0]), controls))
    np.testing.assert_allclose(poses[-1, :2], [0.0, 0.0], atol=1e-10)
    assert abs(wrap(poses[-1, 2])) < 1e-10
    # every pose on the circle of radius r centred at (0, r), heading tangent: closed form
    t = np.arange(T + 1) * dt
    np.testing.assert_allclose(poses[:, 0], r * np.sin(omega * t), atol=1e-10)
    np.testing.assert_allclose(poses[:, 1], r * (1 - np.cos(omega * t)), atol=1e-10)
    np.testing.assert_allclose(wrap(poses[:, 2] - omega * t), 0.0, atol=1e-10)


def test_increments_recompose_to_poses_gtsam(batch):
    _, runs = batch
    poses, inc = np.asarray(runs.poses[0]), np.asarray(runs.increments[0])
    for t in range(0, inc.shape[0], 7):
        P = gtsam.Pose2(*poses[t]).compose(gtsam.Pose2(*inc[t]))
        np.testing.assert_allclose([P.x(), P.y()], poses[t + 1, :2], atol=1e-12)
        assert abs(wrap(P.theta() - poses[t + 1, 2])) < 1e-12


def test_waypoints_visited_in_order_and_non_loop_stops():
    wps = jnp.array([[5.0, 0.0], [5.0, 5.0], [0.0, 5.0]])
    kw = dict(speed=1.0, dt=0.1, max_turn_rate=2.0, waypoint_radius=0.3, num_steps=250)
    traj = sim.follow_waypoints(jnp.zeros(3), wps, loop=False, **kw)
    poses, ctrl, idx = (
        np.asarray(traj.poses),
        np.asarray(traj.controls),
        np.asarray(traj.waypoint_index),
    )
    # ~15.5 m of route at 1 m/s: finished well before 25 s, then standing still at the last waypoint
    fin = np.asarray(traj.finished)
    assert fin[-1] and not fin[0]
    first = int(np.argmax(fin))
    assert np.all(fin[first:]) and not np.any(fin[:first])
    np.testing.assert_allclose(ctrl[first:, :2], 0.0)
    np.testing.assert_allclose(ctrl[:first, 0], 1.0)
    assert np.all(np.abs(ctrl[:, 1]) <= 2.0 + 1e-12)
    assert np.linalg.norm(poses[-1, :2] - np.asarray(wps[-1])) < 0.3
    assert np.all(poses[first:] == poses[-1])
    # targets are visited in order 0, 1, 2 and each was reached within the radius
    assert np.all(np.diff(idx) >= 0) and idx[0] == 0 and idx[-1] == 2
    for k, wp in enumerate(np.asarray(wps)):
        assert np.min(np.linalg.norm(poses[:, :2] - wp, axis=1)) < 0.3, k
    # with loop=True the index wraps back to 0 after the last waypoint
    looped = sim.follow_waypoints(jnp.zeros(3), wps, loop=True, **kw)
    li = np.asarray(looped.waypoint_index)
    assert np.any(li[np.argmax(li == 2) :] == 0)
    assert not np.any(np.asarray(looped.finished))


# ---------------------------------------------------------------- odometry noise statistics
def test_noisy_increments_statistics():
    inc = jnp.array([[0.3, 0.0, 0.05], [0.2, 0.01, -0.1]])
    Q = np.array(
        [[4e-4, 1e-4, 0.0], [1e-4, 1e-4, 2e-5], [0.0, 2e-5, 2.5e-5]]
    )  # correlated on purpose
    keys = jr.split(jr.key(1), 5000)
    noisy = jax.jit(jax.vmap(lambda k: sim.noisy_increments(inc, jnp.asarray(Q), key=k)))(keys)
    err = np.asarray(noisy - inc[None]).reshape(-1, 3)  # 10 000 samples
    _cov_within(err, Q)


# ---------------------------------------------------------------- observations
def test_observation_noise_statistics_correlated_R():
    lms = jnp.array([[3.0, 0.5], [2.0, -1.0], [-1.0, 4.0]])
    x = jnp.array([0.5, 0.2, 0.3])
    R = np.array([[0.04, 0.003], [0.003, 0.0009]])  # [range, bearing], correlated on purpose
    keys = jr.split(jr.key(3), 10000)
    obs = jax.jit(
        jax.vmap(
            lambda k: sim.observe_landmarks(
                x, lms, key=k, R=jnp.asarray(R), max_range=10.0, fov=2 * np.pi, max_obs=4
            )
        )
    )(keys)
    assert np.all(np.asarray(obs.valid[:, :3])) and not np.any(np.asarray(obs.valid[:, 3]))
    # independent oracle for the true measurement (numpy)
    d = np.asarray(lms) - np.asarray(x[:2])
    r_true = np.hypot(d[:, 0], d[:, 1])
    b_true = wrap(np.arctan2(d[:, 1], d[:, 0]) - 0.3)
    order = np.argsort(r_true)
    np.testing.assert_array_equal(np.asarray(obs.true_ids[0, :3]), order)
    z = np.asarray(obs.z)
    for slot, lm in enumerate(order):
        err = np.stack([z[:, slot, 0] - r_true[lm], wrap(z[:, slot, 1] - b_true[lm])], axis=-1)
        _cov_within(err, R)
    # the bearing is wrapped
    assert np.all(np.abs(z[:, :3, 1]) <= np.pi)


def test_negative_noisy_range_is_no_return():
    # a landmark 0.05 m away with σ_r = 0.1 m: about 31 % of draws would be negative ranges
    lms = jnp.array([[0.55, 0.2], [3.0, 0.2]])
    x = jnp.array([0.5, 0.2, 0.0])
    R = jnp.diag(jnp.array([0.01, 1e-4]))
    keys = jr.split(jr.key(4), 400)
    obs = jax.jit(  # jitted: an eager vmap dispatches (and compiles) op by op
        jax.vmap(
            lambda k: sim.observe_landmarks(
                x, lms, key=k, R=R, max_range=10.0, fov=2 * np.pi, max_obs=2
            )
        )
    )(keys)
    near = np.asarray(obs.valid[:, 0])
    assert 0.15 < 1.0 - near.mean() < 0.5  # those draws became padding …
    assert np.all(np.asarray(obs.z[:, :, 0]) >= 0.0)  # … and no negative range reaches a filter
    assert np.all(np.asarray(obs.z)[~near, 0] == 0.0)
    assert np.all(np.asarray(obs.valid[:, 1]))  # the far landmark is unaffected


def _visible_oracle(pose, lms, max_range, fov):
    d = lms - pose[:2]
    r = np.hypot(d[:, 0], d[:, 1])
    b = wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
    return r, b, (r <= max_range) & (np.abs(b) <= fov / 2)


def test_masks_order_and_padding(batch):
    _, runs = batch
    runs = jax.tree_util.tree_map(np.asarray, runs)  # host copies: no per-index device dispatch
    c = SMALL
    lms = np.asarray(c.landmarks)
    checked_some = False
    for b in range(2):
        for t in range(c.num_steps):
            pose = np.asarray(runs.poses[b, t + 1])  # observation set t is taken at poses[t + 1]
            r, bear, vis = _visible_oracle(pose, lms, float(c.max_range), float(c.fov))
            valid = np.asarray(runs.valid[b, t])
            tid = np.asarray(runs.true_ids[b, t])
            n = min(int(vis.sum()), c.max_obs)
            assert int(runs.num_visible[b, t]) == int(vis.sum())
            # valid slots first, exactly the nearest visible ones, by increasing range
            np.testing.assert_array_equal(valid, np.arange(c.max_obs) < n)
            expect = [i for i in np.argsort(np.where(vis, r, np.inf), kind="stable")[:n]]
            np.testing.assert_array_equal(tid[:n], expect)
            assert np.all(r[tid[:n]] <= float(c.max_range)) and np.all(
                np.abs(bear[tid[:n]]) <= np.pi / 2
            )
            # padded slots: invalid, ids -1, z zero
            assert np.all(tid[n:] == -1) and np.all(np.asarray(runs.ids[b, t, n:]) == -1)
            assert np.all(np.asarray(runs.z[b, t, n:]) == 0.0)
            # known ids: reported ids are the true ones
            np.testing.assert_array_equal(np.asarray(runs.ids[b, t, :n]), tid[:n])
            checked_some |= n > 0
    assert checked_some


def test_max_obs_keeps_the_nearest():
    lms = sim.grid_landmarks((5, 5), 1.0, (-2.0, -2.0))
    x = jnp.array([0.1, 0.05, 0.0])
    obs = jax.jit(
        lambda x: sim.observe_landmarks(
            x, lms, key=jr.key(0), R=jnp.eye(2) * 1e-4, max_range=10.0, fov=2 * np.pi, max_obs=3
        )
    )(x)
    assert int(obs.num_visible) == 25 and np.all(np.asarray(obs.valid))
    r = np.hypot(*(np.asarray(lms) - np.asarray(x[:2])).T)
    np.testing.assert_array_equal(np.asarray(obs.true_ids), np.argsort(r)[:3])


def test_outliers():
    lms = sim.grid_landmarks((4, 4), 1.0, (1.0, -2.0))
    x = jnp.zeros(3)
    keys = jr.split(jr.key(4), 400)
    f = jax.jit(
        jax.vmap(
            lambda k, p: sim.observe_landmarks(
                x,
                lms,
                key=k,
                R=jnp.eye(2) * 1e-6,
                max_range=4.0,
                fov=np.pi / 2,
                max_obs=16,
                outlier_prob=p,
            ),
            in_axes=(0, None),
        )
    )
    allout = f(keys, 1.0)
    v = np.asarray(allout.valid)
    assert v.sum() > 0 and np.all(np.asarray(allout.outlier) == v)
    z = np.asarray(allout.z)[v]
    assert np.all((z[:, 0] >= 0) & (z[:, 0] <= 4.0)) and np.all(np.abs(z[:, 1]) <= np.pi / 4)
    # clutter is uniform over the sensor's range: mean range 2 m (sd 4/sqrt(12) / sqrt(n))
    assert abs(z[:, 0].mean() - 2.0) < 5 * (4 / np.sqrt(12)) / np.sqrt(len(z))
    some = f(keys, 0.3)
    v = np.asarray(some.valid)
    frac = np.asarray(some.outlier)[v].mean()
    assert abs(frac - 0.3) < 5 * np.sqrt(0.3 * 0.7 / v.sum())
    assert not np.any(np.asarray(some.outlier)[~v])
    # non-outlier slots keep the Gaussian model (tiny R here): close to the truth
    good = v & ~np.asarray(some.outlier)
    tid = np.asarray(some.true_ids)[good]
    r_true = np.hypot(*np.asarray(lms)[tid].T)
    np.testing.assert_allclose(np.asarray(some.z)[good][:, 0], r_true, atol=1e-2)


# ---------------------------------------------------------------- keys, jit, vmap, dtype
def test_determinism_vmap_and_hidden_ids(batch):
    keys, runs = batch
    # one unbatched run with hidden ids and the same key as batch row 1: every field but the ids
    # equals the vmapped run (same key, same truth; integer fields exactly, floats to a few ulps:
    # vmapped and unbatched programs are compiled separately and may round differently), the ids
    # are all -1 and the truth is kept
    hidden = dataclasses.replace(SMALL, known_ids=False)
    again = jax.jit(lambda k: sim.simulate(hidden, key=k))(keys[1])
    for name in (
        "odometry",
        "controls",
        "motion_noise",
        "z",
        "true_ids",
        "valid",
        "outlier",
        "poses",
        "num_visible",
    ):
        a, b = np.asarray(getattr(again, name)), np.asarray(getattr(runs, name)[1])
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert np.all(np.asarray(again.ids) == -1)
    assert np.any(np.asarray(again.true_ids) >= 0)
    assert np.any(np.asarray(runs.ids[1]) >= 0)
    # the same keys again: bit-identical
    rerun = _simulate_batch(keys)
    for a, b in zip(jax.tree_util.tree_leaves(rerun), jax.tree_util.tree_leaves(runs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # different keys: different noise, and (the drive is noisy) different true paths
    for name in ("odometry", "motion_noise", "z", "poses"):
        assert not np.allclose(
            np.asarray(getattr(runs, name)[0]), np.asarray(getattr(runs, name)[1])
        ), name
    # the odometry errors are within 6 sigma of the configured Q (the statistics test is below)
    err = np.asarray(runs.odometry - runs.increments).reshape(-1, 3)
    assert np.all(np.abs(err) < 6 * np.sqrt(np.diag(np.asarray(SMALL.odometry_cov))))


def test_float32_runs():
    with jax.enable_x64(False):
        c32 = dataclasses.replace(sim.default_landmark_config(dtype=jnp.float32), num_steps=40)
        run = jax.jit(lambda k: sim.simulate(c32, key=k))(jr.key(7))
        for name in ("poses", "z", "controls", "motion_noise", "odometry", "landmarks"):
            assert getattr(run, name).dtype == jnp.float32, name
        assert bool(jnp.all(jnp.isfinite(run.z))) and bool(jnp.all(jnp.isfinite(run.poses)))
        run = jax.tree_util.tree_map(np.asarray, run)
    # the float32 path obeys the velocity model (arc formula, evaluated here in float64 numpy)
    x, u, w = (
        run.poses[:-1].astype(float),
        run.controls.astype(float),
        run.motion_noise.astype(float),
    )
    d, phi = u[:, 0] * u[:, 2] + w[:, 0], u[:, 1] * u[:, 2] + w[:, 1]
    chord = d * np.sinc(phi / 2 / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
    nxt = np.stack(
        [x[:, 0] + chord * np.cos(x[:, 2] + phi / 2), x[:, 1] + chord * np.sin(x[:, 2] + phi / 2)],
        -1,
    )
    np.testing.assert_allclose(run.poses[1:, :2], nxt, atol=1e-4)
    np.testing.assert_allclose(wrap(run.poses[1:, 2] - x[:, 2] - phi), 0.0, atol=1e-4)
    assert run.valid.sum() > 0 and np.all(run.z[run.valid][:, 0] < 6.0 + 5 * 0.1)


# ---------------------------------------------------------------- worlds
def test_random_landmarks_box_and_separation():
    lo, hi = jnp.array([-5.0, 0.0]), jnp.array([5.0, 20.0])
    f = jax.jit(
        jax.vmap(
            lambda k, lo, hi: sim.random_landmarks(30, lo, hi, key=k, min_separation=1.5),
            (0, None, None),
        )
    )
    keys = jr.split(jr.key(5), 4)
    pts = np.asarray(f(keys, lo, hi))
    assert pts.shape == (4, 30, 2)
    assert np.all(pts >= np.asarray(lo)) and np.all(pts <= np.asarray(hi))
    for p in pts:
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(30) * 1e9
        assert d.min() >= 1.5
    assert not np.allclose(pts[0], pts[1])
    # 30 points 1.5 m apart cannot fit in a 2 m x 2 m box: a run-time error, not a crowded world
    with pytest.raises(Exception, match="min_separation"):
        jax.block_until_ready(f(keys, jnp.zeros(2), 2.0 * jnp.ones(2)))
    plain = np.asarray(sim.random_landmarks(2000, lo, hi, key=jr.key(6)))
    # uniform: mean at the box centre within 5 standard errors (sd = width / sqrt(12))
    se = np.array([10.0, 20.0]) / np.sqrt(12) / np.sqrt(2000)
    np.testing.assert_array_less(np.abs(plain.mean(0) - [0.0, 10.0]), 5 * se)


def test_grid_landmarks_closed_form():
    g = np.asarray(sim.grid_landmarks((3, 2), (1.0, 2.0), (10.0, -1.0)))
    np.testing.assert_allclose(g, [[10, -1], [11, -1], [12, -1], [10, 1], [11, 1], [12, 1]])


def test_world_from_bailey(datasets):
    w = sim.world_from_bailey(datasets / "landmark/bailey_sim_maps/example_webmap.mat")
    assert w.landmarks.shape == (35, 2) and w.waypoints.shape == (17, 2)
    np.testing.assert_allclose(w.landmarks[0], [2.9922, -25.7009])
    webmap = datasets / "landmark/bailey_sim_maps/example_webmap.mat"
    np.testing.assert_allclose(w.landmarks[-1], np.loadtxt(webmap, skiprows=2, max_rows=35)[-1])
    # it plugs into a scenario config (shapes are checked there)
    cfg = dataclasses.replace(SMALL, landmarks=w.landmarks, waypoints=w.waypoints, max_range=30.0)
    assert cfg.landmarks.shape == (35, 2)


# ---------------------------------------------------------------- load2D arrays, bad input
def test_to_load2d(batch):
    _, runs = batch
    one = jax.tree_util.tree_map(lambda a: a[0], runs)
    arr = sim.to_load2d(one)
    T = SMALL.num_steps
    np.testing.assert_array_equal(arr.odom_i, np.arange(T))
    np.testing.assert_array_equal(arr.odom_j, np.arange(1, T + 1))
    np.testing.assert_array_equal(arr.odom_z, np.asarray(one.odometry))
    assert arr.odom_cov.shape == (T, 3, 3)
    K = int(np.asarray(one.valid).sum())
    assert arr.pose.shape == (K,) and arr.z.shape == (K, 2) and K > 0
    np.testing.assert_allclose(arr.sigma, np.tile([0.1, 0.02], (K, 1)))
    # every sighting re-derives from its pose and landmark within 6 sigma (independent numpy check)
    poses, lms = np.asarray(one.poses), np.asarray(one.landmarks)
    d = lms[arr.landmark] - poses[arr.pose, :2]
    r = np.hypot(d[:, 0], d[:, 1])
    b = wrap(np.arctan2(d[:, 1], d[:, 0]) - poses[arr.pose, 2])
    assert np.all(np.abs(arr.z[:, 0] - r) < 6 * 0.1) and np.all(
        np.abs(wrap(arr.z[:, 1] - b)) < 6 * 0.02
    )
    with pytest.raises((ValueError, TypeError), match="diagonal"):
        sim.to_load2d(dataclasses.replace(one, R=jnp.array([[0.01, 0.001], [0.001, 0.01]])))


def test_bad_input_names_the_argument():
    c = sim.default_landmark_config()
    with pytest.raises((ValueError, TypeError), match="landmarks"):
        dataclasses.replace(c, landmarks=jnp.zeros((4, 3)))
    with pytest.raises((ValueError, TypeError), match="R must be positive definite"):
        dataclasses.replace(c, R=jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises((ValueError, TypeError), match="dt"):
        dataclasses.replace(c, dt=0.0)
    with pytest.raises((ValueError, TypeError), match="max_obs"):
        dataclasses.replace(c, max_obs=0)
    with pytest.raises((ValueError, TypeError), match="fov"):
        sim.observe_landmarks(
            jnp.zeros(3), c.landmarks, key=jr.key(0), R=c.R, max_range=5.0, fov=7.0, max_obs=2
        )
    with pytest.raises((ValueError, TypeError), match="cov must be positive definite"):
        sim.noisy_increments(jnp.zeros((2, 3)), -jnp.eye(3), key=jr.key(0))


# ------------------------------------------------------------- consistency with the motion models
@jax.jit
def _noisy_drives(keys):
    """Noisy drives of the small scenario with noisy increments, and the dead-reckoning NEES."""
    c = SMALL

    def one(k):
        k1, k2 = jr.split(k)
        traj = sim.follow_waypoints(
            c.x0, c.waypoints, speed=c.speed, dt=c.dt, max_turn_rate=c.max_turn_rate,
            waypoint_radius=c.waypoint_radius, num_steps=c.num_steps, key=k1,
            velocity_alphas=c.velocity_alphas, velocity_floor=c.velocity_floor,
        )  # fmt: skip
        odo = sim.noisy_increments(traj.increments, c.odometry_cov, key=k2)
        cov_v = lambda u: models.velocity_noise_cov(u, c.velocity_alphas, c.velocity_floor)

        def dr(f, us, cov_fn, nw):
            def step(carry, u):
                x, P = carry
                A, W = models.jacobians(f, x, u, jnp.zeros(nw))
                return (f(x, u, jnp.zeros(nw)), A @ P @ A.T + W @ cov_fn(u) @ W.T), None

            (x, P), _ = jax.lax.scan(step, (traj.poses[0], jnp.zeros((3, 3))), us)
            e = traj.poses[-1] - x
            e = e.at[2].set(jnp.mod(e[2] + jnp.pi, 2 * jnp.pi) - jnp.pi)
            return e @ jnp.linalg.solve(P, e)

        n_odo = dr(models.odometry_motion, odo, lambda u: c.odometry_cov, 3)
        n_vel = dr(models.velocity_motion, traj.controls, cov_v, 2)
        return traj, n_odo, n_vel

    return jax.vmap(one)(keys)


@pytest.fixture(scope="module")
def drives():
    return _noisy_drives(jr.split(jr.key(9), 2000))


def test_motion_noise_statistics(drives):
    """The executed noise w_t is N(0, velocity_noise_cov(u_t)): whitened by the hand-computed
    diagonal sigma's it is standard normal (80 000 samples per component, 5 standard errors)."""
    traj, _, _ = drives
    u, w = np.asarray(traj.controls).reshape(-1, 3), np.asarray(traj.motion_noise).reshape(-1, 2)
    a, f = np.asarray(SMALL.velocity_alphas), float(SMALL.velocity_floor)
    dist, ang = np.abs(u[:, 0] * u[:, 2]), np.abs(u[:, 1] * u[:, 2])
    var = np.stack([a[0] * dist + a[1] * ang + f, a[2] * dist + a[3] * ang + f], -1)
    _cov_within(w / np.sqrt(var), np.eye(2))
    # the drive really is closed loop: every run still reaches the first corner (8, 0)
    near = np.min(
        np.linalg.norm(np.asarray(traj.poses)[:, :, :2] - np.array([8.0, 0.0]), axis=-1), axis=1
    )
    assert np.all(near < float(SMALL.waypoint_radius))


def test_odometry_consistent_with_motion_models(drives):
    """A dead-reckoning filter with the same model and noise is consistent: mean NEES ~ 3.

    Commands go with velocity_motion and velocity_noise_cov(command); increments with
    odometry_motion and Q. The NEES of the final pose over n runs has mean 3 and standard error
    sqrt(6 / n) for a consistent Gaussian; 5 standard errors (0.27 at n = 2000) are allowed.
    """
    _, nees_odo, nees_vel = drives
    tol = 5 * np.sqrt(6 / 2000)
    assert abs(float(jnp.mean(nees_odo)) - 3.0) < tol
    assert abs(float(jnp.mean(nees_vel)) - 3.0) < tol
