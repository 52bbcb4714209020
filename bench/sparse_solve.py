"""Sparse normal equations of real pose graphs: assembly, PCG, host direct solve, dense.

For each graph, at the file's poses with a gauge prior on pose 0 and LM damping λ = 1e-4
(``diag`` mode): linearise (jacfwd of the Logmap between residual, jit), assemble ``H = JᵀJ`` and
``g`` with ``graph._sparse.normal_equations`` (jit), then solve ``H δ = -g`` by
``solve_pcg`` (block-Jacobi, rtol 1e-10, in JAX), by ``solve_direct`` (the default host
factorisation, ordering reused: the numba block Cholesky with the ``fast`` extra) and, where
``3 num_poses <= --dense-max``, by dense ``jnp.linalg.solve``. The host baseline
``scipy.sparse.linalg.splu`` with its default ordering recomputed per call is timed too.
Compile (first call) and steady state are separate; float64.

Run: ``python -m bench.sparse_solve [--graphs FR079_P_toro.g2o,input_M3500_g2o.g2o,city10000.g2o]``.
Needs JAXSLAM_DATA (or --data). Writes ``bench/results/sparse_solve.json``.

Latest (2026-12-20 23:19, 2 cores, no other jobs, float64, steady state, the numba block
Cholesky): FR079 direct 1 ms, dense 467 ms; M3500 assemble 2.2 ms, direct 6 ms (SciPy splu with
its default per-call ordering 47 ms), PCG 435 ms (1237 it), whole linearise+assemble+direct step
12 ms; city10000 assemble 5.9 ms, direct 57 ms (SciPy 386 ms), PCG 1.7 s (1081 it), step 72 ms.
The symbolic analysis, once per pattern (block ordering, fill, levels): 0.03 / 0.23 / 0.93 s.
Earlier, with SuperLU as the host solve: city10000 direct 376 ms, step 394 ms.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--graphs", default="FR079_P_toro.g2o,input_M3500_g2o.g2o,city10000.g2o", type=str
    )
    ap.add_argument("--data", default=os.environ.get("JAXSLAM_DATA", ""))
    ap.add_argument("--dense-max", type=int, default=4000, help="largest dense system (unknowns)")
    ap.add_argument("--max-steps", type=int, default=5000, help="PCG iteration cap")
    args = ap.parse_args(argv)
    if not args.data:
        ap.error("set JAXSLAM_DATA or pass --data (the shared datasets directory)")

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from bench._common import time_jax, time_python, write_result
    from jaxslam import geometry, io
    from jaxslam.graph import _sparse as sparse

    def residual(x_i, x_j, z):
        return geometry.log(geometry.between(z, geometry.between(x_i, x_j)))

    @jax.jit
    def linearise(poses, i, j, z, L):
        xi, xj = poses[i], poses[j]
        e = jax.vmap(residual)(xi, xj, z)
        Ji, Jj = jax.vmap(jax.jacfwd(residual, argnums=(0, 1)))(xi, xj, z)
        return jnp.einsum("eab,eb->ea", L, e), L @ Ji, L @ Jj

    prior = jnp.diag(1.0 / jnp.array([1e-3, 1e-3, 1e-4]))
    out = {}
    for name in args.graphs.split(","):
        path = pathlib.Path(args.data) / "posegraph" / name
        graph = io.read_g2o(path)
        N, E = graph.poses.shape[0], graph.i.shape[0]
        t0 = time.perf_counter()
        pattern = sparse.BlockPattern(graph.i, graph.j, N)
        t_pattern = time.perf_counter() - t0
        L = jnp.swapaxes(jnp.linalg.cholesky(jnp.asarray(graph.info)), -1, -2)
        data = (
            jnp.asarray(graph.poses),
            jnp.asarray(graph.i),
            jnp.asarray(graph.j),
            jnp.asarray(graph.z),
            L,
        )

        @jax.jit
        def assemble(r, Ji, Jj, pattern=pattern):
            H, g = sparse.normal_equations(pattern, r, Ji, Jj)
            H, g = sparse.add_prior(H, g, 0, jnp.zeros(3), prior)
            return sparse.damp(H, 1e-4), g

        t_lin = time_jax(linearise, *data)
        r, Ji, Jj = linearise(*data)
        t_asm = time_jax(assemble, r, Ji, Jj)
        H, g = assemble(r, Ji, Jj)
        b = -g

        pcg = jax.jit(lambda H, b: sparse.solve_pcg(H, b, rtol=1e-10, max_steps=args.max_steps))
        t_pcg = time_jax(pcg, H, b, repeats=3)
        s_pcg = pcg(H, b)
        from jaxslam.graph import _sparse

        host_solver = _sparse._host_solver()
        t0 = time.perf_counter()  # the symbolic analysis, once per pattern
        if host_solver == "block":
            pattern.block_cholesky()  # block ordering, fill, elimination-tree levels
        else:
            pattern.host_direct()._scalar()  # scalar ordering + CSC layout
        t_analyse = time.perf_counter() - t0
        direct_jit = jax.jit(sparse.solve_direct)
        host = pattern.host_direct()

        def fresh(fn):
            # solve_direct keeps the last factorisation for the adjoint solve; drop it so that
            # every timed call factorises (as a new LM iterate would)
            def call(*a):
                host._last = None
                return fn(*a)

            return call

        direct = fresh(direct_jit)
        t_direct = time_jax(direct, H, b)
        s_direct = direct(H, b)
        x_d = np.asarray(s_direct.x)

        # whole step: linearise + assemble + solve, one jit
        @jax.jit
        def gn_step(poses, i, j, z, L, pattern=pattern):
            r, Ji, Jj = linearise(poses, i, j, z, L)
            H, g = assemble(r, Ji, Jj)
            return sparse.solve_direct(H, -g).x

        t_step = time_jax(fresh(gn_step), *data)

        # SciPy baseline: splu with its default ordering, from a fresh CSC each call
        A_dense_free = _scipy_matrix(sp, H)
        bf = np.asarray(b).reshape(-1)
        t_scipy = time_python(lambda: spla.splu(A_dense_free).solve(bf))

        entry = {
            "num_poses": N,
            "num_edges": E,
            "unknowns": 3 * N,
            "num_pairs": pattern.num_pairs,
            "nnz_H": pattern.nnz,
            "lu_fill_nnz": pattern.host_direct().fill,
            "pattern_build_s": t_pattern,
            "direct_analyse_s": t_analyse,
            "direct_host_solver": host_solver,
            "linearise": t_lin,
            "assemble": t_asm,
            "pcg": {
                **t_pcg,
                "num_steps": int(s_pcg.num_steps),
                "converged": bool(s_pcg.converged),
                "max_abs_diff_vs_direct": float(np.abs(np.asarray(s_pcg.x) - x_d).max()),
            },
            "direct": {**t_direct, "residual_norm": float(s_direct.residual_norm)},
            "gn_step_direct": t_step,
            "scipy_splu_default_ordering": t_scipy,
            "max_abs_step": float(np.abs(x_d).max()),
        }
        if 3 * N <= args.dense_max:
            dense = jax.jit(lambda H, b: jnp.linalg.solve(H.todense(), b.reshape(-1)))
            entry["dense"] = time_jax(dense, H, b, repeats=3)
            entry["dense"]["max_abs_diff_vs_direct"] = float(
                np.abs(np.asarray(dense(H, b)).reshape(-1) - x_d.reshape(-1)).max()
            )
        out[name] = entry
        print(
            f"{name}: N={N} E={E} assemble {t_asm['steady_s'] * 1e3:.1f} ms, "
            f"PCG {t_pcg['steady_s'] * 1e3:.0f} ms ({entry['pcg']['num_steps']} it), "
            f"direct {t_direct['steady_s'] * 1e3:.0f} ms, "
            f"scipy default {t_scipy['steady_s'] * 1e3:.0f} ms, "
            f"GN step {t_step['steady_s'] * 1e3:.0f} ms"
            + (f", dense {entry['dense']['steady_s'] * 1e3:.0f} ms" if "dense" in entry else "")
        )
    path = write_result("sparse_solve", {"graphs": out, "damping": 1e-4, "pcg_rtol": 1e-10})
    print(f"wrote {path}")


def _scipy_matrix(sp, H):
    """The full symmetric scalar CSC matrix of ``H`` built by SciPy from COO (baseline)."""
    p = H.pattern
    diag, off = np.asarray(H.diag), np.asarray(H.off)
    k = np.arange(3)
    rows, cols, vals = [], [], []
    for bi, bj, blocks in (
        (np.arange(p.num_poses), np.arange(p.num_poses), diag),
        (p.rows, p.cols, off),
        (p.cols, p.rows, np.swapaxes(off, -1, -2)),
    ):
        rows.append((3 * bi[:, None, None] + k[None, :, None] + 0 * k).reshape(-1))
        cols.append((3 * bj[:, None, None] + k[None, None, :] + 0 * k[:, None]).reshape(-1))
        vals.append(blocks.reshape(-1))
    n = 3 * p.num_poses
    return sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


if __name__ == "__main__":
    main()
