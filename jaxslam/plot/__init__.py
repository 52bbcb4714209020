"""Matplotlib plots of trajectories, covariances, landmarks, pose graphs, grids and particles.

Every function accepts NumPy or JAX arrays, takes an optional ``ax`` and returns the Axes; none
calls ``plt.show`` (safe with the Agg backend). ``save(fig, path)`` writes a figure file.
"""

from ._plots import (
    covariance_ellipse as covariance_ellipse,
    ellipse_axes as ellipse_axes,
    grid_extent as grid_extent,
    landmarks as landmarks,
    occupancy_grid as occupancy_grid,
    particles as particles,
    pose_graph as pose_graph,
    save as save,
    trajectories as trajectories,
)

__all__ = [
    "covariance_ellipse",
    "ellipse_axes",
    "grid_extent",
    "landmarks",
    "occupancy_grid",
    "particles",
    "pose_graph",
    "save",
    "trajectories",
]
