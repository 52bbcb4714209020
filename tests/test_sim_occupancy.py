"""jaxslam.sim occupancy world: ray casting (exact and grid), rasterisation, the laser scenario."""

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxslam import sim


def square_room(half: float) -> jnp.ndarray:
    h = half
    c = [[-h, -h], [h, -h], [h, h], [-h, h]]
    return jnp.array([[c[i], c[(i + 1) % 4]] for i in range(4)])


# ---------------------------------------------------------------- exact ray casting
def test_beam_angles_convention():
    a = np.asarray(sim.beam_angles(5, np.pi))
    np.testing.assert_allclose(a, [-np.pi / 2, -np.pi / 4, 0.0, np.pi / 4, np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(np.asarray(sim.beam_angles(1, 1.0)), [0.0])
    with pytest.raises(ValueError, match="n_beams"):
        sim.beam_angles(0, 1.0)


@pytest.mark.parametrize("theta", [0.0, 0.4, -0.9])
def test_single_wall_closed_form(theta):
    # a wall on the line x = d (y in [-50, 50]); from the origin, a beam at world angle phi hits at
    # d / cos(phi) when cos(phi) > 0 and that is within range; otherwise max_range.
    d, max_range = 3.0, 10.0
    wall = jnp.array([[[d, -50.0], [d, 50.0]]])
    n, fov = 37, 1.5 * np.pi
    r = np.asarray(
        sim.raycast_segments(
            jnp.array([0.0, 0.0, theta]), wall, n_beams=n, fov=fov, max_range=max_range
        )
    )
    phi = theta + (-fov / 2 + np.arange(n) * fov / (n - 1))
    c = np.cos(phi)
    expect = np.where(c > 1e-12, d / np.where(c > 1e-12, c, 1.0), np.inf)
    expect = np.minimum(expect, max_range)
    np.testing.assert_allclose(r, expect, rtol=1e-12, atol=1e-12)
    assert np.any(r < max_range) and np.any(r == max_range)


def test_ray_misses_short_wall_and_hits_nearest():
    # two walls ahead at x = 2 (short, y in [1, 2]) and x = 5 (long): the ray along +x passes the
    # short one and stops at the long one; one tilted to y = 1.5 at x = 2 stops at the short one
    walls = jnp.array([[[2.0, 1.0], [2.0, 2.0]], [[5.0, -10.0], [5.0, 10.0]]])
    assert float(sim.ray_segment_distance(jnp.zeros(2), 0.0, walls, 20.0)) == pytest.approx(
        5.0, abs=1e-12
    )
    a = np.arctan2(1.5, 2.0)
    assert float(sim.ray_segment_distance(jnp.zeros(2), a, walls, 20.0)) == pytest.approx(
        2.5, abs=1e-12
    )
    # pointing away: nothing behind the sensor is hit
    assert float(sim.ray_segment_distance(jnp.zeros(2), np.pi, walls, 20.0)) == 20.0


def test_square_room_from_centre():
    half = 2.0
    walls = square_room(half)
    r = np.asarray(
        sim.raycast_segments(
            jnp.array([0.0, 0.0, 0.0]), walls, n_beams=9, fov=2 * np.pi, max_range=10.0
        )
    )
    # beams every 45 degrees from -pi: axes at half, diagonals at half * sqrt(2)
    expect = np.array([half, half * np.sqrt(2)] * 4 + [half])
    np.testing.assert_allclose(r, expect, rtol=1e-12)
    # the same from the grid ray-cast: within one cell (walls thicken to whole cells) plus a step
    res = 0.05
    g = sim.rasterize_walls(
        walls, resolution=res, origin=jnp.array([-2.51, -2.51]), shape=(101, 101)
    )
    # one compiled ray cast (the grid is an argument), reused for the empty grid below
    cast = jax.jit(
        lambda p, grid: sim.raycast_grid(
            p,
            grid,
            resolution=res,
            origin=jnp.array([-2.51, -2.51]),
            n_beams=9,
            fov=2 * np.pi,
            max_range=10.0,
        )
    )
    rg = np.asarray(cast(jnp.array([0.0, 0.0, 0.0]), g))
    assert np.all(rg <= expect + 0.5 * res + 1e-9)  # first sample inside the wall's cell
    assert np.all(rg >= expect - np.sqrt(2) * res - 1e-9)  # wall cells reach at most a cell inward
    # and max_range when the grid holds nothing (same shapes: no second compilation)
    re = cast(jnp.array([0.3, -0.2, 1.0]), jnp.zeros_like(g))
    np.testing.assert_array_equal(np.asarray(re), 10.0)


def test_raycast_segments_vmap_and_float32():
    walls = square_room(3.0)
    poses = jnp.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5], [-2.0, 2.0, -2.0]])
    f = jax.jit(
        jax.vmap(lambda p: sim.raycast_segments(p, walls, n_beams=16, fov=np.pi, max_range=9.0))
    )
    batch = np.asarray(f(poses))
    for i in range(3):
        single = np.asarray(
            sim.raycast_segments(poses[i], walls, n_beams=16, fov=np.pi, max_range=9.0)
        )
        np.testing.assert_allclose(batch[i], single, rtol=1e-12)
    with jax.enable_x64(False):
        r32 = sim.raycast_segments(
            jnp.asarray(poses[1], jnp.float32),
            jnp.asarray(walls, jnp.float32),
            n_beams=16,
            fov=np.pi,
            max_range=9.0,
        )
        assert r32.dtype == jnp.float32
        r32 = np.asarray(r32)
    np.testing.assert_allclose(r32, batch[1], rtol=1e-5)


# ---------------------------------------------------------------- rasterisation
def test_rasterize_axis_aligned_segment():
    seg = jnp.array([[[0.25, 0.55], [0.95, 0.55]]])
    g = np.asarray(sim.rasterize_walls(seg, resolution=0.1, origin=jnp.zeros(2), shape=(10, 12)))
    expect = np.zeros((10, 12), bool)
    expect[5, 2:10] = True  # row = floor(0.55 / 0.1) = 5, cols 2..9
    np.testing.assert_array_equal(g, expect)


def test_rasterize_wall_on_cell_boundaries_marks_both_sides():
    """Walls on integer coordinates with 0.1 m cells lie on cell boundaries, where ``origin +
    col r`` rounds either way (it differed with the XLA optimisation level): for several origins
    the vertical wall x = 1 and the horizontal wall y = 1 each mark the two cells beside them,
    over exactly the cells they span, and nothing else."""
    walls = jnp.asarray([[[1.0, 0.2], [1.0, 0.8]], [[0.2, 1.0], [0.8, 1.0]]])
    for ox, oy in [(-0.5, -0.5), (-0.3, -1.7), (-2.9, -0.1)]:
        occ = np.asarray(
            sim.rasterize_walls(walls, resolution=0.1, origin=jnp.asarray([ox, oy]), shape=(60, 60))
        )
        cx, cy = round((1.0 - ox) / 0.1), round((1.0 - oy) / 0.1)  # first cell right of / above
        r0, r1 = round((0.2 - oy) / 0.1), round((0.8 - oy) / 0.1)  # cells the wall spans (closed)
        c0, c1 = round((0.2 - ox) / 0.1), round((0.8 - ox) / 0.1)
        expect = np.zeros_like(occ)
        expect[r0 - 1 : r1 + 1, cx - 1 : cx + 1] = True
        expect[cy - 1 : cy + 1, c0 - 1 : c1 + 1] = True
        np.testing.assert_array_equal(occ, expect, err_msg=f"origin {(ox, oy)}")


def test_rasterize_diagonal_matches_dense_sampling():
    seg = np.array([[0.13, 0.21], [1.87, 1.34]])
    res, origin = 0.1, np.array([0.0, 0.0])
    g = np.asarray(
        sim.rasterize_walls(
            jnp.asarray(seg)[None], resolution=res, origin=jnp.asarray(origin), shape=(20, 20)
        )
    )
    # oracle: the cells containing 200 001 points along the segment (a generic segment touches no
    # cell only at a corner, so the two agree exactly)
    t = np.linspace(0.0, 1.0, 200001)[:, None]
    pts = seg[0] + t * (seg[1] - seg[0])
    ij = np.floor((pts - origin) / res).astype(int)
    expect = np.zeros((20, 20), bool)
    expect[ij[:, 1], ij[:, 0]] = True
    np.testing.assert_array_equal(g, expect)


def test_default_world_rasterises_and_bad_walls():
    walls = sim.default_walls()
    assert walls.shape == (11, 2, 2)
    g = np.asarray(
        sim.rasterize_walls(
            walls, resolution=0.1, origin=jnp.array([-0.05, -0.05]), shape=(82, 102)
        )
    )
    # outer walls: the cells centred on x = 0 and y = 0 are occupied along [0, 8] / [0, 10] and
    # not beyond (row 81 spans y in [8.05, 8.15], column 101 x in [10.05, 10.15])
    assert g[:81, 0].all() and not g[81, 0] and g[0, :101].all() and not g[0, 101]
    door_row, part_col = int((4.0 + 0.05) / 0.1), int((6.0 + 0.05) / 0.1)
    assert not g[door_row, part_col] and g[int((2.0 + 0.05) / 0.1), part_col]
    with pytest.raises((ValueError, TypeError), match="walls"):
        sim.rasterize_walls(jnp.zeros((3, 4)), resolution=0.1, origin=jnp.zeros(2), shape=(5, 5))


# ---------------------------------------------------------------- laser scenario
SMALL = dataclasses.replace(
    sim.default_laser_config(), num_steps=60, dropout_prob=jnp.asarray(0.05)
)


@pytest.fixture(scope="module")
def laser_batch():
    keys = jr.split(jr.key(11), 2)
    return keys, jax.jit(jax.vmap(lambda k: sim.simulate_laser_run(SMALL, key=k)))(keys)


def test_laser_run_masks_noise_and_dropouts(laser_batch):
    _, runs = laser_batch
    T, n = SMALL.num_steps, SMALL.n_beams
    assert runs.scans.shape == (2, T, n) and runs.poses.shape == (2, T + 1, 3)
    scans, true, hit = np.asarray(runs.scans), np.asarray(runs.true_scans), np.asarray(runs.hit)
    assert np.all((scans >= 0) & (scans <= 8.0))
    np.testing.assert_array_equal(scans[~hit], 8.0)
    in_range = true < 8.0
    assert np.all(hit <= in_range)
    # dropout fraction among in-range beams ~ 0.05 (5 binomial standard errors)
    m = in_range.sum()
    drop = 1.0 - hit.sum() / m
    assert abs(drop - 0.05) < 5 * np.sqrt(0.05 * 0.95 / m)
    # range noise of hits: mean 0, sd 0.02 (ranges >> sigma, so the clip at 0 never acts here)
    err = (scans - true)[hit & (true < 8.0 - 0.2)]
    k = len(err)
    assert abs(err.mean()) < 5 * 0.02 / np.sqrt(k)
    assert abs(err.var() / 0.02**2 - 1.0) < 5 * np.sqrt(2.0 / k)
    # odometry noise is independent across keys; the true path is the same
    np.testing.assert_array_equal(np.asarray(runs.poses[0]), np.asarray(runs.poses[1]))
    assert not np.allclose(np.asarray(runs.odometry[0]), np.asarray(runs.odometry[1]))


def test_laser_true_scans_match_pose_geometry(laser_batch):
    # scan t is taken at poses[t + 1]: check a few beams against an independent numpy ray cast
    _, runs = laser_batch
    walls = np.asarray(SMALL.walls)
    angles = np.asarray(runs.beam_angles[0])
    for t in (0, 17, 59):
        x, y, th = np.asarray(runs.poses[0, t + 1])
        for i in (0, 30, 60):
            u = np.array([np.cos(th + angles[i]), np.sin(th + angles[i])])
            best = 8.0
            for a, b in walls:
                e = b - a
                A = np.array([u, -e]).T
                if abs(np.linalg.det(A)) < 1e-12:
                    continue
                s, tt = np.linalg.solve(A, a - np.array([x, y]))
                if s >= 0 and 0 <= tt <= 1:
                    best = min(best, s)
            assert float(runs.true_scans[0, t, i]) == pytest.approx(best, abs=1e-9)
    # the vehicle stays inside the room, off the walls
    assert np.all(np.asarray(runs.true_scans) > 0.1)
