"""The built-in simulated landmark scenario's command-line options, shared by demo and simulate."""

from __future__ import annotations

import argparse
import dataclasses

from ._common import UsageError


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the simulation (default 0)")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="number of time steps (default: the scenario's 150, about one lap)",
    )


def scenario_config(args: argparse.Namespace):
    """``sim.default_landmark_config()`` with ``--steps`` applied (validated)."""
    from .. import sim

    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {args.steps}")
    config = sim.default_landmark_config()
    if args.steps is not None:
        config = dataclasses.replace(config, num_steps=args.steps)
    return config
