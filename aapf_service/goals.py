"""From a goal message to a planner goal: orientation, tolerances, method, reach."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from aapf_service.errors import GoalError
from aapf_service.kinematics import RobotModel
from aapf_service.method import Goal, MethodParams
from aapf_service.orientation import rotation_from_quaternion, rotation_from_rpy
from aapf_service.protocol import GoalRequest

FloatArray = npt.NDArray[np.float64]


WRIST_FRAME = "wrist_3_link"


@dataclass(frozen=True, eq=False)
class Reach:
    """Spheres that hold every position the arm reaches, centred on the base axis.

    Attributes:
        centre: The base axis at the shoulder's height (fixed under every joint) [m].
        grasp_radius: Farthest grasp point from ``centre`` [m].
        wrist_radius: Farthest ``wrist_3_link`` origin from ``centre`` [m].
        wrist_offset: Distance from the wrist-3 origin to the grasp point along the tool axis [m].
    """

    centre: FloatArray
    grasp_radius: float
    wrist_radius: float
    wrist_offset: float


def sampled_reach(robot: RobotModel, samples: int = 2048, seed: int = 0) -> Reach:
    """The arm's reach, from ``samples`` random configurations inside the joint limits.

    Deterministic. A position farther than a sampled radius is out of reach; one within may
    still be unreachable (these are necessary conditions, not inverse kinematics).
    """
    rng = np.random.default_rng(seed)
    model = robot.model
    height = float(model.jointPlacements[model.getJointId("shoulder_pan_joint")].translation[2])
    centre = np.array([0.0, 0.0, height])
    wrist = model.getFrameId(WRIST_FRAME)
    qs = rng.uniform(robot.lower_limits, robot.upper_limits, size=(samples, 6))
    placements = robot.joint_placements_batch(qs)  # compiled, all samples at once
    grasp = placements[:, robot.grasp_parent_joint] @ robot.grasp_in_parent
    frame = model.frames[wrist]
    wrist_positions = (
        placements[:, frame.parentJoint, :3, :3] @ frame.placement.translation
        + placements[:, frame.parentJoint, :3, 3]
    )
    grasp_radius = float(np.max(np.linalg.norm(grasp[:, :3, 3] - centre, axis=1)))
    wrist_radius = float(np.max(np.linalg.norm(wrist_positions - centre, axis=1)))
    config = robot.configuration(np.zeros(6))
    wrist_position = config.frame_position(wrist)
    offset = float((config.grasp_position - wrist_position) @ config.grasp_rotation[:, 2])
    return Reach(centre, grasp_radius, wrist_radius, offset)


@dataclass(frozen=True, eq=False)
class AcceptedGoal:
    """A validated goal: what the planner needs, the method variant it runs with, and a note
    for the user when the method was adapted (e.g. the pre-grasp skipped)."""

    id: str
    goal: Goal
    method: MethodParams
    note: str = ""


class GoalValidator:
    """Turns goal messages into planner goals, or raises :class:`GoalError` saying why not."""

    def __init__(
        self,
        robot: RobotModel,
        base_method: MethodParams,
        position_tolerance: float,
        orientation_tolerance: float,
        reach_margin: float,
    ) -> None:
        self.base_method = base_method
        self.position_tolerance = position_tolerance
        self.orientation_tolerance = orientation_tolerance
        self.reach = sampled_reach(robot)
        self.reach_margin = reach_margin

    def out_of_reach(self, position: FloatArray, rotation: FloatArray | None) -> str:
        """Why a grasp pose is out of reach, or ``""`` when it passes the reach checks."""
        reach, margin = self.reach, self.reach_margin
        distance = float(np.linalg.norm(position - reach.centre))
        if distance > margin * reach.grasp_radius:
            return (
                f"{distance:.3f} m from the shoulder, beyond the grasp point's reach of "
                f"{margin * reach.grasp_radius:.3f} m"
            )
        if rotation is not None:
            wrist = position - reach.wrist_offset * rotation[:, 2]
            distance = float(np.linalg.norm(wrist - reach.centre))
            if distance > margin * reach.wrist_radius:
                return (
                    f"with this orientation the wrist would be {distance:.3f} m from the "
                    f"shoulder, beyond its reach of {margin * reach.wrist_radius:.3f} m"
                )
        return ""

    def accept(self, request: GoalRequest) -> AcceptedGoal:
        """Validate a goal message; raises :class:`GoalError` with the reason."""
        position = np.array(request.position, dtype=np.float64)
        rotation = None
        if request.quaternion is not None:
            rotation = rotation_from_quaternion(request.quaternion)
        elif request.rpy is not None:
            rotation = rotation_from_rpy(request.rpy)
        problem = self.out_of_reach(position, rotation)
        if problem:
            raise GoalError(
                f"goal {request.id} at {list(request.position)} is out of reach: {problem}"
            )
        goal = Goal(
            position=position,
            rotation=rotation,
            orientation_control=request.orientation_control and rotation is not None,
            position_tolerance=request.position_tolerance or self.position_tolerance,
            orientation_tolerance=request.orientation_tolerance or self.orientation_tolerance,
        )
        adaptive = self.base_method.adaptive if request.method is None else request.method == "aapf"
        method = replace(self.base_method, adaptive=adaptive)
        note = ""
        if rotation is not None and method.pregrasp_distance > 0.0:
            pregrasp = position - method.pregrasp_distance * rotation[:, 2]
            problem = self.out_of_reach(pregrasp, rotation)
            if problem:
                method = replace(method, pregrasp_distance=0.0)
                note = f"pre-grasp skipped ({problem})"
        return AcceptedGoal(request.id, goal, method, note)
