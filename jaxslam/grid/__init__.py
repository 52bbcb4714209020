"""Occupancy grids with known poses: log-odds mapping, distance maps, likelihood field, map files.

``grid[row, col]`` with rows going up in ``y`` (:class:`GridSpec`); one grid per call — batch
particles or runs with ``jax.vmap``. Mapping: :func:`integrate_scan` (one scan, fixed-length ray
sampling, scatter-add) and :func:`build_map` (a ``lax.scan`` over a log). Weighting:
:func:`distance_transform` (exact, capped) and :func:`likelihood_field_log_prob`. Files:
:func:`write_png`, :func:`write_map_server` / :func:`read_map_server` (ROS PGM + YAML).
"""

from ._beam import (
    BeamModelParams as BeamModelParams,
    beam_component_log_densities as beam_component_log_densities,
    beam_log_prob as beam_log_prob,
    beam_model_log_prob as beam_model_log_prob,
    expected_ranges as expected_ranges,
)
from ._export import (
    MapServerMap as MapServerMap,
    read_map_server as read_map_server,
    write_map_server as write_map_server,
    write_png as write_png,
)
from ._likelihood import (
    LikelihoodFieldParams as LikelihoodFieldParams,
    distance_transform as distance_transform,
    likelihood_field_log_prob as likelihood_field_log_prob,
    lookup_distance as lookup_distance,
)
from ._mapping import (
    MappingParams as MappingParams,
    build_map as build_map,
    integrate_scan as integrate_scan,
    integrate_scans as integrate_scans,
    inverse_sensor_model as inverse_sensor_model,
    num_ray_samples as num_ray_samples,
    occupancy_probability as occupancy_probability,
)
from ._spec import (
    GridSpec as GridSpec,
    cell_to_world as cell_to_world,
    check_extent as check_extent,
    fits_extent as fits_extent,
    in_bounds as in_bounds,
    spec_from_poses as spec_from_poses,
    world_to_cell as world_to_cell,
)

__all__ = [
    "BeamModelParams",
    "GridSpec",
    "LikelihoodFieldParams",
    "MapServerMap",
    "MappingParams",
    "beam_component_log_densities",
    "beam_log_prob",
    "beam_model_log_prob",
    "build_map",
    "cell_to_world",
    "check_extent",
    "distance_transform",
    "expected_ranges",
    "fits_extent",
    "in_bounds",
    "integrate_scan",
    "integrate_scans",
    "inverse_sensor_model",
    "likelihood_field_log_prob",
    "lookup_distance",
    "num_ray_samples",
    "occupancy_probability",
    "read_map_server",
    "spec_from_poses",
    "world_to_cell",
    "write_map_server",
    "write_png",
]
