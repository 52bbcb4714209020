"""Laser scanners: exact ray/segment intersection and fixed-step ray sampling in a grid."""

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float


def beam_angles(
    n_beams: int, fov: float | Float[ArrayLike, ""], *, dtype=None
) -> Float[Array, " n_beams"]:
    """Beam bearings in the robot frame: beam ``i`` of ``n`` at ``-fov/2 + i * fov / (n - 1)``.

    This is the CARMEN convention of CONVENTIONS.md (beam 0 on the right, counter-clockwise). With
    ``n_beams == 1`` the single beam points straight ahead (bearing 0).

    Args:
        n_beams: number of beams (static, >= 1).
        fov: total field of view in radians (e.g. ``pi`` for a 180° scanner).
        dtype: floating dtype of the result (default: JAX's default float).

    Static arguments: ``n_beams``, ``dtype``.
    """
    n_beams = int(n_beams)
    if n_beams < 1:
        raise ValueError(f"n_beams must be >= 1, got {n_beams}")
    fov = jnp.asarray(fov, dtype=dtype) if dtype is not None else jnp.asarray(fov)
    if not jnp.issubdtype(fov.dtype, jnp.floating):
        fov = fov.astype(jnp.zeros(()).dtype)
    if n_beams == 1:
        return jnp.zeros((1,), fov.dtype)
    i = jnp.arange(n_beams, dtype=fov.dtype)
    return -0.5 * fov + i * (fov / (n_beams - 1))


def _as_float(x, dtype):
    return jnp.asarray(x).astype(dtype)


def _check_walls(walls) -> Array:
    walls = jnp.asarray(walls)
    if walls.ndim != 3 or walls.shape[1:] != (2, 2):
        raise ValueError(
            f"walls must have shape (num_walls, 2, 2) as [[x0, y0], [x1, y1]], got {walls.shape}"
        )
    return walls


def _check_pose(pose) -> Array:
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    return pose


def ray_segment_distance(
    origin: Float[ArrayLike, "2"],
    angle: Float[ArrayLike, ""],
    walls: Float[ArrayLike, "num_walls 2 2"],
    max_range: float | Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """Distance along one ray to the nearest wall segment, or ``max_range`` when nothing is hit.

    Ray ``o + s u`` with ``u = (cos angle, sin angle)``, ``s >= 0``; segment ``a + t (b - a)``,
    ``t in [0, 1]``. With ``e = b - a``, ``d = a - o`` and ``cross(p, q) = p_x q_y - p_y q_x``:
    ``s = cross(d, e) / cross(u, e)``, ``t = cross(d, u) / cross(u, e)``. Segments parallel to the
    ray (``cross(u, e) = 0``) are not hit (a double-``where`` keeps the division finite). The
    result is ``min(max_range, min over hit segments of s)``.

    Static arguments: none (the number of walls is a shape).
    """
    origin = jnp.asarray(origin)
    dtype = origin.dtype
    walls = _as_float(_check_walls(walls), dtype)
    angle = _as_float(angle, dtype)
    max_range = _as_float(max_range, dtype)
    ux, uy = jnp.cos(angle), jnp.sin(angle)
    a, b = walls[:, 0, :], walls[:, 1, :]
    ex, ey = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    dx, dy = a[:, 0] - origin[0], a[:, 1] - origin[1]
    denom = ux * ey - uy * ex
    tiny = jnp.finfo(dtype).eps * (jnp.abs(ex) + jnp.abs(ey))
    ok = jnp.abs(denom) > tiny
    denom_safe = jnp.where(ok, denom, jnp.ones_like(denom))
    s = (dx * ey - dy * ex) / denom_safe
    t = (dx * uy - dy * ux) / denom_safe
    hit = ok & (s >= 0) & (t >= 0) & (t <= 1)
    s = jnp.where(hit, s, jnp.full_like(s, jnp.inf))
    return jnp.minimum(jnp.min(s, initial=jnp.inf), max_range)


def raycast_segments(
    pose: Float[ArrayLike, "3"],
    walls: Float[ArrayLike, "num_walls 2 2"],
    *,
    n_beams: int,
    fov: float | Float[ArrayLike, ""],
    max_range: float | Float[ArrayLike, ""],
) -> Float[Array, " n_beams"]:
    """Exact laser scan of a segment world: the range of every beam to the nearest wall.

    Beam ``i`` leaves the robot at ``(x, y)`` with world angle ``theta + beta_i``,
    ``beta_i = -fov/2 + i fov/(n-1)`` (:func:`beam_angles`), and returns the distance of
    :func:`ray_segment_distance` (``max_range`` where nothing is hit within range). Vectorised over
    beams and segments (a ``(n_beams, num_walls)`` computation). The sensor sits at the robot
    origin. Differentiable in the pose and walls away from segment endpoints.

    Args:
        pose: robot pose ``(x, y, theta)`` in the world frame (metres, radians).
        walls: segments ``[[x0, y0], [x1, y1]]`` in the world frame (metres).
        n_beams: number of beams (static).
        fov: total field of view (radians).
        max_range: range returned for beams that hit nothing closer (metres).

    Returns:
        Ranges in metres, in beam order.

    Example (a batch of poses): ``jax.vmap(lambda p: raycast_segments(p, walls, n_beams=181,
    fov=jnp.pi, max_range=8.0))(poses)``.

    Static arguments: ``n_beams``.
    """
    pose = _check_pose(pose)
    angles = pose[2] + beam_angles(n_beams, _as_float(fov, pose.dtype))
    return jax.vmap(lambda a: ray_segment_distance(pose[:2], a, walls, max_range))(angles)


def raycast_grid(
    pose: Float[ArrayLike, "3"],
    grid: Bool[ArrayLike, "height width"],
    *,
    resolution: float,
    origin: Float[ArrayLike, "2"],
    n_beams: int,
    fov: float | Float[ArrayLike, ""],
    max_range: float,
    step: float | None = None,
) -> Float[Array, " n_beams"]:
    """Laser scan of an occupancy grid by fixed-step sampling along each beam.

    Samples ``s_k = k * step``, ``k = 1..K`` with ``K = ceil(max_range / step)``, along every beam
    (angles as in :func:`raycast_segments`); the range is the first ``s_k`` (capped at
    ``max_range``) whose point falls in an occupied cell, else ``max_range``. Cells are indexed
    ``grid[row, col]`` with ``row = floor((y - origin_y) / resolution)`` and
    ``col = floor((x - origin_x) / resolution)`` (see :func:`rasterize_walls`); points outside the
    grid count as free. The result over-estimates the distance to the cell boundary by less than
    ``step`` (and a ray grazing a cell corner may skip it when ``step`` is large): keep
    ``step <= resolution / 2`` (the default). Not differentiable in the grid (a hard lookup).

    Args:
        pose: robot pose ``(x, y, theta)`` in the world frame.
        grid: boolean occupancy grid, True = occupied.
        resolution: cell size in metres (static).
        origin: world coordinates of the lower-left corner of cell ``[0, 0]``.
        n_beams, fov: beam layout (``n_beams`` static).
        max_range: maximum range in metres (static: it fixes the number of samples).
        step: sampling step in metres (static), default ``resolution / 2``.

    Example: ``jax.vmap(lambda p: raycast_grid(p, grid, resolution=0.05, origin=o, n_beams=181,
    fov=jnp.pi, max_range=8.0))(poses)``.

    Static arguments: ``resolution``, ``n_beams``, ``max_range``, ``step``.
    """
    pose = _check_pose(pose)
    grid = jnp.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"grid must be a 2D (height, width) boolean array, got shape {grid.shape}")
    resolution = float(resolution)
    max_range = float(max_range)
    if not resolution > 0:
        raise ValueError(f"resolution must be > 0, got {resolution}")
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0, got {max_range}")
    step = 0.5 * resolution if step is None else float(step)
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step}")
    dtype = pose.dtype
    origin = _as_float(origin, dtype)
    if origin.shape != (2,):
        raise ValueError(f"origin must have shape (2,), got {origin.shape}")
    num = max(1, math.ceil(max_range / step))
    s = jnp.minimum(jnp.arange(1, num + 1, dtype=dtype) * step, max_range)  # (K,)
    angles = pose[2] + beam_angles(n_beams, _as_float(fov, dtype))  # (B,)
    px = pose[0] + jnp.cos(angles)[:, None] * s[None, :]  # (B, K)
    py = pose[1] + jnp.sin(angles)[:, None] * s[None, :]
    col = jnp.floor((px - origin[0]) / resolution).astype(jnp.int32)
    row = jnp.floor((py - origin[1]) / resolution).astype(jnp.int32)
    h, w = grid.shape
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    occ = grid.astype(bool)[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)] & inside
    first = jnp.argmax(occ, axis=1)
    any_hit = jnp.any(occ, axis=1)
    return jnp.where(any_hit, s[first], jnp.full_like(s[first], max_range))
