"""Block-sparse normal equations of SE(2) pose graphs and their solves (``jaxslam.graph.sparse``).

``H = JᵀJ`` and ``g = Jᵀr`` assembled as 3×3 blocks on a fixed pattern (built once on the host),
a matrix-free product, block-Jacobi preconditioned CG in JAX, and a host sparse direct solve
(through ``jax.pure_callback``, with ``lax.custom_linear_solve`` so gradients are an adjoint
solve: a block Cholesky on a symbolic analysis shared by the pattern, compiled with the optional
``numba``, else CHOLMOD or SciPy's SuperLU; under ``jax.vmap`` the host factorises the whole
batch at once with the block Cholesky vectorised across it). ``assemble``
builds the matrix from arbitrary per-edge 6x6 blocks (e.g. exact Hessians). See
``bench/sparse_solve.py`` and ``bench/posegraph_batch.py`` for measured times.
"""

from ._sparse import (
    BlockPattern as BlockPattern,
    BlockSparseMatrix as BlockSparseMatrix,
    SparseSolution as SparseSolution,
    add_prior as add_prior,
    as_lineax_operator as as_lineax_operator,
    assemble as assemble,
    block_jacobi as block_jacobi,
    block_jacobi_operator as block_jacobi_operator,
    damp as damp,
    matvec as matvec,
    normal_equations as normal_equations,
    solve_direct as solve_direct,
    solve_pcg as solve_pcg,
)

__all__ = [
    "BlockPattern",
    "BlockSparseMatrix",
    "SparseSolution",
    "add_prior",
    "assemble",
    "as_lineax_operator",
    "block_jacobi",
    "block_jacobi_operator",
    "damp",
    "matvec",
    "normal_equations",
    "solve_direct",
    "solve_pcg",
]
