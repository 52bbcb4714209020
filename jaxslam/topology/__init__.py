"""Topological maps: visibility graphs of identifiable features, fewest-hop and shortest routes."""

from ._graph import (
    Route as Route,
    TopologicalMap as TopologicalMap,
    fewest_hops as fewest_hops,
    group_by_time as group_by_time,
    is_connected as is_connected,
    plot_map as plot_map,
    shortest_path as shortest_path,
    visibility_graph as visibility_graph,
)

__all__ = [
    "Route",
    "TopologicalMap",
    "fewest_hops",
    "group_by_time",
    "is_connected",
    "plot_map",
    "shortest_path",
    "visibility_graph",
]
