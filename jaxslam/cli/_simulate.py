"""``jaxslam simulate``: write a simulated landmark run as files the other commands (and gtsam)
read: ``run.txt`` (gtsam load2D: ODOMETRY + BR lines), ``truth.tum`` (true poses, one row per pose
id) and ``landmarks.csv`` (true landmark positions, ``id,x,y``)."""

from __future__ import annotations

import argparse
from typing import Any

from ._common import Command, Context
from ._scenario import add_scenario_arguments, scenario_config


def _add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import jax.random as jr
    import numpy as np

    from .. import io, sim

    config = scenario_config(args)
    run = sim.simulate(config, key=jr.key(args.seed))
    graph = sim.to_pose_graph(run)
    io.write_load2d(ctx.path("run.txt"), graph)
    io.write_tum(ctx.path("truth.tum"), np.asarray(run.poses))
    lm = np.asarray(run.landmarks)
    with open(ctx.path("landmarks.csv"), "w") as f:
        f.write("id,x,y\n")
        for k, (x, y) in enumerate(lm.tolist()):
            f.write(f"{k},{x:.17g},{y:.17g}\n")
    ctx.log(f"simulate: wrote {ctx.path('run.txt')}, truth.tum, landmarks.csv")
    return {
        "steps": int(config.num_steps),
        "seed": int(args.seed),
        "poses": int(graph.num_poses),
        "odometry_edges": int(graph.num_edges),
        "sightings": int(graph.num_obs),
        "landmarks_seen": int(graph.num_landmarks),
        "landmarks": int(lm.shape[0]),
        "files": ["run.txt", "truth.tum", "landmarks.csv"],
    }


COMMAND = Command(
    name="simulate",
    help="write a simulated landmark run (gtsam load2D run.txt, truth.tum, landmarks.csv) "
    "into --out",
    add_arguments=_add_arguments,
    run=_run,
    takes_input=False,
)
