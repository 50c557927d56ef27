"""Perception sources for the network benchmarks, in a process of their own.

``python -m aapf_service.bench.sources --connect ENDPOINT --sources N --rate HZ``: ``N`` sets of
spheres spread over the cell's surfaces (:func:`~aapf_service.bench.scenes.surface_cloud`, seed
``k`` for source ``camK``), each published on ``{ns}/obstacles/camK`` at ``HZ`` until SIGINT or
SIGTERM. Each frame moves every centre by seeded noise (``--noise``, 2 mm by default), as a
camera's spheres change from frame to frame: a set equal to its source's last one is only
re-stamped by the planner's inbox, which would leave its decoding out of the measurement.
Encoding a few thousand spheres a frame is interpreter work: done in the robot
stand-in's process it delayed that process's own timestamps (the robot's publishing thread was
32 ms late at p99 in one 60 s run), so the measuring process does not do it. ``--layout``: the
compact layout (``sphere_columns``, as ``aapf-perception`` publishes; the default) or a list of
one map per sphere (as a hand-written client may).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np
import numpy.typing as npt

from aapf_service.bench.scenes import surface_cloud
from aapf_service.processes import stop_on_signals
from aapf_service.protocol import (
    Keys,
    ObstacleSet,
    Sphere,
    SphereColumns,
    encode_obstacle_columns,
    encode_obstacles,
)
from aapf_service.session import ZenohOptions


def encode_frame(
    layout: str,
    cloud: tuple[Sphere, ...],
    columns: SphereColumns,
    noise: npt.NDArray[np.float64],
    stamp: float,
) -> bytes:
    """One frame of a source: its spheres moved by ``noise`` (N, 3) [m], in ``layout``."""
    if layout == "columns":
        moved = replace(columns, centers=columns.centers + noise)
        return encode_obstacle_columns(stamp, 1.0, moved)
    frame = tuple(
        replace(s, center=(s.center[0] + x, s.center[1] + y, s.center[2] + z))
        for s, (x, y, z) in zip(cloud, noise.tolist(), strict=True)
    )
    return encode_obstacles(ObstacleSet(stamp, 1.0, frame))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-bench-sources", description=__doc__)
    parser.add_argument("--connect", required=True, metavar="ENDPOINT")
    parser.add_argument("--sources", type=int, required=True)
    parser.add_argument("--rate", type=float, required=True, help="[Hz], each source")
    parser.add_argument("--spheres", type=int, default=512, help="a set")
    parser.add_argument("--noise", type=float, default=0.002, help="[m] per frame, each axis")
    parser.add_argument("--ns", default="ur5")
    parser.add_argument(
        "--layout",
        choices=("columns", "maps"),
        default="columns",
        help="the compact layout (as aapf-perception publishes) or a list of maps",
    )
    args = parser.parse_args(argv)
    stop = stop_on_signals()
    keys = Keys(args.ns)
    session = ZenohOptions(connect=(args.connect,)).open()
    try:
        publishers = [
            session.declare_publisher(f"{keys.obstacles_prefix}cam{k}") for k in range(args.sources)
        ]
        clouds = [surface_cloud(args.spheres, seed=k) for k in range(args.sources)]
        columns = [SphereColumns.of(cloud) for cloud in clouds]
        rng = np.random.default_rng(0)
        period = 1.0 / args.rate
        deadline = started = time.monotonic()
        frames = 0
        while not stop.is_set():
            frames += 1
            for publisher, cloud, fields in zip(publishers, clouds, columns, strict=True):
                noise = rng.normal(0.0, args.noise, (len(cloud), 3))
                publisher.put(encode_frame(args.layout, cloud, fields, noise, time.monotonic()))
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))
            deadline = max(deadline, time.monotonic() - period)  # no catch-up bursts
        elapsed = time.monotonic() - started
        print(  # what the sources managed: at high rates, fewer frames than asked for
            f"{frames} frames of {args.sources} sets in {elapsed:.1f} s: "
            f"{frames / max(elapsed, 1e-9):.1f} Hz a source (asked {args.rate:g})",
            flush=True,
        )
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
