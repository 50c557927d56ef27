"""``python -m aapf_service`` (or ``aapf-service``): the planner service."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from aapf_service.config import ServiceConfig, load_config
from aapf_service.errors import AapfError
from aapf_service.processes import add_log_argument, configure_logging, exit_status, stop_on_signals
from aapf_service.service import PlannerService
from aapf_service.session import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_options_from_args

SWITCH_INTERVAL = 0.0005
"""Interpreter thread switch interval of the service process [s]."""


def main(config: ServiceConfig) -> int:
    """Run the planner service until SIGINT or SIGTERM; the arm is stopped smoothly on exit."""
    # The obstacle decoder is a Python thread: hand the interpreter back to the tick's thread
    # within half a millisecond (the default is 5 ms, a whole period at 200 Hz).
    sys.setswitchinterval(SWITCH_INTERVAL)
    zenoh_options = config.zenoh.with_defaults(listen=[DEFAULT_ENDPOINT])
    session = zenoh_options.open()
    stop = stop_on_signals()
    try:
        PlannerService(config, session).run(stop)
    finally:
        session.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    """Command line of the planner service."""
    parser = argparse.ArgumentParser(
        prog="aapf-service", description="AAPF planner service over Zenoh"
    )
    parser.add_argument("--config", metavar="PATH", help="TOML parameter file")
    parser.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help="override one parameter (repeatable), e.g. --set loop.rate=500",
    )
    parser.add_argument("--rate", type=float, help="loop rate [Hz] (same as --set loop.rate=)")
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    overrides = list(args.set) + ([f"loop.rate={args.rate}"] if args.rate is not None else [])
    try:
        config = load_config(args.config, overrides)
        config = replace(config, zenoh=zenoh_options_from_args(args, config.zenoh))
    except AapfError as error:
        parser.error(str(error))
    return exit_status("aapf-service", lambda: main(config))


if __name__ == "__main__":
    sys.exit(cli())
