"""What the method is configured with: the fields' gains, the variant of the method, the step
rule's parameters, and the goal (value types only; the planner's pieces use them).

``planner.py`` says how they combine; ``docs/paper-reproduction.md`` how they map to the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError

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
        adaptive_exponent: AAPF exponent ``n`` (>= 1: below 1 the force grows without bound
            near the goal; > 1 makes it vanish there).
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
        joint_limit_gain: ``k_l`` of a repulsion from each joint's nearer limit,
            ``k_l (1/rho - 1/rho_0)^2 / 2`` within ``rho_0`` of it (``rho`` the distance to
            the limit) [N m rad]; 0 (the default): off (the step rule still keeps
            ``step.joint_limit_margin`` from the limits).
        joint_limit_distance: ``rho_0``: that repulsion's influence [rad].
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
    joint_limit_gain: float = 0.0
    joint_limit_distance: float = 0.3

    def __post_init__(self) -> None:
        _check_positive("fields.attractive_gain", self.attractive_gain, "N/m")
        _check_positive("fields.attractive_distance", self.attractive_distance, "m")
        _check_positive("fields.orientation_gain", self.orientation_gain, "N m/rad")
        _check_positive("fields.orientation_distance", self.orientation_distance, "rad")
        _check_positive("fields.repulsive_gain", self.repulsive_gain, "N m^3", allow_zero=True)
        if not (math.isfinite(self.adaptive_exponent) and self.adaptive_exponent >= 1.0):
            # Below 1 the AAPF term n rho_g^(n-1) grows without bound as a point nears its goal.
            raise ConfigError(
                "fields.adaptive_exponent", self.adaptive_exponent, "a finite value >= 1"
            )
        _check_positive("fields.adaptive_length_scale", self.adaptive_length_scale, "m")
        _check_positive("fields.min_distance", self.min_distance, "m")
        _check_positive(
            "fields.configuration_gain", self.configuration_gain, "N m/rad", allow_zero=True
        )
        if not self.configuration_distance > 0.0:
            raise ConfigError(
                "fields.configuration_distance", self.configuration_distance, "> 0 rad (inf: off)"
            )
        _check_positive(
            "fields.joint_limit_gain", self.joint_limit_gain, "N m rad", allow_zero=True
        )
        _check_positive("fields.joint_limit_distance", self.joint_limit_distance, "rad")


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
        singularity_threshold: ``epsilon``: below this smallest singular value of the
            weighted grasp Jacobian ``G^(1/2) J`` the DLS damping grows (Nakamura and
            Hanafusa's variable damping), ``lambda^2 = dls_damping^2 + singularity_damping^2
            (1 - (sigma / epsilon)^2)``, so that joint speeds along a direction the grasp
            frame cannot move in stay bounded near a singularity; 0 (the default): off.
        singularity_damping: ``lambda_max`` of that growth (at ``sigma = 0``).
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
    singularity_threshold: float = 0.0
    singularity_damping: float = 0.5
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
        # 0 would make the DLS mapping singular where the grasp Jacobian is (the upright start).
        _check_positive("step.dls_damping", self.dls_damping, "")
        _check_positive(
            "step.singularity_threshold", self.singularity_threshold, "", allow_zero=True
        )
        _check_positive("step.singularity_damping", self.singularity_damping, "")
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
        pregrasp_configuration: Joint positions at the pre-grasp pose nearest
            ``configuration``, clear when it was solved with it [rad] (where an escape's
            joint path goes), or ``None``.
    """

    position: FloatArray
    rotation: FloatArray | None = None
    orientation_control: bool = True
    position_tolerance: float = 0.01
    orientation_tolerance: float = 0.05
    configuration: FloatArray | None = None
    pregrasp_configuration: FloatArray | None = None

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
        for name in ("configuration", "pregrasp_configuration"):
            value = getattr(self, name)
            if value is not None:
                joints = np.asarray(value, dtype=np.float64)
                if joints.shape != (6,) or not np.all(np.isfinite(joints)):
                    raise ConfigError(f"goal.{name}", value, "6 joint positions")
                object.__setattr__(self, name, joints)
