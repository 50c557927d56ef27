"""Ruckig between the fields and the robot: every command within velocity, acceleration, jerk.

The field planner gives a joint velocity each tick; Ruckig's velocity interface follows it with
a jerk-limited motion, one instance, ``pass_to_input`` every cycle. Its current state is the last
commanded state; :meth:`MotionSmoother.reset` re-seeds it from a measured state. Joint position
limits are kept by capping each joint's target velocity toward a limit to one it can still brake
from within the remaining distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    Synchronization,
    Trajectory,
)

from aapf_service import JOINT_NAMES, kernels
from aapf_service.errors import ConfigError, PlannerError

FloatArray = npt.NDArray[np.float64]
N_JOINTS = len(JOINT_NAMES)


def _six(name: str, values: tuple[float, ...], unit: str) -> None:
    if len(values) != N_JOINTS or not all(math.isfinite(v) and v > 0.0 for v in values):
        raise ConfigError(name, values, f"{N_JOINTS} finite values > 0 {unit}")


@dataclass(frozen=True)
class MotionLimits:
    """Limits of every published command, per joint in :data:`JOINT_NAMES` order.

    Defaults are conservative, well inside the UR5 (CB3) datasheet's 180 deg/s joint speed:
    1.0 rad/s (57 deg/s), 2.0 rad/s^2 and 15 rad/s^3 on every joint.

    Attributes:
        max_velocity: [rad/s].
        max_acceleration: [rad/s^2].
        max_jerk: [rad/s^3].
        position_margin: Distance kept from the URDF's joint limits [rad].
    """

    max_velocity: tuple[float, ...] = (1.0,) * N_JOINTS
    max_acceleration: tuple[float, ...] = (2.0,) * N_JOINTS
    max_jerk: tuple[float, ...] = (15.0,) * N_JOINTS
    position_margin: float = 0.02

    def __post_init__(self) -> None:
        _six("limits.max_velocity", self.max_velocity, "rad/s")
        _six("limits.max_acceleration", self.max_acceleration, "rad/s^2")
        _six("limits.max_jerk", self.max_jerk, "rad/s^3")
        if not (math.isfinite(self.position_margin) and self.position_margin >= 0.0):
            raise ConfigError("limits.position_margin", self.position_margin, ">= 0 rad")


@dataclass(frozen=True, eq=False)
class SmoothedState:
    """One commanded state: position [rad], velocity [rad/s], acceleration [rad/s^2]."""

    position: FloatArray
    velocity: FloatArray
    acceleration: FloatArray


def velocity_input(limits: MotionLimits) -> InputParameter:
    """A Ruckig input in its velocity interface with ``limits``, reaching zero acceleration.

    Phase-synchronised: when the current velocity and acceleration are along the target
    velocity (from rest, and a stop from a steady motion) every joint follows the same profile
    scaled, so the motion stays on the direction the clearance layer chose and a stop stays
    on the line it was moving along. Time synchronisation ramps each joint on its own jerk
    limit, which bends the first ticks of a motion off that direction: an arm held at a
    safety distance went micrometres deeper and the shield refused every step out.
    Otherwise Ruckig falls back to time synchronisation.
    """
    parameters = InputParameter(N_JOINTS)
    parameters.control_interface = ControlInterface.Velocity
    parameters.synchronization = Synchronization.Phase
    parameters.max_velocity = list(limits.max_velocity)
    parameters.max_acceleration = list(limits.max_acceleration)
    parameters.max_jerk = list(limits.max_jerk)
    parameters.target_acceleration = [0.0] * N_JOINTS
    return parameters


def load_state(parameters: InputParameter, state: SmoothedState) -> None:
    """Make ``state`` the current state of a Ruckig input."""
    parameters.current_position = [float(v) for v in state.position]
    parameters.current_velocity = [float(v) for v in state.velocity]
    parameters.current_acceleration = [float(v) for v in state.acceleration]


class StopPlanner:
    """The jerk-limited stop from a state: Ruckig's velocity interface, target velocity zero.

    The planner's shield verifies this stop before a command goes out, and the robot side
    follows the same one when commands stop coming (``JointCommand.stop``): both compute it
    with this class from the same numbers, so the arm stops on the path that was checked.
    """

    def __init__(self, limits: MotionLimits) -> None:
        self.limits = limits
        self._ruckig = Ruckig(N_JOINTS)
        self._input = velocity_input(limits)
        self._input.target_velocity = [0.0] * N_JOINTS

    def plan(self, state: SmoothedState) -> Trajectory:
        """The stop from ``state``; ``trajectory.at_time(t)`` is the state ``t`` [s] in."""
        load_state(self._input, state)
        trajectory = Trajectory(N_JOINTS)
        result = self._ruckig.calculate(self._input, trajectory)
        if result not in (Result.Working, Result.Finished):
            raise PlannerError("stop trajectory", f"Ruckig could not plan a stop: {result}")
        return trajectory


def state_at(trajectory: Trajectory, time: float) -> SmoothedState:
    """The state of ``trajectory`` at ``time`` [s], at rest from its end on."""
    if time >= trajectory.duration:
        position = trajectory.at_time(trajectory.duration)[0]
        return SmoothedState(np.array(position), np.zeros(N_JOINTS), np.zeros(N_JOINTS))
    position, velocity, acceleration = trajectory.at_time(max(time, 0.0))
    return SmoothedState(np.array(position), np.array(velocity), np.array(acceleration))


def sample_every(
    trajectory: Trajectory, start: float, period: float
) -> tuple[FloatArray, FloatArray]:
    """Times ``start + k period`` [s] until ``trajectory`` ends, then its end, and the
    positions there [rad] (one row a time): where a robot following it is at each tick.

    Evaluated from Ruckig's phases in one compiled pass
    (:func:`~aapf_service.kernels.jerk_profile_positions`, the same numbers as
    :func:`positions_at`): the shield samples a candidate's stop every tick, 300 ticks at
    500 Hz, which through ``at_time`` took 0.13-0.35 ms, a fifth of the tick."""
    times = np.append(np.arange(start, trajectory.duration, period), trajectory.duration)
    profile = jerk_profile(trajectory)
    if profile is None:
        return times, positions_at(trajectory, times)
    return times, kernels.jerk_profile_positions(times, profile, trajectory.duration)


def positions_at(trajectory: Trajectory, times: FloatArray) -> FloatArray:
    """The positions [rad] of ``trajectory`` at ``times`` [s] through Ruckig's ``at_time``,
    one call a time (the reference :func:`sample_every`'s kernel is tested against)."""
    return np.array([trajectory.at_time(float(t))[0] for t in times], dtype=np.float64)


NO_BRAKE = (0.0,) * 10
"""A joint's brake columns when it has no brake pre-trajectory."""


def jerk_profile(trajectory: Trajectory) -> FloatArray | None:
    """The rows :func:`~aapf_service.kernels.jerk_profile_positions` evaluates ``trajectory``
    from (one a joint, :data:`~aapf_service.kernels.JERK_PROFILE_COLUMNS`), read from its
    profiles in one pass (some 10 us). None for a trajectory of several sections or with an
    acceleration post-trajectory, which ``at_time`` evaluates instead (a stop has neither)."""
    sections = trajectory.profiles
    if len(sections) != 1:
        return None
    rows = []
    for profile in sections[0]:
        if profile.accel.duration != 0.0:
            return None
        brake = profile.brake
        row = profile.t + profile.p + profile.v + profile.a + profile.j
        if brake.duration > 0.0:
            row += [brake.duration, brake.t[0], *brake.p, *brake.v, *brake.a, *brake.j]
        else:
            row += NO_BRAKE
        rows.append(row)
    return np.array(rows, dtype=np.float64)


class MotionSmoother:
    """One Ruckig instance in its velocity interface, stepped once per planner tick."""

    def __init__(
        self, limits: MotionLimits, period: float, lower: FloatArray, upper: FloatArray
    ) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ConfigError("period", period, "a finite period > 0 s")
        self.limits = limits
        self.period = period
        self.lower = np.asarray(lower, dtype=np.float64) + limits.position_margin
        self.upper = np.asarray(upper, dtype=np.float64) - limits.position_margin
        self._max_velocity = np.array(limits.max_velocity)
        self._max_acceleration = np.array(limits.max_acceleration)
        self._max_jerk = np.array(limits.max_jerk)
        self._ruckig = Ruckig(N_JOINTS, period)
        self._input = velocity_input(limits)
        self._output = OutputParameter(N_JOINTS)
        self._seeded = False

    @property
    def seeded(self) -> bool:
        """Whether the smoother has a current state."""
        return self._seeded

    def state(self) -> SmoothedState:
        """The last commanded state."""
        return SmoothedState(
            np.array(self._input.current_position),
            np.array(self._input.current_velocity),
            np.array(self._input.current_acceleration),
        )

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Re-seed from a measured state (acceleration 0; velocity clipped into the limits)."""
        velocity = np.zeros(N_JOINTS) if velocity is None else np.asarray(velocity)
        velocity = np.clip(velocity, -self._max_velocity, self._max_velocity)
        self._input.current_position = [float(v) for v in position]
        self._input.current_velocity = [float(v) for v in velocity]
        self._input.current_acceleration = [0.0] * N_JOINTS
        self._seeded = True

    def set_state(self, state: SmoothedState) -> None:
        """Make ``state`` the last commanded state (the shield replaced Ruckig's)."""
        load_state(self._input, state)
        self._seeded = True

    def braking_velocity(self, distance: FloatArray) -> FloatArray:
        """Largest speed [rad/s] from which each joint stops within ``distance`` [rad].

        Conservative for a jerk-limited stop starting at zero acceleration: the stop takes at
        most ``v^2 / (2 a) + v a / j``.
        """
        a, j = self._max_acceleration, self._max_jerk
        d = np.maximum(distance, 0.0)
        return np.asarray(a * (-a / j + np.sqrt((a / j) ** 2 + 2.0 * d / a)), dtype=np.float64)

    def track(self, target_velocity: FloatArray, periods: int = 1) -> SmoothedState:
        """``periods`` periods toward ``target_velocity`` [rad/s] (more than one after a missed
        tick, so that the commanded state stays the reference at the time it is sent);
        returns the new commanded state."""
        if not self._seeded:
            raise PlannerError("smoother", "not seeded: reset() with a measured state first")
        requested = np.clip(np.asarray(target_velocity), -self._max_velocity, self._max_velocity)
        for _ in range(max(1, periods)):
            position = np.array(self._input.current_position)
            up = self.braking_velocity(self.upper - position)
            down = self.braking_velocity(position - self.lower)
            self._input.target_velocity = [float(v) for v in np.clip(requested, -down, up)]
            result = self._ruckig.update(self._input, self._output)
            if result not in (Result.Working, Result.Finished):
                # Invalid input (should not happen with clipped targets): publish nothing Ruckig
                # did not compute; the loop turns this into a fault and a stop.
                raise PlannerError("ruckig", f"no valid motion ({result})")
            self._output.pass_to_input(self._input)
        return SmoothedState(
            np.array(self._output.new_position),
            np.array(self._output.new_velocity),
            np.array(self._output.new_acceleration),
        )

    def stop(self, periods: int = 1) -> SmoothedState:
        """``periods`` periods of a smooth stop (target velocity zero); holds once stopped."""
        return self.track(np.zeros(N_JOINTS), periods)
