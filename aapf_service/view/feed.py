"""What the view hears on the wire: the newest value of every topic of a namespace.

The Zenoh callbacks do no work: joint states, statuses and goals go to ring channels of the
newest samples, obstacle messages to the planner's own :class:`~aapf_service.inbox.ObstacleInbox`
(newest per source, decoded and validated on its worker thread). :meth:`CellFeed.poll` decodes
what arrived since the last call on the view's thread and returns a :class:`CellSnapshot`. A
message that fails validation is counted with its reason and changes nothing: the view keeps
showing the last good data, as the planner does.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from aapf_service.inbox import DecodedSet, ObstacleInbox
from aapf_service.protocol import (
    GoalCancel,
    GoalRequest,
    JointState,
    Keys,
    ProtocolError,
    RobotStatus,
    decode_goal,
    decode_joint_state,
    decode_robot_status,
    decode_status,
)

log = logging.getLogger("aapf_service.view")

GOAL_QUEUE = 8
"""Goal messages kept between two polls (goals and cancels matter in order, unlike states)."""


@dataclass(frozen=True, eq=False)
class CellSnapshot:
    """The newest good data of every topic.

    Attributes:
        joint_state: The newest joint state (``None``: none yet).
        status: The planner's newest status, decoded (``None``: none yet).
        robot_status: The robot side's newest status (``None``: none yet).
        goal: The goal the planner was last sent, by anyone (``None``: none, or cancelled).
        obstacles: Each source's last good set, expired ones included (see
            :meth:`~aapf_service.inbox.DecodedSet.remaining`).
        rejected: Messages the view could not decode since it started.
        last_rejection: Why the last one was refused (``""``: none).
    """

    joint_state: JointState | None = None
    status: dict[str, Any] | None = None
    robot_status: RobotStatus | None = None
    goal: GoalRequest | None = None
    obstacles: dict[str, DecodedSet] = field(default_factory=dict)
    rejected: int = 0
    last_rejection: str = ""


class CellFeed:
    """Subscribes to one namespace's topics; :meth:`poll` gives the newest of each."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        default_gain: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        ring = zenoh.handlers.RingChannel
        self._states = session.declare_subscriber(keys.joint_states, ring(1))
        self._status = session.declare_subscriber(keys.status, ring(1))
        self._robot = session.declare_subscriber(keys.robot_status, ring(1))
        self._goals = session.declare_subscriber(keys.goal, ring(GOAL_QUEUE))
        self._inbox = ObstacleInbox(keys.source_of, default_gain, clock)
        inbox = self._inbox
        self._obstacles = session.declare_subscriber(
            keys.obstacles_all,
            lambda sample: inbox.put(str(sample.key_expr), sample.payload.to_bytes()),
        )
        self._joint_state: JointState | None = None
        self._status_value: dict[str, Any] | None = None
        self._robot_status: RobotStatus | None = None
        self._goal: GoalRequest | None = None
        self._sets: dict[str, DecodedSet] = {}
        self.rejected = 0
        self.last_rejection = ""

    def poll(self) -> CellSnapshot:
        """Decode what arrived since the last call; the newest good data of every topic."""
        sample = self._states.try_recv()
        if sample is not None:
            state = self._decode(decode_joint_state, sample)
            if state is not None:
                self._joint_state = state
        sample = self._status.try_recv()
        if sample is not None:
            self._status_value = self._decode(decode_status, sample) or self._status_value
        sample = self._robot.try_recv()
        if sample is not None:
            self._robot_status = self._decode(decode_robot_status, sample) or self._robot_status
        while (sample := self._goals.try_recv()) is not None:
            goal = self._decode(decode_goal, sample)
            if isinstance(goal, GoalCancel):
                if self._goal is not None and goal.id in (self._goal.id, "*"):
                    self._goal = None
            elif goal is not None:
                self._goal = goal
        for entry in self._inbox.take():
            if isinstance(entry, DecodedSet):
                self._sets[entry.source] = entry
            else:
                self._reject(str(entry.error))
        return CellSnapshot(
            joint_state=self._joint_state,
            status=self._status_value,
            robot_status=self._robot_status,
            goal=self._goal,
            obstacles=dict(self._sets),
            rejected=self.rejected,
            last_rejection=self.last_rejection,
        )

    def _decode(self, decode: Callable[[str, bytes], Any], sample: zenoh.Sample) -> Any:
        try:
            return decode(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError as error:
            self._reject(str(error))
            return None

    def _reject(self, reason: str) -> None:
        if reason != self.last_rejection:
            log.warning("ignored a message: %s", reason)
        self.rejected += 1
        self.last_rejection = reason

    def close(self) -> None:
        """Stop the subscriptions and the decoder thread."""
        for subscriber in (self._states, self._status, self._robot, self._goals, self._obstacles):
            subscriber.undeclare()
        self._inbox.close()
