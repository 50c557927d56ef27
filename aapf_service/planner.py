"""The field planner: fields on the control points, mapped to a joint motion (eq. 8 and 15).

One call of :meth:`FieldPlanner.step` is one planner tick: forward kinematics and Jacobians once
(:class:`~aapf_service.kinematics.Configuration`), the attractive, orientation and repulsive
fields on every control point, then a joint motion by the step rule. Three pieces, each read
and tested alone, composed here:

- :mod:`aapf_service.field_terms`: the potentials and forces at one configuration;
- :mod:`aapf_service.step_rule`: how their joint torque becomes one tick's motion;
- :mod:`aapf_service.approach`: which target (pre-grasp, goal) attracts the grasp point.

Total artificial joint torque (eq. 15, with the defects of the paper's code removed)::

    tau = J_v,grasp^T F_att + J_w,grasp^T F_w + sum_i J_v,i^T F_rep,i  = -dU/dq

where ``U = U_att + U_w + sum U_rep`` is the total potential, so ``tau`` is exactly its negative
gradient in joint space (checked by finite differences in the tests). The parameters live in
:mod:`aapf_service.method`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from aapf_service.approach import Approach
from aapf_service.errors import PlannerError
from aapf_service.field_terms import FieldEvaluation, FieldTerms
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.method import FieldParams, Goal, MethodParams, StepParams
from aapf_service.obstacles import ObstacleArrays
from aapf_service.step_rule import StepRule

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PlanStep:
    """Result of one planner tick.

    Attributes:
        q_next: Joint target for the next tick [rad].
        velocity: ``(q_next - q) / dt`` [rad/s].
        evaluation: The fields at ``q``.
        phase: ``"pregrasp"`` or ``"grasp"``: which target attracted the grasp point.
        step_fraction: Fraction of the proposed step taken (monotone rule; 0: no fraction of
            it decreased ``U``, the arm is at a stationary point), 1 for the gradient rule.
        converged: Within the goal's tolerances at ``q``.
        config: The kinematics at ``q`` (with Jacobians).
    """

    q_next: FloatArray
    velocity: FloatArray
    evaluation: FieldEvaluation
    phase: str
    step_fraction: float
    converged: bool
    config: Configuration


class FieldPlanner:
    """The field terms, the step rule and the approach phases of one robot model, composed."""

    def __init__(
        self,
        robot: RobotModel,
        fields: FieldParams | None = None,
        method: MethodParams | None = None,
        step: StepParams | None = None,
    ) -> None:
        self.robot = robot
        self.fields = fields if fields is not None else FieldParams()
        self.method = method if method is not None else MethodParams()
        self.step_params = step if step is not None else StepParams()
        self.terms = FieldTerms(robot, self.fields, self.method)
        self.rule = StepRule(robot, self.step_params, self.method)
        self.approach = Approach(self.method)

    @property
    def goal(self) -> Goal | None:
        return self.approach.goal

    @property
    def phase(self) -> str:
        """``"pregrasp"`` or ``"grasp"``: which target attracts the grasp point."""
        return self.approach.phase

    @property
    def obstacles(self) -> ObstacleArrays:
        return self.terms.obstacles

    # -- inputs -------------------------------------------------------------------------------
    def set_fields(self, fields: FieldParams) -> None:
        """Replace the gains and distances, keeping the goal, its phase and the obstacles."""
        self.fields = fields
        self.terms.fields = fields

    def set_obstacles(self, obstacles: ObstacleArrays) -> None:
        """Replace the obstacle set (packed once, used every tick)."""
        self.terms.set_obstacles(obstacles)

    def set_goal(self, goal: Goal | None) -> None:
        """Replace the goal; a pre-grasp, when configured, is approached first."""
        self.terms.set_goal(goal)
        self.approach.set_goal(goal)

    def skip_pregrasp(self) -> None:
        """The goal attracts the grasp point from now on (see ``Approach.skip_pregrasp``)."""
        self.approach.skip_pregrasp()

    def set_goal_configuration(self, configuration: FloatArray | None) -> None:
        """Replace the goal's configuration (whole-arm AAPF), keeping the approach phase."""
        goal = self.goal
        if goal is None:
            raise PlannerError("goal configuration", "no goal: set one before its configuration")
        updated = replace(goal, configuration=configuration)
        self.terms.set_goal(updated)
        self.approach.goal = updated

    def joint_attraction_distance(self, q: FloatArray) -> float | None:
        """Joint-space distance [rad] from ``q`` to the goal configuration while the joint
        attraction pulls toward it (``fields.configuration_gain > 0`` and whole-arm AAPF has
        solved one), else ``None``: the distance that attraction descends."""
        goal = self.goal
        if self.fields.configuration_gain <= 0.0 or goal is None or goal.configuration is None:
            return None
        return float(np.linalg.norm(q - goal.configuration))

    def pregrasp_position(self) -> FloatArray | None:
        """Pre-grasp point [m], or ``None`` (see :class:`~aapf_service.approach.Approach`)."""
        return self.approach.pregrasp_position()

    def target_position(self) -> FloatArray:
        """Where the grasp point is attracted to now [m]."""
        return self.approach.target_position()

    # -- fields -------------------------------------------------------------------------------
    def evaluate(self, config: Configuration) -> FieldEvaluation:
        """All fields at ``config`` toward the current target."""
        return self.terms.evaluate(config, self.approach.target_position())

    def potential(self, q: FloatArray) -> float:
        """Total potential at ``q`` [J] toward the current target."""
        return self.terms.potential(q, self.approach.target_position())

    # -- motion -------------------------------------------------------------------------------
    def step(self, q: npt.ArrayLike) -> PlanStep:
        """One planner tick from the joint positions ``q`` [rad]."""
        config = self.robot.configuration(q)
        evaluation = self.evaluate(config)
        if self.approach.update(config.grasp_position, evaluation.orientation_error):
            evaluation = self.evaluate(config)
        goal = self.goal
        assert goal is not None
        converged = evaluation.position_error <= goal.position_tolerance and (
            goal.rotation is None or evaluation.orientation_error <= goal.orientation_tolerance
        )
        assert evaluation.torque is not None
        q_next, fraction = self.rule.take(config, evaluation, goal, self.potential)
        return PlanStep(
            q_next,
            (q_next - config.q) / self.step_params.period,
            evaluation,
            self.phase,
            fraction,
            converged,
            config,
        )
