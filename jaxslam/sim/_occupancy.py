"""A 2D segment world for laser simulation and its rasterisation to an occupancy grid."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._raycast import _check_walls

# A 10 m x 8 m room (outer walls), a partition wall with a 1.2 m door, a short wall sticking out of
# the north wall and a free-standing pillar (a 0.4 m square): corners, a corridor and occlusions.
_DEFAULT_WALLS = np.array(
    [
        # outer walls, counter-clockwise
        [[0.0, 0.0], [10.0, 0.0]],
        [[10.0, 0.0], [10.0, 8.0]],
        [[10.0, 8.0], [0.0, 8.0]],
        [[0.0, 8.0], [0.0, 0.0]],
        # partition at x = 6 with a door between y = 3.4 and y = 4.6
        [[6.0, 0.0], [6.0, 3.4]],
        [[6.0, 4.6], [6.0, 8.0]],
        # stub from the north wall of the west part
        [[3.0, 8.0], [3.0, 5.5]],
        # pillar centred at (3, 2.5)
        [[2.8, 2.3], [3.2, 2.3]],
        [[3.2, 2.3], [3.2, 2.7]],
        [[3.2, 2.7], [2.8, 2.7]],
        [[2.8, 2.7], [2.8, 2.3]],
    ]
)

# A loop through the free space of the default room, through the door and back (x, y, metres).
_DEFAULT_WAYPOINTS = np.array(
    [
        [1.5, 1.5],
        [4.5, 1.2],
        [5.2, 4.0],
        [8.5, 4.0],
        [8.5, 6.8],
        [8.5, 1.2],
        [7.0, 4.0],
        [4.5, 4.0],
        [1.5, 6.5],
    ]
)


def default_walls(*, dtype=None) -> Float[Array, "11 2 2"]:
    """The default occupancy world: a 10 m x 8 m room with inner walls, as segments.

    Outer walls ``[0, 10] x [0, 8]``, a partition at ``x = 6`` with a door for ``y in (3.4, 4.6)``,
    a stub wall ``x = 3, y in [5.5, 8]`` and a 0.4 m square pillar centred at ``(3, 2.5)``.
    Segments are ``[[x0, y0], [x1, y1]]`` in metres. :func:`default_room_waypoints` gives a loop
    through its free space.

    Static arguments: ``dtype``.
    """
    return jnp.asarray(_DEFAULT_WALLS, dtype=dtype or jnp.zeros(()).dtype)


def default_room_waypoints(*, dtype=None) -> Float[Array, "9 2"]:
    """Waypoints (metres) of a loop through the free space of :func:`default_walls` (the door)."""
    return jnp.asarray(_DEFAULT_WAYPOINTS, dtype=dtype or jnp.zeros(()).dtype)


def _segment_hits_boxes(seg, lo_x, lo_y, hi_x, hi_y):
    """Whether the closed segment meets each closed box (slab / Liang-Barsky test)."""
    p = seg[0]
    d = seg[1] - seg[0]

    def axis(p0, d0, lo, hi):
        # returns (t_enter, t_exit) of the slab lo <= p0 + t d0 <= hi; a zero direction component
        # gives (-inf, inf) when p0 is inside the slab and an empty interval otherwise.
        zero = d0 == 0
        d_safe = jnp.where(zero, jnp.ones_like(d0), d0)
        t1 = (lo - p0) / d_safe
        t2 = (hi - p0) / d_safe
        inside = (p0 >= lo) & (p0 <= hi)
        t_in = jnp.where(zero, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        t_out = jnp.where(zero, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
        return t_in, t_out

    tx_in, tx_out = axis(p[0], d[0], lo_x, hi_x)
    ty_in, ty_out = axis(p[1], d[1], lo_y, hi_y)
    t_in = jnp.maximum(jnp.maximum(tx_in, ty_in), 0.0)
    t_out = jnp.minimum(jnp.minimum(tx_out, ty_out), 1.0)
    return t_in <= t_out


def rasterize_walls(
    walls: Float[ArrayLike, "num_walls 2 2"],
    *,
    resolution: float,
    origin: Float[ArrayLike, "2"],
    shape: tuple[int, int],
) -> Bool[Array, "height width"]:
    """Rasterise wall segments to a boolean occupancy grid (True = occupied).

    Cell ``[row, col]`` is the closed square ``[ox + col r, ox + (col+1) r] x [oy + row r,
    oy + (row+1) r]`` (``r = resolution``, ``(ox, oy) = origin``, the lower-left corner of cell
    ``[0, 0]``; rows go up in ``y``, columns in ``x``, as ROS map_server before its top-row-first
    image flip). A cell is occupied exactly when some segment meets it (slab test, vectorised over
    cells and segments), so a wall lying on a cell boundary marks the cells on both sides (the
    boxes are widened by a few ulps of the grid's extent, so this holds whatever the rounding).

    Args:
        walls: segments ``[[x0, y0], [x1, y1]]`` in metres.
        resolution: cell size in metres.
        origin: lower-left corner of the grid in metres.
        shape: ``(height, width)`` in cells (static).

    Static arguments: ``shape`` (``resolution`` may be traced).
    """
    walls = _check_walls(walls)
    dtype = walls.dtype if jnp.issubdtype(walls.dtype, jnp.floating) else jnp.zeros(()).dtype
    walls = walls.astype(dtype)
    h, w = (int(v) for v in shape)
    if h < 1 or w < 1:
        raise ValueError(f"shape must be (height, width) with positive sizes, got {shape}")
    try:
        if not float(resolution) > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
    except (TypeError, jax.errors.ConcretizationTypeError):
        pass
    r = jnp.asarray(resolution).astype(dtype)
    origin = jnp.asarray(origin).astype(dtype)
    if origin.shape != (2,):
        raise ValueError(f"origin must have shape (2,), got {origin.shape}")
    cols = jnp.arange(w, dtype=dtype)
    rows = jnp.arange(h, dtype=dtype)
    lo_x = (origin[0] + cols * r)[None, :]
    hi_x = (origin[0] + (cols + 1.0) * r)[None, :]
    lo_y = (origin[1] + rows * r)[:, None]
    hi_y = (origin[1] + (rows + 1.0) * r)[:, None]
    # widen every box by a few ulps of the grid's extent: a wall on a cell boundary then marks the
    # cells on both sides whatever the rounding of ``origin + col r`` (FMA contraction and the like
    # differ between compilers and optimisation levels), so the raster never depends on them
    tol = 64.0 * jnp.finfo(dtype).eps * (jnp.max(jnp.abs(origin)) + max(h, w) * jnp.abs(r))
    lo_x, hi_x, lo_y, hi_y = lo_x - tol, hi_x + tol, lo_y - tol, hi_y + tol
    lo_x, hi_x = jnp.broadcast_to(lo_x, (h, w)), jnp.broadcast_to(hi_x, (h, w))
    lo_y, hi_y = jnp.broadcast_to(lo_y, (h, w)), jnp.broadcast_to(hi_y, (h, w))
    hits = jax.vmap(lambda s: _segment_hits_boxes(s, lo_x, lo_y, hi_x, hi_y))(walls)
    return jnp.any(hits, axis=0)
