"""Tests of grid FastSLAM (jaxslam.fastslam) on the simulated laser room and the Intel raw log."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.ndimage
from helpers import tree_allclose

from jaxslam import fastslam, geometry, grid, io, metrics, sim

RES = 0.1
SPEC = grid.GridSpec(origin=np.array([-0.5, -0.5]), resolution=RES, shape=(90, 110))


@pytest.fixture(scope="module")
def laser_run():
    return sim.simulate_laser_run(sim.default_laser_config(), key=jr.key(7))


@pytest.fixture(scope="module")
def true_map(laser_run):
    """``grid.build_map`` of the whole simulated run at the true poses (the oracle map)."""
    run = laser_run
    mapping = grid.MappingParams(max_range=run.max_range, usable_range=8.0)
    return grid.build_map(SPEC, run.poses[1:], run.scans, run.beam_angles, mapping)


def _params(run, **kw):
    mapping = grid.MappingParams(max_range=run.max_range, usable_range=8.0)
    lf = grid.LikelihoodFieldParams(sigma_hit=0.05, max_range=run.max_range)
    kw.setdefault("odometry_cov", run.odometry_cov)
    return fastslam.FastSlamParams(
        spec=SPEC, angles=run.beam_angles, mapping=mapping, likelihood=lf, **kw
    )


def _dead_reckon(x0, increments):
    def body(x, u):
        x = geometry.compose(x, u)
        return x, x

    return jax.lax.scan(body, x0, increments)[1]


# --------------------------------------------------------------------------- reduction


def test_one_particle_exact_odometry_equals_known_pose_mapping(laser_run, true_map):
    """One particle, exact increments, zero noise, odometry proposal == grid.build_map."""
    run = laser_run
    params = _params(run, odometry_cov=jnp.zeros((3, 3)), num_iterations=0)
    T = run.scans.shape[0]
    p0 = fastslam.init_particles(1, run.poses[0], SPEC, T)
    res = fastslam.run(p0, run.increments, run.scans, key=jr.key(1), params=params)
    ref = true_map
    np.testing.assert_allclose(res.trajectory, run.poses[1:], atol=1e-9)
    np.testing.assert_array_equal(np.asarray(res.map), np.asarray(ref))
    assert int(res.particles.num_resamples) == 0  # N_eff = 1 >= 1/2
    assert float(jnp.abs(ref).max()) > 0.5  # the map is not trivially empty
    assert int(res.particles.step_index) == T


# --------------------------------------------------------------------------- proposal


def test_scan_matched_proposal_corrects_odometry_error(laser_run):
    """A 0.01 rad/step heading bias: odometry-only drifts metres, matching stays within cm."""
    run = laser_run
    T = run.scans.shape[0]
    odo = run.odometry + jnp.array([[0.0, 0.0, 0.01]])
    dead = _dead_reckon(run.poses[0], odo)
    err_dead = float(jnp.linalg.norm(dead[-1, :2] - run.poses[-1, :2]))
    errs = {}
    # The odometry proposal with one particle (compiled already by the reduction test) and the
    # scan-matched proposal with four.
    for it, n in ((0, 1), (10, 4)):
        params = _params(run, num_iterations=it, match_step=(0.05, 0.05, 0.02))
        p0 = fastslam.init_particles(n, run.poses[0], SPEC, T)
        # The drifting odometry-only path maps walls off the grid: read `fits` instead of failing.
        res = fastslam.run(p0, odo, run.scans, key=jr.key(3), params=params, check_extent=False)
        assert not np.any(np.isnan(np.asarray(res.trajectory)))
        assert bool(res.fits) == (it > 0)
        errs[it] = np.linalg.norm(np.asarray(res.trajectory[:, :2] - run.poses[1:, :2]), axis=1)
    assert err_dead > 2.0  # the injected error matters
    assert errs[0][-1] > 1.0  # odometry sampling alone does not fix it
    assert errs[10][-1] < 0.25 and errs[10].max() < 0.3
    assert errs[10][-1] < 0.1 * err_dead


def test_match_scan_recovers_offset_and_never_worsens(laser_run, true_map):
    run = laser_run
    m = true_map
    D = grid.distance_transform(m > 0, resolution=RES, max_distance=1.0)
    lf = grid.LikelihoodFieldParams(sigma_hit=0.05, max_range=run.max_range, max_distance=1.0)
    t = 60
    truth = run.poses[t + 1]
    start = truth + jnp.array([0.15, -0.1, 0.05])
    x, s = fastslam.match_scan(
        D,
        SPEC,
        start,
        run.scans[t],
        run.beam_angles,
        lf,
        step=jnp.array([0.05, 0.05, 0.02]),
        num_iterations=20,
    )
    s0 = grid.likelihood_field_log_prob(D, SPEC, start, run.scans[t], run.beam_angles, lf)
    s_direct = grid.likelihood_field_log_prob(D, SPEC, x, run.scans[t], run.beam_angles, lf)
    np.testing.assert_allclose(s, s_direct, rtol=1e-10)
    assert float(s) > float(s0)
    assert float(jnp.linalg.norm(x[:2] - truth[:2])) < 0.05
    assert abs(float(geometry.angle_diff(x[2], truth[2]))) < 0.02
    x0, s0b = fastslam.match_scan(
        D, SPEC, start, run.scans[t], run.beam_angles, lf, step=jnp.ones(3), num_iterations=0
    )
    np.testing.assert_allclose(x0, start)
    np.testing.assert_allclose(s0b, s0)


def _gmapping_optimize(score, x0, step, refinements, max_iterations):
    """Oracle: GMapping's ScanMatcher::optimize control flow in plain Python (six axis moves
    per iteration, the best one kept if it raises the score; the step halves after an iteration
    without a move; stop after such an iteration once the step was halved ``refinements``
    times). Returns the pose and the number of iterations. The moves are tried in jaxslam's
    order (+x, +y, +θ, -x, -y, -θ; GMapping's is ±x, ±y, ±θ): they differ only on exact ties."""
    x, s, d = np.asarray(x0, float), float(score(x0)), np.asarray(step, float)
    halvings = iterations = 0
    while iterations < max_iterations:
        cands = [x + sign * d * e for sign in (1.0, -1.0) for e in np.eye(3)]
        scores = [float(score(c)) for c in cands]
        k = int(np.argmax(scores))
        iterations += 1
        if scores[k] > s:
            x, s = cands[k], scores[k]
            continue
        if halvings == refinements:
            break
        halvings += 1
        d = 0.5 * d
    return x, iterations


def test_match_scan_gmapping_stop(laser_run, true_map):
    """refinements=R: the moves of GMapping's loop (a Python oracle), fewer iterations than the
    cap; refinements=None: the oracle's fixed-count loop; gradients equal central finite
    differences (the moves held, as no comparison flips); vmap equals per-pose calls."""
    run = laser_run
    D = grid.distance_transform(true_map > 0, resolution=RES, max_distance=1.0)
    lf = grid.LikelihoodFieldParams(sigma_hit=0.05, max_range=run.max_range, max_distance=1.0)
    t = 60
    z, a = run.scans[t], run.beam_angles
    step = jnp.array([0.05, 0.05, 0.02])
    starts = run.poses[t + 1][None, :] + jnp.array(
        [[0.15, -0.1, 0.05], [-0.2, 0.1, -0.04], [0.05, 0.05, 0.0]]
    )
    score = jax.jit(lambda x: grid.likelihood_field_log_prob(D, SPEC, x, z, a, lf))
    match = lambda x, it, r: fastslam.match_scan(
        D, SPEC, x, z, a, lf, step=step, num_iterations=it, refinements=r
    )

    def check(x, s, x_ref):
        np.testing.assert_allclose(x[:2], x_ref[:2], atol=1e-12)
        np.testing.assert_allclose(geometry.angle_diff(x[2], x_ref[2]), 0.0, atol=1e-12)
        np.testing.assert_allclose(s, score(x_ref), rtol=1e-10)

    used = []
    for start in starts:
        for r in (0, 2, 5):
            x, s = match(start, 40, r)
            x_ref, n_it = _gmapping_optimize(score, start, step, r, 40)
            check(x, s, x_ref)
            assert float(s) >= float(score(start))
            used.append(n_it)
        for it in (0, 3, 12):  # no stop: exactly `it` iterations
            x_ref, n_it = _gmapping_optimize(score, start, step, 10**9, it)
            assert n_it == it
            check(*match(start, it, None), x_ref)
    assert min(used) < max(used) < 40  # the stop depends on the pose, before the cap
    # vmap (each member stops on its own; the loop runs until the last one has)
    xs, ss = jax.vmap(lambda x: match(x, 40, 2))(starts)
    for i, start in enumerate(starts):
        x, s_ = match(start, 40, 2)
        np.testing.assert_allclose(xs[i], x, atol=1e-12)
        np.testing.assert_allclose(ss[i], s_, rtol=1e-12)

    # gradients in sigma_hit, the start pose and the first step, against central differences
    def loss(sigma, x0, st, it, r):
        lf_s = eqx.tree_at(lambda p: p.sigma_hit, lf, sigma)
        x, s = fastslam.match_scan(D, SPEC, x0, z, a, lf_s, step=st, num_iterations=it,
                                   refinements=r)  # fmt: skip
        return s + jnp.sum(x * jnp.array([1.0, 2.0, 3.0]))

    args = [jnp.asarray(0.05), starts[0], step]
    for it, r in ((40, 2), (12, None)):
        g = jax.grad(loss, argnums=(0, 1, 2))(*args, it, r)
        for n, arg in enumerate(args):
            flat = np.atleast_1d(np.asarray(arg, float))
            fd = []
            for k in range(flat.size):
                e = np.zeros_like(flat)
                e[k] = 1e-6
                shift = lambda d: [*args[:n], jnp.asarray((flat + d).reshape(np.shape(arg))),
                                   *args[n + 1:]]  # fmt: skip
                fd.append((loss(*shift(e), it, r) - loss(*shift(-e), it, r)) / 2e-6)
            np.testing.assert_allclose(np.atleast_1d(g[n]), fd, rtol=1e-5, atol=1e-6)
        assert np.any(np.asarray(g[2]) != 0)  # the result depends on the step
    x_end = match(starts[0], 12, None)[0]  # d loss / d x0 = grad s at the end + (1, 2, 3)
    g = jax.grad(loss, argnums=1)(*args, 12, None)
    np.testing.assert_allclose(g, jax.grad(score)(x_end) + np.array([1.0, 2.0, 3.0]))
    j = jax.jacfwd(lambda x0: match(x0, 12, 3)[0])(starts[0])
    np.testing.assert_allclose(j, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="refinements must be None or an int >= 0"):
        match(starts[0], 5, -1)
    with pytest.raises(ValueError, match="match_refinements must be None or an int >= 0"):
        _params(run, match_refinements=2.0)
    for bad in (True, -1, 2.0):  # a bool is not an iteration count (nor for the refinements)
        with pytest.raises(ValueError, match="num_iterations must be a Python int >= 0"):
            match(starts[0], bad, None)
        with pytest.raises(ValueError, match="num_iterations must be a Python int >= 0"):
            _params(run, num_iterations=bad)
    with pytest.raises(ValueError, match="refinements must be None or an int >= 0"):
        match(starts[0], 5, True)


def test_local_distance_map_matches_scipy_edt_inside_window(laser_run, true_map):
    run = laser_run
    m = true_map
    params = _params(run, match_range=2.0, max_distance=0.5)
    pose = jnp.array([4.0, 3.0, 0.3])
    D, local = fastslam.local_distance_map(m, pose, params)
    h = int(np.ceil((2.0 + 0.5) / RES)) + 1
    assert D.shape == (2 * h + 1, 2 * h + 1)
    c0, r0 = np.round((np.asarray(local.origin) - np.asarray(SPEC.origin)) / RES).astype(int)
    cell = np.asarray(grid.world_to_cell(SPEC, pose[:2]))
    assert (r0, c0) == (cell[0] - h, cell[1] - h)  # centred (this pose is far from the border)
    occ = np.asarray(m) > 0
    full = np.minimum(scipy.ndimage.distance_transform_edt(~occ) * RES, 0.5)
    win = full[r0 : r0 + D.shape[0], c0 : c0 + D.shape[1]]
    k = 5  # cells nearer than max_distance to the window's border may miss obstacles outside it
    np.testing.assert_allclose(np.asarray(D)[k:-k, k:-k], win[k:-k, k:-k], atol=1e-12)
    # A pose near the grid's corner: the window is shifted to stay inside the grid.
    D2, local2 = fastslam.local_distance_map(m, jnp.array([-0.4, -0.4, 0.0]), params)
    np.testing.assert_allclose(local2.origin, SPEC.origin)
    sub = full[: D2.shape[0], : D2.shape[1]]  # the grid's border is the window's: exact there
    np.testing.assert_allclose(np.asarray(D2)[:-k, :-k], sub[:-k, :-k], atol=1e-12)


# --------------------------------------------------------------------------- resampling


def _np_systematic(w, u):
    """Probabilistic Robotics Table 4.4, written as a loop (the oracle)."""
    n = len(w)
    out, c, i = [], w[0], 0
    for m in range(n):
        U = (u + m) / n
        while U > c and i < n - 1:
            i += 1
            c += w[i]
        out.append(i)
    return np.array(out)


@pytest.mark.parametrize("n", [1, 7, 50])
def test_systematic_resample_counts_and_oracle(n, getkey):
    for _ in range(5):
        lw = 3.0 * jr.normal(getkey(), (n,))
        key = getkey()
        idx = np.asarray(fastslam.systematic_resample(lw, key=key))
        w = np.exp(np.asarray(lw) - np.logaddexp.reduce(np.asarray(lw)))
        counts = np.bincount(idx, minlength=n)
        assert idx.shape == (n,) and counts.sum() == n
        assert np.all(np.abs(counts - n * w) < 1.0 + 1e-9)
        u = float(jr.uniform(key, (), jnp.float64))
        np.testing.assert_array_equal(idx, _np_systematic(w, u))
        assert np.all(np.diff(idx) >= 0)


def test_effective_sample_size_closed_form(getkey):
    lw = jr.normal(getkey(), (9,)) + 100.0  # unnormalised, large offset
    w = np.exp(np.asarray(lw) - np.logaddexp.reduce(np.asarray(lw)))
    np.testing.assert_allclose(fastslam.effective_sample_size(lw), 1.0 / np.sum(w**2), rtol=1e-12)
    np.testing.assert_allclose(fastslam.effective_sample_size(jnp.zeros(6)), 6.0, rtol=1e-12)


def _labelled_set(log_weights):
    """Particle ``i`` has pose ``(i, 0, 0)``, grid filled with ``i``, trajectory rows ``i``."""
    n = log_weights.shape[0]
    lab = jnp.arange(n, dtype=jnp.float64)
    return fastslam.ParticleSet(
        poses=jnp.stack([lab, jnp.zeros(n), jnp.zeros(n)], axis=1),
        log_weights=log_weights,
        grids=jnp.broadcast_to(lab[:, None, None], (n, 3, 4)),
        trajectories=jnp.broadcast_to(lab[:, None, None], (n, 5, 3)),
        step_index=jnp.asarray(2, jnp.int32),
        num_resamples=jnp.asarray(0, jnp.int32),
        motion_since_update=jnp.zeros(2),
        extent=jnp.asarray([0, 3, 0, 4], jnp.int32),
    )


def test_resample_duplicates_heavy_particles_and_gathers_everything(getkey):
    n = 8
    lw = jnp.log(jnp.array([0.01, 0.01, 0.9, 0.01, 0.01, 0.04, 0.01, 0.01]))
    ps = _labelled_set(lw)
    out, did = fastslam.resample(ps, key=getkey())
    assert bool(did)
    assert out.poses.shape == ps.poses.shape and out.grids.shape == ps.grids.shape
    lab = np.asarray(out.poses[:, 0]).astype(int)
    assert np.sum(lab == 2) >= 7  # N w = 7.2, within ±1
    np.testing.assert_array_equal(np.asarray(out.grids[:, 0, 0]), lab)
    np.testing.assert_array_equal(np.asarray(out.trajectories[:, -1, 0]), lab)
    np.testing.assert_allclose(out.log_weights, np.full(n, -np.log(n)))
    assert int(out.num_resamples) == 1 and int(out.step_index) == 2


def test_in_place_permutation_equals_gather(getkey):
    """The in-place row permutation of resampling equals a gather for non-decreasing indices
    (every multiplicity pattern of systematic resampling: few survivors, identity, shifts)."""
    from jaxslam.fastslam._resample import _permute_rows

    n = 9
    rows = jnp.arange(n * 4, dtype=jnp.float64).reshape(n, 2, 2)
    traj = -jnp.arange(n * 3, dtype=jnp.float64).reshape(n, 3)
    f = jax.jit(_permute_rows)
    cases = [np.arange(n), np.zeros(n, int), np.full(n, n - 1), np.repeat([0, 4, 8], 3)]
    cases += [np.sort(np.asarray(jr.randint(getkey(), (n,), 0, n))) for _ in range(30)]
    for idx in cases:
        idx = jnp.asarray(idx, jnp.int32)
        a, b = f((rows, traj), idx)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(rows[idx]))
        np.testing.assert_array_equal(np.asarray(b), np.asarray(traj[idx]))


def test_in_place_map_permutation_copies_the_extent(getkey):
    """With every map 0 outside the extent's box, the maps' permutation equals a gather: grids
    smaller than a tile, extents on the border, not a multiple of the tile; an empty extent
    copies nothing (maps nonzero everywhere stay as they are)."""
    from jaxslam.fastslam._resample import _permute_maps

    n = 7
    f = jax.jit(_permute_maps)
    for (h, w), ext in [
        ((3, 4), (0, 3, 0, 4)),
        ((3, 4), (1, 2, 2, 4)),
        ((150, 600), (10, 140, 5, 590)),
        ((150, 600), (0, 150, 0, 600)),
        ((150, 600), (149, 150, 0, 1)),
        ((150, 600), (150, 0, 600, 0)),  # empty: nothing is copied
    ]:
        r0, r1, c0, c1 = ext
        g = jr.normal(getkey(), (n, h, w))
        mask = np.zeros((h, w), bool)
        mask[r0:r1, c0:c1] = True
        empty = r0 >= r1
        if not empty:  # (the tiles may copy cells outside the box: zeros there)
            g = jnp.where(jnp.asarray(mask)[None], g, 0.0)
        for idx in [np.arange(n), np.zeros(n, int), np.repeat([1, 3, 6], [3, 3, 1])] + [
            np.sort(np.asarray(jr.randint(getkey(), (n,), 0, n))) for _ in range(5)
        ]:
            idx = jnp.asarray(idx, jnp.int32)
            got = f(g, idx, jnp.asarray(ext, jnp.int32))
            want = np.asarray(g) if empty else np.asarray(g[idx])
            np.testing.assert_array_equal(np.asarray(got), want)
    # under vmap (its own rule: whole maps copied, the extents unused) it is a gather per member
    g = jr.normal(getkey(), (3, n, 20, 30))
    idx = jnp.stack(
        [
            jnp.arange(n),
            jnp.zeros(n, int),
            jnp.repeat(jnp.asarray([1, 3, 6]), jnp.asarray([3, 3, 1]), total_repeat_length=n),
        ]
    ).astype(jnp.int32)
    ext = jnp.asarray([[0, 20, 0, 30], [20, 0, 30, 0], [2, 5, 3, 9]], jnp.int32)
    got = jax.jit(jax.vmap(_permute_maps))(g, idx, ext)
    want = jax.vmap(lambda a, i: a[i])(g, idx)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_extent_bounds_the_maps_and_resampling_equals_full_copies(laser_run):
    """``ParticleSet.extent`` after a run bounds every nonzero cell of every map (and is not the
    whole grid), and a run that resamples gives exactly the same set as one whose extent is the
    whole grid from the start (full copies of the maps)."""
    run = laser_run
    params = _params(run, num_iterations=2, resample_threshold=1.0)
    p0 = fastslam.init_particles(4, run.poses[0], SPEC, 8)
    full = eqx.tree_at(lambda p: p.extent, p0, jnp.asarray([0, 90, 0, 110], jnp.int32))
    key = jr.key(5)
    a = fastslam.run(p0, run.odometry[:8], run.scans[:8], key=key, params=params).particles
    b = fastslam.run(full, run.odometry[:8], run.scans[:8], key=key, params=params).particles
    assert int(a.num_resamples) >= 3
    r0, r1, c0, c1 = (int(v) for v in a.extent)
    assert 0 <= r0 < r1 <= 90 and 0 <= c0 < c1 <= 110 and (r1 - r0) * (c1 - c0) < 90 * 110
    outside = np.ones((90, 110), bool)
    outside[r0:r1, c0:c1] = False
    g = np.asarray(a.grids)
    assert np.all(g[:, outside] == 0.0) and np.any(g[:, ~outside] != 0.0)
    # One scan's box against the cells integrate_scans writes: it contains them and is tight
    # up to its margin (one cell; the free samples of a no-return beam may stop a cell short).
    # (A run's extent is the union over all particles ever, also those resampled away.)
    from jaxslam.fastslam._step import _mapped_extent

    zero_ranges = jnp.zeros_like(run.scans[0])  # a range of 0 is a hit in the pose cell
    for x, scan in [(run.poses[t + 1 : t + 3], run.scans[t]) for t in range(3)] + [
        (run.poses[4:6], zero_ranges)
    ]:
        e = np.asarray(_mapped_extent(SPEC, x, scan, run.beam_angles, params.mapping))
        one = grid.integrate_scans(jnp.zeros((2, 90, 110)), SPEC, x, scan,
                                   run.beam_angles, params.mapping)  # fmt: skip
        nz = np.argwhere(np.any(np.asarray(one) != 0.0, axis=0))
        lo, hi = nz.min(0), nz.max(0) + 1
        assert e[0] <= lo[0] and e[1] >= hi[0] and e[2] <= lo[1] and e[3] >= hi[1]
        assert max(lo[0] - e[0], e[1] - hi[0], lo[1] - e[2], e[3] - hi[1]) <= 2
    for x, y in zip(jax.tree.leaves(eqx.tree_at(lambda p: p.extent, a, b.extent)),
                    jax.tree.leaves(b), strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="extent"):
        fastslam.ParticleSet(**{**{k: getattr(p0, k) for k in p0.__dataclass_fields__},
                                "extent": jnp.zeros(3, jnp.int32)})  # fmt: skip


def test_resample_is_noop_when_neff_at_least_half(getkey):
    n = 10
    ok = np.full(n, 0.1)
    ok[0], ok[1] = 0.19, 0.01  # N_eff = 1 / (8 * 0.01 + 0.0361 + 0.0001) = 8.6 >= N/2
    bad = np.array([0.05] * 9 + [0.55])  # N_eff = 1 / (9 * 0.0025 + 0.3025) = 3.08 < N/2
    assert 1 / np.sum(ok**2) >= n / 2 > 1 / np.sum(bad**2)
    ps = _labelled_set(jnp.log(jnp.asarray(ok)))
    out, did = fastslam.resample(ps, key=getkey())
    assert not bool(did)
    assert tree_allclose(out, ps, rtol=0, atol=0)
    # Exactly at the threshold N_eff = N/2 (two equal weights, N = 4): still no resampling.
    half = _labelled_set(jnp.log(jnp.array([0.5, 0.5, 0.0, 0.0]) + 1e-300))
    np.testing.assert_allclose(fastslam.effective_sample_size(half.log_weights), 2.0, rtol=1e-12)
    assert not bool(fastslam.resample(half, key=getkey())[1])
    out_bad, did_bad = fastslam.resample(_labelled_set(jnp.log(jnp.asarray(bad))), key=getkey())
    assert bool(did_bad) and int(out_bad.num_resamples) == 1


# --------------------------------------------------------------------------- transforms


def test_step_jit_once_and_vmap_over_filters(laser_run, getkey):
    run = laser_run
    params = _params(run, num_iterations=3)
    p0 = fastslam.init_particles(3, run.poses[0], SPEC, 4)
    step = jax.jit(
        eqx.debug.assert_max_traces(
            lambda p, u, z, k: fastslam.step(p, u, z, key=k, params=params), max_traces=1
        )
    )
    k2 = jr.split(getkey(), 2)
    loops = []
    for b in range(2):
        p, keys = p0, jr.split(k2[b], 4)  # run splits its key the same way
        for t in range(4):
            p, info = step(p, run.odometry[t], run.scans[t], keys[t])
            assert info.log_likelihood.shape == (3,)
            assert bool(jnp.all(jnp.isfinite(info.log_likelihood)))
        assert int(p.step_index) == 4
        np.testing.assert_allclose(jax.nn.logsumexp(p.log_weights), 0.0, atol=1e-12)
        loops.append(p)
    # jit(vmap(run)) over two seeds equals the two step-by-step loops.
    f = lambda k: fastslam.run(p0, run.odometry[:4], run.scans[:4], key=k, params=params)
    batched = jax.jit(jax.vmap(f))(k2)
    for b in range(2):
        np.testing.assert_allclose(
            batched.particles.trajectories[b], loops[b].trajectories, atol=1e-9
        )
        np.testing.assert_allclose(batched.particles.grids[b], loops[b].grids, atol=1e-9)
        np.testing.assert_allclose(
            batched.particles.log_weights[b], loops[b].log_weights, atol=1e-9
        )
        i = int(jnp.argmax(loops[b].log_weights))
        np.testing.assert_allclose(batched.trajectory[b], loops[b].trajectories[i], atol=1e-9)


def test_float32_run(laser_run):
    run = laser_run
    params = _params(run, num_iterations=3)
    p0 = fastslam.init_particles(2, run.poses[0].astype(jnp.float32), SPEC, 5)
    res = fastslam.run(p0, run.odometry[:5], run.scans[:5], key=jr.key(0), params=params)
    assert res.map.dtype == jnp.float32 and res.trajectory.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(res.trajectory)))
    np.testing.assert_allclose(res.trajectory, run.poses[1:6], atol=0.1)


def test_donated_run_updates_the_input_buffer_and_equals_plain_run(laser_run):
    """``run(..., donate=True)`` updates the maps in the input's buffer (the same buffer comes
    back, the input is deleted), call after call, with the same results as plain runs."""
    run = laser_run
    params = _params(run, num_iterations=3)
    x0 = run.poses[0].astype(jnp.float32)
    u, z = run.odometry[:6].astype(jnp.float32), run.scans[:6].astype(jnp.float32)
    k1, k2 = jr.split(jr.key(3))
    p1 = fastslam.init_particles(2, x0, SPEC, 6)
    ptr = p1.grids.unsafe_buffer_pointer()
    a = fastslam.run(p1, u[:3], z[:3], key=k1, params=params, donate=True)
    assert p1.grids.is_deleted()
    assert a.particles.grids.unsafe_buffer_pointer() == ptr
    with pytest.raises(RuntimeError, match="deleted"):
        np.asarray(p1.grids)
    b = fastslam.run(a.particles, u[3:], z[3:], key=k2, params=params, donate=True)
    assert b.particles.grids.unsafe_buffer_pointer() == ptr
    # the same two calls without donation
    a2 = fastslam.run(fastslam.init_particles(2, x0, SPEC, 6), u[:3], z[:3], key=k1,
                      params=params)  # fmt: skip
    b2 = fastslam.run(a2.particles, u[3:], z[3:], key=k2, params=params)
    for got, want in zip(jax.tree.leaves(b), jax.tree.leaves(b2), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


# --------------------------------------------------------------------------- bad input


def test_bad_input_is_a_clear_error(laser_run):
    run = laser_run
    params = _params(run)
    p0 = fastslam.init_particles(2, run.poses[0], SPEC, 5)
    bad = run.scans[:5].at[2, 4].set(jnp.nan)
    with pytest.raises(ValueError, match=r"scans\[2, 4\]"):
        fastslam.run(p0, run.odometry[:5], bad, key=jr.key(0), params=params)
    with pytest.raises(ValueError, match=r"scans\[1, 0\]"):
        fastslam.run(
            p0, run.odometry[:5], run.scans[:5].at[1, 0].set(-1.0), key=jr.key(0), params=params
        )
    with pytest.raises(ValueError, match="one range per beam"):
        fastslam.run(p0, run.odometry[:5], run.scans[:5, :-1], key=jr.key(0), params=params)
    # (under --jaxtyping-packages the signature check raises a TypeError first)
    with pytest.raises((ValueError, TypeError), match="odometry"):
        fastslam.run(p0, run.odometry[:4], run.scans[:5], key=jr.key(0), params=params)
    with pytest.raises(ValueError, match="num_scans=6"):
        fastslam.run(p0, run.odometry[:6], run.scans[:6], key=jr.key(0), params=params)
    full = eqx.tree_at(lambda p: p.step_index, p0, jnp.asarray(5, jnp.int32))
    with pytest.raises(ValueError, match="rows, all written"):
        fastslam.step(full, run.odometry[0], run.scans[0], key=jr.key(0), params=params)
    with pytest.raises(ValueError, match="odometry_cov"):
        _params(run, odometry_cov=-jnp.eye(3))
    with pytest.raises(ValueError, match="num_particles"):
        fastslam.init_particles(0, run.poses[0], SPEC, 5)
    with pytest.raises(ValueError, match="threshold"):
        fastslam.resample(p0, key=jr.key(0), threshold=2.0)


# --------------------------------------------------------------------------- real data


@pytest.mark.slow
@pytest.mark.runtime_bound
def test_intel_raw_prefix_against_gmapping(datasets):
    """First 200 scans of Intel raw (the robot drives from scan ~25), 6 particles at 10 cm, the
    CLI's GMapping-style configuration (kernel score, 0.5 m / 0.25 rad updates, matching in
    between) with 15 hill-climbing iterations instead of 25, float32. Relation error to
    GMapping's matched poses over the 9 relations of the 10 matched scans must meet the issue's
    bound (0.10 m / 2 deg) and beat raw odometry by a wide margin.

    Cost is particles x iterations per scan (the matcher dominates): 6 x 15 is 36% of the CLI's
    10 x 25. The step halves after every non-improving iteration (0.1 m / 2^10 < 0.1 mm), so 15
    iterations leave room for 5 moves. Measured with this configuration: 0.082 m / 0.72 deg
    (odometry 0.522 m / 13.3 deg); 5 particles on 180 scans gave 0.104 m (fails the bound)."""
    from jaxslam.cli._fastslam import fastslam_params

    d = datasets / "laser"
    log = io.read_carmen(d / "intel-mrpt-raw.log.gz")
    gm = io.read_gfs_matches(d / "intel-mrpt-raw_gfs_matches.txt")
    S, fr = 200, log.front
    odo_pose = jnp.asarray(fr.odom_pose[:S], jnp.float32)
    prev = jnp.concatenate([odo_pose[:1], odo_pose[:-1]], axis=0)
    inc = jax.vmap(geometry.between)(prev, odo_pose)  # increment ending at each scan (0 first)
    spec = grid.spec_from_poses(fr.odom_pose[:S], resolution=0.1, max_range=15.0, margin=2.0)
    N = 6
    params = fastslam_params(fr, spec, N, iterations=15)
    p0 = fastslam.init_particles(N, odo_pose[0], spec, S)
    z = jnp.asarray(fr.ranges[:S], jnp.float32)
    res = fastslam.run(p0, inc, z, key=jr.key(0), params=params, check_extent=False)
    traj = np.asarray(res.trajectory, np.float64)
    assert np.all(np.isfinite(traj)) and np.all(np.isfinite(np.asarray(res.map)))
    assert 0 < int(np.sum(np.asarray(res.updated))) < S
    sel = gm.raw_index < S
    ri, ref = gm.raw_index[sel], jnp.asarray(gm.pose[sel])
    assert len(ri) >= 8
    rel = jax.vmap(geometry.between)(ref[:-1], ref[1:])
    i, j = jnp.asarray(ri[:-1]), jnp.asarray(ri[1:])
    e = metrics.relation_error(jnp.asarray(traj), i, j, rel)
    e_odo = metrics.relation_error(jnp.asarray(fr.odom_pose[:S]), i, j, rel)
    print(
        f"intel prefix relation error: {float(e.translation_mean):.3f} m "
        f"{np.degrees(float(e.rotation_mean)):.2f} deg (odometry "
        f"{float(e_odo.translation_mean):.3f} m {np.degrees(float(e_odo.rotation_mean)):.2f} deg)"
    )
    assert float(e.translation_mean) <= 0.10
    assert np.degrees(float(e.rotation_mean)) <= 2.0
    assert float(e.translation_mean) < 0.3 * float(e_odo.translation_mean)


def test_grid_too_small_fails_clearly_or_reports(laser_run):
    """Returns falling off a too-small grid: a ValueError naming the scan, or ``fits = False``
    with per-scan counts equal to a NumPy count of the endpoints outside the bounds."""
    run = laser_run
    small = grid.GridSpec(origin=np.array([-0.5, -0.5]), resolution=RES, shape=(40, 60))
    params = fastslam.FastSlamParams(
        spec=small,
        angles=run.beam_angles,
        odometry_cov=jnp.zeros((3, 3)),
        mapping=grid.MappingParams(max_range=run.max_range, usable_range=8.0),
        num_iterations=0,
    )
    T = 6
    p0 = fastslam.init_particles(1, run.poses[0], small, T)
    args = (p0, run.increments[:T], run.scans[:T])
    with pytest.raises(ValueError, match=r"too small: \d+ returns of scans\[0\]"):
        fastslam.run(*args, key=jr.key(0), params=params)
    res = fastslam.run(*args, key=jr.key(0), params=params, check_extent=False)
    assert not bool(res.fits)
    P, Z, A = (
        np.asarray(run.poses[1 : T + 1]),
        np.asarray(run.scans[:T]),
        np.asarray(run.beam_angles),
    )
    ex = P[:, :1] + Z * np.cos(P[:, 2:] + A)
    ey = P[:, 1:2] + Z * np.sin(P[:, 2:] + A)
    outside = (ex < -0.5) | (ex >= 5.5) | (ey < -0.5) | (ey >= 3.5)
    expected = np.sum(outside & (Z < float(run.max_range)), axis=1)
    assert expected[0] > 0
    np.testing.assert_array_equal(np.asarray(res.hits_outside), expected)


# --------------------------------------------------------------------------- GMapping kernel score


def _np_kernel_score(g, origin, res, pose, ranges, angles, k, sigma, lsig, null, thr):
    """GMapping's ScanMatcher::likelihoodAndScore written as loops over beams and kernel cells
    (cell centres instead of GMapping's mean hit point; the oracle of ``kernel_score``)."""
    H, W = g.shape
    occ = lambda r, c: 0 <= r < H and 0 <= c < W and g[r, c] > thr
    s = l = 0.0
    for rng, a in zip(ranges, angles):
        if not np.isfinite(rng) or rng < 0:
            continue
        ux, uy = np.cos(pose[2] + a), np.sin(pose[2] + a)
        ex, ey = pose[0] + rng * ux, pose[1] + rng * uy
        row, col = int(np.floor((ey - origin[1]) / res)), int(np.floor((ex - origin[0]) / res))
        br, bc = -int(np.round(np.sqrt(2) * uy)), -int(np.round(np.sqrt(2) * ux))
        best = None
        for dr in range(-k, k + 1):
            for dc in range(-k, k + 1):
                r, c = row + dr, col + dc
                if occ(r, c) and not occ(r + br, c + bc):
                    cx, cy = origin[0] + (c + 0.5) * res, origin[1] + (r + 0.5) * res
                    d2 = (ex - cx) ** 2 + (ey - cy) ** 2
                    best = d2 if best is None else min(best, d2)
        if best is not None:
            s += np.exp(-best / sigma)
            l += -best / lsig
        else:
            l += null / lsig
    return s, l


def test_kernel_score_matches_loop_oracle(getkey):
    rng = np.random.default_rng(4)
    spec = grid.GridSpec(origin=np.array([-0.3, 0.2]), resolution=0.1, shape=(14, 17))
    g = np.where(rng.random(spec.shape) < 0.25, 1.5, -0.7) * rng.random(spec.shape)
    angles = np.linspace(-np.pi, np.pi, 23, endpoint=False)
    score = jax.jit(fastslam.kernel_score, static_argnames="kernel_size")
    matched = []
    for k in (0, 2):
        for _ in range(3):
            pose = np.array([0.5 + rng.random(), 0.9 + rng.random(), rng.uniform(-3, 3)])
            z = rng.uniform(0.0, 1.2, angles.shape)
            z[3], z[7] = np.nan, -1.0  # ignored beams
            kw = dict(sigma=0.05, likelihood_sigma=0.075, null_likelihood=-0.5)
            s, l = score(
                jnp.asarray(g), spec, pose, z, angles, kernel_size=k, occupied_threshold=0.3, **kw
            )
            s_ref, l_ref = _np_kernel_score(
                g, (-0.3, 0.2), 0.1, pose, z, angles, k, 0.05, 0.075, -0.5, 0.3
            )
            np.testing.assert_allclose([float(s), float(l)], [s_ref, l_ref], rtol=1e-9, atol=1e-9)
            matched.append(s_ref > 0)
    assert sum(matched) >= 4  # beams matched in most cases (the comparison is not vacuous)


def test_kernel_score_free_cell_rule():
    """A wall cell matches a beam only when the cell in front of it (toward the sensor) is not
    occupied: a two-cell-thick wall matches only at its front face."""
    spec = grid.GridSpec(origin=np.array([0.0, 0.0]), resolution=0.1, shape=(5, 10))
    g = np.zeros(spec.shape)
    g[:, 5] = 2.0  # wall at x in [0.5, 0.6)
    pose = np.array([0.05, 0.25, 0.0])
    one = jax.jit(
        lambda g, r: fastslam.kernel_score(g, spec, pose, r[None], jnp.zeros(1), kernel_size=0)
    )
    s, l = one(g, 0.5)
    np.testing.assert_allclose(float(s), 1.0, rtol=1e-12)  # endpoint at the cell's centre
    np.testing.assert_allclose(float(l), 0.0, atol=1e-12)
    g2 = g.copy()
    g2[:, 4] = 2.0  # thicker wall: the cell x in [0.5, 0.6) is now behind an occupied cell
    s2, l2 = one(g2, 0.5)
    assert float(s2) == 0.0
    np.testing.assert_allclose(float(l2), -0.5 / 0.075, rtol=1e-12)
    s3, _ = one(g2, 0.38)  # the front face (x in [0.4, 0.5)) matches, 2 cm off its centre
    np.testing.assert_allclose(float(s3), np.exp(-(0.02**2) / 0.05), rtol=1e-9)


# --------------------------------------------------------------------------- GMapping options


def test_update_gating_maps_only_after_enough_motion(laser_run):
    """update_distance / update_angle: with exact odometry and one particle, the map equals
    known-pose mapping of exactly the scans a NumPy accumulation of |(dx, dy)| and |dθ| selects."""
    run = laser_run
    T = 40
    params = _params(
        run,
        odometry_cov=jnp.zeros((3, 3)),
        num_iterations=0,
        scorer="kernel",
        update_distance=0.3,
        update_angle=0.2,
    )
    p0 = fastslam.init_particles(1, run.poses[0], SPEC, T)
    res = fastslam.run(p0, run.increments[:T], run.scans[:T], key=jr.key(2), params=params)
    inc = np.asarray(run.increments[:T])
    expected, d, a = [], 0.0, 0.0
    for t in range(T):
        d += np.hypot(inc[t, 0], inc[t, 1])
        a += abs(inc[t, 2])
        up = t == 0 or d >= 0.3 or a >= 0.2
        expected.append(up)
        if up:
            d = a = 0.0
    expected = np.array(expected)
    np.testing.assert_array_equal(np.asarray(res.updated), expected)
    assert 3 < expected.sum() < T - 3
    mapping = grid.MappingParams(max_range=run.max_range, usable_range=8.0)
    sel = np.flatnonzero(expected)
    ref = grid.build_map(SPEC, run.poses[1:][sel], run.scans[sel], run.beam_angles, mapping)
    np.testing.assert_allclose(np.asarray(res.map), np.asarray(ref), atol=1e-12)
    np.testing.assert_allclose(res.trajectory, run.poses[1 : T + 1], atol=1e-9)


def test_motion_noise_standard_deviations(getkey):
    """GMapping's drawFromMotion: per-axis standard deviations srr|dx| + str|dθ| + 0.3 srr|dy|,
    srr|dy| + str|dθ| + 0.3 srr|dx| and stt|dθ| + srt|(dx, dy)| on the increment."""
    spec = grid.GridSpec(origin=np.array([-1.0, -1.0]), resolution=0.5, shape=(4, 4))
    noise = (0.1, 0.2, 0.05, 0.3)
    params = fastslam.FastSlamParams(
        spec=spec,
        angles=jnp.zeros(1),
        odometry_cov=jnp.zeros((3, 3)),
        mapping=grid.MappingParams(usable_range=0.5),
        num_iterations=0,
        scorer="kernel",
        motion_noise=noise,
        resample_threshold=0.0,
    )
    n = 20000
    u = jnp.array([0.4, -0.2, 0.3])
    p0 = fastslam.init_particles(n, jnp.zeros(3), spec, 1)
    step = jax.jit(lambda p, k: fastslam.step(p, u, jnp.array([jnp.nan]), key=k, params=params))
    out, _ = step(p0, getkey())
    # From the origin with theta = 0, x' = u + w (up to the wrap of theta).
    w = np.asarray(out.poses) - np.asarray(u)
    srr, srt, s_tr, stt = noise
    dx, dy, dt = 0.4, 0.2, 0.3
    want = [
        srr * dx + s_tr * dt + 0.3 * srr * dy,
        srr * dy + s_tr * dt + 0.3 * srr * dx,
        stt * dt + srt * np.hypot(dx, dy),
    ]
    np.testing.assert_allclose(w.std(axis=0), want, rtol=0.03)  # 3 sigma of a 20000 sample std
    np.testing.assert_allclose(w.mean(axis=0), 0.0, atol=4 * max(want) / np.sqrt(n))


def test_bad_gmapping_options_are_clear_errors(laser_run):
    run = laser_run
    with pytest.raises(ValueError, match="scorer"):
        _params(run, scorer="beam")
    with pytest.raises(ValueError, match="motion_noise"):
        _params(run, motion_noise=(0.1, 0.2, -0.1, 0.2))
    with pytest.raises(ValueError, match="motion_noise"):
        _params(run, motion_noise=(0.1, 0.2))
    with pytest.raises(ValueError, match="update_distance"):
        _params(run, update_distance=-1.0)
    for bad in (-1, True, 2.0):  # a bool is not a size
        with pytest.raises(ValueError, match="kernel_size must be a Python int >= 0"):
            _params(run, kernel_size=bad)
        with pytest.raises(ValueError, match="kernel_size must be a Python int >= 0"):
            fastslam.kernel_score(
                np.zeros((4, 4)), grid.GridSpec(origin=np.zeros(2), resolution=0.1, shape=(4, 4)),
                np.zeros(3), np.ones(1), np.zeros(1), kernel_size=bad,
            )  # fmt: skip
