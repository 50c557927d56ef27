"""What the UR bridge may do with the controller, cycle by cycle: the bridge's state machine.

One-way and pure: ``step(reading, command, now) -> SupervisorDecision``; the bridge only reads
the controller, steps, acts on the decision (servo to a target, stop, or nothing) and publishes
the status the decision carries. No I/O here, so every rule is tested without a robot.

States (:class:`aapf_service.protocol.RobotSideState`):

- ``connecting``: no reading from the controller yet.
- ``ready``: the controller runs in a normal (or reduced) safety mode and the arm is not
  commanded. Servoing starts only on a fresh command that starts within ``resume_tolerance``
  of the measured position and lies inside the joint limits: commands sent while nobody
  followed them are never jumped to.
- ``servoing``: every cycle the newest command's position goes to the controller (servoJ).
  A command steps from the previous one by at most a period at the speed limit; one the
  planner sent after resynchronising with the measured robot (``resync``: re-seeded from
  where the arm is, e.g. after the controller slowed it in reduced mode) steps that far from
  the measured position instead. A command that is late (no newer one a planner period
  after it arrived) is not held: the arm goes on along the stop that came with it (the
  planner verified that stop against every obstacle and the arm itself, ``docs/safety.md``),
  and back onto the commands when the next one comes.
- ``stopping``: the command stream went stale: the arm follows the last command's stop to its
  end (servoJ along it), or, without one or when the arm is not on it, the controller
  decelerates it (servoStop); a command that jumped, left the joint limits or ran away from the
  measured position: servoStop. Then, at rest, ``ready``. Never "keep the last command".
- ``error``: the connection is gone, the robot is not running, or the controller stopped the
  arm itself (protective stop, emergency stop, ...): stop, and back to ``ready`` only when the
  controller is running normally again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import JointCommand, RobotSideState, RobotStatus
from robot_bridge.command_rules import FollowedCommand, JumpRule, limits_problem
from robot_bridge.command_stop import PlannedStop
from robot_bridge.inbox import Received
from robot_bridge.ur_rtde import ControllerState

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6
SERVING_SAFETY_MODES = ("normal", "reduced")
"""Safety modes in which the controller accepts motion (reduced: it slows the arm itself)."""


class Action(StrEnum):
    """What the bridge does with the controller this cycle."""

    NONE = "none"
    SERVO = "servo"
    STOP = "stop"


@dataclass(frozen=True)
class SupervisorParams:
    """The bridge's rules.

    Attributes:
        lower_limits, upper_limits: Joint limits no command may leave [rad] (the URDF's:
            :func:`aapf_service.kinematics.urdf_joint_limits`).
        period: The controller's cycle [s] (0.008 CB3, 0.002 e-series).
        command_timeout: A command that arrived longer ago than this is stale [s].
        max_velocity: Joint speed limit a command stream may ask for [rad/s]; successive
            command positions further apart than this allows are a jump.
        jump_margin: Slack on that limit for clock jitter between commands (a factor >= 1).
        resume_tolerance: Servoing starts only on a command this close to the measured
            position, every joint [rad].
        tracking_tolerance: While servoing, a command further than this from the measured
            position means the arm is not following: stop [rad].
        stop_tracking_tolerance: A command's stop is followed while the measured position
            stays this close to it; further, servoStop [rad].
        rest_speed: Below this joint speed (every joint) a stopping arm is at rest [rad/s].
        dry_run: Never command motion (readings and the status only).
    """

    lower_limits: tuple[float, ...]
    upper_limits: tuple[float, ...]
    period: float = 0.008
    command_timeout: float = 0.1
    max_velocity: tuple[float, ...] = (1.0,) * N_JOINTS
    jump_margin: float = 1.5
    resume_tolerance: float = 0.01
    tracking_tolerance: float = 0.25
    stop_tracking_tolerance: float = 0.05
    rest_speed: float = 0.005
    dry_run: bool = True

    def __post_init__(self) -> None:
        for name in (
            "period",
            "command_timeout",
            "resume_tolerance",
            "tracking_tolerance",
            "stop_tracking_tolerance",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"bridge.{name}", value, "a finite value > 0")
        if not (math.isfinite(self.rest_speed) and self.rest_speed > 0.0):
            raise ConfigError("bridge.rest_speed", self.rest_speed, "a finite value > 0 rad/s")
        if not (math.isfinite(self.jump_margin) and self.jump_margin >= 1.0):
            raise ConfigError("bridge.jump_margin", self.jump_margin, "a factor >= 1")
        for name in ("max_velocity", "lower_limits", "upper_limits"):
            values = getattr(self, name)
            if len(values) != N_JOINTS or not all(math.isfinite(v) for v in values):
                raise ConfigError(f"bridge.{name}", values, f"{N_JOINTS} finite values")
        if not all(v > 0.0 for v in self.max_velocity):
            raise ConfigError("bridge.max_velocity", self.max_velocity, "values > 0 rad/s")
        if not all(lo < hi for lo, hi in zip(self.lower_limits, self.upper_limits, strict=True)):
            raise ConfigError("bridge.lower_limits", self.lower_limits, "below upper_limits")


@dataclass(frozen=True, eq=False)
class SupervisorDecision:
    """What to do this cycle.

    Attributes:
        action: Servo to ``target``, stop (smooth deceleration), or nothing.
        target: Joint positions to servo to [rad] (``SERVO`` only).
        status: The status to publish.
    """

    action: Action
    target: FloatArray | None
    status: RobotStatus


class BridgeSupervisor:
    """The bridge's state machine (see the module's docstring)."""

    def __init__(self, params: SupervisorParams) -> None:
        self.params = params
        self.state = RobotSideState.CONNECTING
        self.reason = "waiting for the controller"
        self.refused = 0
        self._lower = np.array(params.lower_limits)
        self._upper = np.array(params.upper_limits)
        self._jumps = JumpRule(params.max_velocity, params.jump_margin, params.period)
        self._last_seq = -1
        self._previous: FollowedCommand | None = None
        """The newest command servoed to since servoing began (``None``: none yet)."""
        self._modes = ("", "")
        self._refused_seq = -1
        self._now = 0.0
        self._planned: tuple[int, PlannedStop] | None = None
        self._following: tuple[float, PlannedStop] | None = None  # arrival, the stop

    def step(
        self, reading: ControllerState | None, received: Received | None, now: float
    ) -> SupervisorDecision:
        """One cycle: the controller's reading (``None``: no connection) and the newest
        command received so far (``None``: none yet), at ``now`` [s]."""
        self._now = now
        if reading is None:
            if self.state == RobotSideState.CONNECTING:
                return self._decide(Action.NONE)
            return self._fault("no connection to the controller")
        self._modes = (reading.robot_mode, reading.safety_mode)
        problem = self._controller_problem(reading)
        if problem:
            return self._fault(problem)
        if self.state in (RobotSideState.CONNECTING, RobotSideState.ERROR):
            self._enter(RobotSideState.READY, "")
        fresh = self._fresh(received, now)
        target = np.array(fresh.position, dtype=np.float64) if fresh is not None else None
        if self.state == RobotSideState.STOPPING:
            at_rest = float(np.max(np.abs(reading.velocity))) < self.params.rest_speed
            if self._following is not None:
                arrived, following = self._following
                expected = following.at(now - arrived).position
                gap = float(np.max(np.abs(expected - reading.position)))
                if gap > self.params.stop_tracking_tolerance:
                    self._following = None
                    self.reason += f"; the arm {gap:.4f} rad off the planner's stop: servoStop"
                    return self._decide(Action.STOP)
                # ready once the stop's end was sent a cycle ago and the arm is at rest
                if not (following.ended(now - arrived - self.params.period) and at_rest):
                    return self._decide(Action.SERVO, expected)
                self._following = None
                self._enter(RobotSideState.READY, f"at rest after: {self.reason}")
            elif at_rest:
                self._enter(RobotSideState.READY, f"at rest after: {self.reason}")
            else:
                return self._decide(Action.STOP)
        if self.params.dry_run:
            return self._decide(Action.NONE)
        if self.state == RobotSideState.READY:
            if fresh is None or target is None:
                return self._decide(Action.NONE)
            problem = self._limits_problem(target) or self._start_problem(target, reading)
            if problem:
                if fresh.seq != self._refused_seq:  # each command counts once
                    self._refused_seq = fresh.seq
                    self.refused += 1
                self.reason = f"command not followed: {problem}"
                return self._decide(Action.NONE)
            self._enter(RobotSideState.SERVOING, "")
            return self._servo(fresh, target)
        # servoing
        if fresh is None or target is None:
            age = now - received.arrived if received is not None else math.inf
            reason = f"no fresh command for {age:.3f} s"
            last_stop = self._stop_of(received.command) if received is not None else None
            if last_stop is None or received is None:
                return self._stop_for(reason)
            self._enter(RobotSideState.STOPPING, f"{reason}: following the planner's stop")
            self._following = (received.arrived, last_stop)
            return self._decide(Action.SERVO, last_stop.at(now - received.arrived).position)
        problem = (
            self._limits_problem(target)
            or self._jump_problem(fresh, target, reading)
            or self._tracking_problem(target, reading)
        )
        if problem:
            self._refused_seq = fresh.seq
            self.refused += 1
            return self._stop_for(problem)
        assert received is not None
        late = now - received.arrived
        period = fresh.period if fresh.period is not None else self.params.period
        late_stop = self._stop_of(fresh) if late >= period else None
        if late_stop is not None:  # no newer command in time: on along its stop, not held
            return self._servo(fresh, target, late_stop.at(late).position)
        return self._servo(fresh, target)

    def fail(
        self, reason: str, now: float, reading: ControllerState | None = None
    ) -> SupervisorDecision:
        """Something outside the rules went wrong this cycle (the controller refused a call):
        ``error`` with ``reason``, and a stop. ``reading``: the controller read again after
        the failure; when it shows that the controller stopped the arm itself (a protective
        stop between the cycle's reading and the call), that is the error's reason."""
        self._now = now
        if reading is not None:
            self._modes = (reading.robot_mode, reading.safety_mode)
            reason = self._controller_problem(reading) or reason
        self._enter(RobotSideState.ERROR, reason)
        return self._decide(Action.STOP)

    def lost(
        self, what: str, now: float, reading: ControllerState | None = None
    ) -> SupervisorDecision:
        """No connection to ``what`` (one of the controller's interfaces) this cycle:
        ``error``, and nothing can be sent. ``reading``: the controller's modes, when its
        readings still arrive."""
        self._now = now
        if reading is not None:
            self._modes = (reading.robot_mode, reading.safety_mode)
        return self._fault(f"no connection to {what}")

    @staticmethod
    def _controller_problem(reading: ControllerState) -> str:
        """Why the controller cannot be servoed now, in words (``""``: it can)."""
        if reading.robot_mode != "running":
            return f"the robot is not running (robot mode: {reading.robot_mode})"
        if reading.safety_mode not in SERVING_SAFETY_MODES:
            return f"the controller stopped the arm: {reading.safety_mode}"
        return ""

    # -- rules -------------------------------------------------------------------------------
    def _fresh(self, received: Received | None, now: float) -> JointCommand | None:
        """The newest command if it arrived within the timeout (else ``None``)."""
        if received is None or now - received.arrived > self.params.command_timeout:
            return None
        return received.command

    def _limits_problem(self, q: FloatArray) -> str:
        return limits_problem(q, self._lower, self._upper)

    @staticmethod
    def _gap(target: FloatArray, reading: ControllerState) -> float:
        """Largest joint distance from the command's target to the measured position [rad]."""
        return float(np.max(np.abs(target - reading.position)))

    def _start_problem(self, target: FloatArray, reading: ControllerState) -> str:
        gap = self._gap(target, reading)
        if gap > self.params.resume_tolerance:
            return (
                f"it starts {gap:.4f} rad from the measured position "
                f"(at most {self.params.resume_tolerance} rad to start servoing)"
            )
        return ""

    def _jump_problem(
        self, command: JointCommand, target: FloatArray, reading: ControllerState
    ) -> str:
        """Why ``command`` (to ``target`` [rad]) steps too far (the robot sides' one rule:
        :class:`robot_bridge.command_rules.JumpRule`)."""
        if self._previous is None:
            return ""
        return self._jumps.problem(command, target, self._previous, reading.position)

    def _tracking_problem(self, target: FloatArray, reading: ControllerState) -> str:
        gap = self._gap(target, reading)
        if gap > self.params.tracking_tolerance:
            return (
                f"the arm is {gap:.4f} rad from the command "
                f"(more than {self.params.tracking_tolerance} rad: not following)"
            )
        return ""

    # -- transitions ---------------------------------------------------------------------------
    def _stop_of(self, command: JointCommand) -> PlannedStop | None:
        """The stop that came with ``command`` (planned once per command), if any."""
        if command.stop is None:
            return None
        if self._planned is None or self._planned[0] != command.seq:
            self._planned = (command.seq, PlannedStop(command.stop))
        return self._planned[1]

    def _servo(
        self, command: JointCommand, target: FloatArray, along: FloatArray | None = None
    ) -> SupervisorDecision:
        """Servo on ``command`` (to ``target``, or to ``along`` its stop when it is late)."""
        if command.seq != self._last_seq:
            self._last_seq = command.seq
            self._previous = FollowedCommand(command.seq, target, command.stamp)
        return self._decide(Action.SERVO, target if along is None else along)

    def _stop_for(self, reason: str) -> SupervisorDecision:
        self._enter(RobotSideState.STOPPING, reason)
        return self._decide(Action.STOP)

    def _fault(self, reason: str) -> SupervisorDecision:
        was_moving = self.state in (RobotSideState.SERVOING, RobotSideState.STOPPING)
        self._enter(RobotSideState.ERROR, reason)
        return self._decide(Action.STOP if was_moving else Action.NONE)

    def _enter(self, state: RobotSideState, reason: str) -> None:
        if state != self.state:
            self._previous = None
            self._following = None
        self.state, self.reason = state, reason

    def _decide(self, action: Action, target: FloatArray | None = None) -> SupervisorDecision:
        status = RobotStatus(
            stamp=self._now,
            state=self.state.value,
            reason=self.reason,
            robot_mode=self._modes[0],
            safety_mode=self._modes[1],
            dry_run=self.params.dry_run,
            refused=self.refused,
        )
        return SupervisorDecision(action, target, status)
