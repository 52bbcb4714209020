"""``jaxslam fastslam LOG``: grid FastSLAM (Rao-Blackwellized particle filter, GMapping-style
scan-matched proposal) on a CARMEN laser log; writes ``map.png``, ``map.pgm`` + ``map.yaml`` (ROS
map_server) and ``trajectory.tum`` (one row per scan: the final best particle's path).

The odometry increment of each scan comes from the FLASER lines' odometry poses
(``between(odom[t-1], odom[t])``; zero for the first scan). The grid covers the odometry path plus
a margin (``--margin``); if the estimated path leaves it the run fails with a clear message
naming the scan and a grid that would fit; ``--extent`` sets the grid's bounds instead (the
drifting raw odometry of Intel spans 66 x 57 m, the building ~30 m). Defaults follow GMapping
(:func:`fastslam_params`): kernel scan score, hill climbing until GMapping's stop
(``--refinements``, at most ``--iterations``), map updates after 0.5 m or 0.25 rad with matching
in between, motion-proportional noise ``--motion-noise``, weights ``l / (ogain N)``;
``--iterations 0`` is the odometry proposal. Runs in chunks of scans (one compilation per chunk
length) with a progress bar on stderr. ``compile_seconds`` is XLA's own compile time
(``jax.monitoring``); ``seconds`` the rest of the run.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import time
from typing import Any

import numpy as np

from ._common import Command, Context, UsageError

CHUNK = 100


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--particles", type=int, default=30, help="number of particles (default 30)")
    p.add_argument("--resolution", type=float, default=0.05, help="cell size, m (default 0.05)")
    p.add_argument("--max-range", type=float, default=30.0,
                   help="usable range of a beam for mapping, m (default 30)")  # fmt: skip
    p.add_argument("--match-range", type=float, default=15.0,
                   help="beams up to this range are scan-matched, m (default 15)")  # fmt: skip
    p.add_argument("--iterations", type=int, default=25,
                   help="scan-matching iterations; 0 = odometry proposal (default 25)")  # fmt: skip
    p.add_argument("--refinements", type=_refinements, default=5,
                   help="scan matching stops at the first iteration without a better pose once "
                        "the step has been halved this often (GMapping's 'iterations', default "
                        "5), or after --iterations; 'none': always --iterations")  # fmt: skip
    p.add_argument("--scorer", choices=("kernel", "field"), default="kernel",
                   help="scan score: GMapping's kernel search on the grid (default) or the "
                        "likelihood field of a local distance map")  # fmt: skip
    p.add_argument("--update-distance", type=float, default=0.5,
                   help="map/weight a scan after this much travel, m (default 0.5; 0 = every "
                        "scan)")  # fmt: skip
    p.add_argument("--update-angle", type=float, default=0.25,
                   help="... or after this much turning, rad (default 0.25)")  # fmt: skip
    p.add_argument("--motion-noise", type=str, default="0.1,0.2,0.1,0.2",
                   help="GMapping's srr,srt,str,stt (default 0.1,0.2,0.1,0.2)")  # fmt: skip
    p.add_argument("--ogain", type=float, default=3.0,
                   help="GMapping's ogain: weights use log-likelihood / (ogain * particles) "
                        "(default 3)")  # fmt: skip
    p.add_argument("--extent", type=str, default=None,
                   help="grid bounds XMIN,XMAX,YMIN,YMAX in m (default: the odometry path plus "
                        "--max-range and --margin)")  # fmt: skip
    p.add_argument(
        "--float32",
        action="store_true",
        help="keep the particles' maps and poses in float32 (half the memory)",
    )
    p.add_argument("--scans", type=int, default=None, help="use only the first N scans")
    p.add_argument("--margin", type=float, default=5.0, help="grid margin around the path, m")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    from .. import fastslam, geometry, grid, io

    for name in ("particles", "iterations"):
        if getattr(args, name) < (1 if name == "particles" else 0):
            raise UsageError(f"--{name} must be >= {1 if name == 'particles' else 0}")
    for name in ("resolution", "max_range", "match_range"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0")
    if args.scans is not None and args.scans < 1:
        raise UsageError("--scans must be >= 1")
    for name in ("update_distance", "update_angle"):
        if not getattr(args, name) >= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0")
    if not args.ogain > 0:
        raise UsageError("--ogain must be > 0")
    noise = _floats("--motion-noise", args.motion_noise, 4)
    if min(noise) < 0:
        raise UsageError("--motion-noise values must be >= 0")
    extent = None if args.extent is None else _floats("--extent", args.extent, 4)
    if extent is not None and not (extent[1] > extent[0] and extent[3] > extent[2]):
        raise UsageError("--extent must be XMIN,XMAX,YMIN,YMAX with XMIN < XMAX and YMIN < YMAX")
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
    if extent is None:
        spec = grid.spec_from_poses(np.asarray(odom), resolution=args.resolution,
                                    max_range=args.max_range, margin=args.margin)  # fmt: skip
    else:
        r = args.resolution
        ox, oy = np.floor(extent[0] / r) * r, np.floor(extent[2] / r) * r
        rows = int(np.ceil((extent[3] - oy) / r - 1e-9))
        shape = (rows, int(np.ceil((extent[1] - ox) / r - 1e-9)))
        spec = grid.GridSpec(origin=np.array([ox, oy]), resolution=r, shape=shape)
    params = fastslam_params(
        fr, spec, args.particles, max_range=args.max_range, match_range=args.match_range,
        iterations=args.iterations, refinements=args.refinements, scorer=args.scorer,
        update_distance=args.update_distance, update_angle=args.update_angle, motion_noise=noise,
        ogain=args.ogain,
    )  # fmt: skip
    dtype = np.float32 if args.float32 else np.float64
    odom = odom.astype(dtype)
    inc = inc.astype(dtype)
    H, W = spec.shape
    item = np.dtype(dtype).itemsize
    ctx.log(f"fastslam: {S} scans x {ranges.shape[1]} beams, {args.particles} particles, "
            f"grid {H} x {W} at {args.resolution:g} m "
            f"({args.particles * H * W * item / 1e6:.0f} MB of maps)")  # fmt: skip

    compile_total = [0.0]

    def listener(event, duration, **kwargs):
        if "backend_compile" in event:
            compile_total[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    particles = fastslam.init_particles(args.particles, odom[0], spec, S)
    key = jr.key(args.seed)
    resamples = updates = 0
    t0 = time.perf_counter()
    chunks = range(0, S, CHUNK)
    try:
        for c0 in ctx.progress(chunks, total=len(chunks), desc="fastslam"):
            c1 = min(c0 + CHUNK, S)
            key, sub = jr.split(key)
            res = fastslam.run(particles, inc[c0:c1], jnp.asarray(ranges[c0:c1], dtype),
                               key=sub, params=params, donate=True)  # fmt: skip
            # donated: each chunk updates the maps in place (no copy of all maps per chunk)
            particles = res.particles
            resamples += int(np.sum(np.asarray(res.resampled)))
            updates += int(np.sum(np.asarray(res.updated)))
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
        "updates": updates,
        "iterations": int(args.iterations),
        "refinements": args.refinements,
        "grid_shape": [int(H), int(W)],
        "map_megabytes": args.particles * H * W * item / 1e6,
    }


def _refinements(text: str) -> int | None:
    if text.strip().lower() == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an int >= 0 or 'none', got {text!r}")
    return value


def _floats(flag: str, text: str, n: int) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(np.isfinite(vals)):
        raise UsageError(f"{flag} must be {n} comma-separated numbers, got {text!r}")
    return vals


def fastslam_params(
    scans,
    spec,
    particles: int,
    *,
    max_range: float = 30.0,
    match_range: float = 15.0,
    iterations: int = 25,
    refinements: int | None = 5,
    scorer: str = "kernel",
    update_distance: float = 0.5,
    update_angle: float = 0.25,
    motion_noise=(0.1, 0.2, 0.1, 0.2),
    ogain: float = 3.0,
):
    """The :class:`jaxslam.fastslam.FastSlamParams` of the command for a CARMEN laser stream
    (GMapping's defaults: kernel score, hill climbing with GMapping's stop after ``refinements``
    step halvings (``None``: always ``iterations``), 0.5 m / 0.25 rad updates,
    motion-proportional noise, weights ``l / (ogain N)``; matching also between updates).
    Shared with ``bench/fastslam.py``.
    """
    import jax.numpy as jnp

    from .. import fastslam, grid

    r_max = float(scans.max_range[0])
    return fastslam.FastSlamParams(
        spec=spec,
        angles=jnp.asarray(scans.angles[0]),
        odometry_cov=np.diag([0.01, 0.01, 0.005]) ** 2,
        mapping=grid.MappingParams(max_range=r_max, usable_range=max_range),
        likelihood=grid.LikelihoodFieldParams(sigma_hit=0.1, max_range=r_max),
        num_iterations=iterations,
        match_refinements=refinements,
        match_range=match_range,
        max_distance=1.0,
        match_step=(0.1, 0.1, 0.1),
        likelihood_scale=1.0 / (ogain * particles) if scorer == "kernel" else 0.1,
        scorer=scorer,
        motion_noise=tuple(motion_noise),
        update_distance=update_distance,
        update_angle=update_angle,
        match_between_updates=True,
    )


COMMAND = Command(
    name="fastslam",
    help="grid FastSLAM on a CARMEN log (map.png, map.pgm + map.yaml, trajectory.tum)",
    add_arguments=_add_arguments,
    run=_run,
)
