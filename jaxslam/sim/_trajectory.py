"""True trajectories: integrate velocity commands, or steer through waypoints (``lax.scan``)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, models
from .._types import PRNGKey
from ._checks import check_static_int, check_value, float_array


class Trajectory(eqx.Module):
    """A true trajectory of ``num_steps`` velocity commands (``num_poses = num_steps + 1``).

    ``poses[t + 1] = models.velocity_motion(poses[t], controls[t], motion_noise[t])`` exactly (an
    arc; ``motion_noise = 0`` for a noise-free drive), and
    ``increments[t] = geometry.between(poses[t], poses[t + 1])`` is the true odometry increment
    ``(dx, dy, dtheta)`` in the robot frame at ``poses[t]``, so also
    ``poses[t + 1] = models.odometry_motion(poses[t], increments[t], 0)``.
    """

    poses: Float[Array, "num_poses 3"]
    controls: Float[Array, "num_steps 3"]  # commanded (v m/s, omega rad/s, dt s)
    motion_noise: Float[Array, "num_steps 2"]  # (w_d m, w_theta rad) of models.velocity_motion
    increments: Float[Array, "num_steps 3"]  # (dx, dy, dtheta), robot frame
    waypoint_index: Int[Array, " num_steps"]  # the waypoint steered toward during step t
    finished: Bool[
        Array, " num_steps"
    ]  # True once a non-looping route is complete (then v = omega = 0)


def _increments(poses: Array) -> Array:
    return jax.vmap(geometry.between)(poses[:-1], poses[1:])


def integrate_velocity(
    x0: Float[ArrayLike, "3"], controls: Float[ArrayLike, "num_steps 3"]
) -> Float[Array, "num_poses 3"]:
    """Poses reached by applying velocity commands exactly.

    ``x_{t+1} = velocity_motion(x_t, u_t, 0)``.

    Each ``u_t = (v, omega, dt)`` moves the robot along an arc of length ``v dt`` turning by
    ``omega dt`` (:func:`jaxslam.models.velocity_motion`). ``lax.scan`` over the steps.

    Returns ``poses`` with ``poses[0] = x0``. Example (a batch of command sequences):
    ``jax.vmap(integrate_velocity, in_axes=(None, 0))(x0, controls_batch)``.

    Static arguments: none (``num_steps`` is a shape).
    """
    x0 = float_array("x0", x0, (3,), "(x, y, theta)")
    controls = float_array("controls", controls, (None, 3), "rows (v, omega, dt)").astype(x0.dtype)
    zero = jnp.zeros((2,), x0.dtype)

    def step(x, u):
        x1 = models.velocity_motion(x, u, zero)
        return x1, x1

    _, xs = jax.lax.scan(step, x0, controls)
    return jnp.concatenate([x0[None, :], xs], axis=0)


def follow_waypoints(
    x0: Float[ArrayLike, "3"],
    waypoints: Float[ArrayLike, "num_waypoints 2"],
    *,
    speed: float | Float[ArrayLike, ""],
    dt: float | Float[ArrayLike, ""],
    max_turn_rate: float | Float[ArrayLike, ""],
    waypoint_radius: float | Float[ArrayLike, ""],
    num_steps: int,
    loop: bool = True,
    key: PRNGKey | None = None,
    velocity_alphas: Float[ArrayLike, "4"] | None = None,
    velocity_floor: float | Float[ArrayLike, ""] = 1e-12,
) -> Trajectory:
    """Drive through waypoints: steer toward the current one with a bounded turn rate.

    At each step, first the target switches to the next waypoint while the current one is within
    ``waypoint_radius`` (at most one switch per step; after the last waypoint it wraps to the first
    when ``loop``, otherwise the route is finished and the vehicle stops, ``v = omega = 0``). Then
    the command is ``v = speed``, ``omega = clip(e / dt, -max_turn_rate, max_turn_rate)`` with
    ``e = wrap(atan2(target - p) - theta)`` the heading error (turn fully onto the target within a
    step when the bound allows), and the pose moves exactly along the arc
    (:func:`integrate_velocity`). The vehicle starts at ``x0`` aiming at waypoint 0.

    With a ``key``, the vehicle executes each command with noise (Probabilistic Robotics' velocity
    model, closed loop on the true pose): ``x_{t+1} = velocity_motion(x_t, u_t, w_t)``,
    ``w_t ~ N(0, velocity_noise_cov(u_t, velocity_alphas, velocity_floor))`` on the step's distance
    and angle. The commands ``u_t`` are what the robot knows, so an EKF with
    ``models.velocity_motion`` and process noise ``velocity_noise_cov(u_t, alphas, floor)`` on
    ``controls`` is exactly this generative model (consistent up to linearisation). (Adding noise to
    the commands of a noise-free path instead would not be: the filter would have to evaluate the
    covariance at the noisy command, whose ``|omega dt|`` is inflated by the noise itself.)

    Keep ``waypoint_radius`` larger than the turning radius ``speed / max_turn_rate`` near sharp
    corners, or a waypoint just beside the vehicle can be circled for ever.

    Args:
        x0: initial pose ``(x, y, theta)``.
        waypoints: ``(x, y)`` in metres, visited in order.
        speed: forward speed (m/s).
        dt: time step (s), > 0.
        max_turn_rate: bound on ``|omega|`` (rad/s).
        waypoint_radius: switching radius (m).
        num_steps: number of steps ``T`` (static).
        loop: whether to start over after the last waypoint (static).
        key: PRNG key for the motion noise, or ``None`` for an exact drive (static: None or not).
        velocity_alphas: ``(a1, a2, a3, a4)`` of :func:`jaxslam.models.velocity_noise_cov`
            (required with ``key``).
        velocity_floor: its variance floor (> 0).

    Returns:
        A :class:`Trajectory` with ``T + 1`` poses and ``T`` controls/increments.

    Example (a batch of start poses): ``jax.vmap(lambda x: follow_waypoints(x, wps, speed=1.0,
    dt=0.1, max_turn_rate=1.0, waypoint_radius=1.0, num_steps=100))(x0s)``.

    Static arguments: ``num_steps``, ``loop``, whether ``key`` is ``None``.
    """
    num_steps = check_static_int("num_steps", num_steps, 1)
    x0 = float_array("x0", x0, (3,), "(x, y, theta)")
    dtype = x0.dtype
    waypoints = float_array("waypoints", waypoints, (None, 2), "rows (x, y)").astype(dtype)
    num_wp = waypoints.shape[0]
    if num_wp < 1:
        raise ValueError("waypoints must hold at least one (x, y) row")
    check_value("dt", dt, lambda v: v > 0, "> 0")
    check_value("speed", speed, lambda v: v >= 0, ">= 0")
    check_value("max_turn_rate", max_turn_rate, lambda v: v >= 0, ">= 0")
    check_value("waypoint_radius", waypoint_radius, lambda v: v >= 0, ">= 0")
    speed, dt, w_max, radius = (
        jnp.asarray(v).astype(dtype) for v in (speed, dt, max_turn_rate, waypoint_radius)
    )
    zero = jnp.zeros((2,), dtype)
    if key is not None:
        if velocity_alphas is None:
            raise ValueError("velocity_alphas must be given with key (the motion noise model)")
        alphas = float_array("velocity_alphas", velocity_alphas, (4,), "(a1, a2, a3, a4)").astype(
            dtype
        )
        check_value("velocity_alphas", alphas, lambda a: a >= 0, ">= 0")
        check_value("velocity_floor", velocity_floor, lambda f: f > 0, "> 0")
        floor = jnp.asarray(velocity_floor).astype(dtype)
        step_keys = jr.split(key, num_steps)
    else:
        step_keys = None

    def noise(u, k):
        if k is None:
            return zero
        L = jnp.linalg.cholesky(models.velocity_noise_cov(u, alphas, floor))
        return L @ jr.normal(k, (2,), dtype)

    def step(carry, k_step):
        x, k, done = carry
        d = waypoints[k] - x[:2]
        reached = jnp.sum(d * d) < radius * radius
        k_next = jnp.where(reached, k + 1, k)
        wrapped = k_next >= num_wp
        if loop:
            k_next = jnp.where(wrapped, 0, k_next)
        else:
            done = done | wrapped
            k_next = jnp.minimum(k_next, num_wp - 1)
        d = waypoints[k_next] - x[:2]
        at = jnp.sum(d * d) < jnp.finfo(dtype).tiny  # double-where: atan2(0, 0) has no gradient
        dx = jnp.where(at, jnp.ones_like(d[0]), d[0])
        dy = jnp.where(at, jnp.zeros_like(d[1]), d[1])
        err = jnp.where(at, jnp.zeros_like(dx), geometry.angle_diff(jnp.arctan2(dy, dx), x[2]))
        omega = jnp.clip(err / dt, -w_max, w_max)
        go = jnp.where(done, jnp.zeros_like(speed), jnp.ones_like(speed))
        u = jnp.stack([go * speed, go * omega, dt])
        w = noise(u, k_step)
        x1 = models.velocity_motion(x, u, w)
        return (x1, k_next, done), (x1, u, w, k_next, done)

    init = (x0, jnp.array(0, jnp.int32), jnp.array(False))
    _, (xs, us, ws, ks, dones) = jax.lax.scan(step, init, step_keys, length=num_steps)
    poses = jnp.concatenate([x0[None, :], xs], axis=0)
    return Trajectory(
        poses=poses,
        controls=us,
        motion_noise=ws,
        increments=_increments(poses),
        waypoint_index=ks,
        finished=dones,
    )
