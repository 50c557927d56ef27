"""NEO (Haviland and Corke, 2021), the benchmark's baseline: roboticstoolbox-python's reactive
QP controller, formulated as its published example (``roboticstoolbox/examples/neo.py``) does.

Each tick solves, for the joint velocities ``qd`` and a 6-D slack ``s``::

    min  1/2 (Y |qd|^2 + |s|^2 / e) - J_m(q) . qd
    s.t. J_e(q) qd + s = v          (v: rtb.p_servo towards the goal pose, gain 0.5)
         joint-limit dampers        (rtb's joint_velocity_damper, ps 0.05, pi 0.9 rad)
         collision dampers          n_i . J_i qd <= xi (d_i - d_s) / (d_i_influence - d_s)
         -qd_max <= qd <= qd_max,  -10 <= s <= 10

with ``e`` the summed absolute pose error, ``J_m`` the manipulability Jacobian and the example's
gains. The only departures, for a fair comparison on the project's scenes: the collision
dampers act between the project's control spheres (the same collision model the project's
planner uses) and the obstacle spheres, one row per link and obstacle for the link's sphere
nearest to it (rtb's ``link_collision_damper`` takes the closest points of a link's shape), with
the project's safety distance as ``d_s``; the surface the robot stands on (the plane ``z = 0``,
which the project's planner keeps and the judge counts contacts with) is given to NEO as one
more obstacle of the same damper form, per link that can move up or down, for the link's
lowest point on its collision meshes (the project's floor model, :mod:`aapf_service.floor`:
the control spheres at the shoulder reach below the mounting plane whatever the arm does);
``qd_max`` is the project's joint speed cap; the QP is
solved by quadprog through qpsolvers (the solver qpsolvers chose by default when the example
was written; proxsuite's dense ProxQP reported "not found" on feasible ticks of these
problems, e.g. with 346 damper rows, where quadprog and sparse ProxQP agree). Like the
published example it has no self-collision constraint.

roboticstoolbox-python (with qpsolvers and quadprog) is a benchmark extra
(``pip install 'aapf[bench]'``), imported here only.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.floor import FloorModel
from aapf_service.kinematics import RobotModel, example_robot_data_dir
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import orientation_error

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6


@dataclass(frozen=True)
class NeoParams:
    """NEO's gains (the published example's, unless said otherwise).

    Attributes:
        servo_gain: ``rtb.p_servo`` gain [1/s].
        servo_threshold: ``rtb.p_servo`` arrival threshold (unused for stopping here).
        joint_velocity_weight: ``Y``, the weight of ``|qd|^2``.
        joint_safety: ``ps``: closest approach to a joint limit [rad].
        joint_influence: ``pi``: the joint-limit damper acts this close to a limit [rad].
        influence_distance: ``d_i`` of the collision dampers [m].
        safety_distance: ``d_s`` [m] (the project's safety distance; the example's 0.05 m
            would close the narrow scenes to NEO).
        damper_gain: ``xi``.
        max_joint_velocity: Joint speed cap [rad/s] (the project's).
        slack_bound: Bound on each slack component.
        floor: Whether the plane ``z = floor_height`` is an obstacle (a damper per link;
            needs the collision layout's meshes).
        floor_height: Height of that plane in the world [m] (the project's ``clearance``).
    """

    servo_gain: float = 0.5
    servo_threshold: float = 0.05
    joint_velocity_weight: float = 0.01
    joint_safety: float = 0.05
    joint_influence: float = 0.9
    influence_distance: float = 0.3
    safety_distance: float = 0.01
    damper_gain: float = 1.0
    max_joint_velocity: float = 1.0
    slack_bound: float = 10.0
    floor: bool = True
    floor_height: float = 0.0


def load_rtb_robot(robot: RobotModel) -> Any:
    """roboticstoolbox's model of the same URDF (example-robot-data's UR5), offline."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import roboticstoolbox as rtb
            import xacrodoc.packages
    except ImportError as error:
        raise ConfigError(
            "roboticstoolbox-python", str(error), "installed: pip install 'aapf[bench]'"
        ) from None
    # The URDF names its meshes package://example-robot-data/...: point xacro at the local copy
    # (roboticstoolbox would otherwise try to fetch a description from the network).
    xacrodoc.packages.update_package_cache(
        {"example-robot-data": str(example_robot_data_dir().parent)}
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rtb.Robot.URDF(str(robot.urdf_path))


class NeoController:
    """One NEO step per tick: joint velocities towards the goal pose under the dampers."""

    def __init__(self, robot: RobotModel, params: NeoParams | None = None) -> None:
        import qpsolvers
        import roboticstoolbox as rtb
        import spatialmath as sm

        self.params = params if params is not None else NeoParams()
        self.robot = robot
        self._rtb, self._sm, self._qp = rtb, sm, qpsolvers
        self.rtb_robot = load_rtb_robot(robot)
        model = robot.model
        tool0 = model.frames[model.getFrameId("tool0")]
        grasp = model.frames[robot.grasp_frame_id]
        if tool0.parentJoint != grasp.parentJoint:
            raise ConfigError("grasp frame", grasp.name, "a frame on the tool0 joint")
        self._tool = sm.SE3((tool0.placement.inverse() * grasp.placement).homogeneous)
        bodies = robot.point_joints
        self._sphere_body = np.asarray(bodies)
        self._bodies = np.unique(self._sphere_body)
        self._floor = FloorModel(robot, self.params.floor_height) if self.params.floor else None
        self.failed_solves = 0
        """Ticks whose QP had no solution (the arm was held)."""

    def grasp_pose(self, q: FloatArray) -> FloatArray:
        """The grasp frame in the world by roboticstoolbox (4x4)."""
        return np.asarray(self.rtb_robot.fkine(q, end="tool0", tool=self._tool).A)

    def step(
        self,
        q: FloatArray,
        goal_position: FloatArray,
        goal_rotation: FloatArray,
        obstacles: ObstacleArrays,
    ) -> FloatArray:
        """The joint velocities of this tick [rad/s]."""
        p, n, sm = self.params, N_JOINTS, self._sm
        current = self.rtb_robot.fkine(q, end="tool0", tool=self._tool)
        goal = np.eye(4)
        goal[:3, :3], goal[:3, 3] = goal_rotation, goal_position
        target = sm.SE3(goal, check=False)
        e = float(
            np.sum(np.abs(goal_position - current.t))
            + np.sum(np.abs(orientation_error(current.R, goal_rotation)))
        )
        v, _ = self._rtb.p_servo(current, target, p.servo_gain, p.servo_threshold)
        Q = np.eye(n + 6)
        Q[:n, :n] *= p.joint_velocity_weight
        Q[n:, n:] = (1.0 / max(e, 1e-6)) * np.eye(6)
        Aeq = np.c_[self.rtb_robot.jacobe(q, end="tool0", tool=self._tool), np.eye(6)]
        beq = np.asarray(v, dtype=np.float64).reshape(6)
        rows, bounds = [], []
        A_joint, b_joint = self.rtb_robot.joint_velocity_damper(
            q, p.joint_safety, p.joint_influence, n
        )
        rows.append(np.c_[A_joint, np.zeros((n, 6))])
        bounds.append(b_joint)
        collision = self.collision_dampers(q, obstacles)
        if collision is not None:
            rows.append(np.c_[collision[0], np.zeros((len(collision[1]), 6))])
            bounds.append(collision[1])
        c = np.r_[-np.asarray(self.rtb_robot.jacobm(q, end="tool0")).reshape(n), np.zeros(6)]
        lb = -np.r_[np.full(n, p.max_joint_velocity), np.full(6, p.slack_bound)]
        ub = -lb
        solution = self._qp.solve_qp(
            Q, c, np.vstack(rows), np.concatenate(bounds), Aeq, beq, lb=lb, ub=ub, solver="quadprog"
        )
        if solution is None:
            self.failed_solves += 1
            return np.zeros(n)  # no solution: NEO stops this tick
        return np.clip(np.asarray(solution[:n]), -p.max_joint_velocity, p.max_joint_velocity)

    def collision_dampers(
        self, q: FloatArray, obstacles: ObstacleArrays
    ) -> tuple[FloatArray, FloatArray] | None:
        """Rows ``n . J qd <= xi (d - d_s) / (d_i - d_s)``: per link and obstacle within
        ``d_i``, the link's control sphere nearest the obstacle; with ``floor``, per link that
        can change height, its lowest point against the floor (``n`` straight down). ``None``
        when nothing is near."""
        p = self.params
        config = self.robot.configuration(q)
        rows: list[FloatArray] = []
        distances: list[float] = []
        if self._floor is not None:
            floor = self._floor.distances(config.joint_placements)
            close = np.flatnonzero(floor.distance < p.influence_distance)
            # the height's rate, negated: the approach toward the floor, as n . J qd
            rows.extend(-self._floor.rows(floor, close, config.joint_jacobian))
            distances.extend(floor.distance[close].tolist())
        if len(obstacles):
            positions, radii = config.point_positions, self.robot.radii
            offsets = obstacles.centers[None, :, :] - positions[:, None, :]  # (N, M, 3)
            centre_distance = np.linalg.norm(offsets, axis=2)
            surface = centre_distance - radii[:, None] - obstacles.radii[None, :]
            for body in self._bodies:
                spheres = np.flatnonzero(self._sphere_body == body)
                nearest = spheres[np.argmin(surface[spheres], axis=0)]  # per obstacle
                distance = surface[nearest, np.arange(len(obstacles))]
                for obstacle in np.flatnonzero(distance < p.influence_distance).tolist():
                    sphere = int(nearest[obstacle])
                    direction = offsets[sphere, obstacle] / max(
                        float(centre_distance[sphere, obstacle]), 1e-9
                    )
                    rows.append(direction @ config.point_jacobians[sphere])
                    distances.append(float(distance[obstacle]))
        if not rows:
            return None
        bounds = (
            p.damper_gain
            * (np.array(distances) - p.safety_distance)
            / (p.influence_distance - p.safety_distance)
        )
        return np.array(rows), bounds
