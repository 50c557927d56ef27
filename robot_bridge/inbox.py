"""The newest joint command off the wire, for either robot side (the UR bridge, the sim).

The Zenoh subscriber is a latest-value channel (``RingChannel(1)``): only the newest command
matters. Each cycle takes it once, decodes it and stamps its arrival on the robot side's
clock; a malformed one is counted and logged, and the last good one stays. The cycle itself
(``BridgeLoop.cycle``, ``RobotNode.cycle``) gets the result and never touches the wire.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import zenoh

from aapf_service.protocol import JointCommand, ProtocolError, decode_joint_command

log = logging.getLogger("robot_bridge")


@dataclass(frozen=True, eq=False)
class Received:
    """The newest joint command and when it arrived [s, the robot side's clock]."""

    command: JointCommand
    arrived: float


class CommandInbox:
    """The newest joint command on ``key``, decoded once per cycle (:meth:`take`)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self.received: Received | None = None
        """The newest good command (``None``: none yet)."""
        self.rejected = 0
        """Malformed commands, counted (each logged)."""

    def take(self, now: float) -> Received | None:
        """The newest good command, a new one stamped as arrived at ``now`` [s]."""
        sample = self._subscriber.try_recv()
        if sample is not None:
            try:
                command = decode_joint_command(str(sample.key_expr), sample.payload.to_bytes())
            except ProtocolError as error:
                self.rejected += 1
                log.warning("rejected: %s", error)
            else:
                self.received = Received(command, now)
        return self.received
