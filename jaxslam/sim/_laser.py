"""The laser scenario: a vehicle in a segment world with odometry and a ray-cast range scanner."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float

from .._types import PRNGKey
from ._checks import check_static_int, check_value, float_array
from ._occupancy import default_room_waypoints, default_walls
from ._odometry import noisy_increments
from ._raycast import beam_angles, raycast_segments
from ._scenario import _arr, _check_vehicle, _drive


class LaserConfig(eqx.Module):
    """Everything :func:`simulate_laser_run` needs (metres, radians, seconds).

    ``num_steps``, ``n_beams`` and ``loop`` are static; the rest are arrays.
    """

    walls: Float[Array, "num_walls 2 2"] = eqx.field(converter=_arr)
    waypoints: Float[Array, "num_waypoints 2"] = eqx.field(converter=_arr)
    x0: Float[Array, "3"] = eqx.field(converter=_arr)
    speed: Float[Array, ""] = eqx.field(converter=_arr)
    dt: Float[Array, ""] = eqx.field(converter=_arr)
    max_turn_rate: Float[Array, ""] = eqx.field(converter=_arr)
    waypoint_radius: Float[Array, ""] = eqx.field(converter=_arr)
    odometry_cov: Float[Array, "3 3"] = eqx.field(converter=_arr)  # Q of (dx, dy, dtheta) per step
    fov: Float[Array, ""] = eqx.field(converter=_arr)  # beams at -fov/2 + i fov/(n-1)
    max_range: Float[Array, ""] = eqx.field(converter=_arr)
    range_sigma: Float[Array, ""] = eqx.field(converter=_arr)  # Gaussian range noise of a hit (m)
    dropout_prob: Float[Array, ""] = eqx.field(converter=_arr)  # a beam returns max_range (no echo)
    num_steps: int = eqx.field(static=True, default=200)
    n_beams: int = eqx.field(static=True, default=61)
    loop: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        float_array("walls", self.walls, (None, 2, 2), "segments [[x0, y0], [x1, y1]]")
        float_array("range_sigma", self.range_sigma, (), "a scalar")
        float_array("dropout_prob", self.dropout_prob, (), "a scalar")
        check_static_int("n_beams", self.n_beams, 1)
        _check_vehicle(self)
        check_value("range_sigma", self.range_sigma, lambda v: v >= 0, ">= 0")
        check_value("dropout_prob", self.dropout_prob, lambda p: (p >= 0) & (p <= 1), "in [0, 1]")


def default_laser_config(*, dtype=None) -> LaserConfig:
    """A small laser scenario in :func:`default_walls` (a 10 m x 8 m room with inner walls).

    Starts at ``(1, 1)`` heading +x and follows :func:`default_room_waypoints` (a loop through the
    door) at 0.5 m/s, ``dt = 0.2`` s, turn rate <= 1.5 rad/s, switching radius 0.4 m, 200 steps.
    Odometry ``Q = diag(0.01², 0.005², 0.004²)``; 61 beams over ``fov = pi``, ``max_range = 8`` m,
    range σ 0.02 m, dropout probability 0.01.
    """
    dtype = dtype or jnp.zeros(()).dtype
    f = lambda x: jnp.asarray(x, dtype=dtype)
    return LaserConfig(
        walls=default_walls(dtype=dtype),
        waypoints=default_room_waypoints(dtype=dtype),
        x0=f([1.0, 1.0, 0.0]),
        speed=f(0.5),
        dt=f(0.2),
        max_turn_rate=f(1.5),
        waypoint_radius=f(0.4),
        odometry_cov=f(np.diag([0.01**2, 0.005**2, 0.004**2])),
        fov=f(np.pi),
        max_range=f(8.0),
        range_sigma=f(0.02),
        dropout_prob=f(0.01),
        num_steps=200,
        n_beams=61,
        loop=True,
    )


class LaserRun(eqx.Module):
    """The output of :func:`simulate_laser_run` (arrays only).

    Control ``t`` moves ``poses[t]`` to ``poses[t + 1]``; scan ``t`` is taken at ``poses[t + 1]``.
    ``odometry[t]`` is the noisy increment (use ``models.odometry_motion`` with ``odometry_cov``).
    """

    poses: Float[Array, "num_poses 3"]
    controls: Float[Array, "num_steps 3"]  # true (v, omega, dt)
    increments: Float[Array, "num_steps 3"]  # true (dx, dy, dtheta)
    odometry: Float[Array, "num_steps 3"]  # noisy increments
    odometry_cov: Float[Array, "3 3"]
    scans: Float[Array, "num_steps n_beams"]  # ranges (m); max_range = no echo
    true_scans: Float[
        Array, "num_steps n_beams"
    ]  # exact ranges (max_range where nothing is in range)
    hit: Bool[Array, "num_steps n_beams"]  # a wall echo was returned (in range and not dropped)
    beam_angles: Float[Array, " n_beams"]  # robot frame
    max_range: Float[Array, ""]
    range_sigma: Float[Array, ""]


def simulate_laser_run(config: LaserConfig, *, key: PRNGKey) -> LaserRun:
    """Simulate one laser run: true path, noisy odometry, noisy scans of a segment world.

    Scan ``t`` is ``raycast_segments(poses[t + 1], walls)`` (exact). A beam whose true range is
    below ``max_range`` returns ``clip(r + n, 0, max_range)``, ``n ~ N(0, range_sigma²)``, unless it
    drops out (probability ``dropout_prob``); dropped beams and beams with nothing in range return
    exactly ``max_range`` and have ``hit = False``. Odometry as in :func:`noisy_increments`. All
    arrays take the dtype of ``config.x0``.

    Example (a Monte Carlo batch): ``jax.vmap(lambda k: simulate_laser_run(config, key=k))(keys)``.

    Static arguments: ``config.num_steps``, ``config.n_beams``, ``config.loop``.
    """
    c = config
    dtype = jnp.asarray(c.x0).dtype
    cast = lambda a: jnp.asarray(a).astype(dtype)
    traj = _drive(c, cast)
    k_odo, k_noise, k_drop = jr.split(key, 3)
    odometry = noisy_increments(traj.increments, cast(c.odometry_cov), key=k_odo)
    walls, fov, max_range = cast(c.walls), cast(c.fov), cast(c.max_range)
    true_scans = jax.vmap(
        lambda x: raycast_segments(x, walls, n_beams=c.n_beams, fov=fov, max_range=max_range)
    )(traj.poses[1:])
    shape = true_scans.shape
    in_range = true_scans < max_range
    kept = jr.uniform(k_drop, shape, dtype) >= cast(c.dropout_prob)
    hit = in_range & kept
    noisy = jnp.clip(
        true_scans + cast(c.range_sigma) * jr.normal(k_noise, shape, dtype), 0.0, max_range
    )
    scans = jnp.where(hit, noisy, jnp.full_like(noisy, max_range))
    return LaserRun(
        poses=traj.poses,
        controls=traj.controls,
        increments=traj.increments,
        odometry=odometry,
        odometry_cov=cast(c.odometry_cov),
        scans=scans,
        true_scans=true_scans,
        hit=hit,
        beam_angles=beam_angles(c.n_beams, fov),
        max_range=max_range,
        range_sigma=cast(c.range_sigma),
    )
