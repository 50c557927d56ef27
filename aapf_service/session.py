"""Zenoh options shared by every process of the project, and opening a session from them.

Every entry point takes the same options (:func:`add_zenoh_arguments`): ``--zenoh-config PATH``
(a Zenoh JSON5 file), ``--connect ENDPOINT`` and ``--listen ENDPOINT`` (repeatable), ``--mode
peer|client|router`` and ``--ns NAMESPACE``.

Without a configuration file a session has multicast scouting **off** and only explicit
endpoints: the planner is a peer listening on :data:`DEFAULT_ENDPOINT`; every other process (sim
robot, bridge, perception, tools) is a Zenoh *client* of it by default, so the planner's embedded
peer routes between them and one machine needs no router. (Peers do not route between other
peers: two peers connected only to the planner would not hear each other.) A configuration file
is taken as it is, then ``--mode``, ``--connect`` and ``--listen`` override it.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import zenoh

from aapf_service.errors import ConfigError
from aapf_service.protocol import DEFAULT_NAMESPACE, Keys

log = logging.getLogger("aapf_service.session")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the planner listens, and where the other processes connect, by default."""
CLIENT_CONNECT_TIMEOUT = 30.0
"""How long a client waits for the planner when it starts [s]."""
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2.0}
"""How often a process retries an endpoint that is not up yet (built-in configuration): within
a quarter of a second of the planner listening, not Zenoh's default up to four seconds later
(its first retry after one second, then two: a client started beside a planner that listens
after its two seconds of imports connected after three)."""

Mode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the Zenoh network.

    Attributes:
        config_path: Zenoh JSON5 configuration file, or ``""`` for the built-in loopback peer.
        connect: Endpoints to connect to, e.g. ``tcp/127.0.0.1:7447``.
        listen: Endpoints to listen on.
        mode: Zenoh mode; ``None`` keeps the file's (or ``peer``).
        ns: Namespace of the robot's topics.
    """

    config_path: str = ""
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: Mode | None = None
    ns: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        Keys(self.ns)  # validates the namespace
        for endpoint in (*self.connect, *self.listen):
            if "/" not in endpoint:
                raise ConfigError("zenoh endpoint", endpoint, "a locator like tcp/127.0.0.1:7447")
        if self.mode not in (None, "peer", "client", "router"):
            raise ConfigError("zenoh.mode", self.mode, "peer, client or router")

    @property
    def keys(self) -> Keys:
        """The key expressions of :attr:`ns`."""
        return Keys(self.ns)

    def with_defaults(
        self,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        mode: Mode | None = None,
    ) -> ZenohOptions:
        """These options, completed where the user gave nothing and no configuration file.

        Endpoints are filled in when none were given; the mode when none was given.
        """
        if self.config_path:
            return self
        options = self
        if not self.connect and not self.listen:
            options = replace(options, connect=tuple(connect), listen=tuple(listen))
        if options.mode is None and mode is not None:
            options = replace(options, mode=mode)
        return options

    def zenoh_config(self) -> zenoh.Config:
        """The Zenoh configuration these options describe."""
        if self.config_path:
            path = Path(self.config_path)
            if not path.is_file():
                raise ConfigError("zenoh-config", self.config_path, "an existing JSON5 file")
            config = zenoh.Config.from_file(str(path))
        else:
            config = zenoh.Config()
            config.insert_json5("mode", json.dumps("peer"))
            config.insert_json5("scouting/multicast/enabled", "false")
            config.insert_json5("scouting/gossip/enabled", "false")
            config.insert_json5("listen/endpoints", "[]")
            config.insert_json5("connect/endpoints", "[]")
        if self.mode is not None:
            config.insert_json5("mode", json.dumps(self.mode))
        if not self.config_path:
            # A client waits up to CLIENT_CONNECT_TIMEOUT for the planner at start-up (it may
            # be started a moment later) instead of failing at once; peers retry forever.
            timeout_ms = int(1000 * CLIENT_CONNECT_TIMEOUT)
            config.insert_json5(
                "connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": timeout_ms})
            )
            config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        return config

    def open(self) -> zenoh.Session:
        """Open a Zenoh session, saying in the log how it joins the network."""
        config = self.zenoh_config()
        log.info("zenoh: %s", describe(config, self))
        return zenoh.open(config)


def describe(config: zenoh.Config, options: ZenohOptions) -> str:
    """Mode, endpoints, scouting, configuration file and namespace, in one line."""

    def value(key: str) -> object:
        try:
            return json.loads(config.get_json(key))
        except Exception:  # a key the configuration does not have
            return None

    source = options.config_path or "built-in"
    return (
        f"mode {value('mode')}, listen {value('listen/endpoints')}, "
        f"connect {value('connect/endpoints')}, multicast scouting "
        f"{'on' if value('scouting/multicast/enabled') else 'off'}, config {source}, "
        f"namespace {options.ns}"
    )


def client_options(options: ZenohOptions) -> ZenohOptions:
    """Defaults of every process but the planner: a client of the planner's endpoint; a process
    given ``--listen`` without ``--mode`` is a peer (a Zenoh client cannot listen)."""
    return options.with_defaults(
        connect=[DEFAULT_ENDPOINT], mode="peer" if options.listen else "client"
    )


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the project's Zenoh options to a command line."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--zenoh-config", metavar="PATH", default="", help="Zenoh JSON5 file")
    group.add_argument(
        "--connect", metavar="ENDPOINT", action="append", default=[], help="repeatable"
    )
    group.add_argument(
        "--listen", metavar="ENDPOINT", action="append", default=[], help="repeatable"
    )
    group.add_argument("--mode", choices=("peer", "client", "router"), default=None)
    group.add_argument("--ns", metavar="NAMESPACE", default=None, help="topic namespace")


def zenoh_options_from_args(
    args: argparse.Namespace, base: ZenohOptions | None = None
) -> ZenohOptions:
    """Options from :func:`add_zenoh_arguments`' arguments over ``base`` (e.g. from a file)."""
    base = base if base is not None else ZenohOptions()
    return ZenohOptions(
        config_path=args.zenoh_config or base.config_path,
        connect=tuple(args.connect) or base.connect,
        listen=tuple(args.listen) or base.listen,
        mode=args.mode or base.mode,
        ns=args.ns or base.ns,
    )
