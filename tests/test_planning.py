"""A* planning: optimality vs an independent Dijkstra (scipy), closed forms, inflation, maps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from jaxtyping import TypeCheckError
from scipy.sparse.csgraph import dijkstra

from jaxslam import planning, sim


def dijkstra_cost(occ: np.ndarray, start, goal, res: float) -> float:
    """Oracle: scipy Dijkstra on the same 8-connected graph (no squeeze between two blocks)."""
    h, w = occ.shape
    free = ~occ
    rows, cols, wts = [], [], []
    for dr, dc in [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]:
        for r in range(h):
            for c in range(w):
                nr, nc = r + dr, c + dc
                if not (0 <= nr < h and 0 <= nc < w) or not free[r, c] or not free[nr, nc]:
                    continue
                if dr and dc and occ[r + dr, c] and occ[r, c + dc]:
                    continue
                rows.append(r * w + c)
                cols.append(nr * w + nc)
                wts.append(res * (math.sqrt(2) if dr and dc else 1.0))
    g = sp.csr_matrix((wts, (rows, cols)), shape=(h * w, h * w))
    d = dijkstra(g, indices=start[0] * w + start[1])
    return float(d[goal[0] * w + goal[1]])


def check_path(path, occ, res):
    """The path is connected by legal moves through free cells and its cost is its length."""
    cells = path.cells
    assert not occ[cells[:, 0], cells[:, 1]].any()
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1)
    for (r, c), (dr, dc) in zip(cells[:-1], steps):
        if dr and dc:
            assert not (occ[r + dr, c] and occ[r, c + dc])
    length = res * np.sum(np.where(np.abs(steps).sum(axis=1) == 2, math.sqrt(2), 1.0))
    np.testing.assert_allclose(path.cost, length, rtol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_astar_cost_equals_dijkstra_on_random_grids(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(8, 18, size=2)
    occ = rng.random((h, w)) < 0.3
    free = np.argwhere(~occ)
    res = 0.25
    for _ in range(4):
        s, g = free[rng.choice(len(free), 2, replace=False)]
        expect = dijkstra_cost(occ, s, g, res)
        path = planning.astar(occ, s, g, resolution=res)
        if np.isinf(expect):
            assert not path.found and path.cost == math.inf and path.cells.shape == (0, 2)
        else:
            assert path.found
            np.testing.assert_allclose(path.cost, expect, rtol=1e-12)
            assert tuple(path.cells[0]) == tuple(s) and tuple(path.cells[-1]) == tuple(g)
            check_path(path, occ, res)


@pytest.mark.parametrize("goal", [(0, 9), (9, 0), (9, 9), (3, 9), (9, 4)])
def test_astar_closed_form_on_empty_grid(goal):
    occ = np.zeros((10, 10), bool)
    res = 0.1
    path = planning.astar(occ, (0, 0), goal, resolution=res, origin=(-1.0, 2.0))
    a, b = goal
    np.testing.assert_allclose(path.cost, res * (max(a, b) + (math.sqrt(2) - 1) * min(a, b)))
    assert len(path.cells) == max(a, b) + 1
    np.testing.assert_allclose(path.points[0], [-1.0 + 0.05, 2.0 + 0.05])
    np.testing.assert_allclose(path.points[-1], [-1.0 + (b + 0.5) * res, 2.0 + (a + 0.5) * res])


def test_astar_wall_detour_closed_form():
    # a wall in column 5 from row 0 to row 6 of a 10x11 grid; go (0,0) -> (0,10): the optimal
    # path passes the wall end at row 7: 7 diagonal-ish rows up and down, Octile distances.
    occ = np.zeros((10, 11), bool)
    occ[0:7, 5] = True
    path = planning.astar(occ, (0, 0), (0, 10))
    # via (7, 5): octile((0,0)->(7,5)) + octile((7,5)->(0,10)); squeeze rule does not matter here
    leg = lambda dr, dc: max(dr, dc) + (math.sqrt(2) - 1) * min(dr, dc)
    np.testing.assert_allclose(path.cost, leg(7, 5) + leg(7, 5))
    check_path(path, occ, 1.0)


def test_no_corner_cutting_between_two_blocked_neighbours():
    occ = np.array([[False, True], [True, False]])
    assert not planning.astar(occ, (0, 0), (1, 1)).found
    occ1 = np.array([[False, True], [False, False]])
    np.testing.assert_allclose(planning.astar(occ1, (0, 0), (1, 1)).cost, math.sqrt(2))


def test_start_equals_goal_and_no_path():
    occ = np.zeros((5, 5), bool)
    p = planning.astar(occ, (2, 2), (2, 2))
    assert p.found and p.cost == 0.0 and p.cells.tolist() == [[2, 2]]
    occ[:, 2] = True
    p = planning.astar(occ, (0, 0), (4, 4))
    assert not p.found and math.isinf(p.cost) and p.num_expanded == 10


def test_bad_start_goal_errors():
    occ = np.zeros((5, 6), bool)
    occ[1, 1] = True
    with pytest.raises(ValueError, match="start .*outside the grid"):
        planning.astar(occ, (5, 0), (0, 0))
    with pytest.raises(ValueError, match="goal .*outside the grid"):
        planning.astar(occ, (0, 0), (0, -1))
    with pytest.raises(ValueError, match=r"goal \(1, 1\) lies in an occupied cell"):
        planning.astar(occ, (0, 0), (1, 1))
    # wrong types: our ValueError, or jaxtyping's when run with --jaxtyping-packages
    with pytest.raises((ValueError, TypeCheckError), match="start must be an integer|'start'"):
        planning.astar(occ, (0.5, 0), (0, 0))
    with pytest.raises(
        (ValueError, TypeCheckError), match="occupied must be a non-empty boolean|'occupied'"
    ):
        planning.astar(occ.astype(int), (0, 0), (0, 1))
    with pytest.raises(ValueError, match="resolution"):
        planning.astar(occ, (0, 0), (0, 1), resolution=0.0)
    # world-frame: start inside an obstacle only after inflation
    with pytest.raises(ValueError, match="start .*occupied cell .*robot_radius=0.15"):
        planning.plan(occ, (0.15, 0.25), (0.55, 0.45), resolution=0.1, robot_radius=0.15)
    with pytest.raises(ValueError, match="goal .*outside the grid"):
        planning.plan(occ, (0.05, 0.05), (0.65, 0.05), resolution=0.1)


def test_inflation_disk_and_gap():
    res = 0.1
    occ = np.zeros((21, 21), bool)
    occ[10, 10] = True
    r = 0.3
    infl = np.asarray(planning.inflate(occ, r, resolution=res))
    # oracle: distance from each cell centre to the closed square of the occupied cell
    i, j = np.indices(occ.shape)
    gx = np.maximum(np.abs(j - 10) - 0.5, 0) * res
    gy = np.maximum(np.abs(i - 10) - 0.5, 0) * res
    np.testing.assert_array_equal(infl, np.hypot(gx, gy) < r)
    # by hand: (10, 13) at 0.25 m and (12, 12) at 0.212 m are inside, (10, 14) at 0.35 m and
    # (13, 13) at 0.354 m outside
    assert infl[10, 13] and infl[12, 12] and not infl[10, 14] and not infl[13, 13]
    np.testing.assert_array_equal(np.asarray(planning.inflate(occ, 0.0, resolution=res)), occ)
    # a corridor 1 cell below a wall gap: walls at cols 0..4 and 8..12 of row 10 leave a 3-cell
    # (0.3 m) gap; a robot of radius 0.2 (2r = 0.4 > 0.3) cannot pass, radius 0.1 can (0.3 >=
    # 2r + res = 0.3).
    occ = np.zeros((21, 13), bool)
    occ[10, :5] = True
    occ[10, 8:] = True
    s, g = (2, 6), (18, 6)
    assert planning.astar(occ, s, g).found
    assert not planning.astar(np.asarray(planning.inflate(occ, 0.2, resolution=res)), s, g).found
    thin = np.asarray(planning.inflate(occ, 0.1, resolution=res))
    p = planning.astar(thin, s, g, resolution=res)
    assert p.found and np.isclose(p.cost, 16 * res)
    # jit and vmap over a batch of grids give the same result
    f = jax.jit(jax.vmap(lambda o: planning.inflate(o, 0.2, resolution=res)))
    out = f(jnp.stack([jnp.asarray(occ), jnp.asarray(occ[::-1])]))
    np.testing.assert_array_equal(out[0], planning.inflate(occ, 0.2, resolution=res))


def test_inflate_errors():
    with pytest.raises(ValueError, match="radius"):
        planning.inflate(np.zeros((3, 3), bool), -1.0, resolution=0.1)
    with pytest.raises((ValueError, TypeCheckError), match="boolean grid|'occupied'"):
        planning.inflate(np.zeros((3, 3)), 0.1, resolution=0.1)


def test_rasterize_map_landmark_discs_and_walls():
    res, origin, shape = 0.1, (0.0, 0.0), (20, 30)
    lm = np.array([[1.0, 1.0], [2.23, 0.57], [9.0, 9.0]])
    grid = np.asarray(
        planning.rasterize_map(
            resolution=res,
            origin=origin,
            shape=shape,
            landmarks=lm,
            landmark_radius=0.15,
            landmark_mask=np.array([True, True, False]),
        )
    )
    # oracle: brute-force distance from each landmark to each closed cell square
    i, j = np.indices(shape)
    expect = np.zeros(shape, bool)
    for p in lm[:2]:
        dx = np.abs(p[0] - np.clip(p[0], j * res, (j + 1) * res))
        dy = np.abs(p[1] - np.clip(p[1], i * res, (i + 1) * res))
        expect |= np.hypot(dx, dy) <= 0.15
    np.testing.assert_array_equal(grid, expect)
    assert grid[10, 10] and grid[9, 9] and not grid[12, 12]
    walls = np.array([[[0.5, 0.05], [0.5, 1.95]]])
    g2 = np.asarray(planning.rasterize_map(resolution=res, origin=origin, shape=shape, walls=walls))
    np.testing.assert_array_equal(
        g2,
        np.asarray(
            sim.rasterize_walls(walls, resolution=res, origin=np.array(origin), shape=shape)
        ),
    )


def test_plan_in_default_room_through_the_door():
    res, origin, shape = 0.1, (-0.5, -0.5), (90, 110)
    grid = planning.rasterize_map(
        walls=sim.default_walls(), resolution=res, origin=origin, shape=shape
    )
    path = planning.plan(
        grid, (1.5, 1.5), (8.5, 6.8), resolution=res, origin=origin, robot_radius=0.3
    )
    assert path.found
    pts = path.points
    # it goes through the door in the partition x = 6 (y in 3.4..4.6) with 0.3 m clearance
    cross = np.argmin(np.abs(pts[:, 0] - 6.0))
    assert 3.4 + 0.3 <= pts[cross, 1] <= 4.6 - 0.3
    # every waypoint keeps the robot radius from every wall (cell-centre distance to segments)
    walls = np.asarray(sim.default_walls())
    a, b = walls[:, 0], walls[:, 1]
    t = np.clip(np.einsum("pwk,wk->pw", pts[:, None] - a, b - a) / np.sum((b - a) ** 2, -1), 0, 1)
    near = a + t[..., None] * (b - a)
    assert np.min(np.linalg.norm(pts[:, None] - near, axis=-1)) >= 0.3
    # cost at least the straight-line distance between the cell centres
    assert path.cost >= np.linalg.norm(pts[-1] - pts[0])
    # a radius wider than half the door closes it: the east room is unreachable
    closed = planning.plan(
        grid, (1.5, 1.5), (8.5, 6.8), resolution=res, origin=origin, robot_radius=0.65
    )
    assert not closed.found


def test_world_cell_round_trip():
    c = planning.world_to_cell(
        jnp.array([[0.37, 1.21], [-0.5, -0.5]]), origin=(-0.5, -0.5), resolution=0.1
    )
    np.testing.assert_array_equal(c, [[17, 8], [0, 0]])
    w = planning.cell_to_world(c, origin=(-0.5, -0.5), resolution=0.1)
    np.testing.assert_allclose(w, [[0.35, 1.25], [-0.45, -0.45]])
