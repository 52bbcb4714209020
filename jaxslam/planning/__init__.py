"""Path planning on occupancy grids: A* (8-connected, octile heuristic), inflation by a robot
radius, and grids rasterised on demand from wall / landmark maps."""

from ._astar import GridPath as GridPath, astar as astar, plan as plan
from ._grid import (
    cell_to_world as cell_to_world,
    inflate as inflate,
    rasterize_map as rasterize_map,
    world_to_cell as world_to_cell,
)

__all__ = [
    "GridPath",
    "astar",
    "cell_to_world",
    "inflate",
    "plan",
    "rasterize_map",
    "world_to_cell",
]
