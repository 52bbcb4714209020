"""Grids for planning: obstacle inflation by a robot radius, rasterised maps, cell <-> world."""

import functools

import jax
import jax.numpy as jnp
import jax.scipy.signal as jsignal
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..sim import rasterize_walls
from ..sim._raycast import _check_walls


def _check_grid(name: str, occupied) -> Array:
    occ = jnp.asarray(occupied)
    if occ.dtype != jnp.bool_:
        raise ValueError(f"{name} must be a boolean grid (True = occupied), got dtype {occ.dtype}")
    if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
        raise ValueError(f"{name} must have shape (height, width), got {occ.shape}")
    return occ


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a concrete number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def inflate(
    occupied: Bool[ArrayLike, "height width"], radius: float, *, resolution: float
) -> Bool[Array, "height width"]:
    """Inflate obstacles by a robot radius: a disk dilation of the occupied cells.

    A cell becomes occupied when the distance from its centre to the nearest occupied cell (taken
    as the closed square it covers) is ``< radius``; with cell offsets ``(di, dj)`` that is
    ``resolution · ‖(max(|di| − ½, 0), max(|dj| − ½, 0))‖ < radius``. Consequences: a free gap of
    width ``w`` (metres, between the faces of the occupied cells) closes whenever ``w < 2 radius``
    and a gap with ``w ≥ 2 radius + resolution`` keeps a free cell (the planner moves between cell
    centres, so widths in between depend on where the cell centres fall). ``radius = 0`` returns
    the grid unchanged. Cells outside the grid are not obstacles (nothing is inflated inward from
    the border); the planner never leaves the grid anyway.

    Args:
        occupied: boolean grid, True = occupied, ``[row, col]`` as in :func:`jaxslam.sim.
            rasterize_walls` (rows go up in y).
        radius: robot radius in metres (concrete, ≥ 0).
        resolution: cell size in metres (concrete, > 0).

    Returns:
        The inflated boolean grid (a 2D convolution with the disk kernel, so it is jit-able).

    Static arguments: ``radius`` and ``resolution`` (they fix the kernel size); batch maps with
    ``jax.vmap(lambda g: inflate(g, 0.3, resolution=0.05))(grids)``.
    """
    occ = _check_grid("occupied", occupied)
    res = _positive("resolution", resolution)
    try:
        r = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"radius must be a concrete number, got {radius!r}") from None
    if not (np.isfinite(r) and r >= 0):
        raise ValueError(f"radius must be a finite number >= 0 (metres), got {radius!r}")
    if r == 0:
        return occ
    k = int(np.ceil(r / res + 0.5))
    gap = np.maximum(np.abs(np.arange(-k, k + 1)) - 0.5, 0.0)
    disk = res * np.hypot(gap[:, None], gap[None, :]) < r
    # A symmetric kernel, so convolution and correlation agree; float32 sums of 0/1 are exact.
    hits = jsignal.convolve2d(
        occ.astype(jnp.float32), jnp.asarray(disk, dtype=jnp.float32), mode="same"
    )
    return hits > 0.5


def rasterize_map(
    *,
    resolution: float,
    origin: Float[ArrayLike, "2"] | tuple[float, float],
    shape: tuple[int, int],
    walls: Float[ArrayLike, "num_walls 2 2"] | None = None,
    landmarks: Float[ArrayLike, "num_landmarks 2"] | None = None,
    landmark_radius: float | Float[ArrayLike, ""] = 0.2,
    landmark_mask: Bool[ArrayLike, " num_landmarks"] | None = None,
) -> Bool[Array, "height width"]:
    """Rasterise a landmark / wall map on demand to a boolean occupancy grid for planning.

    Walls are rasterised by :func:`jaxslam.sim.rasterize_walls` (a cell is occupied when a segment
    meets its closed square). Each landmark is a disc of radius ``landmark_radius`` about its
    position; a cell is occupied when the disc meets its closed square, i.e. when
    ``‖p − clip(p, cell_lo, cell_hi)‖ ≤ landmark_radius``. ``landmark_mask`` selects the slots
    to draw (e.g. the ``seen`` slots of an EKF-SLAM state), so padded maps keep static shapes.

    Args:
        resolution: cell size in metres (concrete, static).
        origin: world ``(x, y)`` of the lower-left corner of cell ``[0, 0]``.
        shape: ``(height, width)`` in cells (static).
        walls: optional segments ``[[x0, y0], [x1, y1]]`` in metres.
        landmarks: optional point landmarks ``(x, y)`` in metres.
        landmark_radius: disc radius in metres.
        landmark_mask: which landmarks are real (default: all).

    Static arguments: ``shape``, ``resolution`` and which of ``walls``/``landmarks``/
    ``landmark_mask`` are given.
    """
    h, w = (int(v) for v in shape)
    if h < 1 or w < 1:
        raise ValueError(f"shape must be (height, width) with positive sizes, got {shape}")
    mask = None
    if landmarks is not None:
        lm = jnp.asarray(landmarks)
        if lm.ndim != 2 or lm.shape[1] != 2:
            raise ValueError(f"landmarks must have shape (num_landmarks, 2), got {lm.shape}")
        dtype = lm.dtype if jnp.issubdtype(lm.dtype, jnp.floating) else jnp.zeros(()).dtype
        landmarks = lm.astype(dtype)
        if landmark_mask is None:
            mask = jnp.ones(lm.shape[0], dtype=bool)
        else:
            mask = jnp.asarray(landmark_mask)
            if mask.shape != (lm.shape[0],) or mask.dtype != jnp.bool_:
                raise ValueError(
                    f"landmark_mask must be a boolean array of shape ({lm.shape[0]},), "
                    f"got {mask.dtype} {mask.shape}"
                )
    if walls is not None:
        walls = _check_walls(walls)
    if np.shape(origin) != (2,):
        raise ValueError(f"origin must have shape (2,) as (x, y), got {np.shape(origin)}")
    res = _positive("resolution", resolution)
    origin = jnp.asarray(origin)
    return _rasterize(walls, landmarks, mask, landmark_radius, res, origin, (h, w))


@functools.partial(jax.jit, static_argnames=("resolution", "shape"))
def _rasterize(walls, landmarks, mask, landmark_radius, resolution, origin, shape):
    h, w = shape
    grid = jnp.zeros((h, w), dtype=bool)
    if walls is not None:
        grid = grid | rasterize_walls(walls, resolution=resolution, origin=origin, shape=(h, w))
    if landmarks is not None:
        lm = landmarks
        dtype = lm.dtype
        r = jnp.asarray(resolution).astype(dtype)
        o = jnp.asarray(origin).astype(dtype)
        rad = jnp.asarray(landmark_radius).astype(dtype)
        x_lo = o[0] + jnp.arange(w, dtype=dtype) * r  # (w,)
        y_lo = o[1] + jnp.arange(h, dtype=dtype) * r  # (h,)
        # per landmark and axis: distance to the nearest point of each cell's interval
        dx = jnp.abs(lm[:, 0:1] - jnp.clip(lm[:, 0:1], x_lo[None, :], x_lo[None, :] + r))
        dy = jnp.abs(lm[:, 1:2] - jnp.clip(lm[:, 1:2], y_lo[None, :], y_lo[None, :] + r))
        d2 = dy[:, :, None] ** 2 + dx[:, None, :] ** 2  # (num_landmarks, h, w)
        hit = (d2 <= rad**2) & mask[:, None, None]
        grid = grid | jnp.any(hit, axis=0)
    return grid


def world_to_cell(
    point: Float[ArrayLike, "*batch 2"],
    *,
    origin: Float[ArrayLike, "2"] | tuple[float, float],
    resolution: float,
) -> Int[Array, "*batch 2"]:
    """The ``(row, col)`` of the cell holding a world point: ``floor(((y, x) − (y₀, x₀)) / r)``.

    No range check (a point outside the grid gives an index outside it). Static: nothing.
    """
    p = jnp.asarray(point)
    if p.shape[-1:] != (2,):
        raise ValueError(f"point must have shape (..., 2) as (x, y), got {p.shape}")
    dtype = p.dtype if jnp.issubdtype(p.dtype, jnp.floating) else jnp.zeros(()).dtype
    p = p.astype(dtype)
    o = jnp.asarray(origin).astype(dtype)
    r = jnp.asarray(resolution).astype(dtype)
    col = jnp.floor((p[..., 0] - o[0]) / r)
    row = jnp.floor((p[..., 1] - o[1]) / r)
    return jnp.stack([row, col], axis=-1).astype(int)


def cell_to_world(
    cell: Int[ArrayLike, "*batch 2"],
    *,
    origin: Float[ArrayLike, "2"] | tuple[float, float],
    resolution: float,
) -> Float[Array, "*batch 2"]:
    """World ``(x, y)`` of the centre of cell ``(row, col)``.

    ``(x, y) = (x₀ + (col + ½) r, y₀ + (row + ½) r)``. Static: nothing.
    """
    c = jnp.asarray(cell)
    if c.shape[-1:] != (2,):
        raise ValueError(f"cell must have shape (..., 2) as (row, col), got {c.shape}")
    o = jnp.asarray(origin)
    dtype = o.dtype if jnp.issubdtype(o.dtype, jnp.floating) else jnp.zeros(()).dtype
    o = o.astype(dtype)
    r = jnp.asarray(resolution).astype(dtype)
    c = c.astype(dtype)
    return jnp.stack([o[0] + (c[..., 1] + 0.5) * r, o[1] + (c[..., 0] + 0.5) * r], axis=-1)
