"""The step rule: how the field's joint torque becomes one tick's joint motion.

Joint velocity ``v`` [rad/s] over one period ``dt`` [s]:

- mapping: ``transpose`` (the paper): ``v = k tau`` with the joint mobility ``k``
  [rad/s per N m]; ``dls``: ``v = (J^T G J + lambda^2 I)^-1 tau`` with the grasp frame's Jacobian
  (see :meth:`StepRule.direction`), ``lambda`` growing near a singularity when
  ``singularity_threshold`` is set. Both are descent directions of ``U``.
- caps: the whole vector is scaled down (direction kept) when a joint would exceed its speed
  cap, or the grasp frame would move faster than it could brake to its target
  (:class:`~aapf_service.method.StepParams` ``approach_*``); repulsion that dominates the
  attraction is exempt from the approach caps (:meth:`StepRule.proposals`).
- ``gradient``: ``q_next = clip(q + v dt)`` inside the joint limits shrunk by a margin: gradient
  descent on ``U`` with a fixed gain, as in the paper.
- ``monotone``: then backtracking: the step is halved until the total potential decreases; if
  no fraction of any proposal decreases ``U``, the arm does not move (a stationary point of
  ``U``: the goal, or a local minimum). ``U`` never increases.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from aapf_service.field_terms import FieldEvaluation
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.method import Goal, MethodParams, StepParams

FloatArray = npt.NDArray[np.float64]

EVASION_RATIO = 2.0
"""Repulsion this many times stronger (in joint speed) than attraction is evaded unslowed."""


def _approach_cap(error: float, deceleration: float, gain: float, floor: float) -> float:
    """Speed that closes ``error`` braking at ``deceleration``, at most ``gain * error``."""
    return min(math.sqrt(2.0 * deceleration * error), gain * error) + floor


class StepRule:
    """The joint motion of one tick from the fields' evaluation (see the module's text)."""

    def __init__(self, robot: RobotModel, params: StepParams, method: MethodParams) -> None:
        self.robot = robot
        self.params = params
        self.method = method
        self._weights = np.repeat(
            [1.0 / params.linear_velocity_gain, 1.0 / params.angular_velocity_gain], 3
        )
        """The metric's task weights ``diag(I / c_v, I / c_w)``."""
        self._damping = params.dls_damping**2 * np.eye(6)
        self._sqrt_weights = np.sqrt(self._weights)

    def joint_cap(self, velocity: FloatArray) -> FloatArray:
        """``velocity`` scaled down as a whole (direction kept) to the joint speed cap."""
        peak = float(np.max(np.abs(velocity)))
        cap = self.params.max_joint_velocity
        return velocity * (cap / peak) if peak > cap else velocity

    def approach_scale(
        self, velocity: FloatArray, config: Configuration, evaluation: FieldEvaluation, goal: Goal
    ) -> float:
        """Largest factor <= 1 keeping the grasp frame's speed under ``velocity`` within the
        approach caps (see :class:`StepParams`)."""
        s = self.params
        twist = config.grasp_jacobian @ velocity
        # Position and orientation errors are combined with a length of L metres per radian,
        # so that a grasp frame still turning at its target may still move, and vice versa.
        angle = evaluation.orientation_error if goal.orientation_control else 0.0
        distance = evaluation.target_distance
        length = s.approach_length_per_radian
        caps = []
        if s.approach_deceleration > 0.0:
            cap = _approach_cap(
                distance + length * angle,
                s.approach_deceleration,
                s.approach_gain,
                s.approach_min_speed,
            )
            caps.append((math.sqrt(float(twist[:3] @ twist[:3])), cap))
        if s.approach_angular_deceleration > 0.0 and goal.orientation_control:
            cap = _approach_cap(
                angle + distance / length,
                s.approach_angular_deceleration,
                s.approach_angular_gain,
                s.approach_min_angular_speed,
            )
            caps.append((math.sqrt(float(twist[3:] @ twist[3:])), cap))
        return min([1.0] + [cap / speed for speed, cap in caps if speed > cap])

    def proposals(
        self, config: Configuration, evaluation: FieldEvaluation, goal: Goal
    ) -> list[FloatArray]:
        """Joint velocities to try, in order [rad/s].

        Normally the whole velocity (attraction plus repulsion) slowed as a whole by the joint
        cap and the approach caps: a positive multiple of a descent direction of ``U``, well
        damped where attraction and repulsion balance near the goal. When the repulsion
        dominates (its joint velocity is more than ``EVASION_RATIO`` times the attraction's,
        e.g. an obstacle moving onto the arm), it is not slowed: first the attraction slowed
        by the approach caps plus the repulsion at full speed, then the whole as above.
        """
        assert (
            evaluation.attractive_torque is not None and evaluation.orientation_torque is not None
        )
        assert evaluation.repulsive_torque is not None
        attraction, repulsion = self.directions(
            config,
            np.stack(
                (
                    evaluation.attractive_torque + evaluation.orientation_torque,
                    evaluation.repulsive_torque,
                ),
                axis=1,
            ),
            goal,
        ).T
        whole = self.joint_cap(attraction + repulsion)
        proposals = [whole * self.approach_scale(whole, config, evaluation, goal)]
        if float(repulsion @ repulsion) > EVASION_RATIO**2 * float(attraction @ attraction):
            scale = self.approach_scale(self.joint_cap(attraction), config, evaluation, goal)
            if scale < 1.0:
                proposals.insert(0, self.joint_cap(scale * attraction + repulsion))
        return proposals

    def direction(self, config: Configuration, torque: FloatArray, goal: Goal) -> FloatArray:
        """Joint velocity [rad/s] along which the arm descends ``U``, before the speed cap."""
        return self.directions(config, torque[:, None], goal)[:, 0]

    def directions(self, config: Configuration, torques: FloatArray, goal: Goal) -> FloatArray:
        """:meth:`direction` of each column of ``torques`` (6, T), shape (6, T) [rad/s] (one
        factorisation of the metric for all of them)."""
        s = self.params
        if self.method.attraction_mapping == "transpose":
            return s.joint_mobility * torques
        # Levenberg-Marquardt preconditioning with the grasp frame's Jacobian:
        #   v = (J^T G J + lambda^2 I)^-1 tau,   G = diag(I/c_v, I/c_w).
        # For the attractive and orientation terms (tau = J^T F) this is exactly the damped
        # least-squares task velocity J^T (G J J^T + lambda^2 I)^-1 F, i.e. the grasp frame moves
        # at c_v F and rotates at c_w F_w (straight, not the wide arc of the transpose); applied
        # to the whole torque, the matrix is symmetric positive definite, so v is a descent
        # direction of U whatever the repulsive terms are.
        jacobian = config.grasp_jacobian
        if goal.orientation_control:
            weights = self._weights
        else:
            jacobian = jacobian[:3]
            weights = self._weights[:3]
        metric = jacobian.T @ (weights[:, None] * jacobian) + self._damping
        extra = self.singularity_damping(jacobian, goal.orientation_control)
        if extra > 0.0:
            metric = metric + extra * np.eye(len(metric))
        return np.asarray(np.linalg.solve(metric, torques), dtype=np.float64)

    def singularity_damping(self, jacobian: FloatArray, orientation: bool) -> float:
        """The damping added to ``lambda^2`` near a singularity of the grasp frame's task
        (``jacobian``: its rows in use; ``orientation``: with the angular rows), 0 away from
        one or with ``singularity_threshold`` 0 (see :class:`StepParams`)."""
        s = self.params
        if s.singularity_threshold <= 0.0:
            return 0.0
        scale = self._sqrt_weights if orientation else self._sqrt_weights[:3]
        sigma = float(np.linalg.svd(scale[:, None] * jacobian, compute_uv=False)[-1])
        if sigma >= s.singularity_threshold:
            return 0.0
        return s.singularity_damping**2 * (1.0 - (sigma / s.singularity_threshold) ** 2)

    def take(
        self,
        config: Configuration,
        evaluation: FieldEvaluation,
        goal: Goal,
        potential: Callable[[FloatArray], float],
    ) -> tuple[FloatArray, float]:
        """The next joint positions [rad] from ``config`` and the fraction of the proposed step
        taken (0: no fraction of any proposal decreased ``potential``, the arm stays)."""
        s = self.params
        proposals = self.proposals(config, evaluation, goal)
        if self.method.step_rule == "gradient":
            q_next = self.robot.clip_to_limits(
                config.q + proposals[0] * s.period, s.joint_limit_margin
            )
            return q_next, 1.0
        start = evaluation.potential
        for velocity in proposals:
            fraction = 1.0
            for _ in range(s.max_backtracks + 1):
                q_try = self.robot.clip_to_limits(
                    config.q + fraction * velocity * s.period, s.joint_limit_margin
                )
                if potential(q_try) < start:
                    return q_try, fraction
                fraction *= 0.5
        return config.q.copy(), 0.0
