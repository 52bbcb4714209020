"""``jaxslam fastslam LOG``: grid FastSLAM (Rao-Blackwellized particle filter, GMapping-style
scan-matched proposal) on a CARMEN laser log; writes ``map.png``, ``map.pgm`` + ``map.yaml`` (ROS
map_server) and ``trajectory.tum`` (one row per scan: the final best particle's path).

The odometry increment of each scan comes from the FLASER lines' odometry poses
(``between(odom[t-1], odom[t])``; zero for the first scan). The grid covers the odometry path plus
a margin (``--margin``); if the estimated path leaves it the run fails with a clear message
naming the scan and a grid that would fit. Runs in chunks of scans (one compilation per chunk
length) with a progress bar on stderr. ``compile_seconds`` is XLA's own compile time
(``jax.monitoring``); ``seconds`` the rest of the run.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import time
from typing import Any

from ._common import Command, Context, UsageError

CHUNK = 100


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--particles", type=int, default=30, help="number of particles (default 30)")
    p.add_argument("--resolution", type=float, default=0.05, help="cell size, m (default 0.05)")
    p.add_argument("--max-range", type=float, default=30.0,
                   help="usable range of a beam for mapping, m (default 30)")  # fmt: skip
    p.add_argument("--match-range", type=float, default=8.0,
                   help="beams up to this range are scan-matched, m (default 8)")  # fmt: skip
    p.add_argument("--iterations", type=int, default=10,
                   help="scan-matching iterations; 0 = odometry proposal")  # fmt: skip
    p.add_argument("--scans", type=int, default=None, help="use only the first N scans")
    p.add_argument("--margin", type=float, default=5.0, help="grid margin around the path, m")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    import jax.random as jr
    import numpy as np

    from .. import fastslam, geometry, grid, io

    for name in ("particles", "iterations"):
        if getattr(args, name) < (1 if name == "particles" else 0):
            raise UsageError(f"--{name} must be >= {1 if name == 'particles' else 0}")
    for name in ("resolution", "max_range", "match_range"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0")
    if args.scans is not None and args.scans < 1:
        raise UsageError("--scans must be >= 1")
    path = pathlib.Path(args.input)
    if not path.exists():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    log = io.read_carmen(path)
    fr = log.front if log.front.ranges.shape[0] else log.robot_laser
    if fr.ranges.shape[0] == 0:
        raise io.DataFormatError(path, None, "no laser scans (FLASER or ROBOTLASER1 lines)")
    S = fr.ranges.shape[0] if args.scans is None else min(args.scans, fr.ranges.shape[0])
    ranges = np.asarray(fr.ranges[:S], dtype=np.float64)
    if not np.all(np.isfinite(ranges)) or np.any(ranges < 0):
        t, b = np.argwhere(~np.isfinite(ranges) | (ranges < 0))[0]
        raise io.DataFormatError(
            path, int(fr.line[t]), f"scan {t}: beam {b} has range {ranges[t, b]}"
        )
    if not np.allclose(fr.angles[:S], fr.angles[0]):
        raise io.DataFormatError(path, None, "beam angles change between scans")
    odom = jnp.asarray(fr.odom_pose[:S])
    prev = jnp.concatenate([odom[:1], odom[:-1]], axis=0)
    inc = jax.vmap(geometry.between)(prev, odom)
    r_max = float(fr.max_range[0])
    spec = grid.spec_from_poses(np.asarray(odom), resolution=args.resolution,
                                max_range=args.max_range, margin=args.margin)  # fmt: skip
    params = fastslam.FastSlamParams(
        spec=spec,
        angles=jnp.asarray(fr.angles[0]),
        odometry_cov=np.diag([0.02, 0.02, 0.01]) ** 2,
        mapping=grid.MappingParams(max_range=r_max, usable_range=args.max_range),
        likelihood=grid.LikelihoodFieldParams(sigma_hit=0.1, max_range=r_max),
        num_iterations=args.iterations,
        match_range=args.match_range,
        max_distance=1.0,
        likelihood_scale=0.1,
    )
    H, W = spec.shape
    ctx.log(f"fastslam: {S} scans x {ranges.shape[1]} beams, {args.particles} particles, "
            f"grid {H} x {W} at {args.resolution:g} m "
            f"({args.particles * H * W * 8 / 1e6:.0f} MB of maps)")  # fmt: skip

    compile_total = [0.0]

    def listener(event, duration, **kwargs):
        if "backend_compile" in event:
            compile_total[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    particles = fastslam.init_particles(args.particles, odom[0], spec, S)
    key = jr.key(args.seed)
    resamples = 0
    t0 = time.perf_counter()
    chunks = range(0, S, CHUNK)
    try:
        for c0 in ctx.progress(chunks, total=len(chunks), desc="fastslam"):
            c1 = min(c0 + CHUNK, S)
            key, sub = jr.split(key)
            res = fastslam.run(particles, inc[c0:c1], jnp.asarray(ranges[c0:c1]), key=sub,
                               params=params)  # fmt: skip
            particles = res.particles
            resamples += int(np.sum(np.asarray(res.resampled)))
    except ValueError as exc:
        raise io.DataFormatError(path, None, f"{exc}") from exc
    jax.block_until_ready(particles)
    total = time.perf_counter() - t0
    compile_s = min(compile_total[0], total)
    seconds = total - compile_s
    best_map, traj, best = fastslam.best_particle(particles)
    best_map, traj = np.asarray(best_map), np.asarray(traj)[:S]

    ts = np.asarray(fr.timestamp[:S])
    io.write_tum(ctx.path("trajectory.tum"), traj, ts if np.any(ts != 0) else None)
    grid.write_png(ctx.path("map.png"), best_map)
    grid.write_map_server(ctx.path("map.pgm"), best_map, spec)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    ctx.log(f"fastslam: wrote map.png, map.pgm, map.yaml, trajectory.tum into {ctx.out}")
    return {
        "input": str(path),
        "scans": int(S),
        "particles": int(args.particles),
        "resolution": float(args.resolution),
        "seconds": seconds,
        "seconds_per_scan": seconds / S,
        "compile_seconds": compile_s,
        "resamples": resamples,
        "peak_memory_mb": peak_mb,
        "best_particle": int(best),
    }


COMMAND = Command(
    name="fastslam",
    help="grid FastSLAM on a CARMEN log (map.png, map.pgm + map.yaml, trajectory.tum)",
    add_arguments=_add_arguments,
    run=_run,
)
