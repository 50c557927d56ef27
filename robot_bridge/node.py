"""The robot side of the wire contract, shared by the simulated and the real robot.

At the robot rate the node publishes ``{ns}/joint_states``, takes the newest
``{ns}/joint_command`` (a ``RingChannel(1)``: only the latest matters), and applies it when it
is due. When the next command is late, the arm follows the stop that came with the last one
(``JointCommand.stop``: the stop the planner verified against every obstacle and the arm
itself) from that command's due time on, so a planner that pauses or dies leaves the arm on a
checked path; a command that comes again takes over. Without such a stop, or when the arm is
not where the stop says (it did not track), the node stops the arm from its measured state
with its own limits once no command came for ``command_timeout``. Then it holds. A
simulator whose process was paused steps the time it missed by these same rules, period by
period. It declares ``{ns}/alive/robot``. A command the UR bridge would refuse (a joint
outside its limits, a step faster than the speed limit: :mod:`robot_bridge.command_rules`) is
not followed here either, so a planner the real robot would stop fails its tests on the sim.

``RobotNode.cycle(received, now) -> NodeOutput`` is one-way, as the bridge's
``BridgeLoop.cycle``: it gets the newest command already decoded
(:class:`robot_bridge.inbox.CommandInbox`, the same inbox the bridge takes its commands from)
and returns the joint state and the status to publish; :class:`NodeRunner` does the wire.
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
from aapf_service.protocol import (
    JointCommand,
    JointState,
    Keys,
    RobotSideState,
    RobotStatus,
    encode_joint_state,
)
from aapf_service.smoothing import (
    MotionLimits,
    MotionSmoother,
)
from robot_bridge.backend import RobotBackend
from robot_bridge.command_rules import FollowedCommand, JumpRule, limits_problem
from robot_bridge.command_stop import PlannedStop
from robot_bridge.inbox import CommandInbox, Received
from robot_bridge.status import StatusPublisher

log = logging.getLogger("robot_bridge")
OFFSET_CREEP = 1e-3
"""How fast the estimated planner-to-robot clock offset may grow, per command, in periods."""


@dataclass(frozen=True)
class NodeParams:
    """The robot node.

    Attributes:
        rate: Joint state and control rate [Hz] (125: CB3, 500: e-series).
        command_period: Period of the planner's commands [s] when a command does not carry
            its own (``JointCommand.period``; the planner's always do): a command is due this
            long after its stamp (on the planner's clock, mapped to the robot's by the smallest
            arrival delay seen), so that jitter in their arrival does not jerk the arm.
        command_timeout: A command older than this (since it arrived) is not applied [s].
        stop_limits: Limits of the node's own smooth stop (from the measured state).
        stop_tracking_tolerance: The command's stop is followed while the measured positions
            stay this close to it [rad]; further, the node stops from the measured state. A
            command further than this from the measured positions is not followed.
        resume_tolerance: After a silence (or before the first command), a command is
            followed only if it was computed from a joint state published since the silence
            began (its ``state_seq``) or starts this close to the measured position [rad]:
            commands a planner sent while it could not hear the robot (from where it believed
            the arm to be) are not jumped to when the link comes back.
        max_catch_up: A simulator that fell behind wall-clock time (its process was paused)
            steps up to this much robot time in one cycle [s]: a real arm keeps moving while
            our process pauses, so dropping that time would leave the simulated arm behind its
            commands.
        rest_speed: Below this joint speed (every joint) a stopped arm is at rest: its status
            goes from ``stopping`` to ``ready`` [rad/s].
        max_velocity: Joint speed limit a command stream may ask for [rad/s]: a command that
            steps further from the previous one than this allows is not followed (the UR
            bridge's rule, :class:`robot_bridge.command_rules.JumpRule`).
        jump_margin: Slack on that limit for clock jitter between commands (a factor >= 1).
    """

    rate: float = 125.0
    command_period: float = 0.008
    command_timeout: float = 0.1
    stop_limits: MotionLimits = field(default_factory=MotionLimits)
    stop_tracking_tolerance: float = 0.05
    resume_tolerance: float = 0.01
    max_catch_up: float = 0.25
    rest_speed: float = 0.005
    max_velocity: tuple[float, ...] = (1.0,) * 6
    jump_margin: float = 1.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 1.0 <= self.rate <= 1000.0):
            raise ConfigError("robot.rate", self.rate, "a rate in [1, 1000] Hz")
        if not (math.isfinite(self.command_period) and 0.0 < self.command_period <= 1.0):
            raise ConfigError("robot.command_period", self.command_period, "a period in (0, 1] s")
        if not (math.isfinite(self.command_timeout) and self.command_timeout > 0.0):
            raise ConfigError("robot.command_timeout", self.command_timeout, "> 0 s")
        if not (math.isfinite(self.stop_tracking_tolerance) and self.stop_tracking_tolerance > 0.0):
            raise ConfigError(
                "robot.stop_tracking_tolerance", self.stop_tracking_tolerance, "> 0 rad"
            )
        if not (math.isfinite(self.resume_tolerance) and self.resume_tolerance > 0.0):
            raise ConfigError("robot.resume_tolerance", self.resume_tolerance, "> 0 rad")
        if not (math.isfinite(self.max_catch_up) and self.max_catch_up > 0.0):
            raise ConfigError("robot.max_catch_up", self.max_catch_up, "> 0 s")
        if not (math.isfinite(self.rest_speed) and self.rest_speed > 0.0):
            raise ConfigError("robot.rest_speed", self.rest_speed, "> 0 rad/s")
        JumpRule(self.max_velocity, self.jump_margin, 1.0 / self.rate)  # checks them


@dataclass(frozen=True, eq=False)
class NodeOutput:
    """What one cycle produced: the measured joint state and the node's status to publish."""

    joint_state: JointState
    status: RobotStatus


class RobotNode:
    """Runs a :class:`RobotBackend` by the robot side's rules, one :meth:`cycle` a robot
    period (:class:`NodeRunner` keeps it on the wire)."""

    def __init__(
        self,
        backend: RobotBackend,
        params: NodeParams,
        lower: np.ndarray,
        upper: np.ndarray,
    ) -> None:
        self.backend = backend
        self.params = params
        self._taken: Received | None = None
        """The newest command :meth:`cycle` was given (a new one is taken once)."""
        self._stopper = MotionSmoother(params.stop_limits, 1.0 / params.rate, lower, upper)
        self._lower = np.asarray(lower, dtype=np.float64)
        self._upper = np.asarray(upper, dtype=np.float64)
        self._jumps = JumpRule(params.max_velocity, params.jump_margin, 1.0 / params.rate)
        self._previous: FollowedCommand | None = None
        """The newest command followed (a jump is judged from it until a silence)."""
        self.reason = "waiting for a command"
        """Why the node is in its mode, in words (its ``{ns}/robot_status``)."""
        self._last_command: tuple[float, np.ndarray, np.ndarray] | None = None
        """Arrival time [s], position [rad] and velocity [rad/s] of the newest command."""
        self._command_stop: PlannedStop | None = None
        self.mode = "waiting"
        """``waiting`` (no command yet), ``following`` (commands), ``command_stop`` (the last
        command's stop), ``own_stop`` (stopping from the measured state)."""
        self._new_command = False
        self._told_stale = False
        self._stale_seq = 0
        """``seq`` of the joint state published when the command stream was last found stale."""
        self._told_refusing: set[str] = set()  # the refusal rules said since last accepting
        self._followed = False
        """Whether any command has been followed yet."""
        self.refused = 0
        """Commands not followed on resuming (computed before the silence, far from the arm)."""
        self._offset: float | None = None
        self._due = 0.0
        self.seq = 0
        self._start: float | None = None
        self._robot_time = 0.0

    def _take_command(self, received: Received | None, position: np.ndarray) -> None:
        """Take ``received`` if it is new (the arm measured at ``position`` [rad]): follow it
        from its arrival by the node's rules, or refuse it."""
        self._new_command = False
        if received is None or received is self._taken:
            return
        self._taken = received
        command, arrived = received.command, received.arrived
        target = np.array(command.position)
        problem = limits_problem(target, self._lower, self._upper)
        if not self._accepts("limits", not problem, "not following a command: %s", problem):
            return
        if (not self._followed or self._told_stale) and not self._resumes(
            command, target, position
        ):
            return
        if not self._near_enough(target, position):
            return
        previous = None if self._told_stale else self._previous  # nothing to continue
        problem = self._jumps.problem(command, target, previous, position)
        if not self._accepts("jump", not problem, "not following a command: %s", problem):
            return
        self._previous = FollowedCommand(command.seq, target, command.stamp)
        self._last_command = (arrived, target, np.array(command.velocity))
        self._command_stop = PlannedStop(command.stop) if command.stop is not None else None
        self._new_command = True
        # A command is due one period after the planner's tick that made it (its stamp, on the
        # planner's clock), the period the planner says it runs at (else the configured one).
        # The offset between the clocks is the smallest arrival delay seen, allowed to creep up
        # slowly (clock drift) and reset when it jumps (a new planner).
        period = command.period if command.period is not None else self.params.command_period
        delay = arrived - command.stamp
        if self._offset is None or abs(delay - self._offset) > 10 * period:
            self._offset = delay
        else:
            self._offset = min(self._offset + OFFSET_CREEP * period, delay)
        self._due = command.stamp + self._offset + period

    def _resumes(self, command: JointCommand, target: np.ndarray, position: np.ndarray) -> bool:
        """Whether ``command`` (to ``target`` [rad]) may end a silence (or be the first):
        computed from a joint state published since the silence began, or starting within
        ``resume_tolerance`` of the measured ``position`` [rad]. Otherwise it is counted, said
        once, and not followed."""
        jump = float(np.max(np.abs(target - position)))
        since_silence = self._followed and command.state_seq > self._stale_seq
        return self._accepts(
            "resume",
            since_silence or jump <= self.params.resume_tolerance,
            "not following a command %.3f rad from the arm, computed from joint state %d "
            "(before the silence at %d): waiting for one from where the arm is",
            jump,
            command.state_seq,
            self._stale_seq,
        )

    def _near_enough(self, target: np.ndarray, position: np.ndarray) -> bool:
        """Whether a command to ``target`` [rad] may be followed from the measured ``position``:
        not further than ``stop_tracking_tolerance`` on any joint. A command further away was
        computed for an arm elsewhere (the planner has not yet seen where the arm went), and
        driving there takes a path nobody checked; the node goes on as if it had not come
        (along the last command's stop, or its own), until the planner's commands start from
        where the arm is. Counted in ``refused``, said once."""
        jump = float(np.max(np.abs(target - position)))
        return self._accepts(
            "far",
            jump <= self.params.stop_tracking_tolerance,
            "not following a command %.3f rad from the arm (more than %.3f): waiting for one "
            "from where the arm is",
            jump,
            self.params.stop_tracking_tolerance,
        )

    def _accepts(self, rule: str, accepted: bool, warning: str, *args: object) -> bool:
        """``accepted``, counting a refusal in ``refused`` and saying ``warning`` once until
        ``rule`` accepts again."""
        if accepted:
            self._told_refusing.discard(rule)
            return True
        self.refused += 1
        self.reason = "command not followed: " + warning % args
        if rule not in self._told_refusing:
            self._told_refusing.add(rule)
            log.warning(warning, *args)
        return False

    def _follow_command_stop(self, now: float, position: np.ndarray) -> bool:
        """Between commands, past the last one's due time: command its stop one period on.
        ``False`` if there is none or the arm is not on it."""
        stop = self._command_stop
        if stop is None:
            return False
        period = 1.0 / self.params.rate
        expected = stop.at(max(now - self._due, 0.0)).position
        off = float(np.max(np.abs(expected - position)))
        if off > self.params.stop_tracking_tolerance:
            log.warning(
                "arm %.3f rad off the command's stop (tolerance %.3f): stopping from measured",
                off,
                self.params.stop_tracking_tolerance,
            )
            return False
        target = stop.at(now + period - self._due)
        self.backend.command(target.position, target.velocity, period)
        self.mode = "command_stop"
        return True

    def cycle(self, received: Received | None, now: float) -> NodeOutput:
        """One control cycle at ``now`` [s] with the newest command received so far: let the
        time the process missed pass, measure, apply the newest command or stop. The joint
        state returned is the one measured before the command; then :meth:`advance`."""
        if self._start is None:
            self._start = now
        self._catch_up(now)
        position, velocity = self.backend.read()
        self.seq += 1
        state = JointState(now, self.seq, tuple(position.tolist()), tuple(velocity.tolist()))
        self._take_command(received, position)
        self._steer(now, position, velocity)
        return NodeOutput(state, self.status(now, velocity))

    def advance(self) -> None:
        """Let the cycle's period pass on the backend (a simulator steps it; separate from
        :meth:`cycle` so that its state is published before the physics steps)."""
        self._robot_time += 1.0 / self.params.rate
        self.backend.advance(1.0 / self.params.rate)

    def status(self, now: float, velocity: np.ndarray) -> RobotStatus:
        """The node's state in the bridge's words (``{ns}/robot_status``): ``servoing`` while
        it follows commands, ``stopping`` along a stop, ``ready`` waiting or at rest; a
        simulator's controller always runs in its normal safety mode."""
        if self.mode == "following":
            state = RobotSideState.SERVOING
        elif self.mode == "waiting" or float(np.max(np.abs(velocity))) < self.params.rest_speed:
            state = RobotSideState.READY
        else:
            state = RobotSideState.STOPPING
        reason = "" if state == RobotSideState.SERVOING and not self._told_refusing else self.reason
        if state == RobotSideState.READY and self.mode != "waiting":
            reason = f"at rest after: {reason}"
        return RobotStatus(now, state.value, reason, "running", "normal", False, self.refused)

    def _catch_up(self, now: float) -> None:
        """Robot time keeps up with wall-clock time: after a late cycle (the process was
        paused) a simulator steps the time that really passed, up to ``max_catch_up`` a cycle,
        so the commands, which come in real time, are not followed by an arm running slow
        motion. It steps it period by period as the node would have run them, on what it had
        before the pause: on to the last command, then along that command's stop. (Stepping
        the whole time on the last command would carry the arm on along its velocity, a
        motion nobody verified: it left the arm 0.05-0.15 rad off the planner's stop in
        loaded test runs, and inside its safety distances.)"""
        assert self._start is not None
        period = 1.0 / self.params.rate
        behind = (now - self._start) - self._robot_time
        steps = min(int(behind / period + 1e-6), int(self.params.max_catch_up / period + 1e-6))
        for _ in range(steps):
            then = self._start + self._robot_time
            position, velocity = self.backend.read()
            self._new_command = False
            self._steer(then, position, velocity)
            self._robot_time += period
            self.backend.advance(period)

    def _steer(self, now: float, position: np.ndarray, velocity: np.ndarray) -> None:
        """Command the backend for the period from ``now`` [s]: the new command, the way on to
        the last one, its stop, or the node's own stop from the measured state."""
        period = 1.0 / self.params.rate
        fresh = (
            self._last_command is not None
            and now - self._last_command[0] <= self.params.command_timeout
        )
        if self._new_command:
            assert self._last_command is not None
            if self._told_stale:
                log.info("fresh joint commands: following them again")
            self._told_stale = False
            _, target, target_velocity = self._last_command
            self.backend.command(target, target_velocity, self._due - now)
            self.mode, self._followed = "following", True
            self.reason = ""
        elif self.mode == "following" and now + period <= self._due:
            pass  # the backend is still on its way to the last command
        elif self.mode in ("following", "command_stop") and self._follow_command_stop(
            now, position
        ):
            if not fresh and not self._told_stale:
                self._told_stale, self._stale_seq = True, self.seq
                self.reason = "no fresh joint command: following the planner's stop to rest"
                log.warning(self.reason)
        elif self.mode == "following" and fresh and self._command_stop is None:
            pass  # no stop came with the commands: follow the last one on until the timeout
        else:
            if self.mode != "own_stop":
                # Stop from where the arm is and how it moves now: no jump back to the last
                # command, which it has followed on since.
                self._stopper.reset(position, velocity)
                if self.mode != "waiting":
                    self._told_stale, self._stale_seq = True, self.seq
                    self.reason = "no fresh joint command: stopping smoothly and holding"
                    log.warning(self.reason)
                self.mode = "own_stop"
            state = self._stopper.stop()
            self.backend.command(state.position, state.velocity, period)


class NodeRunner:
    """A :class:`RobotNode` on the wire contract: each :meth:`cycle` takes the newest command
    off ``{ns}/joint_command`` (:class:`CommandInbox`), runs the node's cycle at ``clock()``,
    publishes its joint state and its status, and only then steps the backend's period (the
    planner waits for the state, not for the physics); the ``{ns}/alive/robot`` token is
    declared while it lives. ``clock``: the robot's
    time [s] (tests run it on a clock of their own)."""

    def __init__(
        self,
        node: RobotNode,
        session: zenoh.Session,
        keys: Keys,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.node = node
        self._clock = clock
        self.inbox = CommandInbox(session, keys.joint_command)
        self._states = session.declare_publisher(keys.joint_states, express=True)
        self._status = StatusPublisher(
            session.declare_publisher(keys.robot_status), log_changes=False
        )
        self._token = session.liveliness().declare_token(keys.alive_robot)

    def cycle(self) -> NodeOutput:
        """One cycle of the node, on the wire, then its period on the backend."""
        now = self._clock()
        output = self.node.cycle(self.inbox.take(now), now)
        self._states.put(encode_joint_state(output.joint_state))
        self._status.publish(output.status)
        self.node.advance()
        return output
