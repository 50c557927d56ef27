"""The robot side of the wire contract, shared by the simulated and the real robot.

At the robot rate the node publishes ``{ns}/joint_states``, takes the newest
``{ns}/joint_command`` (a ``RingChannel(1)``: only the latest matters), and applies it if it is
fresh. A command older than ``command_timeout`` (from its arrival) is not applied: the node
brings the arm to a smooth stop on its own, jerk-limited from the last commanded state, and
holds. It declares ``{ns}/alive/robot``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from aapf_service.errors import ConfigError
from aapf_service.processes import Stoppable
from aapf_service.protocol import (
    JointState,
    Keys,
    ProtocolError,
    decode_joint_command,
    encode_joint_state,
)
from aapf_service.rate import Rate
from aapf_service.smoothing import MotionLimits, MotionSmoother
from robot_bridge.backend import RobotBackend

log = logging.getLogger("robot_bridge")
OFFSET_CREEP = 1e-3
"""How fast the estimated planner-to-robot clock offset may grow, per command, in periods."""


@dataclass(frozen=True)
class NodeParams:
    """The robot node.

    Attributes:
        rate: Joint state and control rate [Hz] (125: CB3, 500: e-series).
        command_period: Period of the planner's commands [s]: a command is due this long after
            its stamp (on the planner's clock, mapped to the robot's by the smallest arrival
            delay seen), so that jitter in their arrival does not jerk the arm.
        command_timeout: A command older than this (since it arrived) is not applied [s].
        stop_limits: Limits of the node's own smooth stop.
        max_catch_up: A simulator that fell behind wall-clock time (its process was paused)
            steps up to this much robot time in one cycle [s]: a real arm keeps moving while
            our process pauses, so dropping that time would leave the simulated arm behind its
            commands.
    """

    rate: float = 125.0
    command_period: float = 0.008
    command_timeout: float = 0.1
    stop_limits: MotionLimits = field(default_factory=MotionLimits)
    max_catch_up: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 1.0 <= self.rate <= 1000.0):
            raise ConfigError("robot.rate", self.rate, "a rate in [1, 1000] Hz")
        if not (math.isfinite(self.command_period) and 0.0 < self.command_period <= 1.0):
            raise ConfigError("robot.command_period", self.command_period, "a period in (0, 1] s")
        if not (math.isfinite(self.command_timeout) and self.command_timeout > 0.0):
            raise ConfigError("robot.command_timeout", self.command_timeout, "> 0 s")
        if not (math.isfinite(self.max_catch_up) and self.max_catch_up > 0.0):
            raise ConfigError("robot.max_catch_up", self.max_catch_up, "> 0 s")


class RobotNode:
    """Runs a :class:`RobotBackend` on the wire contract."""

    def __init__(
        self,
        backend: RobotBackend,
        session: zenoh.Session,
        keys: Keys,
        params: NodeParams,
        lower: np.ndarray,
        upper: np.ndarray,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.backend = backend
        self.keys = keys
        self.params = params
        self._clock = clock
        self._commands = session.declare_subscriber(
            keys.joint_command, zenoh.handlers.RingChannel(1)
        )
        self._states = session.declare_publisher(keys.joint_states, express=True)
        self._token = session.liveliness().declare_token(keys.alive_robot)
        self._stopper = MotionSmoother(params.stop_limits, 1.0 / params.rate, lower, upper)
        self._last_command: tuple[float, np.ndarray, np.ndarray] | None = None
        self._stopping = False
        self._new_command = False
        self._offset: float | None = None
        self._due = 0.0
        self.rejected = 0
        self.seq = 0
        self._start: float | None = None
        self._robot_time = 0.0

    def _take_command(self, now: float) -> None:
        self._new_command = False
        sample = self._commands.try_recv()
        if sample is None:
            return
        try:
            command = decode_joint_command(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError as error:
            self.rejected += 1
            log.warning("rejected: %s", error)
            return
        self._last_command = (now, np.array(command.position), np.array(command.velocity))
        self._new_command = True
        # A command is due one period after the planner's tick that made it (its stamp, on the
        # planner's clock). The offset between the clocks is the smallest arrival delay seen,
        # allowed to creep up slowly (clock drift) and reset when it jumps (a new planner).
        period = self.params.command_period
        delay = now - command.stamp
        if self._offset is None or abs(delay - self._offset) > 10 * period:
            self._offset = delay
        else:
            self._offset = min(self._offset + OFFSET_CREEP * period, delay)
        self._due = command.stamp + self._offset + period

    def cycle(self) -> None:
        """One control cycle: publish the state, apply or stop, let one period pass."""
        now = self._clock()
        position, velocity = self.backend.read()
        self.seq += 1
        self._states.put(
            encode_joint_state(JointState(now, self.seq, tuple(position), tuple(velocity)))
        )
        self._take_command(now)
        fresh = (
            self._last_command is not None
            and now - self._last_command[0] <= self.params.command_timeout
        )
        if fresh:
            assert self._last_command is not None
            if self._new_command or self._stopping:
                # Each command once: between commands the backend follows the last one on.
                _, target, target_velocity = self._last_command
                self.backend.command(target, target_velocity, self._due - now)
            self._stopping = False
        else:
            if not self._stopping:
                # Stop from where the arm is and how it moves now: no jump back to the last
                # command, which it has followed on since.
                self._stopper.reset(position, velocity)
                self._stopping = True
                if self._last_command is not None:
                    log.warning("no fresh joint command: stopping smoothly and holding")
            state = self._stopper.stop()
            self.backend.command(state.position, state.velocity, 1.0 / self.params.rate)
        # Robot time keeps up with wall-clock time: after a late cycle a simulator steps the
        # time that really passed (bounded), so the commands, which come in real time, are
        # not followed by an arm running slow motion.
        period = 1.0 / self.params.rate
        if self._start is None:
            self._start = now
        behind = (now - self._start + period) - self._robot_time
        duration = min(max(behind, 0.0), max(self.params.max_catch_up, period))
        self._robot_time += duration
        self.backend.advance(duration)

    def run(self, stop: Stoppable) -> None:
        """Cycle at the robot rate until ``stop`` is set; then bring the arm to rest."""
        rate = Rate(1.0 / self.params.rate, self._clock)
        log.info("robot node running at %.0f Hz on namespace %s", self.params.rate, self.keys.ns)
        while not stop.is_set():
            self.cycle()
            rate.sleep()
        self._token.undeclare()
