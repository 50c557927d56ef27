"""``python -m aapf_service.view`` / ``aapf-view``: serve the live view of a cell."""

from __future__ import annotations

import argparse
import logging
import sys

from aapf_service.processes import (
    add_log_argument,
    configure_logging,
    exit_status,
    stop_on_signals,
)
from aapf_service.session import add_zenoh_arguments, zenoh_options_from_args

log = logging.getLogger("aapf_service.view")


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="aapf-view", description="the cell in a web browser (http://HOST:PORT)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to serve the page on")
    parser.add_argument("--port", type=int, default=8080, help="TCP port of the page")
    parser.add_argument("--rate", type=float, default=20.0, help="redraws a second [Hz]")
    parser.add_argument(
        "--config", default="", help="the planner's TOML file (its tool and safety distance)"
    )
    parser.add_argument(
        "--meshes",
        choices=("collision", "visual"),
        default="collision",
        help="the arm's meshes (collision: light, for browsers without a GPU)",
    )
    add_zenoh_arguments(parser)
    add_log_argument(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        from aapf_service.view.app import ViewConfig, main
    except ImportError as error:
        print(
            f"aapf-view needs the view extra: pip install 'aapf[view]' ({error})", file=sys.stderr
        )
        return 2

    def serve() -> int:
        config = ViewConfig(
            zenoh_options_from_args(args), args.host, args.port, args.rate, args.config, args.meshes
        )
        return main(config, stop_on_signals())

    try:
        return exit_status("aapf-view", serve)
    except OSError as error:  # the port is taken, the address is not ours...
        print(f"aapf-view: cannot serve on {args.host}:{args.port}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
