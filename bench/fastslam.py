"""Grid FastSLAM on Intel raw (``intel-mrpt-raw.log.gz``): time per scan vs particles, memory,
and the seed study (relation error to GMapping's poses, success rate vs particles and proposal).

Configuration: the ``jaxslam fastslam`` command's (``cli._fastslam.fastslam_params``: GMapping's
kernel score, 0.5 m / 0.25 rad map updates with matching in between, motion-proportional noise,
weights ``l / (3 N)``), 180 beams, float32 maps. Proposals side by side in one process:
``scanmatch`` (hill climbing with GMapping's stop after 5 step halvings, at most 25 iterations:
the command's default), ``scanmatch_fixed`` (always 25 iterations: the default before
2026-12-20) and ``odometry`` (0 iterations: sample the motion model, weight by the same
likelihood).

Memory: the particles' maps are one dense ``(N, H, W)`` float32 array (``N * H * W * 4`` bytes,
updated and resampled in place); see ``jaxslam/fastslam/_particles.py`` for why.

Parts (each writes ``bench/results/fastslam*.json``):

- ``--speed`` (default): ``--speed-scans`` scans from scan 100 on a 40 m x 40 m grid around
  their start, for each ``--particles`` count and ``--speed-proposals``, then ``--size-particles``
  particles on the other ``--sizes`` (map side in metres): first call (compile + run) and the
  steady-state seconds per scan (median of ``--repeats`` further calls; each call gets a fresh
  set, made outside the timing, and donates it, as the CLI does).
  Known-pose mapping speed vs a NumPy baseline is ``bench/grid_mapping.py``.
  Each row also records this machine's speed right before it, ``filterpy_steps_per_s``
  (``bench._common.speed_index``: filterpy's EKF-SLAM loop of ``bench/ekf_slam.py``), and
  ``ms_per_scan_reference``, the per-scan time scaled to the issue's reference machine (filterpy
  1,700 steps/s): an estimate for the absolute goal (30 ms/scan) on a machine whose speed
  drifts ~3x between days (2026-12-20, 30 particles: 14.3 and 14.1 ms/scan measured at 13:34 and
  18:36, 30.6 and 17.6 ms scaled: the scaling is as noisy as the machine).
- ``--memory``: copies of the maps on ``--memory-sizes`` grids (40 m, and 136 m, about the whole
  log's 127 m x 137 m grid), ``--size-particles`` particles, ``--memory-scans`` scans: whole
  copies (no donation, whole maps resampled), donation, donation with resampling inside the
  written extent (:func:`memory`), interleaved, least time of ``--rounds``.
- ``--interleave``: the whole log on the command's grid, ``--size-particles`` particles, each of
  ``--interleave-proposals`` in one process, chunk by chunk in alternating order: the steady
  seconds of each (compilation outside the timing) and its relation error
  (``fastslam_interleave.json``). The fairest comparison of two proposals' speeds here.
- ``--study``: ``--seeds`` seeds x ``--study-particles`` x both proposals over the first
  ``--study-scans`` scans (default: the whole log); success = relation error (consecutive
  GMapping-matched scans, mean) <= 0.10 m and <= 2 deg.

Run: ``JAXSLAM_DATA=... python -m bench.fastslam [--speed] [--study] ...``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

CHUNK = 100


def load(scans: int | None, start: int = 0):
    import jax
    import jax.numpy as jnp

    from jaxslam import geometry, io

    d = pathlib.Path(os.environ.get("JAXSLAM_DATA", "/work/shared/datasets")) / "laser"
    fr = io.read_carmen(d / "intel-mrpt-raw.log.gz").front
    gm = io.read_gfs_matches(d / "intel-mrpt-raw_gfs_matches.txt")
    total = fr.ranges.shape[0] - start
    S = total if scans is None else min(scans, total)
    odom = jnp.asarray(np.asarray(fr.odom_pose[start : start + S]), jnp.float32)
    prev = jnp.concatenate([odom[:1], odom[:-1]], axis=0)
    inc = jax.vmap(geometry.between)(prev, odom)
    ranges = jnp.asarray(np.asarray(fr.ranges[start : start + S]), jnp.float32)
    return fr, gm, S, odom, inc, ranges


def make_params(fr, spec, n: int, proposal: str):
    from jaxslam.cli._fastslam import fastslam_params

    if proposal not in ("scanmatch", "scanmatch_fixed", "odometry"):
        raise ValueError(f"unknown proposal {proposal!r}")
    if proposal == "odometry":
        return fastslam_params(fr, spec, n, iterations=0)
    return fastslam_params(fr, spec, n, iterations=25,
                           refinements=5 if proposal == "scanmatch" else None)  # fmt: skip


def spec_square(metres: float, resolution: float, centre) -> object:
    """A ``metres`` x ``metres`` grid centred on ``centre`` (40 m: the issue's memory example;
    Intel is ~30 m across)."""
    from jaxslam import grid

    cells = int(round(metres / resolution))
    origin = np.floor((np.asarray(centre) - metres / 2) / resolution) * resolution
    return grid.GridSpec(origin=origin, resolution=resolution, shape=(cells,) * 2)


def relation_error(traj, gm, S: int):
    import jax
    import jax.numpy as jnp

    from jaxslam import geometry, metrics

    sel = gm.raw_index < S
    ri, ref = gm.raw_index[sel], jnp.asarray(np.asarray(gm.pose[sel]))
    rel = jax.vmap(geometry.between)(ref[:-1], ref[1:])
    e = metrics.relation_error(jnp.asarray(traj), jnp.asarray(ri[:-1]), jnp.asarray(ri[1:]), rel)
    return float(e.translation_mean), float(np.degrees(float(e.rotation_mean))), int(sel.sum())


def run_log(fr, spec, n, proposal, odom, inc, ranges, seed):
    """The whole (prefix of the) log in chunks, as the CLI does; returns trajectory and stats."""
    import jax
    import jax.random as jr

    from jaxslam import fastslam

    params = make_params(fr, spec, n, proposal)
    S = ranges.shape[0]
    p = fastslam.init_particles(n, odom[0], spec, S)
    key = jr.key(seed)
    t0 = time.perf_counter()
    resamples = updates = 0
    fits = True
    for c0 in range(0, S, CHUNK):
        key, sub = jr.split(key)
        c1 = min(c0 + CHUNK, S)
        res = fastslam.run(p, inc[c0:c1], ranges[c0:c1], key=sub, params=params, check_extent=False)
        p = res.particles
        resamples += int(np.sum(np.asarray(res.resampled)))
        updates += int(np.sum(np.asarray(res.updated)))
        fits = fits and bool(res.fits)
    jax.block_until_ready(p)
    seconds = time.perf_counter() - t0
    m, traj, _ = fastslam.best_particle(p)
    return (
        np.asarray(traj),
        np.asarray(m),
        dict(seconds=seconds, resamples=resamples, updates=updates, fits=fits),
    )


def speed(args) -> dict:
    import jax
    import jax.random as jr

    from bench._common import REFERENCE_FILTERPY_STEPS_PER_S, speed_index, write_result
    from jaxslam import fastslam

    # Scans 100.. (the robot stands still for the first ~25); the grid is centred on scan 100.
    fr, _, S, odom, inc, ranges = load(args.speed_scans, start=100)
    rows = []
    sizes = [float(v) for v in args.sizes.split(",")]
    configs = [(40.0, int(n)) for n in args.particles.split(",")]
    configs += [(m, args.size_particles) for m in sizes if m != 40.0]
    for metres, n in configs:
        spec = spec_square(metres, args.resolution, centre=np.asarray(odom[0, :2]))
        for proposal in args.speed_proposals.split(","):
            params = make_params(fr, spec, n, proposal)
            fp = speed_index()  # the machine's speed right before the row (it drifts)
            # as jaxslam fastslam runs: the set donated to run (a fresh one per call, made
            # outside the timing)
            calls, upd = [], 0
            for _ in range(args.repeats + 1):
                p0 = fastslam.init_particles(n, odom[0], spec, S)
                jax.block_until_ready(p0)
                t0 = time.perf_counter()
                res = fastslam.run(p0, inc, ranges, key=jr.key(0), params=params,
                                   check_extent=False, donate=True)  # fmt: skip
                jax.block_until_ready(res)
                calls.append(time.perf_counter() - t0)
                upd = int(np.sum(np.asarray(res.updated)))
                del res, p0
            steady = float(np.median(calls[1:]))
            t = dict(first_call_s=calls[0], steady_s=steady)
            row = dict(
                particles=n,
                proposal=proposal,
                map_metres=metres,
                scans=S,
                updates=upd,
                first_call_s=t["first_call_s"],
                steady_s=t["steady_s"],
                ms_per_scan=1000 * t["steady_s"] / S,
                ms_per_update=1000 * t["steady_s"] / max(upd, 1),
                map_megabytes=n * spec.shape[0] * spec.shape[1] * 4 / 1e6,
                grid_shape=list(spec.shape),
                filterpy_steps_per_s=fp,
            )
            if fp is not None:  # scaled to the reference machine (bench._common.speed_index)
                row["ms_per_scan_reference"] = (
                    row["ms_per_scan"] * fp / REFERENCE_FILTERPY_STEPS_PER_S
                )
            print(row, flush=True)
            rows.append(row)
            out = dict(
                resolution=args.resolution,
                beams=int(ranges.shape[1]),
                steady="median of --repeats calls after the first",
                reference_filterpy_steps_per_s=REFERENCE_FILTERPY_STEPS_PER_S,
                load_average=list(os.getloadavg()),
                rows=rows,
            )
            write_result("fastslam" + args.tag, out)  # after every row: partial runs count
    return out


def memory(args) -> dict:
    """The maps' memory traffic: the same run three ways, interleaved in one process (least time
    of the rounds after the first, which compiles), on ``--memory-scans`` scans:

    - ``full_copy``: ``run`` without donation (it copies the input maps when it starts) and
      resampling that copies whole maps (the set's ``extent`` set to the whole grid, copied in
      tiles; before 2026-12-20 a whole map was one copy);
    - ``donated``: ``run(..., donate=True)`` (the maps are updated in the input's buffer), whole
      maps copied on resampling;
    - ``donated_extent``: donated, and resampling copies only the ``extent`` box of the maps
      (the default, as ``jaxslam fastslam`` runs).

    The set is made fresh before every call (not timed). The three give the same trajectory."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    from bench._common import speed_index, write_result
    from jaxslam import fastslam

    fr, _, S, odom, inc, ranges = load(args.memory_scans, start=100)
    n = args.size_particles
    rows = []
    for metres in [float(v) for v in args.memory_sizes.split(",")]:
        spec = spec_square(metres, args.resolution, centre=np.asarray(odom[0, :2]))
        H, W = spec.shape
        params = make_params(fr, spec, n, "scanmatch")
        times: dict[str, list[float]] = {}
        trajectories, info = {}, {}
        fp = speed_index()
        for r in range(args.rounds):
            for mode in ("full_copy", "donated", "donated_extent"):
                p0 = fastslam.init_particles(n, odom[0], spec, S)
                if mode != "donated_extent":
                    whole = jnp.asarray([0, H, 0, W], jnp.int32)
                    p0 = eqx.tree_at(lambda p: p.extent, p0, whole)
                jax.block_until_ready(p0)
                t0 = time.perf_counter()
                res = fastslam.run(p0, inc, ranges, key=jr.key(0), params=params,
                                   check_extent=False, donate=mode != "full_copy")  # fmt: skip
                jax.block_until_ready(res)
                times.setdefault(mode, []).append(time.perf_counter() - t0)
                trajectories[mode] = np.asarray(res.trajectory)
                if mode == "donated_extent":
                    r0, r1, c0, c1 = (int(v) for v in res.particles.extent)
                    info = dict(resamples=int(np.sum(np.asarray(res.resampled))),
                                extent=[r0, r1, c0, c1],
                                extent_fraction=(r1 - r0) * (c1 - c0) / (H * W))  # fmt: skip
                del res, p0
        same = all(np.array_equal(trajectories["full_copy"], t) for t in trajectories.values())
        row = dict(particles=n, map_metres=metres, grid_shape=[H, W], scans=S,
                   map_megabytes=n * H * W * 4 / 1e6, same_trajectories=bool(same),
                   rounds=args.rounds, filterpy_steps_per_s=fp, **info)  # fmt: skip
        for mode, ts in times.items():
            row[f"{mode}_ms_per_scan"] = 1000 * min(ts[1:]) / S
            row[f"{mode}_all_s"] = ts
        row["full_copy_over_donated_extent"] = (
            row["full_copy_ms_per_scan"] / row["donated_extent_ms_per_scan"]
        )
        row["donated_over_donated_extent"] = (
            row["donated_ms_per_scan"] / row["donated_extent_ms_per_scan"]
        )
        print({k: v for k, v in row.items() if not k.endswith("_all_s")}, flush=True)
        rows.append(row)
        write_result("fastslam_memory" + args.tag, dict(resolution=args.resolution,
                     load_average=list(os.getloadavg()), rows=rows))  # fmt: skip
    return dict(rows=rows)


def interleave(args) -> dict:
    """The whole log (or its first ``--interleave-scans``) with each of ``--interleave-proposals``
    in one process, on the command's grid, chunk by chunk in alternating order (the machine's
    drift hits every proposal alike); both chunk lengths are compiled before the timing. Sum of
    the chunks' seconds per proposal, and the relation error of each."""
    import jax
    import jax.random as jr

    from bench._common import speed_index, write_result
    from jaxslam import fastslam, grid

    fr, gm, S, odom, inc, ranges = load(args.interleave_scans)
    # the command's default grid
    spec = grid.spec_from_poses(np.asarray(odom), resolution=args.resolution, max_range=30.0,
                                margin=5.0)  # fmt: skip
    n = args.size_particles
    names = args.interleave_proposals.split(",")
    params = {k: make_params(fr, spec, n, k) for k in names}
    for k in names:
        for length in sorted({min(CHUNK, S), S % CHUNK} - {0}):
            q = fastslam.init_particles(n, odom[0], spec, S)
            jax.block_until_ready(fastslam.run(q, inc[:length], ranges[:length], key=jr.key(1),
                                               params=params[k], donate=True))  # fmt: skip
            del q
    fp_before = speed_index()
    sets = {k: fastslam.init_particles(n, odom[0], spec, S) for k in names}
    keys = {k: jr.key(0) for k in names}
    seconds = {k: 0.0 for k in names}
    for j, c0 in enumerate(range(0, S, CHUNK)):
        for k in names if j % 2 == 0 else names[::-1]:
            keys[k], sub = jr.split(keys[k])
            t0 = time.perf_counter()
            sets[k] = fastslam.run(sets[k], inc[c0 : c0 + CHUNK], ranges[c0 : c0 + CHUNK],
                                   key=sub, params=params[k], donate=True).particles  # fmt: skip
            jax.block_until_ready(sets[k])
            seconds[k] += time.perf_counter() - t0
    rows = []
    for k in names:
        _, traj, _ = fastslam.best_particle(sets[k])
        et, er, m = relation_error(np.asarray(traj), gm, S)
        rows.append(dict(proposal=k, particles=n, scans=S, steady_s=seconds[k],
                         ms_per_scan=1000 * seconds[k] / S, translation_mean_m=et,
                         rotation_mean_deg=er, matched_scans=m,
                         resamples=int(sets[k].num_resamples)))  # fmt: skip
        print(rows[-1], flush=True)
    out = dict(resolution=args.resolution, grid_shape=list(spec.shape), rows=rows,
               filterpy_steps_per_s=[fp_before, speed_index()],
               load_average=list(os.getloadavg()))  # fmt: skip
    write_result("fastslam_interleave" + args.tag, out)
    return out


def study(args) -> dict:
    from bench._common import write_result
    from jaxslam import grid

    fr, gm, S, odom, inc, ranges = load(args.study_scans)
    lo = np.asarray(odom[:, :2]).min(0) - 17.0
    hi = np.asarray(odom[:, :2]).max(0) + 17.0
    spec = grid.spec_from_poses(
        np.array([[lo[0], lo[1], 0.0], [hi[0], hi[1], 0.0]]),
        resolution=args.resolution,
        max_range=0.0,
    )
    rows = []
    for n in [int(v) for v in args.study_particles.split(",")]:
        for proposal in args.proposals.split(","):
            for seed in range(args.seeds):
                traj, m, st = run_log(fr, spec, n, proposal, odom, inc, ranges, seed)
                et, er, k = relation_error(traj, gm, S)
                row = dict(particles=n, proposal=proposal, seed=seed, scans=S,
                           translation_mean_m=et, rotation_mean_deg=er, matched_scans=k,
                           success=bool(et <= 0.10 and er <= 2.0), **st)  # fmt: skip
                print(row, flush=True)
                rows.append(row)
                write_result("fastslam_study" + args.tag, _summary(args, spec, rows))
                if args.png:
                    grid.write_png(f"{args.png}_{proposal}_{n}_{seed}.png", m)
    return _summary(args, spec, rows)


def _summary(args, spec, rows) -> dict:
    summary = {}
    for r in rows:
        key = f"{r['proposal']}_{r['particles']}"
        summary.setdefault(key, []).append(r["success"])
    return dict(
        resolution=args.resolution,
        grid_shape=list(spec.shape),
        rows=rows,
        success_rate={k: float(np.mean(v)) for k, v in summary.items()},
        runs={k: len(v) for k, v in summary.items()},
        load_average=list(os.getloadavg()),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--memory", action="store_true", help="map copies: donation, extent")
    ap.add_argument("--memory-sizes", default="40,136", help="map sides (m) of --memory")
    ap.add_argument("--memory-scans", type=int, default=400, help="scans of --memory")
    ap.add_argument("--rounds", type=int, default=4, help="interleaved rounds of --memory")
    ap.add_argument("--resolution", type=float, default=0.05)
    ap.add_argument("--particles", default="10,30,100,300")
    ap.add_argument("--speed-scans", type=int, default=60)
    ap.add_argument("--speed-proposals", default="scanmatch,scanmatch_fixed,odometry",
                    help="proposals of --speed")  # fmt: skip
    ap.add_argument("--sizes", default="20,40,80", help="map sides (m) of the map-size rows")
    ap.add_argument("--size-particles", type=int, default=30, help="particles of those rows")
    ap.add_argument("--repeats", type=int, default=3, help="steady-state calls (median)")
    ap.add_argument("--study-particles", default="10,30")
    ap.add_argument("--study-scans", type=int, default=None)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--proposals", default="scanmatch,odometry")
    ap.add_argument("--png", default=None, help="write each study map to PREFIX_*.png")
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    ap.add_argument(
        "--interleave",
        action="store_true",
        help="whole log, proposals alternating chunk by chunk in one process",
    )
    ap.add_argument("--interleave-proposals", default="scanmatch,scanmatch_fixed")
    ap.add_argument("--interleave-scans", type=int, default=None)
    args = ap.parse_args()
    if not (args.speed or args.study or args.memory or args.interleave):
        args.speed = True
    if args.interleave:
        interleave(args)
    if args.speed:
        speed(args)
    if args.memory:
        memory(args)
    if args.study:
        study(args)


if __name__ == "__main__":
    main()
