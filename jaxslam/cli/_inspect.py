"""``jaxslam inspect INPUT``: read any supported file with the library's readers and summarise it
(counts, extents); ``summary.json`` in ``--out`` and, with ``--plot``, ``input.png``.

A first look at a dataset, and the quickest way to find out whether (and where) a file is
malformed: a bad file exits 1 with ``FILE:LINE: what was expected``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import pathlib
from typing import Any

from ._common import Command, Context, UsageError, to_jsonable

FORMATS = ("g2o", "g2o3d", "toro", "load2d", "carmen", "mrclam", "tum", "relations", "bailey")


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--format",
        choices=FORMATS,
        default=None,
        help="input format (default: from the name: directory = mrclam, .g2o, .graph = "
        "toro, .txt = load2d, .log/.clf[.gz] = carmen, .tum, .relations, .mat = bailey)",
    )
    p.add_argument("--robot", type=int, default=1, help="MRCLAM robot number (default 1)")
    p.add_argument("--plot", action="store_true", help="also write input.png")


def _is_3d_g2o(path: pathlib.Path) -> bool:
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", errors="replace") as f:
            for _, line in zip(range(200), f):
                tag = line.split(maxsplit=1)[0] if line.strip() else ""
                if tag.startswith(("VERTEX_SE3", "EDGE_SE3")):
                    return True
    except (OSError, EOFError):
        return False  # let the reader report it
    return False


def detect_format(path: pathlib.Path) -> str:
    """Guess the format from the path (see ``--format``)."""
    if path.is_dir():
        return "mrclam"
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    if name.endswith(".g2o"):
        return "g2o3d" if _is_3d_g2o(path) else "g2o"
    for suffix, fmt in (
        (".graph", "toro"),
        (".txt", "load2d"),
        (".log", "carmen"),
        (".clf", "carmen"),
        (".tum", "tum"),
        (".relations", "relations"),
        (".mat", "bailey"),
    ):
        if name.endswith(suffix):
            return fmt
    raise UsageError(
        f"{path}: cannot tell the format from the name; pass --format ({', '.join(FORMATS)})"
    )


def _extent(xy) -> list[float]:
    import numpy as np

    xy = np.asarray(xy)
    if xy.size == 0:
        return []
    return [
        float(xy[:, 0].min()),
        float(xy[:, 0].max()),
        float(xy[:, 1].min()),
        float(xy[:, 1].max()),
    ]


def _run(args: argparse.Namespace, ctx: Context) -> dict[str, Any]:
    import numpy as np

    from .. import io

    path = pathlib.Path(args.input)
    if not path.exists():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    fmt = args.format or detect_format(path)
    summary: dict[str, Any] = {"input": str(path), "format": fmt}
    draw = None
    if fmt in ("g2o", "toro", "load2d"):
        reader = {"g2o": io.read_g2o, "toro": io.read_toro, "load2d": io.read_load2d}[fmt]
        g = reader(path)
        odo = g.is_odometry
        summary.update(
            poses=g.num_poses,
            edges=g.num_edges,
            odometry_edges=int(odo.sum()),
            loop_closures=int((~odo).sum()),
            landmarks=g.num_landmarks,
            landmark_measurements=g.num_obs,
            has_vertices=bool(g.has_vertices),
            extent=_extent(g.poses[:, :2]),
        )

        def draw(ax, g=g):
            from .. import plot

            plot.pose_graph(g.poses, g.i, g.j, ax=ax, show_vertices=g.num_poses < 2000)
            if g.num_landmarks:
                ax.scatter(g.landmarks[:, 0], g.landmarks[:, 1], s=8, c="C2", label="landmarks")
    elif fmt == "g2o3d":
        g = io.read_g2o_3d(path)
        summary.update(
            poses=int(g.poses.shape[0]),
            edges=int(g.z.shape[0]),
            odometry_edges=int(g.is_odometry.sum()),
            loop_closures=int((~g.is_odometry).sum()),
        )
    elif fmt == "carmen":
        log = io.read_carmen(path)
        scans = log.front if log.front.ranges.shape[0] else log.robot_laser
        summary.update(
            laser_scans=int(scans.ranges.shape[0]),
            beams=int(scans.ranges.shape[1]) if scans.ranges.size else 0,
            rear_scans=int(log.rear.ranges.shape[0]),
            robot_laser_scans=int(log.robot_laser.ranges.shape[0]),
            odometry=int(log.odometry.pose.shape[0]),
            params=len(log.params),
            extent=_extent(scans.pose[:, :2]) if scans.ranges.size else [],
        )

        def draw(ax, scans=scans, odom=log.odometry):
            from .. import plot

            if odom.pose.shape[0]:
                ax.plot(odom.pose[:, 0], odom.pose[:, 1], lw=0.6, color="0.6", label="ODOM")
            if scans.ranges.size:
                plot.trajectories(scans.pose, ax=ax, labels=("laser pose", ""))
    elif fmt == "mrclam":
        d = io.read_mrclam(path, robot=args.robot)
        summary.update(
            robot=d.robot,
            odometry=int(d.odometry.shape[0]),
            measurements=int(d.measurement.shape[0]),
            robot_sightings=int(d.robot_sighting.shape[0]),
            landmarks=int(d.landmark.shape[0]),
            duration_s=float(d.odometry_time[-1] - d.odometry_time[0]),
            has_groundtruth=d.groundtruth is not None,
        )

        def draw(ax, d=d):
            ax.scatter(d.landmark[:, 0], d.landmark[:, 1], c="k", s=20, label="landmarks (truth)")
            for s, (x, y) in zip(d.landmark_subject.tolist(), d.landmark.tolist()):
                ax.annotate(str(s), (x, y), fontsize=7)
            if d.groundtruth is not None:
                ax.plot(d.groundtruth[:, 0], d.groundtruth[:, 1], lw=0.6, label="robot (truth)")
    elif fmt == "tum":
        t = io.read_tum(path)
        summary.update(poses=int(t.pose.shape[0]), extent=_extent(t.pose[:, :2]))

        def draw(ax, t=t):
            from .. import plot

            plot.trajectories(t.pose, ax=ax, labels=("trajectory", ""))
    elif fmt == "relations":
        r = io.read_relations(path)
        summary.update(relations=int(r.pose.shape[0]))
    elif fmt == "bailey":
        m = io.read_bailey_map(path)
        summary.update(
            landmarks=int(m.landmarks.shape[0]),
            waypoints=int(m.waypoints.shape[0]),
            extent=_extent(np.concatenate([m.landmarks, m.waypoints])),
        )

        def draw(ax, m=m):
            ax.scatter(m.landmarks[:, 0], m.landmarks[:, 1], c="k", s=12, label="landmarks")
            ax.plot(m.waypoints[:, 0], m.waypoints[:, 1], "o-", ms=3, label="waypoints")
    else:  # pragma: no cover - argparse restricts the choices
        raise UsageError(f"unknown format {fmt}")

    ctx.path("summary.json").write_text(
        json.dumps(to_jsonable(summary), indent=2, sort_keys=True) + "\n"
    )
    if args.plot:
        if draw is None:
            ctx.log(f"inspect: no plot for format {fmt}")
        else:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            from .. import plot

            fig, ax = plt.subplots(figsize=(7, 7))
            draw(ax)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{path.name} ({fmt})")
            ax.legend(loc="best", fontsize=8)
            plot.save(fig, ctx.path("input.png"))
    return summary


COMMAND = Command(
    name="inspect",
    help="read a dataset file with jaxslam's readers and summarise it "
    "(summary.json, --plot: input.png)",
    add_arguments=_add_arguments,
    run=_run,
)
