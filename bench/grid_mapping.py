"""Known-pose occupancy mapping on the Intel corrected log: jaxslam vs a plain NumPy baseline.

jaxslam: ``grid.build_map`` (fixed-length ray sampling at half a cell, per-beam dedupe,
scatter-add, ``lax.scan`` over the scans, jit). Baseline: the same inverse sensor model written
in NumPy, one scan at a time, vectorised over beams x samples, ``np.add.at`` into the grid.
Both in float64 on GMapping's corrected poses; the two maps are compared cell by cell.

Run: ``python -m bench.grid_mapping [--scans 910] [--resolution 0.05] [--usable-range 30]``.
Writes ``bench/results/grid_mapping.json``. Needs ``JAXSLAM_DATA`` (the shared datasets folder).

Latest (2026-12-20, float64): 910 scans x 180 beams, 5 cm, usable range 30 m, grid 1721 x 1716:
jaxslam 1.16 s steady (1.3 ms/scan; compile 1.1 s), NumPy 2.54 s in the same run (2.2x); the
maps agree to 3.6e-15 in every cell. Alternating with the previous commit (60cfd82, which
clamped the free cells in a second pass with a gather and a scatter): 1.13 and 1.16 s against
1.52 and 1.69 s. (2026-12-18, a slow phase of this machine: 5.43 s against NumPy's 9.11 s.)
jaxslam maps with :func:`jaxslam.grid.integrate_scans`: the samples of all beams end to end,
16,384 at a time, instead of 1201 per beam.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib

import numpy as np


def numpy_build_map(
    origin,
    resolution,
    shape,
    poses,
    scans,
    angles,
    l_occ,
    l_free,
    l_min,
    l_max,
    max_range,
    usable_range,
):
    """The reference: half-cell samples, first sample per cell run, hit cell l_occ, clamp."""
    h, w = shape
    g = np.zeros(h * w)
    step = 0.5 * resolution
    s = np.arange(int(math.floor(usable_range / step + 1e-9)) + 1) * step
    for pose, z in zip(poses, scans):
        phi = pose[2] + angles
        c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
        col = np.floor((pose[0] + s * c - origin[0]) / resolution).astype(np.int64)
        row = np.floor((pose[1] + s * sn - origin[1]) / resolution).astype(np.int64)
        zz = z[:, None]
        hit = (zz < max_range) & (zz <= usable_range)
        ec = np.floor((pose[0] + zz * c - origin[0]) / resolution).astype(np.int64)
        er = np.floor((pose[1] + zz * sn - origin[1]) / resolution).astype(np.int64)
        rep = np.zeros_like(row, bool)
        rep[:, 1:] = (row[:, 1:] == row[:, :-1]) & (col[:, 1:] == col[:, :-1])
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        free = (
            (s < np.minimum(zz, usable_range)) & ~rep & inside & ~(hit & (row == er) & (col == ec))
        )
        occ = hit[:, 0] & (er[:, 0] >= 0) & (er[:, 0] < h) & (ec[:, 0] >= 0) & (ec[:, 0] < w)
        fi = (row * w + col)[free]
        oi = (er[:, 0] * w + ec[:, 0])[occ]
        np.add.at(g, fi, l_free)
        np.add.at(g, oi, l_occ)
        t = np.concatenate([fi, oi])
        g[t] = np.clip(g[t], l_min, l_max)
    return g.reshape(h, w)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=910)
    ap.add_argument("--resolution", type=float, default=0.05)
    ap.add_argument("--usable-range", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx

    from bench._common import time_jax, time_python, write_result
    from jaxslam import grid, io

    data = pathlib.Path(os.environ.get("JAXSLAM_DATA", "shared/datasets"))
    log = io.read_carmen(data / "laser" / "intel-corrected.log.gz")
    sc = log.front
    n = min(args.scans, sc.num_scans)
    poses, scans, angles = sc.pose[:n], sc.ranges[:n], sc.angles[0]
    params = grid.MappingParams(usable_range=args.usable_range, max_range=float(sc.max_range[0]))
    spec = grid.spec_from_poses(poses, resolution=args.resolution, max_range=args.usable_range)
    build = eqx.filter_jit(grid.build_map)
    jx = time_jax(build, spec, poses, scans, angles, params, repeats=args.repeats)
    g_jax = np.asarray(build(spec, poses, scans, angles, params))
    ref_args = (
        np.asarray(spec.origin),
        spec.resolution,
        spec.shape,
        poses,
        scans,
        angles,
        float(params.l_occ),
        float(params.l_free),
        float(params.l_min),
        float(params.l_max),
        float(params.max_range),
        args.usable_range,
    )
    npy = time_python(numpy_build_map, *ref_args, repeats=1)
    g_np = numpy_build_map(*ref_args)
    agree = float(np.mean(np.sign(g_np) == np.sign(g_jax)))
    max_diff = float(np.max(np.abs(g_np - g_jax)))
    result = {
        "log": "intel-corrected.log.gz",
        "scans": n,
        "beams": int(scans.shape[1]),
        "resolution": spec.resolution,
        "usable_range": args.usable_range,
        "grid_shape": list(spec.shape),
        "samples_per_beam": grid.num_ray_samples(spec, params),
        "jaxslam": {**jx, "seconds_per_scan": jx["steady_s"] / n},
        "numpy": {**npy, "seconds_per_scan": npy["steady_s"] / n},
        "speedup_vs_numpy": npy["steady_s"] / jx["steady_s"],
        "cells_same_sign": agree,
        "max_abs_logodds_diff": max_diff,
    }
    path = write_result("grid_mapping", result)
    print(
        f"{n} scans, grid {spec.shape}: jaxslam {jx['steady_s']:.2f} s steady "
        f"(+{jx['compile_s']:.2f} s compile), numpy {npy['steady_s']:.2f} s; "
        f"cells with the same sign {agree:.5f}, max |diff| {max_diff:.3g} -> {path}"
    )
    return result


if __name__ == "__main__":
    main()
