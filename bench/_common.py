"""Shared benchmark harness: compile time apart from steady state, environment record, JSON out.

Numbers from these scripts are only comparable within one run (the anchor is timed in the same
process); machines here are noisy, so nothing here is a test threshold.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def block(x):
    import jax

    return jax.block_until_ready(x)


def time_jax(fn: Callable[..., Any], *args, repeats: int = 5) -> dict[str, float]:
    """Time a jitted ``fn(*args)``: the first call (trace + compile + run) and the median of
    ``repeats`` further calls (steady state), in seconds."""
    t0 = time.perf_counter()
    block(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn(*args))
        runs.append(time.perf_counter() - t0)
    steady = statistics.median(runs)
    return {"first_call_s": first, "compile_s": max(first - steady, 0.0), "steady_s": steady}


def time_python(fn: Callable[..., Any], *args, repeats: int = 3) -> dict[str, float]:
    """Median wall time of ``repeats`` calls of a plain Python/NumPy function."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        runs.append(time.perf_counter() - t0)
    return {"steady_s": statistics.median(runs)}


def environment() -> dict[str, Any]:
    import jax
    import numpy as np

    return {
        "jax": jax.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def write_result(name: str, result: dict[str, Any]) -> pathlib.Path:
    """Write ``bench/results/<name>.json`` with the environment attached; returns the path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"benchmark": name, "environment": environment(), **result}
    path.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    return path


# the figure for filterpy's EKF-SLAM loop on "this kind of machine" (#3): the reference
# speed that absolute per-scan goals (#5) refer to
REFERENCE_FILTERPY_STEPS_PER_S = 1700.0


def speed_index(rounds: int = 3) -> float | None:
    """This machine's speed now, as a fixed single-core workload: filterpy's 43-dim EKF-SLAM
    loop of ``bench/ekf_slam.py`` (20 landmarks, 500 steps, 5 updates/step), steps per second,
    least time of ``rounds`` runs; ``None`` without filterpy (the ``bench`` extra).

    This shared machine's speed drifts ~3x between days; timing this next to an absolute
    figure lets it be scaled to the reference machine (``REFERENCE_FILTERPY_STEPS_PER_S``):
    ``t_reference ≈ t × speed_index() / 1700``. An estimate: a Python/NumPy loop and compiled
    XLA code need not slow down by the same factor."""
    try:
        import filterpy  # noqa: F401
    except ImportError:
        return None
    from bench.ekf_slam import filterpy_run, make_problem

    p = make_problem(20, 500, 5)
    best = float("inf")
    for _ in range(rounds + 1):  # the first run pays imports and first calls
        t0 = time.perf_counter()
        filterpy_run(p, 20)
        best = min(best, time.perf_counter() - t0)
    return 500 / best
