"""The stop that comes with each joint command, as the robot side follows it.

The planner sends with every command the jerk-limited stop it checked against every obstacle
and the arm itself (:class:`aapf_service.protocol.CommandStop`, ``docs/safety.md``). A robot
side that gets no newer command in time follows that stop on from the command, so the arm
always moves along a path the planner verified: the sim's node (:mod:`robot_bridge.node`)
and the UR bridge's supervisor (:mod:`robot_bridge.supervisor`) both read it from here.
"""

from __future__ import annotations

import numpy as np
from ruckig import Trajectory

from aapf_service.protocol import CommandStop
from aapf_service.smoothing import MotionLimits, SmoothedState, StopPlanner, state_at


class PlannedStop:
    """A command's stop, planned (Ruckig, from its origin) when first needed."""

    def __init__(self, stop: CommandStop) -> None:
        self.spec = stop
        self._trajectory: Trajectory | None = None

    def _planned(self) -> Trajectory:
        if self._trajectory is None:
            spec = self.spec
            planner = StopPlanner(
                MotionLimits(spec.max_velocity, spec.max_acceleration, spec.max_jerk)
            )
            self._trajectory = planner.plan(
                SmoothedState(
                    np.array(spec.position), np.array(spec.velocity), np.array(spec.acceleration)
                )
            )
        return self._trajectory

    def at(self, time_after_command: float) -> SmoothedState:
        """The stop's state ``time_after_command`` [s] after the command's own state (at rest
        from the stop's end on)."""
        return state_at(self._planned(), self.spec.elapsed + time_after_command)

    def ended(self, time_after_command: float) -> bool:
        """Whether the stop is over ``time_after_command`` [s] after the command."""
        return self.spec.elapsed + time_after_command >= self._planned().duration
