"""Motion models ``x' = f(x, u, w)`` for a planar robot, with the process noise ``w`` explicit.

Every model takes one pose ``x = (x, y, theta)`` (metres, radians), one control ``u`` and one noise
sample ``w`` and returns the next pose with ``theta`` wrapped to [-pi, pi). Because the noise is an
argument, the EKF Jacobians ``A = df/dx`` and ``W = df/dw`` both come from autodiff (see
:func:`jacobians`); no Jacobian is written by hand in the library. Evaluate at ``w = 0`` for the
mean prediction. Batch with ``jax.vmap``, e.g.
``jax.vmap(odometry_motion)(poses, controls, noises)``.

No model has static arguments (changing any value never recompiles; changing a shape does).
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import geometry
from .._types import Pose2


def _check(name: str, a: Float[ArrayLike, "..."], n: int, what: str) -> Array:
    a = jnp.asarray(a)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) as {what}, got shape {a.shape}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {a.dtype}")
    return a


def odometry_motion(
    x: Float[ArrayLike, "3"], u: Float[ArrayLike, "3"], w: Float[ArrayLike, "3"]
) -> Pose2:
    """Odometry-increment motion: ``x' = x ⊕ (u + w)`` (``geometry.compose``).

    ``u = (dx, dy, dtheta)`` is the pose increment measured in the robot frame at ``x`` (metres,
    radians), e.g. ``geometry.between`` of two consecutive odometry poses, and ``w`` (3,) is
    additive noise on that increment (same units), so ``W = df/dw`` is the Jacobian of the
    composition w.r.t. its second argument.

    Args:
        x: pose ``(x, y, theta)`` in the world frame.
        u: increment ``(dx, dy, dtheta)`` in the robot frame.
        w: noise on the increment, ``(w_x, w_y, w_theta)``.

    Returns:
        The new pose ``(x', y', theta')``, ``theta'`` wrapped to [-pi, pi).

    Static arguments: none. Batch: ``jax.vmap(odometry_motion)(xs, us, ws)``.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    u = _check("u", u, 3, "(dx, dy, dtheta)")
    w = _check("w", w, 3, "(w_x, w_y, w_theta)")
    return geometry.compose(x, u + w)


def distance_turn_motion(
    x: Float[ArrayLike, "3"], u: Float[ArrayLike, "2"], w: Float[ArrayLike, "2"]
) -> Pose2:
    """Distance-and-turn motion: drive ``u_d`` along the current heading, then turn by ``u_theta``.

    ``x' = x + (u_d + w_d) cos(theta + w_theta)``, ``y' = y + (u_d + w_d) sin(theta + w_theta)``,
    ``theta' = wrap(theta + u_theta + w_theta)``.

    The heading noise ``w_theta`` perturbs both the direction of travel and the final heading.

    Args:
        x: pose ``(x, y, theta)`` in the world frame.
        u: control ``(u_d, u_theta)``: distance travelled (metres) and turn (radians).
        w: noise ``(w_d, w_theta)`` in metres and radians.

    Returns:
        The new pose, ``theta'`` wrapped to [-pi, pi).

    Static arguments: none. Batch: ``jax.vmap(distance_turn_motion)(xs, us, ws)``.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    u = _check("u", u, 2, "(u_d, u_theta)")
    w = _check("w", w, 2, "(w_d, w_theta)")
    d = u[0] + w[0]
    heading = x[2] + w[1]
    theta = geometry.wrap_angle(x[2] + u[1] + w[1])
    return jnp.stack([x[0] + d * jnp.cos(heading), x[1] + d * jnp.sin(heading), theta])


def _small_half_angle(dtype) -> float:
    # |h| below this uses the Taylor series of sin(h)/h, truncated after h^6: the first omitted
    # term h^8/9! (and its first two derivatives, 56 h^6/9!) are then below the dtype's
    # resolution, while above it sin(h)/h and its derivatives lose little to cancellation.
    return 1e-2 if jnp.finfo(dtype).bits >= 64 else 0.25


def _sinc_half(phi: Float[Array, ""]) -> Float[Array, ""]:
    """``sin(phi/2) / (phi/2)`` with a double-``where`` Taylor branch near ``phi = 0``."""
    h = 0.5 * phi
    small = jnp.abs(h) < _small_half_angle(h.dtype)
    h_safe = jnp.where(small, jnp.ones_like(h), h)
    big = jnp.sin(h_safe) / h_safe
    h2 = h * h
    series = 1.0 - h2 / 6.0 + h2 * h2 / 120.0 - h2 * h2 * h2 / 5040.0
    return jnp.where(small, series, big)


def velocity_motion(
    x: Float[ArrayLike, "3"], u: Float[ArrayLike, "3"], w: Float[ArrayLike, "2"]
) -> Pose2:
    """Unicycle (velocity) motion, integrated exactly along a circular arc.

    With travelled distance ``d = v dt + w_d`` and turn ``phi = omega dt + w_theta``, the robot
    moves along an arc of length ``d`` whose heading changes by ``phi``:

    ``x' = x + d sinc(phi/2) cos(theta + phi/2)``, ``y' = y + d sinc(phi/2) sin(theta + phi/2)``,
    ``theta' = wrap(theta + phi)``, where ``sinc(h) = sin(h)/h``.

    This equals Probabilistic Robotics' ``x + (v/omega)(sin(theta + omega dt) - sin(theta))``, ...
    at ``w = 0`` and tends to the straight line ``x + v dt cos(theta)`` as ``omega -> 0``; a Taylor
    branch with the double-``where`` idiom keeps values and all derivatives finite and exact at
    ``omega = 0``.

    Args:
        x: pose ``(x, y, theta)`` in the world frame.
        u: control ``(v, omega, dt)``: linear velocity (m/s), angular velocity (rad/s), duration
            (s).
        w: noise ``(w_d, w_theta)`` on the distance (m) and angle (rad) increments of the step; see
            :func:`velocity_noise_cov` for a covariance of ``w`` that scales with the motion.

    Returns:
        The new pose, ``theta'`` wrapped to [-pi, pi).

    Static arguments: none. Batch: ``jax.vmap(velocity_motion)(xs, us, ws)``.
    """
    x = _check("x", x, 3, "(x, y, theta)")
    u = _check("u", u, 3, "(v, omega, dt)")
    w = _check("w", w, 2, "(w_d, w_theta)")
    d = u[0] * u[2] + w[0]
    phi = u[1] * u[2] + w[1]
    chord = d * _sinc_half(phi)
    mid = x[2] + 0.5 * phi
    theta = geometry.wrap_angle(x[2] + phi)
    return jnp.stack([x[0] + chord * jnp.cos(mid), x[1] + chord * jnp.sin(mid), theta])


def velocity_noise_cov(
    u: Float[ArrayLike, "3"],
    alphas: Float[ArrayLike, "4"],
    floor: float | Float[ArrayLike, ""] | Float[ArrayLike, "2"] = 1e-12,
) -> Float[Array, "2 2"]:
    """Covariance ``Q`` of the noise ``w = (w_d, w_theta)`` of :func:`velocity_motion` for one step.

    ``Q = diag(a1 |v dt| + a2 |omega dt| + floor_d,  a3 |v dt| + a4 |omega dt| + floor_theta)``.

    The variances grow linearly with the distance ``|v dt|`` and angle ``|omega dt|`` travelled in
    the step (a random walk in the increments, Probabilistic Robotics' odometry-model alphas), so
    the summed noise of a path is independent of how finely it is cut into steps: driving the same
    arc at ten times the command rate gives ten times as many steps of a tenth of the variance.
    (A constant per-step ``Q`` would instead make the end covariance grow with the command rate.)

    Args:
        u: control ``(v, omega, dt)`` as in :func:`velocity_motion` (m/s, rad/s, s).
        alphas: ``(a1, a2, a3, a4)``, all >= 0. Units: ``a1`` m²/m (distance variance per metre
            driven), ``a2`` m²/rad (distance variance per radian turned), ``a3`` rad²/m (angle
            variance per metre driven), ``a4`` rad²/rad (angle variance per radian turned).
        floor: variance added to both diagonal entries (a scalar, m² and rad²) or per entry (a
            (2,) array ``(floor_d, floor_theta)``), keeping ``Q`` positive definite when the robot
            stands still. It is added per step, so keep it negligible (default 1e-12).

    Returns:
        ``Q``, shape (2, 2), ordered ``(w_d, w_theta)``, in the dtype of ``u``.

    Differentiable in ``u`` and ``alphas`` except at ``v dt = 0`` or ``omega dt = 0``, where
    ``|.|`` has a kink (JAX returns the zero subgradient there).

    Static arguments: none. Batch: ``jax.vmap(velocity_noise_cov, in_axes=(0, None))(us, alphas)``.
    """
    u = _check("u", u, 3, "(v, omega, dt)")
    alphas = _check("alphas", alphas, 4, "(a1, a2, a3, a4)")
    floor = jnp.asarray(floor, dtype=u.dtype)
    if floor.shape not in ((), (2,)):
        raise ValueError(f"floor must be a scalar or have shape (2,), got shape {floor.shape}")
    alphas = alphas.astype(u.dtype)
    dist = jnp.abs(u[0] * u[2])
    ang = jnp.abs(u[1] * u[2])
    var = jnp.stack([alphas[0] * dist + alphas[1] * ang, alphas[2] * dist + alphas[3] * ang])
    return jnp.diag(var + floor)


def jacobians(
    f: Callable[[Pose2, Array, Array], Pose2],
    x: Pose2,
    u: Float[ArrayLike, " nu"],
    w: Float[ArrayLike, " nw"],
) -> tuple[Float[Array, "3 3"], Float[Array, "3 nw"]]:
    """The EKF Jacobians ``A = df/dx`` and ``W = df/dw`` of a motion model at ``(x, u, w)``.

    Both come from ``jax.jacfwd``. Linearise at ``w = 0`` for the usual EKF prediction
    ``Σ' = A Σ Aᵀ + W Q Wᵀ``. Note ``d theta'/d theta = 1`` (the wrap is ignored, as everywhere).

    Static arguments: ``f`` (a new function object recompiles under ``jax.jit``).
    """
    x, u, w = jnp.asarray(x), jnp.asarray(u), jnp.asarray(w)
    A, W = jax.jacfwd(f, argnums=(0, 2))(x, u, w)
    return A, W
