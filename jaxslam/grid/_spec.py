"""Grid geometry: the :class:`GridSpec` of an occupancy grid and world <-> cell conversions.

Layout (the one of :func:`jaxslam.sim.rasterize_walls` and :func:`jaxslam.plot.occupancy_grid`):
``grid[row, col]`` is the square ``[ox + col r, ox + (col + 1) r) x [oy + row r, oy + (row + 1) r)``
with ``r = resolution`` and ``(ox, oy) = origin`` the world position of the lower-left corner of
cell ``[0, 0]``; rows go up in ``y``, columns in ``x`` (ROS ``map_server`` before its top-row-first
image flip).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..sim._checks import check_value


def _origin(x) -> Array:
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    return a


class GridSpec(eqx.Module):
    """Where an occupancy grid lies in the world: origin, cell size and shape.

    Attributes:
        origin: ``(2,)`` world ``(x, y)`` of the lower-left corner of cell ``[0, 0]``, metres
            (an array: it may be traced).
        resolution: cell size in metres (static: it sets the number of ray samples).
        shape: ``(rows, cols)`` = ``(height, width)`` in cells (static).

    ``grid[row, col]`` covers ``[ox + col r, ox + (col + 1) r) x [oy + row r, oy + (row + 1) r)``;
    rows go up in ``y``. Build one from a trajectory with :func:`spec_from_poses`.
    """

    origin: Float[Array, "2"] = eqx.field(converter=_origin)
    resolution: float = eqx.field(static=True, converter=float)
    shape: tuple[int, int] = eqx.field(static=True, converter=lambda s: tuple(int(v) for v in s))

    def __check_init__(self):
        if self.origin.shape != (2,):
            raise ValueError(f"origin must have shape (2,) as (x, y), got {self.origin.shape}")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be a positive finite number, got {self.resolution}")
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"shape must be (rows, cols) with positive sizes, got {self.shape}")
        check_value("origin", self.origin, np.isfinite, "finite")

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    def bounds(self) -> Float[Array, "4"]:
        """``(x_min, x_max, y_min, y_max)`` of the area the grid covers, metres."""
        ox, oy = self.origin[0], self.origin[1]
        r = self.resolution
        return jnp.stack([ox, ox + self.width * r, oy, oy + self.height * r])


def world_to_cell(spec: GridSpec, points: Float[ArrayLike, "*batch 2"]) -> Int[Array, "*batch 2"]:
    """The cell ``(row, col)`` holding each world point: ``row = floor((y - oy) / r)``,
    ``col = floor((x - ox) / r)`` (int32; may lie outside the grid, see :func:`in_bounds`).

    Non-finite points give arbitrary indices: mask them before use.

    Static arguments: ``spec.resolution``, ``spec.shape``.
    """
    p = jnp.asarray(points)
    if p.shape[-1:] != (2,):
        raise ValueError(f"points must have shape (..., 2) as (x, y), got {p.shape}")
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(spec.origin.dtype)
    o = spec.origin.astype(p.dtype)
    fx = jnp.floor((p[..., 0] - o[0]) / spec.resolution)
    fy = jnp.floor((p[..., 1] - o[1]) / spec.resolution)
    # Clip before the integer cast so far-away points cannot overflow int32 (stays out of bounds).
    big = float(max(spec.shape) + 1)
    clip = lambda f: jnp.clip(jnp.where(jnp.isfinite(f), f, -big), -big, big)
    return jnp.stack([clip(fy), clip(fx)], axis=-1).astype(jnp.int32)


def cell_to_world(spec: GridSpec, cells: Int[ArrayLike, "*batch 2"]) -> Float[Array, "*batch 2"]:
    """World ``(x, y)`` of the centre of each cell ``(row, col)``:
    ``x = ox + (col + 1/2) r``, ``y = oy + (row + 1/2) r``.

    Static arguments: ``spec.resolution``.
    """
    c = jnp.asarray(cells)
    if c.shape[-1:] != (2,):
        raise ValueError(f"cells must have shape (..., 2) as (row, col), got {c.shape}")
    dtype = spec.origin.dtype
    c = c.astype(dtype)
    x = spec.origin[0] + (c[..., 1] + 0.5) * spec.resolution
    y = spec.origin[1] + (c[..., 0] + 0.5) * spec.resolution
    return jnp.stack([x, y], axis=-1)


def in_bounds(spec: GridSpec, cells: Int[ArrayLike, "*batch 2"]) -> Bool[Array, " *batch"]:
    """Whether each ``(row, col)`` is a cell of the grid (``0 <= row < rows``, ``0 <= col < cols``).

    Static arguments: ``spec.shape``.
    """
    c = jnp.asarray(cells)
    h, w = spec.shape
    return (c[..., 0] >= 0) & (c[..., 0] < h) & (c[..., 1] >= 0) & (c[..., 1] < w)


def _poses_np(poses, name: str = "poses") -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"{name} must have shape (num_poses, 3) as (x, y, theta), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.argmax(~np.all(np.isfinite(p), axis=1)))
        raise ValueError(f"{name} must be finite, row {bad} is {p[bad].tolist()}")
    return p


def _needed_bounds(poses, max_range: float) -> np.ndarray:
    if not (isinstance(max_range, int | float) and math.isfinite(max_range) and max_range >= 0):
        raise ValueError(f"max_range must be a finite number >= 0, got {max_range!r}")
    p = _poses_np(poses)
    lo = p[:, :2].min(axis=0) - max_range
    hi = p[:, :2].max(axis=0) + max_range
    return np.array([lo[0], hi[0], lo[1], hi[1]])


def spec_from_poses(
    poses: Float[ArrayLike, "num_poses 3"],
    *,
    resolution: float,
    max_range: float,
    margin: float = 0.0,
) -> GridSpec:
    """The smallest grid (origin snapped to a multiple of ``resolution``) that holds every pose's
    disc of radius ``max_range + margin``, i.e. every cell a beam of usable range ``max_range``
    can touch. NumPy, never traced (the shape it returns is static).

    Args:
        poses: sensor poses ``(x, y, theta)``, metres.
        resolution: cell size, metres.
        max_range: the usable range of the mapping (e.g. ``MappingParams.usable_range``), metres.
        margin: extra border, metres.
    """
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    resolution = float(resolution)
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive finite number, got {resolution}")
    b = _needed_bounds(poses, max_range)
    b = b + np.array([-margin, margin, -margin, margin])
    ox = math.floor(b[0] / resolution) * resolution
    oy = math.floor(b[2] / resolution) * resolution
    cols = max(1, math.ceil((b[1] - ox) / resolution - 1e-9))
    rows = max(1, math.ceil((b[3] - oy) / resolution - 1e-9))
    return GridSpec(origin=np.array([ox, oy]), resolution=resolution, shape=(rows, cols))


def fits_extent(spec: GridSpec, poses: Float[ArrayLike, "num_poses 3"], max_range: float) -> bool:
    """Whether every point within ``max_range`` of every pose lies inside the grid (NumPy)."""
    need = _needed_bounds(poses, max_range)
    have = np.asarray(spec.bounds(), dtype=np.float64)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(have))))
    return bool(
        need[0] >= have[0] - tol
        and need[1] <= have[1] + tol
        and need[2] >= have[2] - tol
        and need[3] <= have[3] + tol
    )


def check_extent(spec: GridSpec, poses: Float[ArrayLike, "num_poses 3"], max_range: float) -> None:
    """Raise ``ValueError`` when the trajectory plus ``max_range`` does not fit the grid.

    The message gives the extent needed and the one :func:`spec_from_poses` would choose. Mapping
    never writes out of bounds (those samples are dropped), so this is a check that no part of
    the map is lost, not a safety requirement.
    """
    if fits_extent(spec, poses, max_range):
        return
    need = _needed_bounds(poses, max_range)
    have = np.asarray(spec.bounds(), dtype=np.float64)
    fix = spec_from_poses(poses, resolution=spec.resolution, max_range=max_range)
    raise ValueError(
        "spec: the grid covers x in [{:.3f}, {:.3f}], y in [{:.3f}, {:.3f}] m but the poses with "
        "max_range={:g} m need x in [{:.3f}, {:.3f}], y in [{:.3f}, {:.3f}]; e.g. "
        "spec_from_poses(poses, resolution={:g}, max_range={:g}) gives origin {} and "
        "shape {}".format(
            *have,
            max_range,
            *need,
            spec.resolution,
            max_range,
            np.asarray(fix.origin).tolist(),
            fix.shape,
        )
    )
