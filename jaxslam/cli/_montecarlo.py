"""``jaxslam montecarlo``: N seeded runs of the built-in scenario through an estimator in one
batched call (vmap per chunk, sharded over all devices), with NEES/NIS consistency against the χ²
bands. Writes ``summary.json``, ``nees.png`` and ``errors.png``."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from ._common import Command, Context, UsageError, to_jsonable
from ._scenario import add_scenario_arguments, scenario_config

ESTIMATORS = ("localization", "ekfslam")


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimator", choices=ESTIMATORS, default="localization",
                   help="estimator to evaluate: EKF localization on the known map, or EKF-SLAM "
                   "(default localization)")  # fmt: skip
    p.add_argument("--association", choices=("known", "nn", "jcbb"), default="known",
                   help="ekfslam data association: known ids, or ids hidden and nearest "
                   "neighbour / JCBB (default known)")  # fmt: skip
    p.add_argument("--runs", type=int, default=1000, help="number of seeded runs (default 1000)")
    p.add_argument("--chunk", type=int, default=None,
                   help="runs per vmap chunk (bounds memory; default: min(runs, 500))")  # fmt: skip
    p.add_argument("--motion", choices=("odometry", "velocity"), default="odometry",
                   help="motion model the filter uses (default: odometry increments)")  # fmt: skip
    p.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    p.add_argument("--cpu-devices", type=int, default=None, metavar="K",
                   help="split the CPU into K JAX devices and shard the runs over them (XLA's "
                   "--xla_force_host_platform_device_count). On 2 cores, K = 2 gave 1.6-2.0x the "
                   "EKF-SLAM throughput at 1,000-10,000 runs (bench/montecarlo.py). Only before "
                   "JAX has started in the process")  # fmt: skip
    add_scenario_arguments(p)


def _split_cpu(k: int) -> None:
    """Ask XLA for ``k`` host devices; a usage error if JAX's CPU backend already runs with a
    different count (the flag is read once, when the backend starts)."""
    import os
    import re

    if k < 1:
        raise UsageError(f"--cpu-devices must be >= 1, got {k}")
    old = os.environ.get("XLA_FLAGS")
    flags = re.sub(r"--xla_force_host_platform_device_count=\S*", "", old or "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={k}".strip()
    import jax

    n = len(jax.devices("cpu"))
    if n != k:
        if old is None:  # leave the environment as it was (subprocesses inherit it)
            del os.environ["XLA_FLAGS"]
        else:
            os.environ["XLA_FLAGS"] = old
        raise UsageError(
            f"--cpu-devices {k}: JAX's CPU backend had already started in this process with {n} "
            f"device(s); start a new process, or set XLA_FLAGS=--xla_force_host_platform_device_"
            f"count={k} before JAX starts"
        )


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    if args.association != "known" and args.estimator != "ekfslam":
        raise UsageError("--association applies only to --estimator ekfslam")
    if args.motion != "odometry" and args.estimator == "ekfslam":
        raise UsageError("--estimator ekfslam uses odometry increments (--motion odometry)")
    if args.chunk is not None and args.chunk < 1:
        raise UsageError(f"--chunk must be >= 1, got {args.chunk}")
    if args.cpu_devices is not None:
        _split_cpu(args.cpu_devices)
    import jax

    if args.float32:
        jax.config.update("jax_enable_x64", False)
    import jax.numpy as jnp
    import jax.random as jr
    import numpy as np

    from .. import montecarlo, plot, sim

    base = scenario_config(args)
    dtype = jnp.float32 if args.float32 else jnp.float64
    config = sim.default_landmark_config(dtype=dtype)
    import dataclasses

    config = dataclasses.replace(config, num_steps=base.num_steps)
    chunk = args.chunk if args.chunk is not None else min(args.runs, 500)
    if args.estimator == "ekfslam":
        run_fn = lambda k: montecarlo.ekfslam_run(config, k, association=args.association)
    else:
        run_fn = lambda k: montecarlo.localization_run(config, k, motion=args.motion)
    fn = montecarlo.batch_fn(run_fn, chunk_size=chunk)
    keys = jr.split(jr.key(args.seed), args.runs)
    ctx.log(
        f"montecarlo: {args.runs} runs x {config.num_steps} steps of {args.estimator}"
        + (f" ({args.association} association)" if args.estimator == "ekfslam" else "")
        + " "
        f"({'float32' if args.float32 else 'float64'}, chunks of {chunk}, "
        f"{len(jax.devices())} device(s))"
    )
    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    stats = jax.block_until_ready(compiled(keys))
    seconds = time.perf_counter() - t0
    s = montecarlo.summarize(stats)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, config.num_steps + 1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(steps, np.asarray(s.nees_mean), label=f"average pose NEES ({args.runs} runs)")
    a1.axhline(float(s.nees_band.lower), color="0.4", ls=":", label="95 % χ² band")
    a1.axhline(float(s.nees_band.upper), color="0.4", ls=":")
    a1.axhline(3.0, color="0.7", lw=0.8)
    a1.legend(fontsize=8)
    a2.plot(steps, np.asarray(s.nis_mean), label="average NIS per update (expected 2)")
    a2.axhline(2.0, color="0.7", lw=0.8)
    a2.set_xlabel("step")
    a2.legend(fontsize=8)
    fig.suptitle(
        f"{args.estimator}: {float(s.nees_steps_in_band):.0%} of steps inside the band, "
        f"{int(s.num_failures)} failures"
    )
    f1 = plot.save(fig, ctx.path("nees.png"))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(np.asarray(stats.position_rmse), bins=40)
    ax.set_xlabel("position RMSE per run [m]")
    ax.set_ylabel("runs")
    f2 = plot.save(fig, ctx.path("errors.png"))

    result = {
        "estimator": args.estimator,
        "association": args.association if args.estimator == "ekfslam" else None,
        "runs": int(args.runs),
        "steps": int(config.num_steps),
        "dtype": "float32" if args.float32 else "float64",
        "devices": len(jax.devices()),
        "chunk": int(chunk),
        "seconds": seconds,
        "compile_seconds": compile_s,
        "run_steps_per_second": args.runs * config.num_steps / seconds,
        "nees_mean": float(np.mean(np.asarray(s.nees_mean))),
        "nees_in_band_fraction": float(s.nees_in_band_fraction),
        "nees_steps_in_band_fraction": float(s.nees_steps_in_band),
        "nis_mean": float(np.mean(np.asarray(s.nis_mean))),
        "position_rmse_mean_m": float(np.mean(np.asarray(stats.position_rmse))),
        "landmark_rmse_mean_m": (
            float(np.mean(np.asarray(stats.landmark_rmse))) if args.estimator == "ekfslam" else None
        ),
        "failures": int(s.num_failures),
        "association_failures": int(s.num_association_failures),
        "diverged": int(s.num_diverged),
        "figures": [f1.name, f2.name],
    }
    ctx.path("summary.json").write_text(
        json.dumps(to_jsonable(result), indent=2, sort_keys=True) + "\n"
    )
    return result


COMMAND = Command(
    name="montecarlo",
    help="N seeded runs of the built-in scenario in one batched call; NEES/NIS consistency "
    "(summary.json, nees.png, errors.png)",
    add_arguments=_add_arguments,
    run=_run,
    takes_input=False,
)
