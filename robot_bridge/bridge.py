"""One cycle of the UR bridge: read the controller, let the supervisor decide, act, report.

``BridgeLoop.cycle(received, now) -> BridgeOutput`` is one-way, like the planner's tick: the
process around it only takes the newest command off the wire, calls it once per controller
cycle, and publishes what it returns (the joint state and the status). The controller is
reached through two small interfaces, so the cycle is tested with stand-ins and runs the same
against ur_rtde:

- :class:`Receiver`: the controller's readings (ur_rtde's receive interface,
  :class:`robot_bridge.ur_rtde.URReceiver`);
- :class:`Motion`: servo to a target, stop smoothly, kick the controller's watchdog (ur_rtde's
  control interface: ``servoJ``, ``servoStop``, ``kickWatchdog``). ``None`` in the dry run:
  nothing can move the arm.

An exception from either is never the end of the process: a failed reading counts as no
connection, a failed motion call is an ``error`` with its reason, followed by a stop. While
either connection is down no motion call is made (the controller's watchdog stops the arm);
with only the motion's down, the readings are still reported, and the error says which
connection is missing. A call that fails because a connection went down during it is that lost
connection, not a refusal.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import JointState, RobotSideState, RobotStatus
from robot_bridge.inbox import Received
from robot_bridge.supervisor import Action, BridgeSupervisor
from robot_bridge.ur_rtde import ControllerState

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("robot_bridge")


class Receiver(Protocol):
    """The controller's readings."""

    @property
    def connected(self) -> bool: ...

    def read(self) -> ControllerState:
        """The newest reading."""
        ...


class Motion(Protocol):
    """What moves the arm (joint positions in :data:`aapf_service.JOINT_NAMES` order)."""

    @property
    def connected(self) -> bool:
        """Whether the connection that carries the motion calls is up (ur_rtde's control
        interface is a connection of its own, which can drop while readings still arrive)."""
        ...

    def servo(self, target: FloatArray) -> None:
        """Servo to ``target`` [rad] within this cycle."""
        ...

    def stop(self) -> None:
        """Decelerate the arm smoothly to rest."""
        ...

    def kick(self) -> None:
        """Tell the controller the bridge is alive (its watchdog stops the arm otherwise)."""
        ...


@dataclass(frozen=True, eq=False)
class BridgeOutput:
    """What one cycle produced.

    Attributes:
        joint_state: The measured joint state to publish (``None``: no reading).
        status: The bridge's status.
        action: What was sent to the controller.
    """

    joint_state: JointState | None
    status: RobotStatus
    action: Action


class BridgeLoop:
    """The bridge's cycle (see the module's docstring)."""

    def __init__(
        self, supervisor: BridgeSupervisor, receiver: Receiver, motion: Motion | None
    ) -> None:
        if motion is None and not supervisor.params.dry_run:
            raise ConfigError("bridge.dry_run", False, "a dry run: nothing here can move the arm")
        self.supervisor = supervisor
        self.receiver = receiver
        self.motion = motion
        self.seq = 0
        self._failure = ""

    @property
    def connected(self) -> bool:
        """Both connections up: the readings' and (unless a dry run) the motion's."""
        return self._receiving() and self._controlling()

    def cycle(self, received: Received | None, now: float) -> BridgeOutput:
        """One controller cycle at ``now`` [s] with the newest command received so far."""
        receiving = self._receiving()
        reading = self._read() if receiving else None
        if receiving and not self._controlling():
            return self._lost_control(reading, now)
        decision = self.supervisor.step(reading, received, now)
        action = decision.action
        # With a connection down nothing reaches the controller (ur_rtde would try to
        # connect again inside every call, each attempt blocking the cycle): its watchdog
        # stops the arm, and the process reconnects.
        if self.motion is not None and receiving:
            try:
                if action == Action.SERVO:
                    assert decision.target is not None
                    self.motion.servo(decision.target)
                elif action == Action.STOP:
                    self.motion.stop()
                self.motion.kick()
                self._failure = ""
            except Exception as error:  # any failure ends in a stop
                # a connection that went down during the call is the error, and nothing
                # more is sent (the controller's watchdog stops the arm)
                if not self._receiving():
                    decision = self.supervisor.step(None, received, now)
                    return self._output(reading, decision.status, decision.action, now)
                if not self._controlling():
                    return self._lost_control(self._read(), now)
                if action == Action.STOP and decision.status.state == RobotSideState.ERROR:
                    # stopping because the controller stopped the arm itself (a protective
                    # stop...): it refuses the stop too; its reason stays the error's
                    log.warning(
                        "the controller refused the stop (%s): %s", decision.status.reason, error
                    )
                    return self._output(reading, decision.status, action, now)
                reason = f"the controller refused a command: {type(error).__name__}: {error}"
                if reason != self._failure:
                    log.exception("%s", reason)
                    self._failure = reason
                # read again: a protective stop between the reading and the call is the reason
                decision = self.supervisor.fail(reason, now, self._read())
                action = Action.STOP
                try:
                    self.motion.stop()
                except Exception:  # the controller's watchdog is left
                    log.exception("the stop failed too: the controller's watchdog stops the arm")
        return self._output(reading, decision.status, action, now)

    def _lost_control(self, reading: ControllerState | None, now: float) -> BridgeOutput:
        """The motion's connection is down while readings arrive: ``error``, no call made,
        the readings still reported."""
        decision = self.supervisor.lost(
            "the controller's control interface (its readings still arrive)", now, reading
        )
        return self._output(reading, decision.status, decision.action, now)

    def _output(
        self, reading: ControllerState | None, status: RobotStatus, action: Action, now: float
    ) -> BridgeOutput:
        state = None
        if reading is not None:
            self.seq += 1
            state = JointState(
                now,
                self.seq,
                tuple(float(v) for v in reading.position),
                tuple(float(v) for v in reading.velocity),
            )
        return BridgeOutput(state, status, action)

    def _receiving(self) -> bool:
        try:
            return self.receiver.connected
        except Exception:  # a connection that cannot say is not one
            log.exception("asking the controller's connection failed")
            return False

    def _controlling(self) -> bool:
        if self.motion is None:
            return True
        try:
            return self.motion.connected
        except Exception:  # a connection that cannot say is not one
            log.exception("asking the controller's control connection failed")
            return False

    def _read(self) -> ControllerState | None:
        try:
            return self.receiver.read()
        except Exception:  # a reading that fails is no reading
            log.exception("reading the controller failed")
            return None
