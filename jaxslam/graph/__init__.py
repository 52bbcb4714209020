"""Pose graphs (SE(2) between-factors): residuals in gtsam's convention, the error F, and
optimistix Gauss-Newton / Levenberg-Marquardt solves for small and medium graphs.

Every function handles one graph; batch many graphs of the same padded size with ``jax.vmap``.
The block-sparse normal equations and their solves live in :mod:`jaxslam.graph.sparse`.
"""

from . import sparse as sparse
from ._graph import PoseGraph as PoseGraph, from_io as from_io
from ._implicit import (
    hessian as hessian,
    objective as objective,
    solve_sparse_implicit as solve_sparse_implicit,
)
from ._init import (
    lago_initialize as lago_initialize,
    lago_orientations as lago_orientations,
    spanning_tree_initialize as spanning_tree_initialize,
)
from ._landmarks import (
    LandmarkGraph as LandmarkGraph,
    bearing_range_residuals as bearing_range_residuals,
    landmark_error as landmark_error,
    landmark_graph_from_io as landmark_graph_from_io,
)
from ._landmarks_solve import (
    LandmarkSolution as LandmarkSolution,
    landmark_normal_equations as landmark_normal_equations,
    landmark_pattern as landmark_pattern,
    landmark_robust_cost as landmark_robust_cost,
    solve_landmarks as solve_landmarks,
)
from ._marginals import marginals as marginals
from ._relax import RelaxationResult as RelaxationResult, relax as relax
from ._residuals import (
    edge_residuals as edge_residuals,
    error as error,
    robust_cost as robust_cost,
)
from ._robust import KINDS as ROBUST_KINDS, Robust as Robust, parse_robust as parse_robust
from ._solve import PRIOR_SIGMAS as PRIOR_SIGMAS, GraphSolution as GraphSolution, solve as solve
from ._sparse_solve import (
    SolveProgress as SolveProgress,
    print_progress as print_progress,
    solve_sparse as solve_sparse,
)

__all__ = [
    "PRIOR_SIGMAS",
    "GraphSolution",
    "LandmarkGraph",
    "LandmarkSolution",
    "PoseGraph",
    "ROBUST_KINDS",
    "RelaxationResult",
    "Robust",
    "SolveProgress",
    "bearing_range_residuals",
    "edge_residuals",
    "error",
    "from_io",
    "hessian",
    "lago_initialize",
    "lago_orientations",
    "landmark_error",
    "landmark_graph_from_io",
    "landmark_normal_equations",
    "landmark_pattern",
    "landmark_robust_cost",
    "marginals",
    "objective",
    "parse_robust",
    "print_progress",
    "relax",
    "robust_cost",
    "solve",
    "solve_landmarks",
    "solve_sparse",
    "solve_sparse_implicit",
    "spanning_tree_initialize",
    "sparse",
]
