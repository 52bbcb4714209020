"""Dead reckoning with error growth, a forgetful local map, and zero-velocity updates."""

from ._integrate import (
    dead_reckon_odometry as dead_reckon_odometry,
    integrate_odometry as integrate_odometry,
    turn_drive_motion as turn_drive_motion,
)
from ._local_map import (
    LocalMap as LocalMap,
    Query as Query,
    local_map_add as local_map_add,
    local_map_forget as local_map_forget,
    local_map_init as local_map_init,
    local_map_predict as local_map_predict,
    local_map_query as local_map_query,
)
from ._zupt import gyro_motion as gyro_motion, gyro_noise as gyro_noise, zupt_step as zupt_step

__all__ = [
    "LocalMap",
    "Query",
    "dead_reckon_odometry",
    "gyro_motion",
    "gyro_noise",
    "integrate_odometry",
    "local_map_add",
    "local_map_forget",
    "local_map_init",
    "local_map_predict",
    "local_map_query",
    "turn_drive_motion",
    "zupt_step",
]
