"""``jaxslam posegraph INPUT``: optimise a 2D pose graph (g2o, TORO or gtsam load2D file) with
sparse Gauss-Newton or Levenberg-Marquardt (:func:`jaxslam.graph.solve_sparse`); writes
``optimized.g2o`` (full precision) and, with ``--plot``, ``graph.png``.

F is CONVENTIONS.md's error (½ Σ ‖L · Logmap(between(z, between(x_i, x_j)))‖² over the file's
edges, gtsam's convention, no prior); the gauge is fixed during the solve by gtsam's prior on the
first pose. ``--robust KIND:THRESHOLD`` (huber|cauchy|gemanmcclure|dcs) puts gtsam's
``noiseModel.Robust`` kernel on every edge (:class:`jaxslam.graph.Robust`); ``--json`` then adds
``final_robust_cost`` (Σ ρ over the edges at the optimum) and ``init_robust_cost``. Every solver
step is logged on stderr (step, iteration, cost, λ, accepted; ``--quiet`` silences it).

Files with range-bearing landmark sightings (gtsam load2D ``BR`` lines, e.g. Victoria Park) are
solved jointly over poses and landmarks (:func:`jaxslam.graph.solve_landmarks`, gtsam's
``BearingRangeFactor2D`` convention, F over both factor kinds). ``--init ekfslam`` starts from
the EKF-SLAM estimate of the same file (``jaxslam ekfslam`` run in-process, known
association) — the way to Victoria Park's best known optimum (batch LM from odometry stalls in a
poor local minimum); ``--robust`` puts the kernel on every between-edge and sighting, and
``--init lago`` applies to pose-only graphs. g2o 2D has no
bearing-range edge, so for such files ``optimized.g2o`` holds the estimated ``VERTEX_SE2`` and
``VERTEX_XY`` vertices (landmark ids offset by ``max pose id + 1``: g2o ids share one namespace)
and the pose-pose edges; the sightings stay in the input file. 3D files are read by the library
but not solved (a clear error).
"""

from __future__ import annotations

import argparse
import pathlib
import time
from typing import Any

from ._common import Command, Context, UsageError


def _robust_arg(spec: str):
    """argparse type of ``--robust``: a bad spec is a usage error (exit 2) naming the spec."""
    from ..graph._robust import parse_robust

    try:
        return parse_robust(spec)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class _StepLog:
    """The solver's per-step progress callback (one object for the process, so repeated runs
    with equal options reuse the compiled solve); writes to the current run's context."""

    def __init__(self):
        self.ctx: Context | None = None

    def __call__(self, p) -> None:
        if self.ctx is not None:
            mark = "accepted" if p.accepted else "rejected"
            self.ctx.log(f"posegraph: step {p.step} iteration {p.iteration} cost {p.cost:.10g} "
                         f"(trial {p.trial_cost:.10g}) lambda {p.lam:.3g} {mark}")  # fmt: skip


_STEP_LOG = _StepLog()


def _timed_solve(ctx: Context, solve):
    """``(solution, compile_s, solve_s)``: the first call (compile + solve) logs every solver
    step on stderr; the timed second call is silent."""
    import jax

    t0 = time.perf_counter()
    _STEP_LOG.ctx = ctx
    try:
        jax.block_until_ready(solve())
    finally:
        _STEP_LOG.ctx = None
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve())
    solve_s = time.perf_counter() - t0
    return sol, max(first - solve_s, 0.0), solve_s


def _robust_keys(ctx: Context, sol, robust) -> dict:
    """The ``--json`` robust keys of a solution (logging the robust costs), ``{}`` without."""
    if robust is None:
        return {}
    ctx.log(f"posegraph: robust cost {float(sol.initial_robust_cost):.10g} -> "
            f"{float(sol.final_robust_cost):.10g} ({robust})")  # fmt: skip
    return {
        "init_robust_cost": float(sol.initial_robust_cost),
        "final_robust_cost": float(sol.final_robust_cost),
    }


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--solver", choices=("lm", "gn"), default="lm", help="default lm")
    p.add_argument("--init", choices=("odometry", "lago", "ekfslam"), default="odometry",
                   help="initial guess: the file's values (odometry chaining for files without "
                        "vertices), LAGO's orientation-first estimate (pose-only graphs), or the "
                        "EKF-SLAM estimate (graphs with landmarks)")  # fmt: skip
    p.add_argument("--linear", choices=("direct", "pcg"), default="direct",
                   help="linear solver: host sparse direct (default) or PCG")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=100, help="maximum solver steps (default 100)")
    p.add_argument("--robust", type=_robust_arg, default=None, metavar="KIND:THRESHOLD",
                   help="robust kernel on every edge: KIND huber|cauchy|gemanmcclure|dcs, "
                        "THRESHOLD > 0 (whitened units), e.g. huber:1.0; default none")  # fmt: skip
    p.add_argument("--plot", action="store_true", help="also write graph.png")


def _read(path: pathlib.Path):
    from .. import io

    name = path.name.lower().removesuffix(".gz")
    if name.endswith(".graph"):
        return io.read_toro(path)
    if name.endswith(".txt"):
        return io.read_load2d(path)
    return io.read_g2o(path)


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import jax.numpy as jnp
    import numpy as np

    from .. import graph, io

    if args.max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {args.max_steps}")
    path = pathlib.Path(args.input)
    if not path.exists():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    g = _read(path)
    if g.num_obs:
        return _run_landmarks(args, ctx, path, g)
    if args.init == "ekfslam":
        raise UsageError("--init ekfslam needs landmark sightings; this file has none")
    if g.num_edges == 0:
        raise io.DataFormatError(path, None, "no pose-pose edges to optimise")
    G, poses_file = graph.from_io(g)
    initial_error = float(graph.error(G, poses_file))
    if args.init == "lago":
        init_fn = getattr(graph, "lago_initialize", None)
        if init_fn is None:  # pragma: no cover - depends on the installed version
            raise UsageError("--init lago is not available in this version")
        poses0 = jnp.asarray(np.asarray(init_fn(g)), dtype=poses_file.dtype)
    else:
        poses0 = poses_file
    init_error = float(graph.error(G, poses0))
    ctx.log(f"posegraph: {g.num_poses} poses, {g.num_edges} edges; F at the file's values "
            f"{initial_error:.10g}, after --init {args.init} {init_error:.10g}")  # fmt: skip
    pattern = graph.sparse.BlockPattern(g.i, g.j, G.num_poses)

    robust = args.robust
    if robust is not None:
        ctx.log(f"posegraph: robust kernel {robust} on every edge")

    def solve():
        return graph.solve_sparse(G, poses0, solver=args.solver, linear=args.linear,
                                  max_steps=args.max_steps, pattern=pattern, robust=robust,
                                  progress=_STEP_LOG)  # fmt: skip

    sol, compile_s, solve_s = _timed_solve(ctx, solve)
    poses = np.asarray(sol.poses, dtype=np.float64)
    io.write_g2o(ctx.path("optimized.g2o"), g, poses=poses)
    robust_keys = _robust_keys(ctx, sol, robust)
    ctx.log(f"posegraph: {args.solver} F {float(sol.final_error):.10g} after "
            f"{int(sol.num_accepted_steps)} iterations ({int(sol.num_steps)} steps), "
            f"converged={bool(sol.converged)}; wrote {ctx.path('optimized.g2o')}")  # fmt: skip
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from .. import plot

        fig, ax = plt.subplots(figsize=(8, 8))
        plot.pose_graph(poses, g.i, g.j, ax=ax, show_vertices=g.num_poses < 2000)
        ax.set_title(f"{path.name}: F {initial_error:.4g} → {float(sol.final_error):.6g} "
                     f"({args.solver}, {int(sol.num_accepted_steps)} iterations)")  # fmt: skip
        plot.save(fig, ctx.path("graph.png"))
    result = {
        "input": str(path),
        "poses": int(g.num_poses),
        "edges": int(g.num_edges),
        "solver": args.solver,
        "init": args.init,
        "initial_error": initial_error,
        "init_error": init_error,
        "final_error": float(sol.final_error),
        "chi2": 2.0 * float(sol.final_error),
        "iterations": int(sol.num_accepted_steps),
        "steps": int(sol.num_steps),
        "converged": bool(sol.converged),
        "status": int(sol.status),
        "compile_seconds": compile_s,
        "solve_seconds": solve_s,
        "robust": None if robust is None else str(robust),
        **robust_keys,
    }
    return result


def _ekf_start(path: pathlib.Path, g, ctx: Context):
    """Poses and landmarks of ``jaxslam ekfslam INPUT`` (known association), run in-process."""
    import tempfile

    import numpy as np

    from ._main import main as cli_main

    with tempfile.TemporaryDirectory() as d:
        ctx.log("posegraph: --init ekfslam: running jaxslam ekfslam on the same file")
        rc = cli_main(["ekfslam", str(path), "--out", d, "--quiet"])
        if rc != 0:
            raise RuntimeError(f"--init ekfslam: jaxslam ekfslam failed (exit code {rc})")
        tum = np.loadtxt(pathlib.Path(d) / "trajectory.tum", ndmin=2)
        lm = np.loadtxt(pathlib.Path(d) / "landmarks.csv", delimiter=",", skiprows=1, ndmin=2)
    if tum.shape[0] != g.num_poses:
        raise RuntimeError(
            f"--init ekfslam: trajectory.tum has {tum.shape[0]} rows, expected {g.num_poses}"
        )
    # TUM rows follow the graph's pose order; quaternion (qx, qy, qz, qw) of a yaw rotation
    poses = np.column_stack([tum[:, 1], tum[:, 2], 2.0 * np.arctan2(tum[:, 6], tum[:, 7])])
    landmarks = np.array(g.landmarks, dtype=np.float64)  # never-initialised ones keep the file's
    if lm.size:
        ids = lm[:, 0].astype(np.int64)
        idx = np.clip(np.searchsorted(g.landmark_ids, ids), 0, max(g.num_landmarks - 1, 0))
        unknown = g.landmark_ids[idx] != ids
        if np.any(unknown):
            raise RuntimeError(f"--init ekfslam: landmark ids {ids[unknown][:5].tolist()} of the "
                               "EKF-SLAM map are not in the file")  # fmt: skip
        landmarks[idx] = lm[:, 1:3]
    return poses, landmarks


def _run_landmarks(args: argparse.Namespace, ctx: Context, path: pathlib.Path, g):
    """The posegraph command for a graph with range-bearing landmark sightings."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from .. import graph, io

    if args.init == "lago":
        raise UsageError("--init lago applies to pose-only graphs; use odometry or ekfslam")
    G, poses_file, lms_file = graph.landmark_graph_from_io(g)
    initial_error = float(graph.landmark_error(G, poses_file, lms_file))
    if args.init == "ekfslam":
        p0, l0 = _ekf_start(path, g, ctx)
        poses0 = jnp.asarray(p0, dtype=poses_file.dtype)
        lms0 = jnp.asarray(l0, dtype=lms_file.dtype)
    else:
        poses0, lms0 = poses_file, lms_file
    init_error = float(graph.landmark_error(G, poses0, lms0))
    ctx.log(f"posegraph: {g.num_poses} poses, {g.num_landmarks} landmarks, {g.num_edges} edges, "
            f"{g.num_obs} sightings; F at the file's values {initial_error:.10g}, after --init "
            f"{args.init} {init_error:.10g}")  # fmt: skip
    pattern = graph.landmark_pattern(G)
    robust = args.robust
    if robust is not None:
        ctx.log(f"posegraph: robust kernel {robust} on every edge and sighting")

    def solve():
        return graph.solve_landmarks(G, poses0, lms0, solver=args.solver, linear=args.linear,
                                     max_steps=args.max_steps, pattern=pattern, robust=robust,
                                     progress=_STEP_LOG)  # fmt: skip

    sol, compile_s, solve_s = _timed_solve(ctx, solve)
    poses = np.asarray(sol.poses, dtype=np.float64)
    lms = np.asarray(sol.landmarks, dtype=np.float64)
    robust_keys = _robust_keys(ctx, sol, robust)
    offset = int(g.pose_ids.max()) + 1 if g.num_poses else 0
    empty = dict(
        obs_pose=np.zeros((0,), np.int64), obs_landmark=np.zeros((0,), np.int64),
        obs_z=np.zeros((0, 2)), obs_info=np.zeros((0, 2, 2)), obs_kind=np.zeros((0,), np.int64),
    )  # fmt: skip
    g_out = dataclasses.replace(g, landmark_ids=g.landmark_ids + offset, **empty)
    io.write_g2o(ctx.path("optimized.g2o"), g_out, poses=poses, landmarks=lms)
    ctx.log(f"posegraph: {args.solver} F {float(sol.final_error):.10g} after "
            f"{int(sol.num_accepted_steps)} iterations ({int(sol.num_steps)} steps), "
            f"converged={bool(sol.converged)}; wrote {ctx.path('optimized.g2o')}")  # fmt: skip
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from .. import plot

        fig, ax = plt.subplots(figsize=(8, 8))
        plot.pose_graph(poses, g.i, g.j, ax=ax, show_vertices=g.num_poses < 2000)
        ax.plot(lms[:, 0], lms[:, 1], "r+", ms=5, label=f"{g.num_landmarks} landmarks")
        ax.legend(fontsize=8)
        ax.set_title(f"{path.name}: F {init_error:.4g} → {float(sol.final_error):.6g} "
                     f"({args.solver} from {args.init}, {int(sol.num_accepted_steps)} "
                     "iterations)")  # fmt: skip
        plot.save(fig, ctx.path("graph.png"))
    return {
        "input": str(path),
        "poses": int(g.num_poses),
        "edges": int(g.num_edges),
        "landmarks": int(g.num_landmarks),
        "sightings": int(g.num_obs),
        "solver": args.solver,
        "init": args.init,
        "initial_error": initial_error,
        "init_error": init_error,
        "final_error": float(sol.final_error),
        "chi2": 2.0 * float(sol.final_error),
        "iterations": int(sol.num_accepted_steps),
        "steps": int(sol.num_steps),
        "converged": bool(sol.converged),
        "status": int(sol.status),
        "compile_seconds": compile_s,
        "solve_seconds": solve_s,
        "robust": None if robust is None else str(robust),
        **robust_keys,
    }


COMMAND = Command(
    name="posegraph",
    help="optimise a 2D pose graph (g2o, TORO, load2D) with sparse GN/LM (optimized.g2o, --plot)",
    add_arguments=_add_arguments,
    run=_run,
)
