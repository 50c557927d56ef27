"""``aapf-perception``: obstacles from a depth camera (``--from-camera NAME``) or a point cloud
sensor (``--from-points NAME``); without either, the scene stand-in (``--scene printer``,
:mod:`sim_robot.perception`)."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace

from aapf_service.errors import AapfError
from aapf_service.processes import add_log_argument, configure_logging, exit_status, stop_on_signals
from aapf_service.session import add_zenoh_arguments, client_options, zenoh_options_from_args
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
    p.add_argument("--source", default="", help="obstacle source (default camera_NAME)")
    p.add_argument("--ttl", type=float, default=0.5, help="of each obstacle set [s]")
    p.add_argument("--stride", type=int, default=2, help="use every n-th pixel row and column")
    p.add_argument("--voxel-size", type=float, default=0.04, help="one sphere per cube [m]")
    p.add_argument("--min-points", type=int, default=4, help="fewer in a cube is noise")
    p.add_argument("--padding", type=float, default=0.01, help="added to the radii [m]")
    p.add_argument("--influence", type=float, default=0.08, help="rho0 of each sphere [m]")
    p.add_argument("--gain", type=float, default=None, help="eta [N m^3] (planner's default)")
    p.add_argument("--max-spheres", type=int, default=4096, help="per frame")
    p.add_argument("--self-margin", type=float, default=0.03, help="robot's points within [m]")
    p.add_argument("--max-range", type=float, default=4.0, help="depth beyond is dropped [m]")
    p.add_argument("--crop-min", type=float, nargs=3, default=None, metavar="X", help="[m]")
    p.add_argument("--crop-max", type=float, nargs=3, default=None, metavar="X", help="[m]")
    tracking = TrackParams()
    p.add_argument(
        "--no-tracking", action="store_true", help="no velocities: every sphere stands still"
    )
    p.add_argument(
        "--track-window", type=int, default=tracking.window, help="frames a velocity spans"
    )
    p.add_argument(
        "--track-max-voxels", type=int, default=tracking.max_voxels, help="larger is structure"
    )
    p.add_argument("--tool-length", type=float, default=None, help="the planner's tool [m]")
    p.add_argument("--tool-radius", type=float, default=None, help="the planner's tool [m]")
    add_log_argument(p)
    add_zenoh_arguments(p)
    return p


def params_from_args(args: argparse.Namespace) -> FrameParams:
    from aapf_service.kinematics import ModelParams

    defaults = CloudParams()
    cloud = CloudParams(
        crop_min=tuple(args.crop_min) if args.crop_min else defaults.crop_min,
        crop_max=tuple(args.crop_max) if args.crop_max else defaults.crop_max,
        max_range=args.max_range,
        self_margin=args.self_margin,
        spheres=SphereParams(
            voxel_size=args.voxel_size,
            min_points=args.min_points,
            padding=args.padding,
            influence=args.influence,
            gain=args.gain,
            max_spheres=args.max_spheres,
        ),
        tracking=replace(
            TrackParams(),
            enabled=not args.no_tracking,
            window=args.track_window,
            max_voxels=args.track_max_voxels,
        ),
    )
    model = ModelParams(layout="paper")
    tool = {
        name: value
        for name, value in (("tool_length", args.tool_length), ("tool_radius", args.tool_radius))
        if value is not None
    }
    if tool:
        model = replace(model, **tool)
    camera = args.from_camera is not None
    return FrameParams(
        input="camera" if camera else "points",
        name=args.from_camera if camera else args.from_points,
        source=args.source,
        ttl=args.ttl,
        stride=args.stride,
        cloud=cloud,
        model=model,
    )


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
