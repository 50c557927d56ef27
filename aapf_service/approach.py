"""The approach phases: which target attracts the grasp point.

With a goal orientation and ``method.pregrasp_distance > 0`` the grasp point is first attracted
to a pre-grasp point, the goal moved back along the goal's tool axis, and to the goal once the
pre-grasp is reached (within ``pregrasp_position_tolerance`` and
``pregrasp_orientation_tolerance``), so that the tool enters along its axis. Otherwise the goal
attracts from the start. (The escape from a local minimum, :mod:`aapf_service.escape`, is the
other phase of an approach; the loop runs it.)
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from aapf_service.errors import PlannerError
from aapf_service.method import Goal, MethodParams

FloatArray = npt.NDArray[np.float64]
Phase = Literal["pregrasp", "grasp"]


class Approach:
    """The pre-grasp, then the goal."""

    def __init__(self, method: MethodParams) -> None:
        self.method = method
        self.goal: Goal | None = None
        self.phase: Phase = "grasp"

    def set_goal(self, goal: Goal | None) -> None:
        """A new goal: its pre-grasp first, when there is one."""
        self.goal = goal
        use_pregrasp = (
            goal is not None and goal.rotation is not None and self.method.pregrasp_distance > 0.0
        )
        self.phase = "pregrasp" if use_pregrasp else "grasp"

    def skip_pregrasp(self) -> None:
        """Attract the grasp point to the goal from now on: the arm was brought to the goal's
        configuration another way (an escape's joint path), and the pre-grasp behind it is
        where the tool would have come from, not where it is to go."""
        self.phase = "grasp"

    def pregrasp_position(self) -> FloatArray | None:
        """Pre-grasp point: the goal moved back along the goal's tool axis [m], or ``None``."""
        goal = self.goal
        if goal is None or goal.rotation is None or self.method.pregrasp_distance <= 0.0:
            return None
        return np.asarray(
            goal.position - self.method.pregrasp_distance * goal.rotation[:, 2], dtype=np.float64
        )

    def target_position(self) -> FloatArray:
        """Where the grasp point is attracted to now [m]."""
        if self.goal is None:
            raise PlannerError("fields", "no goal: set one before evaluating the fields")
        pregrasp = self.pregrasp_position()
        if self.phase == "pregrasp" and pregrasp is not None:
            return pregrasp
        return self.goal.position

    def update(self, grasp_position: FloatArray, orientation_error: float) -> bool:
        """Leave the pre-grasp phase once it is reached (the grasp point at
        ``grasp_position`` [m], ``orientation_error`` [rad] from the goal orientation). True
        when the phase changed."""
        if self.phase != "pregrasp":
            return False
        distance = float(np.linalg.norm(grasp_position - self.target_position()))
        method = self.method
        if (
            distance <= method.pregrasp_position_tolerance
            and orientation_error <= method.pregrasp_orientation_tolerance
        ):
            self.phase = "grasp"
            return True
        return False
