"""Batched Monte Carlo throughput: run-steps per second against batch size, dtype and devices.

Each configuration runs in its own subprocess (x64 and the forced CPU device count must be set
before JAX starts): for the built-in landmark scenario (150 steps) and each estimator
(``localization``: EKF localization on the known map; ``ekfslam``: EKF-SLAM with known ids) it
times :func:`jaxslam.montecarlo.batch_fn` at batch sizes 1, 10, 100, 1,000 and 10,000 runs
(chunks of at most ``--chunk`` runs, sharded over the devices), compile apart from steady state.
The anchor is the same code run one seed at a time (batch size 1): the ratio
``throughput(N) / throughput(1)`` is what batching buys. Device counts > 1 on CPU are
``--xla_force_host_platform_device_count`` devices sharing this machine's cores: that measures
the sharding path, not extra hardware.

Run: ``python -m bench.montecarlo [--sizes 1,10,100,1000,10000] [--devices 1,2]
[--estimators localization,ekfslam] [--chunk 500]``. Writes ``bench/results/montecarlo.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r"""
import dataclasses, json, sys, time
import jax
dtype_name, estimator, sizes, chunk = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
jax.config.update("jax_enable_x64", dtype_name == "float64")
import jax.numpy as jnp, jax.random as jr
from jaxslam import montecarlo as mc, sim
cfg = sim.default_landmark_config(dtype=getattr(jnp, dtype_name))
if estimator == "ekfslam":
    run_fn = lambda k: mc.ekfslam_run(cfg, k)
else:
    run_fn = lambda k: mc.localization_run(cfg, k)
out = []
for n in [int(s) for s in sizes.split(",")]:
    fn = mc.batch_fn(run_fn, chunk_size=min(n, chunk))
    keys = jr.split(jr.key(0), n)
    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(keys))  # warm-up
    reps = 3 if n <= 1000 else 1
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        stats = jax.block_until_ready(compiled(keys))
        times.append(time.perf_counter() - t0)
    steady = sorted(times)[len(times) // 2]
    s = mc.summarize(stats)
    out.append(dict(runs=n, chunk=min(n, chunk), compile_s=compile_s, steady_s=steady,
                    run_steps_per_s=n * cfg.num_steps / steady,
                    nees_mean=float(jnp.mean(s.nees_mean)), failures=int(s.num_failures)))
    print(json.dumps(out[-1]), file=sys.stderr, flush=True)
print(json.dumps(dict(devices=len(jax.devices()), steps=cfg.num_steps, results=out)))
"""


def run_worker(dtype: str, estimator: str, sizes: str, chunk: int, devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    p = subprocess.run(
        [sys.executable, "-c", WORKER, dtype, estimator, sizes, str(chunk)],
        env=env,
        capture_output=True,
        text=True,
    )
    if p.returncode != 0:
        raise RuntimeError(f"worker {dtype}/{estimator}/{devices} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1,10,100,1000,10000")
    ap.add_argument("--devices", default="1,2")
    ap.add_argument("--estimators", default="localization,ekfslam")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--chunk", type=int, default=500)
    args = ap.parse_args(argv)

    from bench._common import write_result

    table = []
    for est in args.estimators.split(","):
        for dtype in args.dtypes.split(","):
            for nd in (int(d) for d in args.devices.split(",")):
                r = run_worker(dtype, est, args.sizes, args.chunk, nd)
                base = r["results"][0]["run_steps_per_s"]
                for row in r["results"]:
                    row["speedup_vs_batch_1"] = row["run_steps_per_s"] / base
                    print(
                        f"{est:12s} {dtype} devices={nd} runs={row['runs']:6d}: "
                        f"{row['run_steps_per_s']:11.0f} run-steps/s "
                        f"({row['speedup_vs_batch_1']:6.1f}x batch 1), "
                        f"compile {row['compile_s']:.2f} s, NEES {row['nees_mean']:.2f}, "
                        f"failures {row['failures']}"
                    )
                table.append(dict(estimator=est, dtype=dtype, **r))
    path = write_result("montecarlo", {"chunk": args.chunk, "configurations": table})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
