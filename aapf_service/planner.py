"""The field planner: fields on the control points, mapped to a joint motion (eq. 8 and 15).

One call of :meth:`FieldPlanner.step` is one planner tick: forward kinematics and Jacobians once
(:class:`~aapf_service.kinematics.Configuration`), the attractive, orientation and repulsive
fields on every control point, then a joint motion by the documented step rule.

Total artificial joint torque (eq. 15, with the defects of the paper's code removed)::

    tau = J_v,grasp^T F_att + J_w,grasp^T F_w + sum_i J_v,i^T F_rep,i  = -dU/dq

where ``U = U_att + U_w + sum U_rep`` is the total potential, so ``tau`` is exactly its negative
gradient in joint space (checked by finite differences in the tests).

Step rules (joint velocity ``v`` [rad/s] over one period ``dt`` [s]):

- mapping: ``transpose`` (the paper): ``v = k tau`` with the joint mobility ``k``
  [rad/s per N m]; ``dls``: ``v = (J^T G J + lambda^2 I)^-1 tau`` with the grasp frame's Jacobian
  (see :meth:`FieldPlanner._direction`). Both are descent directions of ``U``.
- caps: the whole vector is scaled down (direction kept) when a joint would exceed its speed
  cap, or the grasp frame would move faster than it could brake to its target
  (:class:`StepParams` ``approach_*``); repulsion that dominates the attraction is exempt from
  the approach caps (:meth:`FieldPlanner._proposals`).
- ``gradient``: ``q_next = clip(q + v dt)`` inside the joint limits shrunk by a margin: gradient
  descent on ``U`` with a fixed gain, as in the paper.
- ``monotone``: then backtracking: the step is halved until the total potential decreases; if
  no fraction of any proposal decreases ``U``, the arm does not move (a stationary point of
  ``U``: the goal, or a local minimum). ``U`` never increases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.fields import (
    adaptive_repulsion,
    classic_repulsion,
    pair_geometry,
    parabolic_conic_force,
    parabolic_conic_potential,
)
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import orientation_error

FloatArray = npt.NDArray[np.float64]


def _check_positive(name: str, value: float, unit: str, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
    if not ok:
        raise ConfigError(name, value, f"a finite value {'>=' if allow_zero else '>'} 0 {unit}")


@dataclass(frozen=True)
class FieldParams:
    """Gains and distances of the fields.

    Attributes:
        attractive_gain: ``zeta`` of the grasp point's attraction [N/m].
        attractive_distance: ``d``, switch from the parabolic to the conic well [m].
        orientation_gain: ``zeta_w`` of the orientation attraction [N m/rad].
        orientation_distance: ``d_w``, parabolic/conic switch of the orientation error [rad].
        repulsive_gain: ``eta`` for obstacles that carry none [N m^3].
        adaptive_exponent: AAPF exponent ``n`` (> 0; > 1 makes the AAPF force vanish at the goal).
        adaptive_length_scale: ``L`` [m]: AAPF uses ``rho_g / L``; the paper's equations are
            ``L = 1 m``.
        min_distance: Floor on surface distances in the repulsive fields [m].
        configuration_gain: ``k_q`` of a joint-space attraction ``k_q |q - q_g|^2 / 2`` to the
            goal's configuration, when whole-arm AAPF has one [N m/rad]. It vanishes at the goal
            (which stays an exact equilibrium) and, through the damped least-squares mapping,
            acts mostly where the grasp frame's task leaves the arm free: which way the elbow
            and the wrist fold (from a singular start, the task alone picks a branch at
            random). 0: off.
        configuration_distance: Beyond this joint-space distance from the goal configuration
            the joint attraction's potential is conic (its torque no larger than
            ``k_q d_q``) [rad]; inf (the default): parabolic everywhere. Saturating it at 0.3
            to 0.6 rad let the shelf slot stall (docs/safety.md).
    """

    attractive_gain: float = 500.0
    attractive_distance: float = 0.01
    orientation_gain: float = 20.0
    orientation_distance: float = 0.05
    repulsive_gain: float = 2e-4
    adaptive_exponent: float = 2.0
    adaptive_length_scale: float = 1.0
    min_distance: float = 1e-3
    configuration_gain: float = 0.0
    configuration_distance: float = math.inf

    def __post_init__(self) -> None:
        _check_positive("fields.attractive_gain", self.attractive_gain, "N/m")
        _check_positive("fields.attractive_distance", self.attractive_distance, "m")
        _check_positive("fields.orientation_gain", self.orientation_gain, "N m/rad")
        _check_positive("fields.orientation_distance", self.orientation_distance, "rad")
        _check_positive("fields.repulsive_gain", self.repulsive_gain, "N m^3", allow_zero=True)
        _check_positive("fields.adaptive_exponent", self.adaptive_exponent, "")
        _check_positive("fields.adaptive_length_scale", self.adaptive_length_scale, "m")
        _check_positive("fields.min_distance", self.min_distance, "m")
        _check_positive(
            "fields.configuration_gain", self.configuration_gain, "N m/rad", allow_zero=True
        )
        if not self.configuration_distance > 0.0:
            raise ConfigError(
                "fields.configuration_distance", self.configuration_distance, "> 0 rad (inf: off)"
            )


@dataclass(frozen=True)
class MethodParams:
    """Which variant of the method runs.

    Attributes:
        adaptive: AAPF between adaptive obstacles and the control points with a goal; classic
            APF for every other pair. False: classic APF everywhere.
        adaptive_on_tool: AAPF also on the control points rigidly attached to the grasp frame
            (flange and tool), whose goals follow from the goal pose; False: the grasp point only
            (the paper).
        adaptive_obstacles: Against which obstacles AAPF applies on those points: ``"marked"``
            (the paper: obstacles flagged ``adaptive``, e.g. the tray) or ``"all"`` (every
            obstacle, so that the goal pose is an equilibrium of their fields; the clearance
            layer, not the repulsion, keeps the distance).
        whole_arm: AAPF on every control sphere, whose goal positions come from the goal's
            configuration, when the goal has one (else as ``adaptive_on_tool`` says): the goal
            configuration is then an exact equilibrium of the total field.
        attraction_mapping: ``"transpose"`` (the paper: ``J^T F``) or ``"dls"``: the attractive
            and orientation forces as a task-space velocity through damped least squares.
        step_rule: ``"gradient"`` or ``"monotone"`` (see the module's documentation).
        pregrasp_distance: Distance of a pre-grasp pose behind the goal along the goal's tool
            axis [m]; the grasp point is first attracted there, then to the goal. 0: no
            pre-grasp. Needs a goal orientation.
        pregrasp_position_tolerance: When the pre-grasp counts as reached [m].
        pregrasp_orientation_tolerance: When the pre-grasp counts as reached [rad].
    """

    adaptive: bool = True
    adaptive_on_tool: bool = False
    adaptive_obstacles: Literal["marked", "all"] = "marked"
    whole_arm: bool = False
    attraction_mapping: Literal["transpose", "dls"] = "transpose"
    step_rule: Literal["gradient", "monotone"] = "gradient"
    pregrasp_distance: float = 0.0
    pregrasp_position_tolerance: float = 0.02
    pregrasp_orientation_tolerance: float = 0.1

    def __post_init__(self) -> None:
        if self.attraction_mapping not in ("transpose", "dls"):
            raise ConfigError(
                "method.attraction_mapping", self.attraction_mapping, '"transpose" or "dls"'
            )
        if self.adaptive_obstacles not in ("marked", "all"):
            raise ConfigError(
                "method.adaptive_obstacles", self.adaptive_obstacles, '"marked" or "all"'
            )
        if self.step_rule not in ("gradient", "monotone"):
            raise ConfigError("method.step_rule", self.step_rule, '"gradient" or "monotone"')
        _check_positive("method.pregrasp_distance", self.pregrasp_distance, "m", allow_zero=True)
        _check_positive("method.pregrasp_position_tolerance", self.pregrasp_position_tolerance, "m")
        _check_positive(
            "method.pregrasp_orientation_tolerance", self.pregrasp_orientation_tolerance, "rad"
        )


PROJECT_METHOD = MethodParams(
    adaptive=True,
    adaptive_on_tool=True,
    adaptive_obstacles="all",
    whole_arm=True,
    attraction_mapping="dls",
    step_rule="monotone",
    pregrasp_distance=0.2,
)
"""The project's method (``docs/paper-reproduction.md``, ``docs/safety.md``): AAPF on every
control sphere against every obstacle (the goal configuration is an exact equilibrium),
orientation control, a pre-grasp, damped least squares and the monotone step rule."""


@dataclass(frozen=True)
class StepParams:
    """How the joint torque becomes a joint motion.

    Attributes:
        period: Planner period ``dt`` [s] (125 Hz: a CB3 controller's rate).
        joint_mobility: ``k``: joint velocity per unit of artificial joint torque [rad/s per N m].
        linear_velocity_gain: DLS mapping: grasp point velocity per newton of attraction [m/s/N].
        angular_velocity_gain: DLS mapping: grasp frame angular velocity per N m of orientation
            attraction [rad/s per N m].
        dls_damping: ``lambda`` of the damped least-squares mapping
            ``(J^T G J + lambda^2 I)^-1``; ``1/lambda^2`` is the joint velocity per unit
            torque [rad/s per N m] where the grasp Jacobian is singular.
        max_joint_velocity: Cap on every joint's speed [rad/s].
        joint_limit_margin: Distance kept from the joint limits [rad].
        max_backtracks: Monotone rule: how many times a step may be halved.
        approach_deceleration: ``a``: the grasp point's speed is capped at
            ``min(sqrt(2 a e), k e) + approach_min_speed``, ``e`` its distance to the target, so
            that the arm can brake to the goal within the motion limits and the closed loop
            (delays, Ruckig) stays well damped near it [m/s^2]; 0 disables the cap.
        approach_gain: ``k`` of that cap [1/s].
        approach_min_speed: Floor of that cap [m/s].
        approach_angular_deceleration: The same for the grasp frame's angular speed and the
            orientation error [rad/s^2] (with orientation control); 0 disables it.
        approach_angular_gain: ``k`` of the angular cap [1/s].
        approach_min_angular_speed: Floor of the angular cap [rad/s].
        approach_length_per_radian: ``L``: the linear cap uses ``e + L theta``, the angular cap
            ``theta + e / L`` [m/rad].
    """

    period: float = 0.008
    joint_mobility: float = 0.15
    linear_velocity_gain: float = 0.05
    angular_velocity_gain: float = 0.5
    dls_damping: float = 0.1
    max_joint_velocity: float = 1.0
    joint_limit_margin: float = 0.02
    max_backtracks: int = 10
    approach_deceleration: float = 0.5
    approach_gain: float = 3.0
    approach_min_speed: float = 0.002
    approach_angular_deceleration: float = 1.0
    approach_angular_gain: float = 3.0
    approach_min_angular_speed: float = 0.005
    approach_length_per_radian: float = 0.2

    def __post_init__(self) -> None:
        _check_positive("step.period", self.period, "s")
        _check_positive("step.joint_mobility", self.joint_mobility, "rad/s per N m")
        _check_positive("step.linear_velocity_gain", self.linear_velocity_gain, "m/s per N")
        _check_positive("step.angular_velocity_gain", self.angular_velocity_gain, "rad/s per N m")
        _check_positive("step.dls_damping", self.dls_damping, "", allow_zero=True)
        _check_positive("step.max_joint_velocity", self.max_joint_velocity, "rad/s")
        _check_positive("step.approach_length_per_radian", self.approach_length_per_radian, "m/rad")
        _check_positive("step.joint_limit_margin", self.joint_limit_margin, "rad", allow_zero=True)
        for name, unit in (
            ("approach_deceleration", "m/s^2"),
            ("approach_gain", "1/s"),
            ("approach_min_speed", "m/s"),
            ("approach_angular_deceleration", "rad/s^2"),
            ("approach_angular_gain", "1/s"),
            ("approach_min_angular_speed", "rad/s"),
        ):
            _check_positive(f"step.{name}", getattr(self, name), unit, allow_zero=True)
        if not (isinstance(self.max_backtracks, int) and 0 <= self.max_backtracks <= 60):
            raise ConfigError("step.max_backtracks", self.max_backtracks, "an integer in [0, 60]")


@dataclass(frozen=True, eq=False)
class Goal:
    """Where the grasp point should go.

    Attributes:
        position: Grasp point goal in the world frame [m].
        rotation: Goal orientation of the grasp frame in the world frame, or ``None``.
        orientation_control: Whether the orientation field acts (needs ``rotation``).
        position_tolerance: Converged when the grasp point is this close [m].
        orientation_tolerance: ... and the orientation error this small [rad].
        configuration: Joint positions at the goal pose that keep every clearance [rad]
            (whole-arm AAPF: every control sphere's goal position), or ``None``.
    """

    position: FloatArray
    rotation: FloatArray | None = None
    orientation_control: bool = True
    position_tolerance: float = 0.01
    orientation_tolerance: float = 0.05
    configuration: FloatArray | None = None

    def __post_init__(self) -> None:
        position = np.asarray(self.position, dtype=np.float64)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise ConfigError("goal.position", self.position, "3 finite coordinates [m]")
        object.__setattr__(self, "position", position)
        if self.rotation is not None:
            rotation = np.asarray(self.rotation, dtype=np.float64)
            if rotation.shape != (3, 3) or not np.allclose(
                rotation @ rotation.T, np.eye(3), atol=1e-6
            ):
                raise ConfigError("goal.rotation", self.rotation, "a 3x3 rotation matrix")
            object.__setattr__(self, "rotation", rotation)
        elif self.orientation_control:
            object.__setattr__(self, "orientation_control", False)
        _check_positive("goal.position_tolerance", self.position_tolerance, "m")
        _check_positive("goal.orientation_tolerance", self.orientation_tolerance, "rad")
        if self.configuration is not None:
            configuration = np.asarray(self.configuration, dtype=np.float64)
            if configuration.shape != (6,) or not np.all(np.isfinite(configuration)):
                raise ConfigError("goal.configuration", self.configuration, "6 joint positions")
            object.__setattr__(self, "configuration", configuration)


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


EVASION_RATIO = 2.0
"""Repulsion this many times stronger (in joint speed) than attraction is evaded unslowed."""


def _approach_cap(error: float, deceleration: float, gain: float, floor: float) -> float:
    """Speed that closes ``error`` braking at ``deceleration``, at most ``gain * error``."""
    return min(math.sqrt(2.0 * deceleration * error), gain * error) + floor


class FieldPlanner:
    """Fields on the control points of one robot model and the step rule that follows them."""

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
        self.obstacles = ObstacleArrays.pack((), self.fields.repulsive_gain)
        self.goal: Goal | None = None
        self.phase = "grasp"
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
        self._aapf_mask_grasp = np.zeros(len(robot.control_points), dtype=np.bool_)
        self._aapf_mask_grasp[self._grasp_index] = True

    # -- inputs -------------------------------------------------------------------------------
    def set_obstacles(self, obstacles: ObstacleArrays) -> None:
        """Replace the obstacle set (packed once, used every tick)."""
        self.obstacles = obstacles

    def set_goal(self, goal: Goal | None) -> None:
        """Replace the goal; a pre-grasp, when configured, is approached first."""
        self.goal = goal
        self._goal_points = None
        if goal is not None and goal.configuration is not None and self.method.whole_arm:
            at_goal = self.robot.configuration(goal.configuration, jacobians=False)
            self._goal_points = at_goal.point_positions
        use_pregrasp = (
            goal is not None and goal.rotation is not None and self.method.pregrasp_distance > 0.0
        )
        self.phase = "pregrasp" if use_pregrasp else "grasp"

    def set_goal_configuration(self, configuration: FloatArray | None) -> None:
        """Replace the goal's configuration (whole-arm AAPF), keeping the approach phase."""
        goal = self.goal
        if goal is None:
            raise ConfigError("goal", None, "a goal before its configuration")
        phase = self.phase
        self.set_goal(replace(goal, configuration=configuration))
        self.phase = phase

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
            raise ConfigError("goal", None, "a goal before evaluating the fields")
        pregrasp = self.pregrasp_position()
        if self.phase == "pregrasp" and pregrasp is not None:
            return pregrasp
        return self.goal.position

    # -- fields -------------------------------------------------------------------------------
    def evaluate(self, config: Configuration) -> FieldEvaluation:
        """All fields at ``config``; torques only when ``config`` has Jacobians."""
        goal = self.goal
        if goal is None:
            raise ConfigError("goal", None, "a goal before evaluating the fields")
        f = self.fields
        grasp_position = config.grasp_position
        error = grasp_position - self.target_position()
        attractive_potential = parabolic_conic_potential(
            error, f.attractive_gain, f.attractive_distance
        )
        attractive_force = parabolic_conic_force(error, f.attractive_gain, f.attractive_distance)

        orientation_force = np.zeros(3)
        orientation_potential = 0.0
        angle = math.nan
        if goal.rotation is not None:
            rotation_error = orientation_error(config.grasp_rotation, goal.rotation)
            angle = float(np.linalg.norm(rotation_error))
            if goal.orientation_control:
                orientation_potential = parabolic_conic_potential(
                    -rotation_error, f.orientation_gain, f.orientation_distance
                )
                orientation_force = parabolic_conic_force(
                    -rotation_error, f.orientation_gain, f.orientation_distance
                )

        repulsive_forces, repulsive_potential, min_clearance, closest = self._repulsion(config)

        configuration_potential = 0.0
        configuration_torque = np.zeros(len(config.q))
        if goal.configuration is not None and self._goal_points is not None:
            offset = config.q - goal.configuration
            configuration_potential = parabolic_conic_potential(
                offset, f.configuration_gain, f.configuration_distance
            )
            configuration_torque = parabolic_conic_force(
                offset, f.configuration_gain, f.configuration_distance
            )

        torque = attractive_torque = orientation_torque = repulsive_torque = None
        if config.grasp_jacobian is not None and config.point_jacobians is not None:
            jacobian = config.grasp_jacobian
            attractive_torque = jacobian[:3].T @ attractive_force + configuration_torque
            orientation_torque = jacobian[3:].T @ orientation_force
            repulsive_torque = np.einsum("nij,ni->j", config.point_jacobians, repulsive_forces)
            torque = attractive_torque + orientation_torque + repulsive_torque

        return FieldEvaluation(
            potential=attractive_potential
            + configuration_potential
            + orientation_potential
            + repulsive_potential,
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
            position_error=float(np.linalg.norm(grasp_position - goal.position)),
            target_distance=float(np.linalg.norm(error)),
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
        beyond it), so the pairs are screened first and the forces computed for those alone.
        """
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

    def potential(self, q: FloatArray) -> float:
        """Total potential at ``q`` [J] (forward kinematics only, no Jacobians)."""
        return self.evaluate(self.robot.configuration(q, jacobians=False)).potential

    # -- motion -------------------------------------------------------------------------------
    def _joint_cap(self, velocity: FloatArray) -> FloatArray:
        """``velocity`` scaled down as a whole (direction kept) to the joint speed cap."""
        peak = float(np.max(np.abs(velocity)))
        cap = self.step_params.max_joint_velocity
        return velocity * (cap / peak) if peak > cap else velocity

    def _approach_scale(
        self, velocity: FloatArray, config: Configuration, evaluation: FieldEvaluation
    ) -> float:
        """Largest factor <= 1 keeping the grasp frame's speed under ``velocity`` within the
        approach caps (see :class:`StepParams`)."""
        s = self.step_params
        jacobian = config.grasp_jacobian
        goal = self.goal
        if jacobian is None or goal is None:
            return 1.0
        twist = jacobian @ velocity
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
            caps.append((float(np.linalg.norm(twist[:3])), cap))
        if s.approach_angular_deceleration > 0.0 and goal.orientation_control:
            cap = _approach_cap(
                angle + distance / length,
                s.approach_angular_deceleration,
                s.approach_angular_gain,
                s.approach_min_angular_speed,
            )
            caps.append((float(np.linalg.norm(twist[3:])), cap))
        return min([1.0] + [cap / speed for speed, cap in caps if speed > cap])

    def _proposals(self, config: Configuration, evaluation: FieldEvaluation) -> list[FloatArray]:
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
        attraction = self._direction(
            config, evaluation.attractive_torque + evaluation.orientation_torque
        )
        repulsion = self._direction(config, evaluation.repulsive_torque)
        whole = self._joint_cap(attraction + repulsion)
        proposals = [whole * self._approach_scale(whole, config, evaluation)]
        if np.linalg.norm(repulsion) > EVASION_RATIO * np.linalg.norm(attraction):
            scale = self._approach_scale(self._joint_cap(attraction), config, evaluation)
            if scale < 1.0:
                proposals.insert(0, self._joint_cap(scale * attraction + repulsion))
        return proposals

    def _direction(self, config: Configuration, torque: FloatArray) -> FloatArray:
        """Joint velocity [rad/s] along which the arm descends ``U``, before the speed cap."""
        s = self.step_params
        if self.method.attraction_mapping == "transpose":
            return s.joint_mobility * torque
        # Levenberg-Marquardt preconditioning with the grasp frame's Jacobian:
        #   v = (J^T G J + lambda^2 I)^-1 tau,   G = diag(I/c_v, I/c_w).
        # For the attractive and orientation terms (tau = J^T F) this is exactly the damped
        # least-squares task velocity J^T (G J J^T + lambda^2 I)^-1 F, i.e. the grasp frame moves
        # at c_v F and rotates at c_w F_w (straight, not the wide arc of the transpose); applied
        # to the whole torque, the matrix is symmetric positive definite, so v is a descent
        # direction of U whatever the repulsive terms are.
        jacobian = config.grasp_jacobian
        assert jacobian is not None
        goal = self.goal
        assert goal is not None
        if goal.orientation_control:
            weights = np.repeat([1.0 / s.linear_velocity_gain, 1.0 / s.angular_velocity_gain], 3)
        else:
            jacobian = jacobian[:3]
            weights = np.full(3, 1.0 / s.linear_velocity_gain)
        metric = jacobian.T @ (weights[:, None] * jacobian) + s.dls_damping**2 * np.eye(6)
        return np.asarray(np.linalg.solve(metric, torque), dtype=np.float64)

    def _update_phase(self, evaluation: FieldEvaluation, config: Configuration) -> bool:
        """Leave the pre-grasp phase once it is reached. True when the phase changed."""
        if self.phase != "pregrasp":
            return False
        goal = self.goal
        assert goal is not None and goal.rotation is not None
        distance = float(np.linalg.norm(config.grasp_position - self.target_position()))
        method = self.method
        if (
            distance <= method.pregrasp_position_tolerance
            and evaluation.orientation_error <= method.pregrasp_orientation_tolerance
        ):
            self.phase = "grasp"
            return True
        return False

    def step(self, q: npt.ArrayLike) -> PlanStep:
        """One planner tick from the measured joint positions ``q`` [rad]."""
        config = self.robot.configuration(q)
        evaluation = self.evaluate(config)
        if self._update_phase(evaluation, config):
            evaluation = self.evaluate(config)
        goal = self.goal
        assert goal is not None
        converged = evaluation.position_error <= goal.position_tolerance and (
            goal.rotation is None or evaluation.orientation_error <= goal.orientation_tolerance
        )
        s = self.step_params
        assert evaluation.torque is not None
        proposals = self._proposals(config, evaluation)
        if self.method.step_rule == "gradient":
            q_next = self.robot.clip_to_limits(
                config.q + proposals[0] * s.period, s.joint_limit_margin
            )
            return PlanStep(
                q_next,
                (q_next - config.q) / s.period,
                evaluation,
                self.phase,
                1.0,
                converged,
                config,
            )
        start = evaluation.potential
        for velocity in proposals:
            fraction = 1.0
            for _ in range(s.max_backtracks + 1):
                q_try = self.robot.clip_to_limits(
                    config.q + fraction * velocity * s.period, s.joint_limit_margin
                )
                if self.potential(q_try) < start:
                    return PlanStep(
                        q_try,
                        (q_try - config.q) / s.period,
                        evaluation,
                        self.phase,
                        fraction,
                        converged,
                        config,
                    )
                fraction *= 0.5
        return PlanStep(
            config.q.copy(), np.zeros_like(config.q), evaluation, self.phase, 0.0, converged, config
        )
