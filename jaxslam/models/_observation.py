"""Observation models ``z = h(x, p) + v`` of a point landmark seen from a planar robot.

Measurement noise is additive (``v`` is not an argument): the EKF's ``H = dh/d(x, p)`` comes from
``jax.jacfwd``. Range-bearing measurements are ordered **[range, bearing]** (Probabilistic
Robotics' order; gtsam's files write bearing first, the readers convert). Bearings are measured
from the robot's heading, counter-clockwise positive, wrapped to [-pi, pi). Units: metres, radians.

All functions take one pose ``x = (x, y, theta)`` and one landmark ``p = (p_x, p_y)`` (world frame);
batch them with ``jax.vmap``, e.g. ``jax.vmap(range_bearing, in_axes=(None, 0))(x, landmarks)``.
None has static arguments.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import geometry
from .._types import Point2, Scalar
from ._motion import _check


def _safe_offset(x: Array, p: Array) -> tuple[Array, Array, Array, Array]:
    """World-frame offset ``(dx, dy) = p - t`` and a double-``where`` guard for ``p == t``.

    Returns ``(zero, dx_safe, dy_safe, r2_safe)``: where ``zero`` (the squared range is below the
    dtype's smallest normal number), the offset is replaced by ``(1, 0)`` so that ``sqrt`` and
    ``atan2`` and their derivatives never see ``0/0``.
    """
    dx, dy = p[0] - x[0], p[1] - x[1]
    r2 = dx * dx + dy * dy
    zero = r2 < jnp.finfo(r2.dtype).tiny
    dx_safe = jnp.where(zero, jnp.ones_like(dx), dx)
    dy_safe = jnp.where(zero, jnp.zeros_like(dy), dy)
    r2_safe = jnp.where(zero, jnp.ones_like(r2), r2)
    return zero, dx_safe, dy_safe, r2_safe


def range_only(x: Float[ArrayLike, "3"], p: Float[ArrayLike, "2"]) -> Scalar:
    """Range ``r = sqrt(dx² + dy²)`` from the robot position to the landmark, ``(dx, dy) = p - t``.

    Returns a scalar (shape ``()``), in metres. At ``p == t`` it returns 0 with a zero gradient
    (double-``where``: finite, never NaN). Static arguments: none.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    p = _check("p", p, 2, "(p_x, p_y)")
    zero, _, _, r2_safe = _safe_offset(x, p)
    return jnp.where(zero, jnp.zeros_like(r2_safe), jnp.sqrt(r2_safe))


def bearing_only(x: Float[ArrayLike, "3"], p: Float[ArrayLike, "2"]) -> Scalar:
    """Bearing ``b = wrap(atan2(dy, dx) - theta)`` of the landmark, ``(dx, dy) = p - t``.

    Returns a scalar (shape ``()``), radians in [-pi, pi), counter-clockwise from the heading. At
    ``p == t`` the direction is undefined: it returns ``wrap(-theta)`` (as if ``atan2(0, 0) = 0``)
    with finite derivatives (``db/dtheta = -1``, zero w.r.t. the positions). Static arguments: none.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    p = _check("p", p, 2, "(p_x, p_y)")
    _, dx_safe, dy_safe, _ = _safe_offset(x, p)
    return geometry.wrap_angle(jnp.arctan2(dy_safe, dx_safe) - x[2])


def range_bearing(x: Float[ArrayLike, "3"], p: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    """Range-bearing measurement, ordered **[range, bearing]**.

    ``h(x, p) = [sqrt(dx² + dy²), wrap(atan2(dy, dx) - theta)]`` with ``(dx, dy) = p - (x, y)``.

    Args:
        x: robot pose ``(x, y, theta)`` in the world frame.
        p: landmark position ``(p_x, p_y)`` in the world frame.

    Returns:
        ``[range (m), bearing (rad, in [-pi, pi), counter-clockwise from the heading)]``. At
        ``p == (x, y)`` it returns ``[0, wrap(-theta)]`` with finite (zero positional) derivatives,
        via the double-``where`` idiom; see :func:`range_only` and :func:`bearing_only`.

    Static arguments: none. Batch over landmarks:
    ``jax.vmap(range_bearing, in_axes=(None, 0))(x, landmarks)``.
    """
    return jnp.stack([range_only(x, p), bearing_only(x, p)])


def inverse_range_bearing(x: Float[ArrayLike, "3"], z: Float[ArrayLike, "2"]) -> Point2:
    """Landmark from a pose and a **[range, bearing]** measurement (inverts :func:`range_bearing`).

    ``p = (x + r cos(theta + b), y + r sin(theta + b))``. Used to initialise a landmark.

    Args:
        x: robot pose ``(x, y, theta)`` in the world frame.
        z: measurement ``[range (m), bearing (rad)]``; any bearing is accepted (no wrap needed).

    Returns:
        The landmark ``(p_x, p_y)`` in the world frame.

    Static arguments: none. Batch: ``jax.vmap(inverse_range_bearing, in_axes=(None, 0))(x, zs)``.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    z = _check("z", z, 2, "[range, bearing]")
    a = x[2] + z[1]
    return jnp.stack([x[0] + z[0] * jnp.cos(a), x[1] + z[0] * jnp.sin(a)])


def relative_position(x: Float[ArrayLike, "3"], p: Float[ArrayLike, "2"]) -> Point2:
    """Landmark in the robot frame: ``p_robot = R(theta)ᵀ (p - t)`` (``geometry.transform_to``).

    A Cartesian alternative to [range, bearing], smooth everywhere. Returns ``(forward, left)`` in
    metres. Static arguments: none.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    p = _check("p", p, 2, "(p_x, p_y)")
    return geometry.transform_to(x, p)


def range_bearing_residual(
    z: Float[ArrayLike, "2"], z_hat: Float[ArrayLike, "2"]
) -> Float[Array, "2"]:
    """Innovation of a **[range, bearing]** measurement: ``[z_r - ẑ_r, wrap(z_b - ẑ_b)]``.

    The bearing difference is wrapped to [-pi, pi), so a measurement at ``+pi - e`` and a
    prediction at ``-pi + e`` differ by ``-2e``, not by ``2pi - 2e``. Static arguments: none.
    """
    z = _check("z", z, 2, "[range, bearing]")
    z_hat = _check("z_hat", z_hat, 2, "[range, bearing]")
    return jnp.stack([z[0] - z_hat[0], geometry.angle_diff(z[1], z_hat[1])])
