"""``aapf-perception``: obstacles from a depth camera (``--from-camera NAME``) or a point cloud
sensor (``--from-points NAME``); without either, the scene stand-in (``--scene printer``,
:mod:`sim_robot.perception`)."""

from __future__ import annotations

import argparse
import logging
import sys

from aapf_service.blas import single_blas_thread
from aapf_service.errors import AapfError
from aapf_service.processes import add_log_argument, configure_logging, exit_status, stop_on_signals
from aapf_service.session import add_zenoh_arguments, client_options, zenoh_options_from_args
from perception.config import load_frame_params
from perception.memory import MemoryParams
from perception.pipeline import CloudParams
from perception.process import FrameObstacles, FrameParams, PerceptionNode
from perception.spheres import SphereParams
from perception.tracking import TrackParams

log = logging.getLogger("perception")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aapf-perception",
        description="obstacle spheres from a depth camera or a point cloud, the robot removed "
        "(without --from-camera or --from-points: the scene stand-in, see --scene)",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--from-camera", metavar="NAME", help="read {ns}/camera/NAME/depth")
    source.add_argument("--from-points", metavar="NAME", help="read {ns}/points/NAME")
    p.add_argument("--config", metavar="FILE", help="parameter file (TOML, perception/config.py)")
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="repeatable"
    )
    # Unset options leave the file's value (or the default, in brackets).
    frame, cloud, spheres, tracking, memory = (
        FrameParams("camera", "x"),
        CloudParams(),
        SphereParams(),
        TrackParams(),
        MemoryParams(),
    )
    p.add_argument("--source", help="obstacle source [camera_NAME or points_NAME]")
    p.add_argument("--ttl", type=float, help=f"of each obstacle set [{frame.ttl} s]")
    p.add_argument("--stride", type=int, help=f"every n-th pixel row and column [{frame.stride}]")
    p.add_argument("--voxel-size", type=float, help=f"one sphere per cube [{spheres.voxel_size} m]")
    p.add_argument(
        "--min-points", type=int, help=f"fewer in a cube is noise [{spheres.min_points}]"
    )
    p.add_argument("--padding", type=float, help=f"added to the radii [{spheres.padding} m]")
    p.add_argument("--influence", type=float, help=f"rho0 of each sphere [{spheres.influence} m]")
    p.add_argument("--gain", type=float, help="eta [N m^3] [the planner's default]")
    p.add_argument("--max-spheres", type=int, help=f"per frame [{spheres.max_spheres}]")
    p.add_argument(
        "--self-margin", type=float, help=f"robot's points within [{cloud.self_margin} m]"
    )
    p.add_argument("--max-range", type=float, help=f"depth beyond is dropped [{cloud.max_range} m]")
    p.add_argument("--crop-min", type=float, nargs=3, metavar="X", help=f"[{cloud.crop_min} m]")
    p.add_argument("--crop-max", type=float, nargs=3, metavar="X", help=f"[{cloud.crop_max} m]")
    p.add_argument(
        "--no-tracking", action="store_true", help="no velocities: every sphere stands still"
    )
    p.add_argument(
        "--memory",
        action="store_true",
        help="keep what the arm hides until it is seen free (off by default: perception/memory.py)",
    )
    p.add_argument(
        "--memory-hold", type=float, help=f"longest a hidden voxel is kept [{memory.hold} s]"
    )
    p.add_argument("--track-window", type=int, help=f"frames a velocity spans [{tracking.window}]")
    p.add_argument(
        "--track-max-voxels", type=int, help=f"larger is structure [{tracking.max_voxels}]"
    )
    p.add_argument("--tool-length", type=float, help="the planner's tool [m]")
    p.add_argument("--tool-radius", type=float, help="the planner's tool [m]")
    add_log_argument(p)
    add_zenoh_arguments(p)
    return p


OPTIONS = (
    ("perception", "source", "source"),
    ("perception", "ttl", "ttl"),
    ("perception", "stride", "stride"),
    ("spheres", "voxel_size", "voxel_size"),
    ("spheres", "min_points", "min_points"),
    ("spheres", "padding", "padding"),
    ("spheres", "influence", "influence"),
    ("spheres", "gain", "gain"),
    ("spheres", "max_spheres", "max_spheres"),
    ("cloud", "self_margin", "self_margin"),
    ("cloud", "max_range", "max_range"),
    ("cloud", "crop_min", "crop_min"),
    ("cloud", "crop_max", "crop_max"),
    ("tracking", "window", "track_window"),
    ("memory", "hold", "memory_hold"),
    ("tracking", "max_voxels", "track_max_voxels"),
    ("model", "tool_length", "tool_length"),
    ("model", "tool_radius", "tool_radius"),
)
"""The command line's own options: (section, field, argument)."""


def params_from_args(args: argparse.Namespace) -> FrameParams:
    """Defaults, the ``--config`` file, ``--set``, then the options given."""
    given = [
        f"{section}.{name}={_text(getattr(args, argument))}"
        for section, name, argument in OPTIONS
        if getattr(args, argument) is not None
    ]
    if args.no_tracking:
        given.append("tracking.enabled=false")
    if args.memory:
        given.append("memory.enabled=true")
    camera = args.from_camera is not None
    return load_frame_params(
        "camera" if camera else "points",
        args.from_camera if camera else args.from_points,
        args.config,
        [*args.set, *given],
    )


def _text(value: object) -> str:
    """An option's value as ``--set`` writes it (lists comma-separated)."""
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def cli(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not any(a.startswith(("--from-camera", "--from-points")) for a in argv) and not any(
        a in ("-h", "--help") for a in argv
    ):
        from sim_robot.perception.__main__ import cli as stand_in

        return stand_in(argv)
    args = parser().parse_args(argv)
    configure_logging(args)
    try:
        params = params_from_args(args)
        zenoh_options = client_options(zenoh_options_from_args(args))
    except AapfError as error:
        parser().error(str(error))

    def main() -> int:
        single_blas_thread()
        frames = FrameObstacles(params)
        stop = stop_on_signals()
        with zenoh_options.open() as session:
            node = PerceptionNode(session, zenoh_options, frames)
            log.info(
                "turning %s into obstacles on %s (voxels %.3f m, self margin %.3f m)",
                node.frame_key,
                zenoh_options.keys.obstacles(params.obstacle_source),
                params.cloud.spheres.voxel_size,
                params.cloud.self_margin,
            )
            node.run(stop)
        return 0

    return exit_status("aapf-perception", main)


if __name__ == "__main__":
    sys.exit(cli())
