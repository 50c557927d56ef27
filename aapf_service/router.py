"""``aapf-router``: a Zenoh router for a cell, from a Zenoh JSON5 configuration file.

``zenohd`` is not installable from the package registries this project uses, so this opens a
Zenoh session in router mode with the given configuration: Zenoh's own router code path (it
routes between its clients and peers, and to other routers it connects to), not a relay of
ours. Usage::

    aapf-router --zenoh-config deploy/zenoh/router.json5
    aapf-router --listen tcp/127.0.0.1:7447          # built-in: scouting off, loopback

The command-line endpoints override the file's. The router runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace

from aapf_service.errors import AapfError
from aapf_service.processes import (
    Stoppable,
    add_log_argument,
    configure_logging,
    exit_status,
    stop_on_signals,
)
from aapf_service.session import (
    DEFAULT_ENDPOINT,
    ZenohOptions,
    add_zenoh_arguments,
    zenoh_options_from_args,
)

log = logging.getLogger("aapf_router")
POLL = 0.2
"""How often the router checks for a stop request [s]."""


def run(options: ZenohOptions, stop: Stoppable) -> None:
    """Route until ``stop`` is set."""
    options = replace(options, mode="router").with_defaults(listen=[DEFAULT_ENDPOINT])
    session = options.open()
    try:
        log.info("router %s running", session.zid())
        while not stop.is_set():
            time.sleep(POLL)
    finally:
        session.close()
        log.info("router stopped")


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-router", description="Zenoh router of a cell")
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        options = zenoh_options_from_args(args)
    except AapfError as error:
        parser.error(str(error))
    stop = stop_on_signals()

    def serve() -> int:
        run(options, stop)
        return 0

    return exit_status("aapf-router", serve)


if __name__ == "__main__":
    sys.exit(cli())
