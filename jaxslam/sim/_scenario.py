"""The landmark scenario: waypoint trajectory, noisy odometry and range-bearing observations."""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._types import PRNGKey
from ._checks import check_cov, check_static_int, check_value, float_array
from ._measurements import observe_landmarks
from ._odometry import noisy_increments
from ._trajectory import follow_waypoints
from ._world import grid_landmarks


def _arr(x):
    a = jnp.asarray(x)
    return a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.zeros(()).dtype)


def _check_vehicle(cfg) -> None:
    """Checks shared by the scenario configs: path, vehicle, odometry noise and sensor geometry."""
    float_array("waypoints", cfg.waypoints, (None, 2), "rows (x, y)")
    float_array("x0", cfg.x0, (3,), "(x, y, theta)")
    for name in ("speed", "dt", "max_turn_rate", "waypoint_radius", "max_range", "fov"):
        float_array(name, getattr(cfg, name), (), "a scalar")
    float_array("odometry_cov", cfg.odometry_cov, (3, 3), "a (3, 3) covariance of (dx, dy, dtheta)")
    check_cov("odometry_cov", cfg.odometry_cov, 3)
    check_static_int("num_steps", cfg.num_steps, 1)
    if cfg.waypoints.shape[0] < 1:
        raise ValueError("waypoints must hold at least one (x, y) row")
    check_value("dt", cfg.dt, lambda v: v > 0, "> 0")
    check_value("max_range", cfg.max_range, lambda v: v > 0, "> 0")
    check_value("fov", cfg.fov, lambda v: (v > 0) & (v <= 2 * np.pi + 1e-9), "in (0, 2 pi]")


def _drive(cfg, cast, **motion):
    """``follow_waypoints`` with a config's path and vehicle fields cast to one dtype."""
    return follow_waypoints(
        cast(cfg.x0),
        cast(cfg.waypoints),
        speed=cast(cfg.speed),
        dt=cast(cfg.dt),
        max_turn_rate=cast(cfg.max_turn_rate),
        waypoint_radius=cast(cfg.waypoint_radius),
        num_steps=cfg.num_steps,
        loop=cfg.loop,
        **motion,
    )


class LandmarkConfig(eqx.Module):
    """Everything :func:`simulate` needs: the world, the vehicle, the noise and the sensor.

    Numeric fields are arrays (they may be traced or vmapped); ``num_steps``, ``loop``,
    ``max_obs`` and ``known_ids`` are static (they set shapes or code paths). Build a variant with
    ``dataclasses.replace(default_landmark_config(), num_steps=50)`` or ``eqx.tree_at``.
    Units: metres, radians, seconds.
    """

    landmarks: Float[Array, "num_landmarks 2"] = eqx.field(converter=_arr)
    waypoints: Float[Array, "num_waypoints 2"] = eqx.field(converter=_arr)
    x0: Float[Array, "3"] = eqx.field(converter=_arr)  # initial true pose
    speed: Float[Array, ""] = eqx.field(converter=_arr)  # m/s
    dt: Float[Array, ""] = eqx.field(converter=_arr)  # s
    max_turn_rate: Float[Array, ""] = eqx.field(converter=_arr)  # rad/s
    waypoint_radius: Float[Array, ""] = eqx.field(converter=_arr)  # m
    odometry_cov: Float[Array, "3 3"] = eqx.field(converter=_arr)  # Q of (dx, dy, dtheta) per step
    velocity_alphas: Float[Array, "4"] = eqx.field(
        converter=_arr
    )  # true motion noise, velocity_noise_cov
    velocity_floor: Float[Array, ""] = eqx.field(converter=_arr)  # variance floor, m² and rad²
    R: Float[Array, "2 2"] = eqx.field(converter=_arr)  # [range, bearing] noise covariance
    max_range: Float[Array, ""] = eqx.field(converter=_arr)  # m
    fov: Float[Array, ""] = eqx.field(converter=_arr)  # total field of view, rad
    outlier_prob: Float[Array, ""] = eqx.field(converter=_arr)
    num_steps: int = eqx.field(static=True, default=100)
    max_obs: int = eqx.field(static=True, default=8)
    loop: bool = eqx.field(static=True, default=True)
    known_ids: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        float_array("landmarks", self.landmarks, (None, 2), "rows (x, y)")
        float_array("velocity_floor", self.velocity_floor, (), "a scalar")
        float_array("outlier_prob", self.outlier_prob, (), "a scalar")
        float_array("velocity_alphas", self.velocity_alphas, (4,), "(a1, a2, a3, a4)")
        float_array("R", self.R, (2, 2), "a (2, 2) covariance in [range, bearing] order")
        check_cov("R", self.R, 2)
        check_static_int("max_obs", self.max_obs, 1)
        _check_vehicle(self)
        check_value("outlier_prob", self.outlier_prob, lambda p: (p >= 0) & (p <= 1), "in [0, 1]")
        check_value("velocity_alphas", self.velocity_alphas, lambda a: a >= 0, ">= 0")
        check_value("velocity_floor", self.velocity_floor, lambda f: f > 0, "> 0")


def default_landmark_config(*, dtype=None) -> LandmarkConfig:
    """A small landmark scenario: a 4 x 4 landmark grid around a 8 m square loop.

    Landmarks at ``x, y in {-2, 2, 6, 10}`` (ids row-major, x fastest); the vehicle starts at the
    origin heading +x and drives the square ``(8,0) → (8,8) → (0,8) → (0,0)`` at 1 m/s with
    ``dt = 0.25`` s (turn rate <= 1 rad/s, switching radius 0.5 m) for 150 steps (one lap is
    about 130 steps). Odometry noise ``Q = diag(0.02², 0.01², 0.005²)`` per step (m², m², rad²);
    true motion noise (velocity model) alphas ``(0.01, 0.001, 0.0005, 0.01)``, floor 1e-10;
    sensor ``max_range = 6`` m, ``fov = pi``,
    ``R = diag(0.1², 0.02²)`` in [range, bearing] order, no outliers, ``max_obs = 8``, ids known.

    Args:
        dtype: floating dtype of every array (default: JAX's default float).
    """
    dtype = dtype or jnp.zeros(()).dtype
    f = lambda x: jnp.asarray(x, dtype=dtype)
    return LandmarkConfig(
        landmarks=grid_landmarks((4, 4), 4.0, (-2.0, -2.0), dtype=dtype),
        waypoints=f([[8.0, 0.0], [8.0, 8.0], [0.0, 8.0], [0.0, 0.0]]),
        x0=f([0.0, 0.0, 0.0]),
        speed=f(1.0),
        dt=f(0.25),
        max_turn_rate=f(1.0),
        waypoint_radius=f(0.5),
        odometry_cov=f(np.diag([0.02**2, 0.01**2, 0.005**2])),
        velocity_alphas=f([0.01, 0.001, 0.0005, 0.01]),
        velocity_floor=f(1e-10),
        R=f(np.diag([0.1**2, 0.02**2])),
        max_range=f(6.0),
        fov=f(np.pi),
        outlier_prob=f(0.0),
        num_steps=150,
        max_obs=8,
        loop=True,
        known_ids=True,
    )


class LandmarkRun(eqx.Module):
    """The output of :func:`simulate` (arrays only; a plain ``jax.jit`` can return it).

    Time convention: control ``t`` moves ``poses[t]`` to ``poses[t + 1]``, and observation set
    ``t`` (``z[t]``, ``ids[t]``, ...) is taken at ``poses[t + 1]``, after that control (predict,
    then update). ``poses[0]`` has no observations.

    Motion data, and the model each goes with (do not mix them):

    - ``controls[t]``: the commanded ``(v, omega, dt)``; the vehicle executed it with noise,
      ``poses[t + 1] = velocity_motion(poses[t], controls[t], motion_noise[t])``,
      ``motion_noise[t] ~ N(0, velocity_noise_cov(controls[t], velocity_alphas, velocity_floor))``
      — use ``models.velocity_motion`` on ``controls`` with exactly that process noise.
    - ``odometry[t]``: noisy increment ``(dx, dy, dtheta)`` of the true path, noise
      ``N(0, odometry_cov)`` — use ``models.odometry_motion`` with process noise ``odometry_cov``.

    Both are consistent with their model (the test suite checks the dead-reckoning NEES).
    """

    poses: Float[Array, "num_poses 3"]  # true poses
    controls: Float[Array, "num_steps 3"]  # commanded (v, omega, dt), known to the robot
    motion_noise: Float[Array, "num_steps 2"]  # (w_d, w_theta) with which they were executed
    increments: Float[Array, "num_steps 3"]  # true (dx, dy, dtheta)
    odometry: Float[Array, "num_steps 3"]  # noisy increments
    odometry_cov: Float[Array, "3 3"]
    velocity_alphas: Float[Array, "4"]
    velocity_floor: Float[Array, ""]
    z: Float[Array, "num_steps max_obs 2"]  # [range, bearing]
    ids: Int[Array, "num_steps max_obs"]  # reported ids (-1 when hidden or padded)
    true_ids: Int[Array, "num_steps max_obs"]  # true landmark of each valid slot (-1 when padded)
    valid: Bool[Array, "num_steps max_obs"]
    outlier: Bool[Array, "num_steps max_obs"]
    num_visible: Int[Array, " num_steps"]  # > max_obs: the farthest visible landmarks were dropped
    landmarks: Float[Array, "num_landmarks 2"]
    R: Float[Array, "2 2"]  # [range, bearing] covariance of the (non-outlier) observation noise


def simulate(config: LandmarkConfig, *, key: PRNGKey) -> LandmarkRun:
    """Simulate one landmark-SLAM run: true path, noisy odometry, range-bearing observations.

    ``traj = follow_waypoints(config.x0, config.waypoints, ..., key=k1, velocity_alphas=...)`` (the
    vehicle executes its commands with velocity-model noise); the key is split three ways for that
    drive, :func:`noisy_increments` (``Q = config.odometry_cov``) and the observations, one
    :func:`observe_landmarks` per pose ``poses[1:]`` (keys split per step). All arrays take the
    dtype of ``config.x0``. A pure function of ``(config, key)``.

    Example (a Monte Carlo batch of 100 runs, one world):
    ``runs = jax.jit(jax.vmap(lambda k: simulate(config, key=k)))(jr.split(key, 100))``.

    Static arguments: ``config.num_steps``, ``config.max_obs``, ``config.loop``,
    ``config.known_ids`` (and the array shapes).
    """
    c = config
    dtype = jnp.asarray(c.x0).dtype
    cast = lambda a: jnp.asarray(a).astype(dtype)
    k_motion, k_odo, k_obs = jr.split(key, 3)
    traj = _drive(
        c,
        cast,
        key=k_motion,
        velocity_alphas=cast(c.velocity_alphas),
        velocity_floor=cast(c.velocity_floor),
    )
    odometry = noisy_increments(traj.increments, cast(c.odometry_cov), key=k_odo)
    landmarks, R = cast(c.landmarks), cast(c.R)
    obs = jax.vmap(
        lambda x, k: observe_landmarks(
            x,
            landmarks,
            key=k,
            R=R,
            max_range=cast(c.max_range),
            fov=cast(c.fov),
            max_obs=c.max_obs,
            outlier_prob=cast(c.outlier_prob),
            known_ids=c.known_ids,
        )
    )(traj.poses[1:], jr.split(k_obs, c.num_steps))
    return LandmarkRun(
        poses=traj.poses,
        controls=traj.controls,
        motion_noise=traj.motion_noise,
        increments=traj.increments,
        odometry=odometry,
        odometry_cov=cast(c.odometry_cov),
        velocity_alphas=cast(c.velocity_alphas),
        velocity_floor=cast(c.velocity_floor),
        z=obs.z,
        ids=obs.ids,
        true_ids=obs.true_ids,
        valid=obs.valid,
        outlier=obs.outlier,
        num_visible=obs.num_visible,
        landmarks=landmarks,
        R=R,
    )


class Load2DArrays(NamedTuple):
    """NumPy arrays for a gtsam load2D file (host side; the io writer formats them).

    Odometry edges ``i -> j = i + 1`` with measurement ``(dx, dy, dtheta)`` and covariance, and
    range-bearing sightings from pose ``pose`` of landmark ``landmark`` (ids ``0..L-1``, their own
    namespace: a writer that shares one id space with poses must offset them), measurement
    **[range, bearing]** (gtsam's BR lines write bearing first: swap in the writer) with standard
    deviations in the same order.
    """

    odom_i: np.ndarray  # (T,) int
    odom_j: np.ndarray  # (T,) int
    odom_z: np.ndarray  # (T, 3) noisy increments
    odom_cov: np.ndarray  # (T, 3, 3)
    pose: np.ndarray  # (K,) int, index into poses (1..T)
    landmark: np.ndarray  # (K,) int, true landmark id
    z: np.ndarray  # (K, 2) [range, bearing]
    sigma: np.ndarray  # (K, 2) [sigma_range, sigma_bearing]


def to_load2d(run: LandmarkRun, *, include_outliers: bool = False) -> Load2DArrays:
    """The odometry chain and the sightings of a run, as arrays for a load2D writer (NumPy, host).

    Sightings are the valid slots in time order then slot order, with pose index ``t + 1`` for
    observation set ``t`` (see :class:`LandmarkRun`) and the **true** landmark id (so hidden-id
    runs also convert). Outlier slots are left out unless ``include_outliers`` (their ``z`` is
    not described by the σ's). Odometry edges use the noisy increments with ``run.odometry_cov``.

    Raises ``ValueError`` when ``run.R`` has a non-zero off-diagonal entry: a BR line stores two
    independent σ's, so a correlated ``R`` cannot be written faithfully. Works on a single run
    (no batch axis); not traceable.
    """
    R = np.asarray(run.R, dtype=np.float64)
    if R.shape != (2, 2):
        raise ValueError(f"run.R must be (2, 2) (a single run, not a batch), got shape {R.shape}")
    if R[0, 1] != 0.0 or R[1, 0] != 0.0:
        raise ValueError(
            "run.R must be diagonal to be written as [sigma_range, sigma_bearing], "
            f"got {R.tolist()}"
        )
    odo = np.asarray(run.odometry, dtype=np.float64)
    T = odo.shape[0]
    valid = np.asarray(run.valid)
    if not include_outliers:
        valid = valid & ~np.asarray(run.outlier)
    t, s = np.nonzero(valid)  # row-major: time order, then slot order
    z = np.asarray(run.z, dtype=np.float64)[t, s]
    sigma = np.broadcast_to(np.sqrt(np.diag(R)), z.shape).copy()
    return Load2DArrays(
        odom_i=np.arange(T),
        odom_j=np.arange(1, T + 1),
        odom_z=odo,
        odom_cov=np.broadcast_to(np.asarray(run.odometry_cov, dtype=np.float64), (T, 3, 3)).copy(),
        pose=t + 1,
        landmark=np.asarray(run.true_ids)[t, s].astype(np.int64),
        z=z,
        sigma=sigma,
    )


def to_pose_graph(run: LandmarkRun, *, include_outliers: bool = False):
    """A simulated run as an :class:`jaxslam.io.PoseGraph2D` (host side, NumPy), ready for
    :func:`jaxslam.io.write_load2d` (so gtsam's ``load2D`` and the CLI can read it) or
    :func:`jaxslam.io.write_g2o` after conversion of the sightings.

    Poses ``0..T`` with ids ``0..T``, odometry edges ``t -> t + 1`` with the noisy increments and
    information ``run.odometry_cov⁻¹``; initial poses chain the noisy odometry (what a reader
    without vertices reconstructs); landmarks ``0..L-1`` (their own id namespace, as in load2D)
    initialised from their first sighting; range-bearing measurements from :func:`to_load2d`
    with information ``diag(1/σ_r², 1/σ_b²)``. ``has_vertices=False``. Landmarks never seen are
    left out.
    """
    from .. import geometry, io, models

    arrays = to_load2d(run, include_outliers=include_outliers)
    odo = arrays.odom_z
    x = np.asarray(run.poses[0], dtype=np.float64)
    poses = [x]
    for k in range(odo.shape[0]):
        x = np.asarray(geometry.compose(x, odo[k]), dtype=np.float64)
        poses.append(x)
    poses_arr = np.stack(poses)
    seen = np.unique(arrays.landmark)
    index_of = {int(l): k for k, l in enumerate(seen.tolist())}
    first = {}
    for m, l in enumerate(arrays.landmark.tolist()):
        first.setdefault(int(l), m)
    landmarks = (
        np.stack(
            [
                np.asarray(
                    models.inverse_range_bearing(
                        poses_arr[arrays.pose[first[int(l)]]], arrays.z[first[int(l)]]
                    )
                )
                for l in seen.tolist()
            ]
        )
        if seen.size
        else np.zeros((0, 2))
    )
    info = np.linalg.inv(arrays.odom_cov)
    info = 0.5 * (info + np.swapaxes(info, -1, -2))
    obs_info = np.zeros((arrays.z.shape[0], 2, 2))
    obs_info[:, 0, 0] = 1.0 / arrays.sigma[:, 0] ** 2
    obs_info[:, 1, 1] = 1.0 / arrays.sigma[:, 1] ** 2
    return io.PoseGraph2D(
        pose_ids=np.arange(poses_arr.shape[0]),
        poses=poses_arr,
        i=arrays.odom_i,
        j=arrays.odom_j,
        z=odo,
        info=info,
        has_vertices=False,
        landmark_ids=seen.astype(np.int64),
        landmarks=landmarks,
        obs_pose=arrays.pose.astype(np.int64),
        obs_landmark=np.array([index_of[int(l)] for l in arrays.landmark.tolist()], dtype=np.int64),
        obs_z=arrays.z,
        obs_info=obs_info,
        obs_kind=np.full(arrays.z.shape[0], io.OBS_RANGE_BEARING, dtype=np.int64),
    )
