"""Pure simulators of ``(config, key) -> padded measurements + masks`` for testing estimators.

Landmark SLAM: :func:`simulate` (waypoint trajectory, noisy odometry/velocity commands,
range-bearing observations padded to ``max_obs`` with a ``valid`` mask) and its pieces. Laser /
occupancy: :func:`simulate_laser_run`, segment worlds, rasterisation and ray casting. Every random
function takes a keyword-only ``key``; batch runs with ``jax.vmap`` over keys.
"""

from ._laser import (
    LaserConfig as LaserConfig,
    LaserRun as LaserRun,
    default_laser_config as default_laser_config,
    simulate_laser_run as simulate_laser_run,
)
from ._measurements import Observations as Observations, observe_landmarks as observe_landmarks
from ._occupancy import (
    default_room_waypoints as default_room_waypoints,
    default_walls as default_walls,
    rasterize_walls as rasterize_walls,
)
from ._odometry import noisy_increments as noisy_increments
from ._raycast import (
    beam_angles as beam_angles,
    ray_segment_distance as ray_segment_distance,
    raycast_grid as raycast_grid,
    raycast_segments as raycast_segments,
)
from ._scenario import (
    LandmarkConfig as LandmarkConfig,
    LandmarkRun as LandmarkRun,
    Load2DArrays as Load2DArrays,
    default_landmark_config as default_landmark_config,
    simulate as simulate,
    to_load2d as to_load2d,
    to_pose_graph as to_pose_graph,
)
from ._trajectory import (
    Trajectory as Trajectory,
    follow_waypoints as follow_waypoints,
    integrate_velocity as integrate_velocity,
)
from ._world import (
    LandmarkWorld as LandmarkWorld,
    grid_landmarks as grid_landmarks,
    random_landmarks as random_landmarks,
    world_from_bailey as world_from_bailey,
)

__all__ = [
    "LandmarkConfig",
    "LandmarkRun",
    "LandmarkWorld",
    "LaserConfig",
    "LaserRun",
    "Load2DArrays",
    "Observations",
    "Trajectory",
    "beam_angles",
    "default_landmark_config",
    "default_laser_config",
    "default_room_waypoints",
    "default_walls",
    "follow_waypoints",
    "grid_landmarks",
    "integrate_velocity",
    "noisy_increments",
    "observe_landmarks",
    "random_landmarks",
    "ray_segment_distance",
    "raycast_grid",
    "raycast_segments",
    "rasterize_walls",
    "simulate",
    "simulate_laser_run",
    "to_load2d",
    "to_pose_graph",
]
