"""SE(2) poses as ``(x, y, theta)`` arrays, in GTSAM's conventions.

A pose ``T_a_b = (x, y, theta)`` places frame ``b`` in frame ``a``: a point ``p_b`` has world
coordinates ``p_a = R(theta) p_b + (x, y)``. All functions handle one pose (shape ``(3,)``); batch
them with ``jax.vmap``. None has static arguments.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._angles import wrap_angle


def _split(T: Float[ArrayLike, "3"]) -> tuple[Array, Array, Array]:
    T = jnp.asarray(T)
    if T.shape != (3,):
        raise ValueError(f"an SE(2) pose must have shape (3,) as (x, y, theta), got {T.shape}")
    return T[0], T[1], T[2]


def compose(T_a_b: Float[ArrayLike, "3"], T_b_c: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Group product ``T_a_c = T_a_b * T_b_c`` (gtsam ``Pose2.compose``, the ``⊕`` of SLAM texts).

    ``t_ac = t_ab + R(theta_ab) t_bc``, ``theta_ac = wrap(theta_ab + theta_bc)``.

    Example (a batch): ``jax.vmap(compose)(poses, increments)``.
    """
    x1, y1, t1 = _split(T_a_b)
    x2, y2, t2 = _split(T_b_c)
    c, s = jnp.cos(t1), jnp.sin(t1)
    return jnp.stack([x1 + c * x2 - s * y2, y1 + s * x2 + c * y2, wrap_angle(t1 + t2)])


def inverse(T_a_b: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Group inverse ``T_b_a = T_a_b⁻¹``: ``t = -R(theta)ᵀ t_ab``, ``theta = wrap(-theta_ab)``."""
    x, y, t = _split(T_a_b)
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.stack([-c * x - s * y, s * x - c * y, wrap_angle(-t)])


def between(T_w_a: Float[ArrayLike, "3"], T_w_b: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Relative pose ``T_a_b = T_w_a⁻¹ * T_w_b`` (gtsam ``Pose2.between``, the ``⊖`` of SLAM texts).

    Example: odometry increments of a trajectory ``jax.vmap(between)(poses[:-1], poses[1:])``.
    """
    x1, y1, t1 = _split(T_w_a)
    x2, y2, t2 = _split(T_w_b)
    c, s = jnp.cos(t1), jnp.sin(t1)
    dx, dy = x2 - x1, y2 - y1
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(t2 - t1)])


def transform_from(T_a_b: Float[ArrayLike, "3"], p_b: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    """Map a point from frame ``b`` into frame ``a``: ``p_a = R(theta) p_b + t`` (gtsam
    ``Pose2.transformFrom``). E.g. a landmark seen in the robot frame into the world frame."""
    x, y, t = _split(T_a_b)
    p_b = jnp.asarray(p_b)
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.stack([x + c * p_b[0] - s * p_b[1], y + s * p_b[0] + c * p_b[1]])


def transform_to(T_a_b: Float[ArrayLike, "3"], p_a: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    """Map a point from frame ``a`` into frame ``b``: ``p_b = R(theta)ᵀ (p_a - t)`` (gtsam
    ``Pose2.transformTo``). E.g. a world landmark into the robot frame."""
    x, y, t = _split(T_a_b)
    p_a = jnp.asarray(p_a)
    c, s = jnp.cos(t), jnp.sin(t)
    dx, dy = p_a[0] - x, p_a[1] - y
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy])


def _small_angle_eps(dtype) -> float:
    # Below this |theta| the Taylor branch is used; its truncation error (theta^6 terms) is then
    # far below the dtype's resolution.
    return 1e-4 if jnp.finfo(dtype).bits >= 64 else 3e-2


def exp(xi: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Exponential map of se(2), ``xi = (v_x, v_y, omega)`` (gtsam ``Pose2.Expmap``).

    ``t = V(omega) v`` with ``V = [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]]``,
    ``theta = wrap(omega)``. A Taylor branch (double-``where``) keeps values and derivatives exact
    and finite near ``omega = 0``.
    """
    xi = jnp.asarray(xi)
    if xi.shape != (3,):
        raise ValueError(
            f"a tangent vector must have shape (3,) as (v_x, v_y, omega), got {xi.shape}"
        )
    vx, vy, w = xi[0], xi[1], xi[2]
    small = jnp.abs(w) < _small_angle_eps(xi.dtype)
    w_safe = jnp.where(small, jnp.ones_like(w), w)
    half = 0.5 * w_safe
    a_big = jnp.sin(w_safe) / w_safe  # sin w / w
    b_big = 2.0 * jnp.sin(half) ** 2 / w_safe  # (1 - cos w) / w, cancellation-free
    w2 = w * w
    a_small = 1.0 - w2 / 6.0 + w2 * w2 / 120.0
    b_small = w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0
    a = jnp.where(small, a_small, a_big)
    b = jnp.where(small, b_small, b_big)
    return jnp.stack([a * vx - b * vy, b * vx + a * vy, wrap_angle(w)])


def log(T: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Logarithm map SE(2) -> se(2), the inverse of :func:`exp` for ``theta`` in [-pi, pi)
    (gtsam ``Pose2.Logmap``).

    ``v = V(theta)⁻¹ t`` with ``V⁻¹ = [[a, theta/2], [-theta/2, a]]``,
    ``a = (theta/2) cot(theta/2)``;
    a Taylor branch near ``theta = 0``. This is the pose-graph residual map of CONVENTIONS.md.
    """
    x, y, t = _split(T)
    t = wrap_angle(t)
    small = jnp.abs(t) < _small_angle_eps(jnp.asarray(T).dtype)
    t_safe = jnp.where(small, jnp.ones_like(t), t)
    half = 0.5 * t_safe
    a_big = half * jnp.cos(half) / jnp.sin(half)
    t2 = t * t
    a_small = 1.0 - t2 / 12.0 - t2 * t2 / 720.0
    a = jnp.where(small, a_small, a_big)
    h = 0.5 * t
    return jnp.stack([a * x + h * y, -h * x + a * y, t])
