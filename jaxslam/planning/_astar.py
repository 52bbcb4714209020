"""A* on a boolean occupancy grid (host NumPy + heapq) and world-frame planning with inflation."""

import heapq
import math

import equinox as eqx
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int

from ._grid import _positive, inflate

_SQRT2 = math.sqrt(2.0)
# (d_row, d_col, step length in cells): 4 orthogonal then 4 diagonal moves
_MOVES = (
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, _SQRT2),
    (1, -1, _SQRT2),
    (-1, 1, _SQRT2),
    (-1, -1, _SQRT2),
)


class GridPath(eqx.Module):
    """A planned path on a grid (host NumPy arrays; variable length).

    ``cells[k] = (row, col)`` from start to goal inclusive and ``points[k]`` the world ``(x, y)``
    of those cell centres. When no path exists ``found`` is False, ``cost`` is ``inf`` and
    ``cells``/``points`` have zero rows. ``cost`` is in metres (sum of step lengths,
    ``resolution`` per orthogonal step and ``√2 · resolution`` per diagonal one).
    ``num_expanded`` counts the cells A* closed.
    """

    cells: Int[np.ndarray, "num_cells 2"]
    points: Float[np.ndarray, "num_cells 2"]
    cost: float
    found: bool
    num_expanded: int


def _check_cell(name: str, cell, free: np.ndarray, note: str) -> tuple[int, int]:
    c = np.asarray(cell)
    if c.shape != (2,) or not (
        np.issubdtype(c.dtype, np.integer) or np.all(np.equal(np.mod(c, 1), 0))
    ):
        raise ValueError(f"{name} must be an integer (row, col) cell, got {np.asarray(cell)!r}")
    r, k = int(c[0]), int(c[1])
    h, w = free.shape
    if not (0 <= r < h and 0 <= k < w):
        raise ValueError(f"{name} {(r, k)} is outside the grid of shape (height, width) {(h, w)}")
    if not free[r, k]:
        raise ValueError(f"{name} {(r, k)} lies in an occupied cell{note}")
    return r, k


def astar(
    occupied: Bool[ArrayLike, "height width"],
    start: Int[ArrayLike, "2"] | tuple[int, int],
    goal: Int[ArrayLike, "2"] | tuple[int, int],
    *,
    resolution: float = 1.0,
    origin: Float[ArrayLike, "2"] | tuple[float, float] = (0.0, 0.0),
) -> GridPath:
    """Shortest 8-connected path between two free cells by A* with the octile heuristic.

    Moves go to the 8 neighbours; an orthogonal step costs ``resolution`` and a diagonal one
    ``√2 · resolution``. A diagonal step from ``(r, c)`` to ``(r + dr, c + dc)`` is forbidden when
    *both* orthogonal neighbours ``(r + dr, c)`` and ``(r, c + dc)`` are occupied (no squeezing
    between two obstacles that touch at a corner); it is allowed past a single blocked one.
    The heuristic ``h = resolution · (max(|Δr|, |Δc|) + (√2 − 1) min(|Δr|, |Δc|))`` is the exact
    cost on an empty grid, so it is admissible and consistent and the returned cost is optimal.

    Runs on the host with ``heapq`` (it is not traced): best-first search has a data-dependent
    number of expansions and a variable-length result, and a priority queue makes it
    ``O(N log N)``; a jit-able version would need a fixed-size ``while_loop`` with an ``O(N)``
    masked argmin per expansion (``O(N²)``). Batch plans with a Python loop.

    Args:
        occupied: boolean grid, True = occupied (inflate it first, see :func:`inflate`).
        start, goal: ``(row, col)`` cells; they must lie inside the grid and be free, else
            ``ValueError`` naming the argument.
        resolution: cell size in metres (the unit of ``cost``).
        origin: world ``(x, y)`` of the lower-left corner of cell ``[0, 0]`` (for ``points``).

    Returns:
        :class:`GridPath`; "no path" is ``found=False`` and ``cost=inf`` (not an exception).
    """
    return _search(occupied, start, goal, resolution, origin, "")


def _search(occupied, start, goal, resolution, origin, note: str) -> GridPath:
    occ = np.asarray(occupied)
    if occ.dtype != np.bool_ or occ.ndim != 2 or 0 in occ.shape:
        raise ValueError(
            f"occupied must be a non-empty boolean (height, width) grid, "
            f"got dtype {occ.dtype} shape {occ.shape}"
        )
    res = _positive("resolution", resolution)
    org = np.asarray(origin, dtype=float)
    if org.shape != (2,):
        raise ValueError(f"origin must have shape (2,) as (x, y), got {org.shape}")
    free = ~occ
    s = _check_cell("start", start, free, note)
    g_cell = _check_cell("goal", goal, free, note)
    h, w = free.shape
    gr, gc = g_cell

    def heuristic(r, c):
        dr, dc = abs(r - gr), abs(c - gc)
        return max(dr, dc) + (_SQRT2 - 1.0) * min(dr, dc)

    n = h * w
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=bool)
    start_i, goal_i = s[0] * w + s[1], gr * w + gc
    g[start_i] = 0.0
    heap = [(heuristic(*s), 0.0, start_i)]
    expanded = 0
    while heap:
        _, neg_g, u = heapq.heappop(heap)
        if closed[u]:
            continue
        closed[u] = True
        expanded += 1
        if u == goal_i:
            break
        r, c = divmod(u, w)
        gu = g[u]
        for dr, dc, step in _MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w) or not free[nr, nc]:
                continue
            if dr and dc and not free[r + dr, c] and not free[r, c + dc]:
                continue
            v = nr * w + nc
            ng = gu + step
            if ng < g[v]:
                g[v] = ng
                parent[v] = u
                # ties in f broken towards larger g (deeper nodes first)
                heapq.heappush(heap, (ng + heuristic(nr, nc), -ng, v))
    if not closed[goal_i]:
        empty = np.zeros((0, 2))
        return GridPath(empty.astype(np.int64), empty, math.inf, False, expanded)
    chain = [goal_i]
    while chain[-1] != start_i:
        chain.append(int(parent[chain[-1]]))
    idx = np.array(chain[::-1], dtype=np.int64)
    cells = np.stack([idx // w, idx % w], axis=-1)
    points = np.stack(
        [org[0] + (cells[:, 1] + 0.5) * res, org[1] + (cells[:, 0] + 0.5) * res], axis=-1
    )
    return GridPath(cells, points, float(g[goal_i] * res), True, expanded)


def plan(
    occupied: Bool[ArrayLike, "height width"],
    start: Float[ArrayLike, "2"] | tuple[float, float],
    goal: Float[ArrayLike, "2"] | tuple[float, float],
    *,
    resolution: float,
    origin: Float[ArrayLike, "2"] | tuple[float, float] = (0.0, 0.0),
    robot_radius: float = 0.0,
) -> GridPath:
    """Plan between two world points: inflate by ``robot_radius``, then :func:`astar`.

    ``start``/``goal`` are world ``(x, y)`` in metres, mapped to the cells holding them
    (``floor``, see :func:`world_to_cell`); the path runs between those cell centres. A start or
    goal outside the grid, or in a cell that is occupied after inflation, is a ``ValueError``
    naming the argument.

    Args:
        occupied: boolean grid, True = occupied, ``[row, col]`` with rows going up in y.
        start, goal: world points (metres).
        resolution: cell size in metres.
        origin: world ``(x, y)`` of the lower-left corner of cell ``[0, 0]``.
        robot_radius: robot radius in metres for :func:`inflate`.
    """
    res = _positive("resolution", resolution)
    org = np.asarray(origin, dtype=float)
    if org.shape != (2,):
        raise ValueError(f"origin must have shape (2,) as (x, y), got {org.shape}")
    cells = []
    for name, p in (("start", start), ("goal", goal)):
        q = np.asarray(p, dtype=float)
        if q.shape != (2,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{name} must be a finite world point (x, y), got {np.asarray(p)!r}")
        cells.append(np.floor((q[::-1] - org[::-1]) / res).astype(np.int64))
    grid = np.asarray(inflate(occupied, robot_radius, resolution=res))
    note = f" (after inflating obstacles by robot_radius={robot_radius} m)" if robot_radius else ""
    return _search(grid, cells[0], cells[1], res, org, note)
