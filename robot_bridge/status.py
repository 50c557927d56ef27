"""``{ns}/robot_status`` on the wire: at once on every change, else every ``STATUS_PERIOD``.

The real robot's bridge and the simulated robot's node both publish their state this way, in
the same words (:class:`aapf_service.protocol.RobotSideState`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Protocol

from aapf_service.protocol import RobotStatus, encode_robot_status

log = logging.getLogger("robot_bridge")
STATUS_PERIOD = 0.1
"""``{ns}/robot_status`` goes out this often [s], and at once on every change."""


class Publisher(Protocol):
    """What puts a payload on the wire (a Zenoh publisher)."""

    def put(self, payload: bytes) -> None: ...


class StatusPublisher:
    """Publishes a robot side's status: each change (anything but the stamp) at once, else
    every ``period`` [s]; with ``log_changes``, an ``error`` or ``stopping`` is also logged once
    when it starts (the bridge's log; the sim's node logs its own events where they happen)."""

    def __init__(
        self, publisher: Publisher, period: float = STATUS_PERIOD, log_changes: bool = True
    ) -> None:
        self._publisher = publisher
        self._period = period
        self._log_changes = log_changes
        self._last: RobotStatus | None = None
        self._sent = -math.inf

    def publish(self, status: RobotStatus) -> None:
        previous = self._last
        changed = previous is None or replace(previous, stamp=status.stamp) != status
        if changed and self._log_changes and status.state == "error":
            log.error("robot status: error: %s", status.reason)
        elif changed and self._log_changes and status.state == "stopping":
            log.warning("robot status: stopping: %s", status.reason)
        if changed or status.stamp - self._sent >= self._period:
            self._publisher.put(encode_robot_status(status))
            self._last, self._sent = status, status.stamp
