"""``python -m sim_robot.perception`` / ``aapf-perception --scene printer``."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass

from aapf_service.errors import AapfError
from aapf_service.processes import add_log_argument, configure_logging, exit_status, stop_on_signals
from aapf_service.scene import load_scene
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)
from sim_robot.perception import MovingSphere, PerceptionParams, PerceptionStandIn, as_spheres

log = logging.getLogger("perception")


@dataclass(frozen=True)
class PerceptionConfig:
    """The stand-in process: network, publication, scene and an optional moving sphere."""

    zenoh: ZenohOptions
    params: PerceptionParams
    scene: str
    moving: MovingSphere | None


def main(config: PerceptionConfig) -> int:
    """Publish until SIGINT or SIGTERM."""
    spheres = as_spheres(load_scene(config.scene).obstacles) if config.scene else ()
    stop = stop_on_signals()
    with client_options(config.zenoh).open() as session:
        log.info(
            "publishing %d spheres%s on %s at %.0f Hz",
            len(spheres),
            " and a moving one" if config.moving else "",
            config.zenoh.keys.obstacles(config.params.source),
            config.params.rate,
        )
        PerceptionStandIn(session, config.zenoh.keys, config.params, spheres, config.moving).run(
            stop
        )
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-perception", description="perception stand-in")
    parser.add_argument("--scene", default="", help="scene name (e.g. printer) or file")
    parser.add_argument("--source", default="perception", help="the topic's {source}")
    parser.add_argument("--rate", type=float, default=20.0, help="[Hz]")
    parser.add_argument("--ttl", type=float, default=0.5, help="[s]")
    moving = parser.add_argument_group("a moving sphere")
    moving.add_argument("--move-from", type=float, nargs=3, metavar="X", help="[m]")
    moving.add_argument("--move-to", type=float, nargs=3, metavar="X", help="[m]")
    moving.add_argument("--move-period", type=float, default=4.0, help="back and forth [s]")
    moving.add_argument("--move-delay", type=float, default=0.0, help="wait first [s]")
    moving.add_argument("--move-radius", type=float, default=0.05, help="[m]")
    moving.add_argument("--move-influence", type=float, default=0.1, help="[m]")
    moving.add_argument("--move-gain", type=float, default=None, help="[N m^3]")
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    if (args.move_from is None) != (args.move_to is None):
        parser.error("--move-from and --move-to go together")
    try:
        config = PerceptionConfig(
            zenoh=zenoh_options_from_args(args),
            params=PerceptionParams(args.source, args.rate, args.ttl),
            scene=args.scene,
            moving=MovingSphere(
                "moving",
                tuple(args.move_from),
                tuple(args.move_to),
                args.move_period,
                args.move_radius,
                args.move_influence,
                args.move_gain,
                args.move_delay,
            )
            if args.move_from is not None
            else None,
        )
    except AapfError as error:
        parser.error(str(error))
    return exit_status("aapf-perception", lambda: main(config))


if __name__ == "__main__":
    sys.exit(cli())
