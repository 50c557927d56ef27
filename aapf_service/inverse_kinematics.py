"""Damped least-squares inverse kinematics of the grasp frame (goal checks and experiments).

The planner itself never needs inverse kinematics; it is used to check that a goal pose is
reachable and to find the configuration at a goal pose for analysis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.kinematics import RobotModel
from aapf_service.orientation import orientation_error

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class IkSolution:
    """Result of :func:`solve_grasp_pose`.

    Attributes:
        q: Joint positions reached [rad].
        position_error: Remaining grasp point error [m].
        orientation_error: Remaining orientation error [rad] (0 without a goal rotation).
        within_limits: Whether ``q`` lies inside the joint limits.
    """

    q: FloatArray
    position_error: float
    orientation_error: float
    within_limits: bool

    def reached(
        self, position_tolerance: float = 1e-6, orientation_tolerance: float = 1e-6
    ) -> bool:
        """Whether the pose was reached within the tolerances and the joint limits."""
        return (
            self.within_limits
            and self.position_error <= position_tolerance
            and self.orientation_error <= orientation_tolerance
        )


def nearest_turn(q: npt.ArrayLike, seed: npt.ArrayLike) -> FloatArray:
    """``q`` with each joint moved by whole turns onto the one nearest ``seed`` [rad]."""
    seed = np.asarray(seed, dtype=np.float64)
    return seed + np.mod(np.asarray(q, dtype=np.float64) - seed + np.pi, 2.0 * np.pi) - np.pi


def solve_grasp_pose(
    robot: RobotModel,
    position: FloatArray,
    rotation: FloatArray | None,
    q_seed: npt.ArrayLike,
    iterations: int = 400,
    gain: float = 0.3,
    damping: float = 1e-2,
) -> IkSolution:
    """Joint positions putting the grasp frame at ``position`` (and ``rotation``), from a seed.

    Damped least squares, ``dq = gain * J^T (J J^T + damping^2 I)^-1 e``, on the 6-D error
    (or the 3-D position error without ``rotation``); it converges to the IK branch of the seed.
    """
    q = np.array(q_seed, dtype=np.float64)
    position = np.asarray(position, dtype=np.float64)
    for _ in range(iterations):
        config = robot.configuration(q)
        linear = position - config.grasp_position
        if rotation is None:
            error = linear
            jacobian = config.grasp_jacobian[:3]
        else:
            error = np.concatenate((linear, orientation_error(config.grasp_rotation, rotation)))
            jacobian = config.grasp_jacobian
        if float(np.linalg.norm(error)) < 1e-12:
            break
        gram = jacobian @ jacobian.T + damping**2 * np.eye(len(error))
        q = q + gain * jacobian.T @ np.linalg.solve(gram, error)
    # Revolute joints repeat every 2 pi: take each joint's turn nearest the seed (DLS may
    # have wound it by whole turns), then judge the joint limits.
    q = nearest_turn(q, q_seed)
    config = robot.configuration(q)
    angle = 0.0
    if rotation is not None:
        angle = float(np.linalg.norm(orientation_error(config.grasp_rotation, rotation)))
    within = bool(np.all(q >= robot.lower_limits) and np.all(q <= robot.upper_limits))
    return IkSolution(q, float(np.linalg.norm(position - config.grasp_position)), angle, within)
