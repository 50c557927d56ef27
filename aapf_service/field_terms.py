"""The field terms: every potential and force of the method at one configuration (eq. 8, 15).

Attraction of the grasp point (parabolic-conic), orientation attraction of the grasp frame
(``pin.log3`` of the rotation error), repulsion of every control sphere inside an obstacle's
influence (classic APF, or AAPF on the spheres with a known goal position), the optional
joint-space attraction to the goal configuration and the optional repulsion from the joint
limits (:func:`joint_limit_repulsion`, part of the repulsive potential and torque). The joint
torque is the exact negative gradient of the total potential (finite-difference tested). No
motion is decided here: :mod:`aapf_service.step_rule` turns the torque into a step,
:mod:`aapf_service.approach` says which target attracts the grasp point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service import kernels
from aapf_service.errors import PlannerError
from aapf_service.fields import (
    adaptive_repulsion,
    classic_repulsion,
    pair_geometry,
    parabolic_conic_force,
    parabolic_conic_potential,
)
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.method import FieldParams, Goal, MethodParams
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import orientation_error

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FieldEvaluation:
    """The fields at one configuration.

    Attributes:
        potential: Total potential ``U`` [J].
        attractive_potential, orientation_potential, repulsive_potential: Its parts [J] (the
            attractive part includes the joint-space attraction to a goal configuration).
        attractive_force: On the grasp point, toward the active target [N].
        orientation_force: Orientation attraction ``F_w`` [N m], world frame.
        repulsive_forces: Total repulsive force on each control point, shape (N, 3) [N].
        torque: ``tau = -dU/dq`` (eq. 15) [N m], or ``None`` without Jacobians.
        attractive_torque, orientation_torque, repulsive_torque: Its parts [N m].
        position_error: Grasp point to the final goal [m].
        target_distance: Grasp point to the active target (pre-grasp or goal) [m].
        orientation_error: Angle to the goal orientation [rad] (nan without one).
        min_clearance: Smallest surface distance between a control point and an obstacle [m]
            (inf without obstacles).
        closest: ``(control point, obstacle id)`` of that pair, or ``None``.
    """

    potential: float
    attractive_potential: float
    orientation_potential: float
    repulsive_potential: float
    attractive_force: FloatArray
    orientation_force: FloatArray
    repulsive_forces: FloatArray
    torque: FloatArray | None
    attractive_torque: FloatArray | None
    orientation_torque: FloatArray | None
    repulsive_torque: FloatArray | None
    position_error: float
    target_distance: float
    orientation_error: float
    min_clearance: float
    closest: tuple[str, str] | None

    @property
    def repulsive_force_norm(self) -> float:
        """Root sum of squares of the per-point repulsive forces [N]."""
        return float(np.linalg.norm(self.repulsive_forces))


class FieldTerms:
    """The total field of one robot model toward one goal, among one obstacle set."""

    def __init__(self, robot: RobotModel, fields: FieldParams, method: MethodParams) -> None:
        self.robot = robot
        self.fields = fields
        self.method = method
        self.obstacles = ObstacleArrays.pack((), fields.repulsive_gain)
        self.goal: Goal | None = None
        self._grasp_index = robot.grasp_point_index
        self._radii = robot.radii
        self._names = tuple(p.name for p in robot.control_points)
        self._offsets_in_grasp = np.array(
            [
                p.offset_in_grasp if p.offset_in_grasp is not None else (0.0, 0.0, 0.0)
                for p in robot.control_points
            ]
        )
        self._aapf_mask_tool = np.array(
            [p.offset_in_grasp is not None for p in robot.control_points], dtype=np.bool_
        )
        self._aapf_mask_all = np.ones(len(robot.control_points), dtype=np.bool_)
        self._goal_points: FloatArray | None = None
        self._no_torque = np.zeros(robot.model.nv)
        self._no_torque.setflags(write=False)  # shared: the joint-limit term, when off
        self._aapf_mask_grasp = np.zeros(len(robot.control_points), dtype=np.bool_)
        self._aapf_mask_grasp[self._grasp_index] = True
        self.set_obstacles(self.obstacles)
        self.set_goal(None)

    def set_obstacles(self, obstacles: ObstacleArrays) -> None:
        """Replace the obstacle set (packed once, used every tick)."""
        self.obstacles = obstacles
        self._obstacle_adaptive = np.asarray(
            obstacles.adaptive | (self.method.adaptive_obstacles == "all"), dtype=np.bool_
        )

    def set_goal(self, goal: Goal | None) -> None:
        """Replace the goal; with whole-arm AAPF and a goal configuration every control
        sphere's goal position is known."""
        self.goal = goal
        self._goal_points = None
        if goal is not None and goal.configuration is not None and self.method.whole_arm:
            at_goal = self.robot.configuration(goal.configuration)
            self._goal_points = at_goal.point_positions
        count = len(self.robot.control_points)
        self._point_adaptive = np.zeros(count, dtype=np.bool_)
        self._point_goal_positions = np.zeros((count, 3))
        if goal is not None and self.method.adaptive:
            self._point_adaptive = self._aapf_mask().copy()
            self._point_goal_positions = np.ascontiguousarray(self._point_goals())

    def evaluate(self, config: Configuration, target: FloatArray) -> FieldEvaluation:
        """All fields at ``config`` with the grasp point attracted to ``target`` [m] (the goal
        or the pre-grasp), with the joint torques."""
        goal = self.goal
        if goal is None:
            raise PlannerError("fields", "no goal: set one before evaluating the fields")
        f = self.fields
        grasp_position = config.grasp_position
        terms = self._attraction(config, target)
        error = terms.error
        attractive_potential = terms.attractive
        attractive_force = parabolic_conic_force(error, f.attractive_gain, f.attractive_distance)

        orientation_force = np.zeros(3)
        orientation_potential = terms.orientation
        angle = terms.angle
        if terms.rotation_error is not None and goal.orientation_control:
            orientation_force = parabolic_conic_force(
                -terms.rotation_error, f.orientation_gain, f.orientation_distance
            )

        repulsive_forces, repulsive_potential, min_clearance, closest = self._repulsion(config)
        limit_potential, limit_torque = self._joint_limits(config.q)
        repulsive_potential += limit_potential

        configuration_potential = terms.configuration
        configuration_torque = np.zeros(len(config.q))
        if terms.offset is not None:
            configuration_torque = parabolic_conic_force(
                terms.offset, f.configuration_gain, f.configuration_distance
            )

        jacobian = config.grasp_jacobian
        attractive_torque = jacobian[:3].T @ attractive_force + configuration_torque
        orientation_torque = jacobian[3:].T @ orientation_force
        repulsive_torque = (
            np.einsum("nij,ni->j", config.point_jacobians, repulsive_forces) + limit_torque
        )
        torque = attractive_torque + orientation_torque + repulsive_torque

        return FieldEvaluation(
            potential=_total(terms, repulsive_potential),
            attractive_potential=attractive_potential + configuration_potential,
            orientation_potential=orientation_potential,
            repulsive_potential=repulsive_potential,
            attractive_force=attractive_force,
            orientation_force=orientation_force,
            repulsive_forces=repulsive_forces,
            torque=torque,
            attractive_torque=attractive_torque,
            orientation_torque=orientation_torque,
            repulsive_torque=repulsive_torque,
            position_error=math.dist(grasp_position, goal.position),
            target_distance=math.sqrt(float(error @ error)),
            orientation_error=angle,
            min_clearance=min_clearance,
            closest=closest,
        )

    def _aapf_mask(self) -> npt.NDArray[np.bool_]:
        """Control points on which AAPF applies: those whose goal position is known."""
        goal = self.goal
        if self._goal_points is not None:
            return self._aapf_mask_all
        if self.method.adaptive_on_tool and goal is not None and goal.rotation is not None:
            return self._aapf_mask_tool
        return self._aapf_mask_grasp

    def _point_goals(self) -> FloatArray:
        """Goal position of every control point with a known one [m]: all of them with a goal
        configuration (whole arm), else those attached to the grasp frame."""
        goal = self.goal
        assert goal is not None
        if self._goal_points is not None:
            return self._goal_points
        if goal.rotation is None:
            return np.broadcast_to(goal.position, self._offsets_in_grasp.shape)
        return np.asarray(goal.position + self._offsets_in_grasp @ goal.rotation.T)

    def _repulsion(
        self, config: Configuration
    ) -> tuple[FloatArray, float, float, tuple[str, str] | None]:
        """Repulsive forces on the control points, total potential, clearance, closest pair.

        Only pairs inside their influence distance contribute (the fields are exactly zero
        beyond it). One compiled pass over the pairs (:func:`aapf_service.kernels.repulsion`);
        :meth:`repulsion_reference` is its NumPy twin.
        """
        obstacles = self.obstacles
        if len(obstacles) == 0:
            return np.zeros_like(config.point_positions), 0.0, math.inf, None
        f = self.fields
        forces, potential, clearance, n, m = kernels.repulsion(
            config.point_positions,
            self._radii,
            obstacles.centers,
            obstacles.radii,
            obstacles.influences,
            obstacles.gains,
            self._point_adaptive,
            self._obstacle_adaptive,
            self._point_goal_positions,
            f.adaptive_exponent,
            f.adaptive_length_scale,
            f.min_distance,
        )
        return forces, potential, clearance, (self._names[n], obstacles.ids[m])

    def repulsion_reference(
        self, config: Configuration
    ) -> tuple[FloatArray, float, float, tuple[str, str] | None]:
        """:meth:`_repulsion` in NumPy (the reference the tests compare with): the pairs
        screened on the distance matrix, the forces computed for those inside alone."""
        obstacles = self.obstacles
        points = config.point_positions
        forces = np.zeros_like(points)
        if len(obstacles) == 0:
            return forces, 0.0, math.inf, None
        f = self.fields
        matrix = config.obstacle_distances(obstacles)
        n_closest, m_closest = divmod(int(np.argmin(matrix)), len(obstacles))
        closest_geometry = pair_geometry(
            points[[n_closest]],
            self._radii[[n_closest]],
            obstacles.centers[[m_closest]],
            obstacles.radii[[m_closest]],
        )
        clearance = float(closest_geometry.distance[0])
        closest = (self._names[n_closest], obstacles.ids[m_closest])
        # A margin keeps pairs whose screened distance is within round-off of the influence.
        n, m = np.nonzero(matrix <= obstacles.influences[None, :] + 1e-6)
        if n.size == 0:
            return forces, 0.0, clearance, closest
        geometry = pair_geometry(
            points[n], self._radii[n], obstacles.centers[m], obstacles.radii[m]
        )
        influence, gain = obstacles.influences[m], obstacles.gains[m]
        potential, magnitude = classic_repulsion(geometry.distance, influence, gain, f.min_distance)
        contributions = magnitude[:, None] * geometry.direction
        if self.method.adaptive:
            # AAPF replaces classic APF on the pairs (control point with a goal, adaptive obstacle).
            marked = obstacles.adaptive[m] | (self.method.adaptive_obstacles == "all")
            adaptive = np.flatnonzero(self._aapf_mask()[n] & marked)
            if adaptive.size:
                rows = n[adaptive]
                to_goal = self._point_goals()[rows] - points[rows]
                goal_distance = np.sqrt(np.einsum("kd,kd->k", to_goal, to_goal))
                toward_goal = (
                    to_goal / np.where(goal_distance > 1e-12, goal_distance, np.inf)[:, None]
                )
                a_potential, rep1, rep2 = adaptive_repulsion(
                    geometry.distance[adaptive],
                    influence[adaptive],
                    gain[adaptive],
                    goal_distance,
                    f.adaptive_exponent,
                    f.adaptive_length_scale,
                    f.min_distance,
                )
                potential[adaptive] = a_potential
                contributions[adaptive] = (
                    rep1[:, None] * geometry.direction[adaptive] + rep2[:, None] * toward_goal
                )
        np.add.at(forces, n, contributions)
        return forces, float(potential.sum()), clearance, closest

    def potential(self, q: FloatArray, target: FloatArray) -> float:
        """Total potential at ``q`` [J] (forward kinematics only, no Jacobians, no forces): the
        same sum as :meth:`evaluate`'s ``potential``, to the bit."""
        config = self.robot.configuration(q)
        repulsive = self._repulsion(config)[1] + self._joint_limits(config.q)[0]
        return _total(self._attraction(config, target), repulsive)

    def _joint_limits(self, q: FloatArray) -> tuple[float, FloatArray]:
        """The joint-limit repulsion's potential [J] and torque [N m] at ``q`` (zero when its
        gain is 0)."""
        f = self.fields
        if f.joint_limit_gain <= 0.0:
            return 0.0, self._no_torque
        return joint_limit_repulsion(
            q,
            self.robot.lower_limits,
            self.robot.upper_limits,
            f.joint_limit_gain,
            f.joint_limit_distance,
            f.min_distance,
        )

    def _attraction(self, config: Configuration, target: FloatArray) -> _AttractionTerms:
        """The attractive, orientation and configuration potentials at ``config`` with the grasp
        point attracted to ``target`` [m], and the errors their forces need."""
        goal = self.goal
        assert goal is not None
        f = self.fields
        error = config.grasp_position - target
        attractive = parabolic_conic_potential(error, f.attractive_gain, f.attractive_distance)
        rotation_error = None
        orientation = 0.0
        angle = math.nan
        if goal.rotation is not None:
            rotation_error = orientation_error(config.grasp_rotation, goal.rotation)
            angle = math.sqrt(float(rotation_error @ rotation_error))
            if goal.orientation_control:
                orientation = parabolic_conic_potential(
                    -rotation_error, f.orientation_gain, f.orientation_distance
                )
        offset = None
        configuration = 0.0
        if goal.configuration is not None and self._goal_points is not None:
            offset = config.q - goal.configuration
            configuration = parabolic_conic_potential(
                offset, f.configuration_gain, f.configuration_distance
            )
        return _AttractionTerms(
            error, attractive, rotation_error, angle, orientation, offset, configuration
        )


@dataclass(frozen=True, eq=False)
class _AttractionTerms:
    """The goal's terms at one configuration (:meth:`FieldTerms._attraction`).

    Attributes:
        error: Grasp point minus the target [m].
        attractive: Its potential [J].
        rotation_error: The orientation error (``log3``) [rad], ``None`` without a goal
            orientation.
        angle: Its norm [rad] (``nan`` without one).
        orientation: The orientation potential [J] (0 without orientation control).
        offset: Joint positions minus the goal configuration [rad], ``None`` without one.
        configuration: Its potential [J].
    """

    error: FloatArray
    attractive: float
    rotation_error: FloatArray | None
    angle: float
    orientation: float
    offset: FloatArray | None
    configuration: float


def joint_limit_repulsion(
    q: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    gain: float,
    influence: float,
    floor: float,
) -> tuple[float, FloatArray]:
    """Repulsion of each joint from its nearer limit, Khatib's form in joint space:
    ``U = sum_j k_l (1/rho_j - 1/rho_0)^2 / 2`` over the joints within ``rho_0`` of a limit,
    ``rho_j`` the distance to it [rad] (at least ``floor``), and the torque ``-dU/dq``
    [N m], pointing away from the limit. Zero, with a zero torque, beyond ``rho_0``.

    Args:
        q: Joint positions [rad].
        lower, upper: Joint limits [rad].
        gain: ``k_l`` [N m rad].
        influence: ``rho_0`` [rad].
        floor: Smallest ``rho`` used [rad] (the step rule keeps a margin from the limits).
    """
    to_lower, to_upper = q - lower, upper - q
    rho = np.minimum(to_lower, to_upper)
    inside = rho < influence
    if not np.any(inside):
        return 0.0, np.zeros(len(q))
    clamped = np.maximum(rho, floor)
    excess = np.where(inside, 1.0 / clamped - 1.0 / influence, 0.0)
    potential = 0.5 * gain * float(excess @ excess)
    # d rho / d q = +1 nearer the lower limit, -1 nearer the upper; below the floor the force
    # is clamped at its value there, as the obstacles' repulsion is (fields.min_distance)
    away = np.where(to_lower <= to_upper, 1.0, -1.0)
    torque = gain * excess / (clamped * clamped) * away
    return potential, np.asarray(torque, dtype=np.float64)


def _total(terms: _AttractionTerms, repulsive: float) -> float:
    """The total potential [J]: one sum, in one order, for :meth:`FieldTerms.evaluate` and
    :meth:`FieldTerms.potential`."""
    return terms.attractive + terms.configuration + terms.orientation + repulsive
