"""jaxslam.grid: grid geometry, log-odds mapping with known poses, EDT, likelihood field, files."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import binary_dilation, distance_transform_edt

from jaxslam import grid, io, plot, sim

L_OCC = 0.8472978603872037
L_FREE = -0.4054651081081644


def _spec(rows=20, cols=30, res=0.1, origin=(0.0, 0.0)):
    return grid.GridSpec(origin=jnp.asarray(origin), resolution=res, shape=(rows, cols))


# jitted once per static configuration (spec shape/resolution, usable range) and reused
_integrate = eqx.filter_jit(grid.integrate_scan)
_build = eqx.filter_jit(grid.build_map)
# the default laser run, simulated by two tests: one compile instead of op-by-op dispatch each
_laser_run = eqx.filter_jit(sim.simulate_laser_run)


def _one_beam(spec, pose, r, angle, params):
    g = jnp.zeros(spec.shape)
    z, a = jnp.array([r], dtype=float), jnp.array([angle], dtype=float)
    return np.asarray(_integrate(g, spec, jnp.asarray(pose, dtype=float), z, a, params))


def _traversed_cells(spec, pose, length, angle, h=1e-5):
    """Cells a segment passes through and the length of its chord in each, by dense NumPy
    sampling (an independent oracle)."""
    s = np.arange(0.0, length, h)
    x = pose[0] + s * np.cos(pose[2] + angle)
    y = pose[1] + s * np.sin(pose[2] + angle)
    o = np.asarray(spec.origin)
    rows = np.floor((y - o[1]) / spec.resolution).astype(int)
    cols = np.floor((x - o[0]) / spec.resolution).astype(int)
    cells, counts = np.unique(np.stack([rows, cols], 1), axis=0, return_counts=True)
    return {(int(r), int(c)): n * h for (r, c), n in zip(cells, counts)}


# --------------------------------------------------------------------------------------------
# grid geometry
# --------------------------------------------------------------------------------------------


def test_world_cell_convention_matches_rasterize_and_plot():
    spec = _spec(rows=8, cols=12, res=0.25, origin=(-1.0, 0.5))
    # a tiny wall inside one cell: rasterize_walls marks exactly that cell
    p = np.array([0.6, 1.4])
    walls = jnp.asarray([[p - 0.01, p + 0.01]])
    occ = np.asarray(
        sim.rasterize_walls(walls, resolution=0.25, origin=spec.origin, shape=spec.shape)
    )
    (r, c) = np.asarray(grid.world_to_cell(spec, jnp.asarray(p)))
    assert np.argwhere(occ).tolist() == [[r, c]]
    assert (r, c) == (math.floor((1.4 - 0.5) / 0.25), math.floor((0.6 + 1.0) / 0.25))
    centre = np.asarray(grid.cell_to_world(spec, jnp.array([r, c])))
    np.testing.assert_allclose(centre, [-1.0 + (c + 0.5) * 0.25, 0.5 + (r + 0.5) * 0.25])
    np.testing.assert_allclose(
        np.asarray(spec.bounds()), plot.grid_extent(spec.shape, np.asarray(spec.origin), 0.25)
    )
    cells = jnp.array([[0, 0], [7, 11], [-1, 0], [0, 12], [8, 3]])
    assert np.asarray(grid.in_bounds(spec, cells)).tolist() == [True, True, False, False, False]
    # cell_to_world then world_to_cell is the identity on cells
    rc = jnp.stack(jnp.meshgrid(jnp.arange(8), jnp.arange(12), indexing="ij"), -1).reshape(-1, 2)
    assert np.array_equal(np.asarray(grid.world_to_cell(spec, grid.cell_to_world(spec, rc))), rc)
    # far-away and non-finite points stay out of bounds (no int overflow wrapping them inside)
    far = jnp.array([[1e12, 1e12], [-1e12, 0.6], [jnp.nan, 1.0]])
    assert not np.any(np.asarray(grid.in_bounds(spec, grid.world_to_cell(spec, far))))


def test_spec_validation():
    with pytest.raises(ValueError, match="resolution"):
        grid.GridSpec(origin=jnp.zeros(2), resolution=0.0, shape=(3, 3))
    with pytest.raises(ValueError, match="shape"):
        grid.GridSpec(origin=jnp.zeros(2), resolution=0.1, shape=(0, 3))
    with pytest.raises(ValueError, match="origin"):
        grid.GridSpec(origin=jnp.zeros(3), resolution=0.1, shape=(3, 3))
    with pytest.raises(ValueError, match="origin"):
        grid.GridSpec(origin=jnp.array([0.0, jnp.nan]), resolution=0.1, shape=(3, 3))


def test_spec_from_poses_and_check_extent():
    poses = np.array([[1.0, 2.0, 0.0], [4.0, -1.0, 1.0]])
    spec = grid.spec_from_poses(poses, resolution=0.1, max_range=3.0)
    assert grid.fits_extent(spec, poses, 3.0)
    b = np.asarray(spec.bounds())
    # smallest snapped grid: each side within one cell of the needed extent
    need = np.array([1.0 - 3.0, 4.0 + 3.0, -1.0 - 3.0, 2.0 + 3.0])
    assert np.all(b[[0, 2]] <= need[[0, 2]] + 1e-9) and np.all(b[[1, 3]] >= need[[1, 3]] - 1e-9)
    assert np.all(np.abs(b - need) < 0.1 + 1e-9)
    grid.check_extent(spec, poses, 3.0)
    assert not grid.fits_extent(spec, poses, 3.5)
    with pytest.raises(ValueError, match=r"spec: .*max_range=3.5.*spec_from_poses"):
        grid.check_extent(spec, poses, 3.5)
    with pytest.raises(ValueError, match="poses"):
        grid.spec_from_poses(np.zeros((2, 2)), resolution=0.1, max_range=1.0)
    with pytest.raises(ValueError, match="poses must be finite"):
        grid.spec_from_poses(np.array([[0.0, np.nan, 0.0]]), resolution=0.1, max_range=1.0)


# --------------------------------------------------------------------------------------------
# inverse sensor model and mapping
# --------------------------------------------------------------------------------------------


def test_single_beam_three_zones_axis_aligned():
    spec = _spec(rows=40, cols=60)
    # usable_range as in the oblique test (static: the compiled one-beam update is shared); both
    # beams here end well inside it
    params = grid.MappingParams(usable_range=3.0)
    # along +x from (0.05, 0.55): robot in cell (5, 0); hit at x = 1.28, cell (5, 12)
    g = _one_beam(spec, [0.05, 0.55, 0.0], 1.23, 0.0, params)
    expected = np.zeros(spec.shape)
    expected[5, 0:12] = L_FREE  # free once per cell (per-beam dedupe of the half-cell samples)
    expected[5, 12] = L_OCC  # occupied at the hit cell; unknown (0) beyond and elsewhere
    np.testing.assert_allclose(g, expected, atol=1e-12)
    # the same beam pointing -y from the robot rotated by -pi/2 (world beam angle -pi/2 + 0)
    g = _one_beam(spec, [0.15, 0.95, -np.pi / 2], 0.5, 0.0, params)
    expected = np.zeros(spec.shape)
    expected[5:10, 1] = L_FREE
    expected[4, 1] = L_OCC  # y = 0.45
    np.testing.assert_allclose(g, expected, atol=1e-12)


@pytest.mark.parametrize("angle", [0.3, 2.2, -1.1])
def test_single_beam_zones_oblique(angle):
    spec = _spec(rows=40, cols=60)
    params = grid.MappingParams(usable_range=3.0)
    pose = np.array([2.03, 1.97, 0.4])
    r = 1.377
    g = _one_beam(spec, pose, r, angle, params)
    phi = pose[2] + angle
    end = (
        int(math.floor((pose[1] + r * math.sin(phi)) / 0.1)),
        int(math.floor((pose[0] + r * math.cos(phi)) / 0.1)),
    )
    assert g[end] == pytest.approx(L_OCC)
    assert np.count_nonzero(g > 0) == 1
    free = {tuple(int(v) for v in rc) for rc in np.argwhere(g < 0)}
    np.testing.assert_allclose(g[g < 0], L_FREE)  # each cell updated once
    chords = _traversed_cells(spec, pose, r, angle)
    traversed = set(chords) - {end}
    assert free <= traversed  # nothing beyond the hit, nothing off the ray
    # half-cell sampling (step 0.05) can skip only cells whose chord is shorter than a step
    assert {c for c in traversed if chords[c] > 0.05 + 1e-4} <= free
    assert len(free) >= len(traversed) // 2
    robot = (int(pose[1] // 0.1), int(pose[0] // 0.1))
    assert robot in free


def test_no_return_and_far_beams_only_clear():
    spec = _spec(rows=40, cols=60)
    params = grid.MappingParams(usable_range=2.0, max_range=4.0)
    pose = [0.02, 0.55, 0.0]
    for r in (4.0, 50.0, 3.0):  # no-return code, above it, and a real echo beyond usable range
        g = _one_beam(spec, pose, r, 0.0, params)
        assert not np.any(g > 0)
        expected = np.zeros(spec.shape)
        expected[5, 0:20] = L_FREE  # samples s < 2.0 reach x < 2.02
        np.testing.assert_allclose(g, expected, atol=1e-12)
    # a no-return reading shorter than the usable range clears only up to itself
    params = grid.MappingParams(usable_range=10.0, max_range=1.0)
    g = _one_beam(spec, pose, 1.0, 0.0, params)
    expected = np.zeros(spec.shape)
    expected[5, 0:10] = L_FREE  # samples s < 1.0 reach x <= 0.97
    np.testing.assert_allclose(g, expected, atol=1e-12)
    # NaN / negative beams update nothing inside the jitted core
    for r in (np.nan, -1.0, np.inf):
        assert not np.any(_one_beam(spec, pose, r, 0.0, params))


def test_clamping():
    spec = _spec(rows=40, cols=60)
    params = grid.MappingParams(usable_range=2.5, l_min=-1.0, l_max=2.0)
    pose = jnp.array([0.05, 0.55, 0.0])
    # 40 beams in the same direction within one scan: clamped after the scan
    z = jnp.full((40,), 1.23)
    a = jnp.zeros((40,))
    g = np.asarray(_integrate(jnp.zeros(spec.shape), spec, pose, z, a, params))
    assert g[5, 12] == pytest.approx(2.0)
    np.testing.assert_allclose(g[5, 0:12], -1.0)
    # repeated scans stay clamped; untouched cells keep their values (even out of bounds)
    init = jnp.zeros(spec.shape).at[0, 0].set(7.0)
    scans = jnp.full((6, 3), 1.23)
    g = np.asarray(_build(spec, jnp.tile(pose, (6, 1)), scans, jnp.zeros(3), params, initial=init))
    assert g[5, 12] == pytest.approx(2.0) and g.max() == 7.0
    np.testing.assert_allclose(g[5, 0:12], -1.0)
    assert g.min() >= -1.0


def test_out_of_bounds_samples_are_dropped(getkey):
    """A small grid equals the matching window of a large grid mapped with the same scans."""
    big = _spec(rows=60, cols=60, origin=(-3.0, -3.0))
    small = _spec(rows=20, cols=20, origin=(0.0, 0.0))
    params = grid.MappingParams(usable_range=4.0)
    angles = jnp.linspace(-np.pi, np.pi, 90, endpoint=False)
    poses = jnp.array([[0.3, 0.4, 0.2], [1.9, 1.8, 2.0], [-0.5, 1.0, 0.0], [2.5, -0.5, 1.0]])
    # Off the cell corners: a sample exactly on a cell edge falls on either side depending on the
    # last bit of (x - origin) / resolution, which differs between the two origins (and between
    # XLA optimisation levels); that tie is not what this test is about.
    poses = poses + jnp.array([[0.0123, 0.0371, 0.0]])
    ranges = jax.random.uniform(getkey(), (4, 90), minval=0.2, maxval=5.0)
    gb = np.asarray(_build(big, poses, ranges, angles, params))
    gs = np.asarray(_build(small, poses, ranges, angles, params))
    np.testing.assert_allclose(gs, gb[30:50, 30:50], atol=1e-12)
    assert np.any(gs != 0) and np.any(gb[:30] != 0)  # beams did leave the small grid


@pytest.mark.slow
def test_simulated_room_recovers_walls():
    """Known-pose mapping of the default laser run vs the rasterised walls.

    Precision = share of mapped occupied cells (l > 0) within one cell (8-neighbourhood) of a
    wall cell; recall = share of wall cells within one cell of a mapped occupied cell. Measured
    1.00 / 0.93 at 10 cm; asserted >= 0.95 / >= 0.90.
    """
    cfg = sim.default_laser_config()
    run = _laser_run(cfg, key=jax.random.key(3))
    spec = _spec(rows=100, cols=120, res=0.1, origin=(-1.0, -1.0))
    params = grid.MappingParams(usable_range=10.0, max_range=float(cfg.max_range))
    g = _build(spec, run.poses[1:], run.scans, run.beam_angles, params)
    walls = np.asarray(
        sim.rasterize_walls(cfg.walls, resolution=0.1, origin=spec.origin, shape=spec.shape)
    )
    occ = np.asarray(g) > 0
    near = np.ones((3, 3), bool)
    precision = (occ & binary_dilation(walls, near)).sum() / occ.sum()
    recall = (walls & binary_dilation(occ, near)).sum() / walls.sum()
    assert precision >= 0.95 and recall >= 0.90, (precision, recall)
    # free space: cells well inside the room that the robot saw are mostly free
    free = np.asarray(g) < 0
    assert free.sum() > 3 * occ.sum()
    # and hardly any cell the map calls clearly free is a wall cell
    clear = np.asarray(g) < -1.0
    # (measured 1.4%: the walls lie on cell edges, so rasterize_walls also marks the free side)
    assert (clear & walls).sum() <= 0.02 * clear.sum(), ((clear & walls).sum(), clear.sum())


def test_vmap_over_particles_and_jit_match_loop(getkey):
    spec = _spec(rows=30, cols=30)
    params = grid.MappingParams(usable_range=2.0)
    angles = jnp.linspace(-np.pi / 2, np.pi / 2, 19)
    grids = jax.random.uniform(getkey(), (4, 30, 30), minval=-1.0, maxval=1.0)
    poses = jnp.array([[1.5, 1.5, 0.0], [1.0, 2.0, 1.0], [2.2, 0.7, -2.0], [0.1, 0.1, 0.7]])
    ranges = jax.random.uniform(getkey(), (19,), minval=0.3, maxval=2.5)
    f = jax.jit(
        eqx.debug.assert_max_traces(
            jax.vmap(lambda g, p: grid.integrate_scan(g, spec, p, ranges, angles, params)),
            max_traces=1,
        )
    )
    out = f(grids, poses)
    f(grids + 0.1, poses)  # same shapes: no retrace
    for i in range(4):
        ref = _integrate(grids[i], spec, poses[i], ranges, angles, params)
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(ref), atol=1e-12)


def _np_integrate(grid0, spec, pose, ranges, angles, params):
    """Oracle of integrate_scan: per-beam updates of inverse_sensor_model summed with NumPy,
    then clamped at the touched cells: hit cells to [l_min, l_max], cells only traversed (free
    updates, which only lower a cell) at l_min."""
    g = np.array(grid0, dtype=float)
    touched = np.zeros(g.shape, bool)
    hit = np.zeros(g.shape, bool)
    for r, a in zip(ranges, angles):
        cells, delta = grid.inverse_sensor_model(spec, pose, r, a, params)
        cells, delta = np.asarray(cells), np.asarray(delta)
        ok = delta != 0
        np.add.at(g, (cells[ok, 0], cells[ok, 1]), delta[ok])
        touched[cells[ok, 0], cells[ok, 1]] = True
        hit[cells[delta > 0, 0], cells[delta > 0, 1]] = True
    g[touched] = np.maximum(g[touched], float(params.l_min))
    g[hit] = np.minimum(g[hit], float(params.l_max))
    return g


def test_integrate_scans_many_maps_and_passes(getkey, monkeypatch):
    """integrate_scans of several maps equals the per-beam oracle, also when the samples are
    processed in many small passes (the pass size is patched down to 37 samples)."""
    from jaxslam.grid import _mapping

    spec = _spec(rows=30, cols=30)
    params = grid.MappingParams(usable_range=2.0, max_range=2.4, l_min=-1.0, l_max=1.5)
    angles = jnp.linspace(-np.pi, np.pi, 13, endpoint=False)
    # values beyond both bounds: free cells above l_max are only lowered, not capped
    grids = jax.random.uniform(getkey(), (3, 30, 30), minval=-1.2, maxval=2.4)
    poses = jnp.array([[1.5, 1.5, 0.3], [1.0, 2.0, 1.0], [2.2, 0.7, -2.0]])
    ranges = jax.random.uniform(getkey(), (13,), minval=0.0, maxval=2.6)
    ranges = ranges.at[2].set(jnp.nan).at[5].set(2.4)  # ignored beam, no-return beam
    ref = [_np_integrate(grids[i], spec, poses[i], ranges, angles, params) for i in range(3)]
    one_pass = grid.integrate_scans(grids, spec, poses, ranges, angles, params)
    monkeypatch.setattr(_mapping, "_PASS_SAMPLES", 37)
    total = int(np.sum(np.minimum(np.nan_to_num(np.asarray(ranges)), 2.0) // 0.05 + 2))
    assert total > 8 * 37  # several passes
    many = grid.integrate_scans(grids, spec, poses, ranges, angles, params)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(one_pass[i]), ref[i], atol=1e-12)
        np.testing.assert_allclose(np.asarray(many[i]), ref[i], atol=1e-12)
    changed = np.asarray(many) != np.asarray(grids)
    assert np.sum(changed) > 100  # the scan changed the maps
    assert np.any(np.asarray(many)[changed] > 1.5)  # a free cell lowered but still above l_max
    assert np.any(np.asarray(many)[changed] == -1.0)  # and cells clamped at l_min
    with pytest.raises(ValueError, match=r"poses must have shape \(3, 3\)"):
        grid.integrate_scans(grids, spec, poses[:2], ranges, angles, params)
    with pytest.raises(ValueError, match="grids_logodds must have shape"):
        grid.integrate_scans(grids[0], spec, poses, ranges, angles, params)


def test_float32_matches_float64():
    cfg = sim.default_laser_config()
    run = _laser_run(cfg, key=jax.random.key(1))
    spec = _spec(rows=100, cols=120, res=0.1, origin=(-1.0, -1.0))
    params = grid.MappingParams(usable_range=10.0, max_range=8.0)
    P, Z = run.poses[1:], run.scans
    g64 = np.asarray(_build(spec, P, Z, run.beam_angles, params))
    g32 = _build(spec, P.astype(jnp.float32), Z.astype(jnp.float32), run.beam_angles, params)
    assert g32.dtype == jnp.float32
    # samples landing within float32 rounding of a cell edge may change cell: allow a few cells
    assert np.mean(np.abs(np.asarray(g32) - g64) > 1e-5) < 0.003


def test_mapping_bad_input():
    spec = _spec()
    params = grid.MappingParams(usable_range=1.0)
    poses = jnp.zeros((3, 3))
    with pytest.raises(ValueError, match=r"scans\[1, 2\]"):
        grid.build_map(spec, poses, jnp.ones((3, 4)).at[1, 2].set(jnp.nan), jnp.zeros(4), params)
    with pytest.raises(ValueError, match=r"scans\[0, 0\]"):
        grid.build_map(spec, poses, -jnp.ones((3, 4)), jnp.zeros(4), params)
    with pytest.raises(ValueError, match="one per pose"):
        grid.build_map(spec, poses, jnp.ones((2, 4)), jnp.zeros(4), params)
    with pytest.raises(ValueError, match="angles"):
        grid.build_map(spec, poses, jnp.ones((3, 4)), jnp.zeros(5), params)
    with pytest.raises(ValueError, match="grid_logodds"):
        grid.integrate_scan(jnp.zeros((5, 5)), spec, poses[0], jnp.ones(4), jnp.zeros(4), params)
    with pytest.raises(ValueError, match="l_occ"):
        grid.MappingParams(l_occ=-0.1)
    with pytest.raises(ValueError, match="l_free"):
        grid.MappingParams(l_free=0.1)
    with pytest.raises(ValueError, match="usable_range"):
        grid.MappingParams(usable_range=0.0)
    assert grid.num_ray_samples(spec, grid.MappingParams(usable_range=1.0)) == 21


# --------------------------------------------------------------------------------------------
# distance transform and likelihood field
# --------------------------------------------------------------------------------------------


def _brute_edt(occ, res, cap):
    pts = np.argwhere(occ)
    rr, cc = np.meshgrid(np.arange(occ.shape[0]), np.arange(occ.shape[1]), indexing="ij")
    if len(pts) == 0:
        return np.full(occ.shape, cap)
    d2 = (rr[..., None] - pts[:, 0]) ** 2 + (cc[..., None] - pts[:, 1]) ** 2
    return np.minimum(np.sqrt(d2.min(-1)) * res, cap)


# module level: compiled once for all four densities (one shape), not once per parametrization
_edt = jax.jit(lambda o: grid.distance_transform(o, resolution=0.05, max_distance=0.6))
_edt_stack = jax.jit(
    jax.vmap(lambda o: grid.distance_transform(o, resolution=0.05, max_distance=0.6))
)


@pytest.mark.parametrize("density", [0.0, 0.003, 0.02, 0.3])
def test_distance_transform_equals_brute_force(density):
    rng = np.random.default_rng(int(density * 1000))
    for _ in range(3):
        occ = rng.random((23, 31)) < density
        D = np.asarray(_edt(jnp.asarray(occ)))
        np.testing.assert_allclose(D, _brute_edt(occ, 0.05, 0.6), atol=1e-12)
        if occ.any():
            ref = np.minimum(distance_transform_edt(~occ) * 0.05, 0.6)
            np.testing.assert_allclose(D, ref, atol=1e-12)
    # vmap over a stack of grids
    occs = rng.random((3, 23, 31)) < 0.01
    Ds = _edt_stack(jnp.asarray(occs))
    for o, Dv in zip(occs, Ds):
        np.testing.assert_allclose(np.asarray(Dv), _brute_edt(o, 0.05, 0.6), atol=1e-12)
    with pytest.raises(ValueError, match="boolean"):
        grid.distance_transform(jnp.zeros((3, 3)), resolution=0.1, max_distance=1.0)


def test_likelihood_field_closed_form_one_beam():
    spec = _spec(rows=20, cols=20)
    occ = jnp.zeros(spec.shape, bool).at[10, 15].set(True)  # centre (1.55, 1.05)
    D = grid.distance_transform(occ, resolution=0.1, max_distance=1.0)
    lp = grid.LikelihoodFieldParams(
        sigma_hit=0.2, z_hit=0.8, z_rand=0.15, z_max=0.05, max_range=5.0
    )
    pose = jnp.array([0.55, 1.05, 0.0])  # a cell centre, so bilinear = exact at centres
    # endpoint at x = 1.35 (a centre, 0.2 m from the obstacle centre) and a max-range beam
    z = jnp.array([0.8, 5.0])
    a = jnp.array([0.0, 0.3])
    got = grid.likelihood_field_log_prob(D, spec, pose, z, a, lp)
    p_hit = 0.8 * math.exp(-0.5 * (0.2 / 0.2) ** 2) / (0.2 * math.sqrt(2 * math.pi))
    want = math.log(p_hit + 0.15 / 5.0) + math.log(0.05 + 0.15 / 5.0)
    assert float(got) == pytest.approx(want, rel=1e-10)
    # bilinear halfway between two centres at distances 0.2 and 0.1
    d = grid.lookup_distance(D, spec, jnp.array([1.40, 1.05]), 1.0)
    assert float(d) == pytest.approx(0.15)
    # outside the grid: the `outside` value
    assert float(grid.lookup_distance(D, spec, jnp.array([-5.0, 0.0]), 1.0)) == 1.0


def test_likelihood_field_peaks_at_true_pose(getkey):
    cfg = sim.default_laser_config()
    spec = _spec(rows=100, cols=120, res=0.1, origin=(-1.0, -1.0))
    walls = sim.rasterize_walls(cfg.walls, resolution=0.1, origin=spec.origin, shape=spec.shape)
    D = grid.distance_transform(walls, resolution=0.1, max_distance=1.0)
    lp = grid.LikelihoodFieldParams(sigma_hit=0.1, max_range=8.0, max_distance=1.0)
    true = jnp.array([[1.5, 1.5, 0.3], [4.7, 4.1, 2.0], [8.3, 5.9, -1.2]])
    f = jax.jit(
        jax.vmap(
            lambda p, z: grid.likelihood_field_log_prob(
                D, spec, p, z, sim.beam_angles(61, np.pi), lp
            ),
            in_axes=(0, None),
        )
    )
    # 16 perturbations, each at least 0.1 m or 0.03 rad away from the true pose
    u = jax.random.uniform(getkey(), (16, 3), minval=-1.0, maxval=1.0)
    d = jnp.concatenate(
        [
            jnp.concatenate([0.1 + 0.2 * jnp.abs(u[:8, :1]), 0.3 * u[:8, 1:2], 0.1 * u[:8, 2:]], 1),
            jnp.concatenate([0.05 * u[8:, :2], 0.03 + 0.07 * jnp.abs(u[8:, 2:])], 1),
        ]
    )
    d = d * jnp.where(jax.random.bernoulli(getkey(), 0.5, (16, 3)), 1.0, -1.0)
    for x in true:
        z = sim.raycast_segments(x, cfg.walls, n_beams=61, fov=np.pi, max_range=8.0)
        others = f(x[None, :] + d, z)
        at_true = f(x[None, :] + jnp.zeros((16, 3)), z)[0]
        assert np.all(np.asarray(others) < float(at_true))
    # the pose gradient matches a central finite difference (what a scan matcher uses)
    x = true[0] + jnp.array([0.037, -0.021, 0.011])
    z = sim.raycast_segments(true[0], cfg.walls, n_beams=61, fov=np.pi, max_range=8.0)
    fun = jax.jit(
        lambda p: grid.likelihood_field_log_prob(D, spec, p, z, sim.beam_angles(61, np.pi), lp)
    )
    g = np.asarray(jax.jit(jax.grad(fun))(x))
    h = 1e-6
    fd = [(fun(x + h * e) - fun(x - h * e)) / (2 * h) for e in jnp.eye(3)]
    np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------


def test_map_server_round_trip(tmp_path):
    spec = _spec(rows=5, cols=7, res=0.05, origin=(-1.25, 3.5))
    l = np.zeros(spec.shape)
    l[0, 0] = 3.0  # p = 0.95 occupied
    l[4, 6] = -3.0  # p = 0.047 free
    l[2, 3] = 0.62  # p = 0.650 (just above 0.65? log(0.65/0.35) = 0.619): occupied
    l[1, 1] = 0.6  # p = 0.646 unknown
    l[3, 2] = -1.4  # p = 0.198 unknown (free needs p < 0.196)
    l[3, 3] = -1.42  # p = 0.1947 free
    pgm, yml = grid.write_map_server(tmp_path / "out" / "map.pgm", l, spec)
    assert pgm.name == "map.pgm" and yml.name == "map.yaml"
    raw = pgm.read_bytes()
    header = b"P5\n# jaxslam occupancy grid\n7 5\n255\n"
    assert raw[: len(header)] == header and len(raw) == len(header) + 35
    want = np.full(spec.shape, 205, np.uint8)
    want[0, 0] = want[2, 3] = 0
    want[4, 6] = want[3, 3] = 254
    assert raw[len(header) :] == want[::-1].tobytes()  # top row (largest y) first
    text = yml.read_text().splitlines()
    assert text == [
        "image: map.pgm",
        "resolution: 0.05",
        "origin: [-1.25, 3.5, 0.0]",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
    ]
    m = grid.read_map_server(yml)
    expected = np.full(spec.shape, -1, np.int8)
    expected[0, 0] = expected[2, 3] = 100
    expected[4, 6] = expected[3, 3] = 0
    assert np.array_equal(m.occupancy, expected)
    # image is top row first: the bottom-left occupied cell is the last image row's first pixel
    assert m.image[-1, 0] == 0 and m.image[0, -1] == 254 and m.image[2, 1] == 205
    assert m.image.shape == (5, 7) and set(np.unique(m.image).tolist()) == {0, 205, 254}
    s = m.spec()
    assert s.shape == spec.shape and s.resolution == 0.05
    np.testing.assert_allclose(np.asarray(s.origin), [-1.25, 3.5])


def test_map_server_reader_errors(tmp_path):
    spec = _spec(rows=3, cols=4)
    pgm, yml = grid.write_map_server(tmp_path / "map.pgm", np.zeros((3, 4)), spec)
    good = yml.read_text()
    yml.write_text(good.replace("resolution: 0.1", "resolution: abc"))
    with pytest.raises(io.DataFormatError, match=r"map\.yaml:2: resolution must be a number"):
        grid.read_map_server(yml)
    yml.write_text(good.replace("negate: 0\n", "negate: 0\nnegate: 1\n"))
    with pytest.raises(io.DataFormatError, match=r"map\.yaml:5: duplicate key"):
        grid.read_map_server(yml)
    yml.write_text(good.replace("free_thresh: 0.196\n", ""))
    with pytest.raises(io.DataFormatError, match="free_thresh"):
        grid.read_map_server(yml)
    yml.write_text(good)
    pgm.write_bytes(pgm.read_bytes()[:-1])
    with pytest.raises(io.DataFormatError, match=r"map\.pgm:\d+: expected 12 pixel bytes"):
        grid.read_map_server(yml)
    pgm.write_bytes(b"P2\n4 3\n255\n" + bytes(12))
    with pytest.raises(io.DataFormatError, match=r"map\.pgm:1: expected a binary PGM"):
        grid.read_map_server(yml)
    with pytest.raises(ValueError, match="shape"):
        grid.write_map_server(tmp_path / "m.pgm", np.zeros((2, 2)), spec)


def test_png(tmp_path):
    l = np.array([[0.0, 50.0], [-50.0, 0.0]])
    path = grid.write_png(tmp_path / "map.png", l)
    img = np.asarray(Image.open(path))
    assert img.dtype == np.uint8 and img.shape == (2, 2)
    # top row = grid row 1: [free, unknown]; bottom row = grid row 0: [unknown, occupied]
    assert img.tolist() == [[255, 128], [128, 0]]


# --------------------------------------------------------------------------------------------
# real data
# --------------------------------------------------------------------------------------------


@pytest.mark.data
@pytest.mark.slow
def test_intel_corrected_map_is_consistent(datasets):
    """Map the even scans of the first 200 of intel-corrected at 10 cm with GMapping's poses;
    the hits (r < 10 m) of the 100 held-out odd scans fall in or next to occupied cells.

    Measured: 95% of 16.7 k held-out endpoints lie within 1 cell (0.1 m) of an occupied cell,
    97% within 2 cells. Asserted: >= 90% / >= 95%.
    """
    log = io.read_carmen(datasets / "laser" / "intel-corrected.log.gz")
    sc = log.front
    P, Z, A = sc.pose[:200], sc.ranges[:200], sc.angles[0]
    assert np.allclose(sc.angles, A[None])
    params = grid.MappingParams(usable_range=10.0, max_range=float(sc.max_range[0]))
    spec = grid.spec_from_poses(P, resolution=0.1, max_range=10.0)
    g = grid.build_map(spec, P[0::2], Z[0::2], A, params)
    D = np.asarray(grid.distance_transform(g > 0, resolution=0.1, max_distance=1.0))
    Ph, Zh = P[1::2], Z[1::2]
    phi = Ph[:, 2:3] + A[None]
    hit = Zh < 10.0
    ends = np.stack(
        [(Ph[:, 0:1] + Zh * np.cos(phi))[hit], (Ph[:, 1:2] + Zh * np.sin(phi))[hit]], axis=-1
    )
    rc = np.asarray(grid.world_to_cell(spec, ends))
    assert np.all(np.asarray(grid.in_bounds(spec, rc)))
    d = D[rc[:, 0], rc[:, 1]]
    assert hit.sum() > 10_000
    within1, within2 = np.mean(d <= 0.1 + 1e-9), np.mean(d <= 0.2 + 1e-9)
    assert within1 >= 0.90 and within2 >= 0.95, (within1, within2)
