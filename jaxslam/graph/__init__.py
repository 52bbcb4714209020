"""Pose graphs (SE(2) between-factors): residuals in gtsam's convention, the error F, and
optimistix Gauss-Newton / Levenberg-Marquardt solves for small and medium graphs.

Every function handles one graph; batch many graphs of the same padded size with ``jax.vmap``.
The block-sparse normal equations and their solves live in :mod:`jaxslam.graph.sparse`.
"""

from . import sparse as sparse
from ._graph import PoseGraph as PoseGraph, from_io as from_io
from ._init import (
    lago_initialize as lago_initialize,
    lago_orientations as lago_orientations,
    spanning_tree_initialize as spanning_tree_initialize,
)
from ._relax import RelaxationResult as RelaxationResult, relax as relax
from ._residuals import edge_residuals as edge_residuals, error as error
from ._solve import PRIOR_SIGMAS as PRIOR_SIGMAS, GraphSolution as GraphSolution, solve as solve
from ._sparse_solve import solve_sparse as solve_sparse

__all__ = [
    "PRIOR_SIGMAS",
    "GraphSolution",
    "PoseGraph",
    "RelaxationResult",
    "edge_residuals",
    "error",
    "from_io",
    "lago_initialize",
    "lago_orientations",
    "relax",
    "solve",
    "solve_sparse",
    "spanning_tree_initialize",
    "sparse",
]
