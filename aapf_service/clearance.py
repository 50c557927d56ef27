"""The hard clearance layer: velocity dampers on every sphere pair, solved as a small QP.

After the fields, every tick, the joint velocity ``v_f`` they ask for passes through::

    minimise    |v - v_f|^2
    subject to  approach speed of pair p  <=  xi (d_p - d_s) / (d_i - d_s)   for d_p < d_i
                joint speed and joint-limit dampers (box bounds on v)

for every pair of a control sphere and an obstacle sphere, and of two spheres of non-adjacent
bodies (self-collision), as in NEO (Haviland and Corke): ``d_p`` is the distance between the two
surfaces, ``d_i`` the influence distance, ``d_s`` the safety distance, ``xi`` the approach speed
allowed at ``d_i`` [m/s]; the approach speed is ``-n^T (J_a - J_b) v + n^T v_obstacle`` with
``n`` the unit vector from the other sphere to the arm's. For the sphere pairs (obstacle and
self), ``d_p`` is the distance predicted a short horizon ahead, at the obstacle's velocity and
at the arm's commanded one (speed and separation monitoring), so the dampers brake a fast arm
before it is inside a band too narrow to brake in. At ``d_s`` the pair may not approach at
all; inside it, it must separate at ``xi (d_s - d_p) / (d_i - d_s)`` (capped at
``max_separation_speed``): an arm that finds an obstacle on it moves out. (The layer puts
``d_s`` a ``damper_margin`` of half a millimetre further out than the shield does, so that the
smoothing's small departures from its direction stay clear of the shield's limit.) The QP is
solved by DAQP (a dual active-set solver for small dense QPs); when the dampers cannot all be
met (the arm squeezed, or an obstacle faster than the arm can move away), the layer takes the
velocity that violates them least (weighted slacks), so it always has an answer, and the arm
moves away as fast as it can.

The same dampers hold the body pairs two or three joints apart (on their meshes' convex pieces,
:mod:`aapf_service.self_collision`) and each moving body above the surface the robot stands on
(its lowest point, :mod:`aapf_service.floor`).

No field gain changes the constraints: they are the last word on the joint velocity. Ruckig's
smoothing comes after; :mod:`aapf_service.shield` checks that the commanded positions keep the
clearance too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import daqp
import numpy as np
import numpy.typing as npt

from aapf_service import kernels
from aapf_service.errors import ConfigError
from aapf_service.fields import surface_distance_matrix
from aapf_service.floor import FloorDistances, FloorModel
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.self_collision import NearDistances
from aapf_service.smoothing import MotionLimits

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
SLACK_WEIGHT = 1e4
"""Weight of a damper's violation against the velocity change, when not all can be met
[(rad/s)^2 per (m/s)^2]."""
UNBOUNDED = 1e30
"""A bound that does not bind."""
DAQP_OPTIMAL = 1
"""DAQP's exit flag for an optimal solution (every constraint met)."""


@dataclass(frozen=True)
class ClearanceParams:
    """The clearance layer (``[clearance]``).

    Attributes:
        enabled: Whether the layer acts (off only for the paper's own methods).
        safety_distance: ``d_s``: smallest distance kept between the surfaces of a control
            sphere and an obstacle sphere [m].
        influence_distance: ``d_i``: pairs closer than this are constrained [m].
        approach_speed: ``xi``: approach speed allowed at ``d_i`` [m/s]; it falls linearly to
            zero at ``d_s``.
        self_collision: Whether pairs of non-adjacent bodies are constrained too.
        self_safety_distance: ``d_s`` between two spheres of the arm [m].
        self_influence_distance: ``d_i`` between two spheres of the arm [m].
        near_safety_distance: ``d_s`` between two bodies two or three joints apart (their
            convex mesh pieces, which lie on the meshes) [m]: larger than between spheres,
            which carry their own air, so that the robot's tracking error does not close it.
        near_influence_distance: ``d_i`` between two bodies two or three joints apart (their
            convex mesh pieces) [m]. The UR5's design leaves 1.3 to 1.6 cm between some of
            them in every pose (forearm/wrist 2, wrist 1/wrist 3, base/upper arm): a larger
            influence kept dampers on those pairs all the time, whose linearised rows slowed
            the wrist enough to stall free-space goals. Inside it the damper acts; the shield
            keeps ``self_safety_distance`` whatever it is.
        max_separation_speed: Largest separation speed asked of a pair inside ``d_s`` [m/s].
        prediction_horizon: An obstacle moving toward a sphere counts as closer by its approach
            over this time [s], so the arm starts moving away before it arrives (speed and
            separation monitoring). It should cover what the arm needs to get going (at the
            default limits 0.5 s from rest to 1 rad/s) and the perception's latency (0.1-0.2 s
            from a camera): with 0.4 s a ball thrown at the gripper at 0.6 m/s passed it at
            1.5 to 11.8 cm in 17 end-to-end runs and once touched it (-2 cm) in a soak; with
            0.8 s, 15.1 to 16.6 cm in 10 runs.
        arm_prediction_horizon: The same for the arm's own motion: a control sphere closing on
            an obstacle, or two spheres of the arm closing on each other, at the commanded
            joint velocity count as closer by their approach over this time [s] (0: off).
            Without it a sphere entered the influence distance near the joint speed cap,
            faster than the arm can brake in the band left to the safety distance, and the
            shield had to brake the arm at full deceleration: on benchmark 1's printer
            approaches it replaced 551 of 10,000 commands (stop and go); with 0.4 s, none, and
            the approaches were no slower (687 ticks on average against 713).
        floor: Whether the surface the robot stands on is a constraint (``aapf_service.floor``:
            the bodies from the upper arm to the tool, on their meshes' convex pieces; the
            collision layout only).
        floor_height: The floor's height in the world (the base frame) [m]; 0 is the plane
            of the base's mounting face.
        floor_safety_distance: ``d_s`` between a body and the floor [m].
        floor_influence_distance: ``d_i`` between a body and the floor [m]. Below the upper
            arm's hub (2.8 to 3.2 cm above the mounting face as the shoulder lifts), so that
            the hub, whose lowest point moves as it turns but never gets lower, takes no
            damper.
        joint_limit_distance: Joint-limit damper: within this of a limit (after the motion
            limits' position margin), the speed toward it falls linearly to zero [rad].
        damper_margin: The dampers bring a pair to rest this far outside its safety distance
            [m]; the shield keeps the safety distance itself. Ruckig ramps each joint's
            velocity on its own jerk limit, so the commanded motion leaves the layer's
            direction for a few ticks, and a pair's distance curves along a straight joint
            motion: an arm the dampers held exactly at a safety distance had every further
            step refused by the shield for going micrometres deeper, and stayed there.

    The joint speed cap and the joint-limit margin are the motion limits' (``[limits]``).
    """

    enabled: bool = True
    safety_distance: float = 0.01
    influence_distance: float = 0.08
    approach_speed: float = 0.25
    self_collision: bool = True
    self_safety_distance: float = 0.005
    self_influence_distance: float = 0.05
    near_safety_distance: float = 0.01
    near_influence_distance: float = 0.012
    max_separation_speed: float = 0.1
    prediction_horizon: float = 0.8
    arm_prediction_horizon: float = 0.4
    floor: bool = True
    floor_height: float = 0.0
    floor_safety_distance: float = 0.01
    floor_influence_distance: float = 0.025
    joint_limit_distance: float = 0.2
    damper_margin: float = 0.0005

    def __post_init__(self) -> None:
        for name, unit in (
            ("safety_distance", "m"),
            ("self_safety_distance", "m"),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 0.2):
                raise ConfigError(f"clearance.{name}", value, f"a distance in [0, 0.2] {unit}")
        for name, unit in (
            ("approach_speed", "m/s"),
            ("max_separation_speed", "m/s"),
            ("joint_limit_distance", "rad"),
            ("prediction_horizon", "s"),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"clearance.{name}", value, f"a finite value > 0 {unit}")
        if not (math.isfinite(self.arm_prediction_horizon) and self.arm_prediction_horizon >= 0.0):
            raise ConfigError(
                "clearance.arm_prediction_horizon", self.arm_prediction_horizon, "a time >= 0 s"
            )
        if not (math.isfinite(self.damper_margin) and self.damper_margin >= 0.0):
            raise ConfigError("clearance.damper_margin", self.damper_margin, "a distance >= 0 m")
        if not (self.safety_distance < self.influence_distance <= 1.0):
            raise ConfigError(
                "clearance.influence_distance",
                self.influence_distance,
                "in (clearance.safety_distance, 1] m",
            )
        if not (0.0 <= self.near_safety_distance < self.near_influence_distance <= 1.0):
            raise ConfigError(
                "clearance.near_influence_distance",
                self.near_influence_distance,
                "in (clearance.near_safety_distance, 1] m",
            )
        if not (math.isfinite(self.floor_height) and abs(self.floor_height) <= 2.0):
            raise ConfigError("clearance.floor_height", self.floor_height, "a height in [-2, 2] m")
        if not (0.0 <= self.floor_safety_distance < self.floor_influence_distance <= 1.0):
            raise ConfigError(
                "clearance.floor_influence_distance",
                self.floor_influence_distance,
                "in (clearance.floor_safety_distance, 1] m",
            )
        if not (self.self_safety_distance < self.self_influence_distance <= 1.0):
            raise ConfigError(
                "clearance.self_influence_distance",
                self.self_influence_distance,
                "in (clearance.self_safety_distance, 1] m",
            )
        narrowest = min(
            self.influence_distance - self.safety_distance,
            self.self_influence_distance - self.self_safety_distance,
            self.near_influence_distance - self.near_safety_distance,
            self.floor_influence_distance - self.floor_safety_distance,
        )
        if self.damper_margin >= narrowest:
            raise ConfigError(
                "clearance.damper_margin",
                self.damper_margin,
                f"less than the narrowest band between a safety and an influence distance "
                f"({narrowest:.4f} m)",
            )


@dataclass(frozen=True, eq=False)
class PairClearance:
    """Surface distances of the pairs that matter at one configuration.

    Attributes:
        min_obstacle: Smallest control sphere-obstacle distance [m] (inf without obstacles).
        closest_obstacle: ``(control point, obstacle id)`` of that pair, or ``None``.
        min_self: Smallest distance between spheres of non-adjacent bodies [m] (inf: none).
        closest_self: ``(sphere, sphere)`` of that pair, or ``None`` (or ``(body, body)``
            when the closest is a near pair).
        min_near: Smallest distance between bodies two or three joints apart [m].
        min_floor: Smallest height of a body above the floor [m] (inf: no floor).
        closest_floor: That body, or ``None``.
    """

    min_obstacle: float
    closest_obstacle: tuple[str, str] | None
    min_self: float
    closest_self: tuple[str, str] | None
    min_near: float = math.inf
    min_floor: float = math.inf
    closest_floor: str | None = None


@dataclass(frozen=True, eq=False)
class PairDistances:
    """Surface distances of every pair at one configuration [m] (negative: overlap).

    Attributes:
        obstacles: Control sphere to obstacle, shape (N, M).
        self: The self-collision sphere pairs, shape (P,).
        near: The body pairs two or three joints apart, on their meshes' convex pieces, shape
            (B,) (lower bounds; see :mod:`aapf_service.self_collision`).
        near_detail: Their nearest points and normals, when measured.
        floor: Each floor body's height above the floor, shape (F,) (none without a floor).
        floor_detail: Their lowest points, when measured.
    """

    obstacles: FloatArray
    self: FloatArray
    near: FloatArray
    near_detail: NearDistances | None = None
    floor: FloatArray = field(default_factory=lambda: np.zeros(0))
    floor_detail: FloorDistances | None = None


@dataclass(frozen=True, eq=False)
class ClearanceResult:
    """What the layer did this tick.

    Attributes:
        velocity: The joint velocity it lets through [rad/s].
        constraints: Pair constraints inside their influence distance.
        binding: Of those, how many limit the velocity (active at the solution).
        relaxed: The separations asked for could not all be met and were relaxed.
        clearance: The closest pairs at the configuration.
        distances: Every pair's distance at the configuration.
        q: The configuration [rad].
    """

    velocity: FloatArray
    constraints: int
    binding: int
    relaxed: bool
    clearance: PairClearance
    distances: PairDistances
    q: FloatArray


class ArmClearance:
    """Distances and approach-speed rows of the arm's sphere pairs (obstacles and self)."""

    def __init__(self, robot: RobotModel, params: ClearanceParams) -> None:
        self.robot = robot
        self.params = params
        self.names = tuple(p.name for p in robot.control_points) + tuple(
            f"base_{k}" for k in range(len(robot.base_radii))
        )
        self.radii = robot.radii
        self.all_radii = robot.sphere_radii
        self.self_pairs: IntArray = (
            robot.self_pairs if params.self_collision else np.zeros((0, 2), dtype=np.int64)
        )
        self.self_pair_first = np.ascontiguousarray(self.self_pairs[:, 0], dtype=np.int64)
        self.self_pair_second = np.ascontiguousarray(self.self_pairs[:, 1], dtype=np.int64)
        """The self pairs' first and second spheres, each contiguous (for the kernels)."""
        self._damper_params = np.array(
            (
                params.influence_distance,
                params.safety_distance,
                params.self_influence_distance,
                params.self_safety_distance,
                params.prediction_horizon,
                params.arm_prediction_horizon,
                params.approach_speed,
                params.damper_margin,
                params.max_separation_speed,
            )
        )
        """The parameters :func:`kernels.sphere_damper_rows` reads, in its order (made once,
        not every tick)."""
        self.near = robot.near_pairs if params.self_collision else None
        self.floor = (
            FloorModel(robot, params.floor_height)
            if params.floor and robot.near_pairs is not None
            else None
        )
        """The floor pairs (``None``: no floor, or the paper's layout, which has no meshes)."""
        self._floor_memo: tuple[Configuration, FloorDistances] | None = None

    def self_distances(self, positions: FloatArray) -> FloatArray:
        """Surface distances of the self-collision pairs, shape (P,) [m] (compiled:
        :func:`kernels.pair_gaps`; :meth:`self_distances_reference` is its NumPy twin)."""
        centres = self.robot.sphere_centers(positions)
        return kernels.pair_gaps(
            centres, centres, self.self_pair_first, self.self_pair_second, self.all_radii
        )

    def self_distances_reference(self, positions: FloatArray) -> FloatArray:
        """:meth:`self_distances` in NumPy."""
        centres = self.robot.sphere_centers(positions)
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        return np.asarray(
            np.linalg.norm(centres[a] - centres[b], axis=1) - self.all_radii[a] - self.all_radii[b],
            dtype=np.float64,
        )

    def distances(
        self,
        config: Configuration,
        obstacles: ObstacleArrays,
        near: bool = True,
        floor: bool = True,
    ) -> PairDistances:
        """Every pair's surface distance at ``config`` [m]; near body pairs are measured
        within the self influence distance and bounded beyond (``near=False``: not at all;
        ``floor=False``: no floor pairs)."""
        near_distances = self.near_distances(config.joint_placements) if near else None
        heights = self._floor_heights(config) if floor and self.floor is not None else None
        return PairDistances(
            config.obstacle_distances(obstacles),
            self.self_distances(config.point_positions),
            near_distances.distance if near_distances is not None else np.zeros(0),
            near_distances,
            heights.distance if heights is not None else np.zeros(0),
            heights,
        )

    def _floor_heights(self, config: Configuration) -> FloorDistances:
        """The floor pairs' distances at ``config``, remembered for the last configuration
        asked: the shield measures the candidate's, and the next tick's clearance layer the
        same configuration's (the floor and the arm's meshes never change)."""
        assert self.floor is not None
        if self._floor_memo is None or self._floor_memo[0] is not config:
            self._floor_memo = (config, self.floor.distances(config.joint_placements))
        return self._floor_memo[1]

    def near_distances(
        self, joint_placements: FloatArray, cutoff: float | None = None
    ) -> NearDistances | None:
        """The near body pairs' distances with the joints at ``joint_placements``, measured
        within ``cutoff`` (default: their influence distance); ``None`` without
        self-collision."""
        if self.near is None:
            return None
        if cutoff is None:
            cutoff = self.params.near_influence_distance
        return self.near.measure(joint_placements, cutoff)

    def summarize(self, distances: PairDistances, obstacles: ObstacleArrays) -> PairClearance:
        """The closest obstacle pair and the closest self pair."""
        min_obstacle, closest_obstacle = math.inf, None
        matrix = distances.obstacles
        if matrix.size:
            n, m = divmod(int(np.argmin(matrix)), matrix.shape[1])
            min_obstacle = float(matrix[n, m])
            closest_obstacle = (self.names[n], obstacles.ids[m])
        min_self, closest_self = math.inf, None
        if distances.self.size:
            k = int(np.argmin(distances.self))
            min_self = float(distances.self[k])
            a, b = self.self_pairs[k]
            closest_self = (self.names[a], self.names[b])
        min_near = math.inf
        if distances.near.size and self.near is not None:
            k = int(np.argmin(distances.near))
            min_near = float(distances.near[k])
            if min_near < min_self:
                min_self = min_near
                closest_self = self.near.body_pairs[k]
        min_floor, closest_floor = math.inf, None
        if distances.floor.size and self.floor is not None:
            k = int(np.argmin(distances.floor))
            min_floor, closest_floor = float(distances.floor[k]), self.floor.bodies[k]
        return PairClearance(
            min_obstacle,
            closest_obstacle,
            min_self,
            closest_self,
            min_near,
            min_floor,
            closest_floor,
        )

    def measure(self, config: Configuration, obstacles: ObstacleArrays) -> PairClearance:
        """The closest obstacle pair and the closest self pair at ``config``."""
        return self.summarize(self.distances(config, obstacles), obstacles)

    def goal_pose_clearance(
        self, position: FloatArray, rotation: FloatArray | None, obstacles: ObstacleArrays
    ) -> tuple[float, str, str]:
        """Distance of the spheres fixed to the grasp frame (flange, tool) to the obstacles at
        a goal pose [m], with that pair; ``(inf, "", "")`` without obstacles. Without a goal
        orientation only the sphere at the grasp point has a known position."""
        if not len(obstacles):
            return math.inf, "", ""
        rows = self._goal_pose_rows(rotation)
        centres, radii = self.goal_pose_spheres(position, rotation)
        distance = surface_distance_matrix(centres, radii, obstacles.centers, obstacles.radii)
        n, m = divmod(int(np.argmin(distance)), distance.shape[1])
        return float(distance[n, m]), self.names[rows[n]], obstacles.ids[m]

    def _goal_pose_rows(self, rotation: FloatArray | None) -> list[int]:
        points = self.robot.control_points
        if rotation is None:
            return [self.robot.grasp_point_index]
        return [k for k, p in enumerate(points) if p.offset_in_grasp is not None]

    def goal_pose_spheres(
        self, position: FloatArray, rotation: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """Centres (K, 3) [m] and radii (K,) [m] of the control spheres whose place a goal pose
        fixes (see :meth:`goal_pose_clearance`)."""
        rows = self._goal_pose_rows(rotation)
        points = self.robot.control_points
        offsets = np.array([points[k].offset_in_grasp for k in rows], dtype=np.float64)
        centres = position + offsets @ rotation.T if rotation is not None else position[None]
        return centres, self.radii[rows]

    def goal_pose_floor_clearance(
        self, position: FloatArray, rotation: FloatArray | None
    ) -> tuple[float, str]:
        """Height above the floor [m] of the bodies fixed to the grasp frame (wrist 3, the
        tool) at a goal pose, and the lowest one; without a goal orientation, of the grasp
        point itself; ``(inf, "")`` without a floor."""
        if self.floor is None:
            return math.inf, ""
        if rotation is None:
            return float(position[2]) - self.floor.height, "grasp point"
        grasp = np.eye(4)
        grasp[:3, :3], grasp[:3, 3] = rotation, position
        joint = grasp @ np.linalg.inv(self.robot.grasp_in_parent)
        return self.floor.lowest_on_joint(self.robot.grasp_parent_joint, joint)

    def clear(self, clearance: PairClearance) -> bool:
        """Whether every pair keeps its safety distance."""
        p = self.params
        return clearance.min_obstacle > p.safety_distance and (
            clearance.min_self > p.self_safety_distance
            and clearance.min_near > p.near_safety_distance
            and clearance.min_floor > p.floor_safety_distance
        )

    def damper_rows(
        self,
        config: Configuration,
        obstacles: ObstacleArrays,
        arm_velocity: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, PairDistances]:
        """Constraint rows ``A v <= b`` of the pairs inside their influence distance (sphere
        pairs: at their predicted distance, see ``arm_prediction_horizon``), and every pair's
        distance. ``A`` has the approach speed of each pair per joint velocity, ``b``
        the speed allowed. ``arm_velocity``: the joint velocity the arm is commanded at now
        [rad/s], for ``arm_prediction_horizon`` (``None``: at rest)."""
        p = self.params
        distances = self.distances(config, obstacles)
        if arm_velocity is None:
            arm_velocity = np.zeros(config.q.shape[0])
        sphere_rows, sphere_bounds = self.sphere_rows(config, obstacles, distances, arm_velocity)
        rows: list[FloatArray] = [sphere_rows]
        bounds: list[FloatArray] = [sphere_bounds]
        detail = distances.near_detail
        if detail is not None and self.near is not None:
            close = np.flatnonzero(detail.measured & (detail.distance < p.near_influence_distance))
            if close.size:
                rows.append(-self.near.rows(detail, close, config.joint_jacobian))
                bounds.append(
                    self._allowed(
                        detail.distance[close], p.near_safety_distance, p.near_influence_distance
                    )
                )
        floor = distances.floor_detail
        if floor is not None and self.floor is not None:
            close = np.flatnonzero(floor.distance < p.floor_influence_distance)
            if close.size:
                rows.append(-self.floor.rows(floor, close, config.joint_jacobian))
                bounds.append(
                    self._allowed(
                        floor.distance[close],
                        p.floor_safety_distance,
                        p.floor_influence_distance,
                    )
                )
        if len(rows) == 1:
            return sphere_rows, sphere_bounds, distances
        return np.vstack(rows), np.concatenate(bounds), distances

    def sphere_rows(
        self,
        config: Configuration,
        obstacles: ObstacleArrays,
        distances: PairDistances,
        arm_velocity: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """The dampers of the sphere pairs (obstacle pairs, then self pairs) inside their
        influence at their predicted distance, ``A v <= b`` (compiled:
        :func:`kernels.sphere_damper_rows`; :meth:`sphere_rows_reference` is its NumPy twin)."""
        jacobians = config.point_jacobians
        return kernels.sphere_damper_rows(
            np.ascontiguousarray(config.point_positions),
            np.ascontiguousarray(jacobians),
            np.ascontiguousarray(arm_velocity, dtype=np.float64),
            np.ascontiguousarray(distances.obstacles).reshape(len(self.radii), -1),
            np.ascontiguousarray(obstacles.centers).reshape(-1, 3),
            np.ascontiguousarray(obstacles.velocities).reshape(-1, 3),
            self.robot.sphere_centers(config.point_positions),
            self.self_pair_first,
            self.self_pair_second,
            np.ascontiguousarray(distances.self),
            self._damper_params,
        )

    def sphere_rows_reference(
        self,
        config: Configuration,
        obstacles: ObstacleArrays,
        distances: PairDistances,
        arm_velocity: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`sphere_rows` in NumPy."""
        p = self.params
        jacobians = config.point_jacobians
        positions = config.point_positions
        rows: list[FloatArray] = [np.zeros((0, jacobians.shape[2]))]
        bounds: list[FloatArray] = [np.zeros(0)]
        horizon = p.arm_prediction_horizon
        # Each sphere's speed at the commanded velocity [m/s]: it closes on nothing faster.
        sphere_speeds = np.linalg.norm(jacobians @ arm_velocity, axis=1)
        if distances.obstacles.size:
            matrix = distances.obstacles
            speeds = np.linalg.norm(obstacles.velocities, axis=1)
            reach = (p.influence_distance + speeds * p.prediction_horizon)[None, :]
            n, m = np.nonzero(matrix < reach + horizon * sphere_speeds[:, None])
            if n.size:
                offsets = positions[n] - obstacles.centers[m]
                normals = offsets / np.maximum(np.linalg.norm(offsets, axis=1), 1e-12)[:, None]
                # approach speed = -d' = -n^T J v + n^T v_obstacle
                approach = -np.einsum("kd,kdj->kj", normals, jacobians[n])
                rows.append(approach)
                toward = np.einsum("kd,kd->k", normals, obstacles.velocities[m])
                predicted = (
                    matrix[n, m]
                    - np.maximum(toward, 0.0) * p.prediction_horizon
                    - np.maximum(approach @ arm_velocity, 0.0) * horizon
                )
                bounds.append(
                    self._allowed(predicted, p.safety_distance, p.influence_distance) - toward
                )
        all_speeds = np.concatenate((sphere_speeds, np.zeros(len(self.robot.base_radii))))
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        self_reach = p.self_influence_distance + horizon * (all_speeds[a] + all_speeds[b])
        near = np.flatnonzero(distances.self < self_reach)
        if near.size:
            a, b = a[near], b[near]
            centres = self.robot.sphere_centers(positions)
            offsets = centres[a] - centres[b]
            normals = offsets / np.maximum(np.linalg.norm(offsets, axis=1), 1e-12)[:, None]
            all_jacobians = np.concatenate(
                (jacobians, np.zeros((len(self.robot.base_radii), 3, jacobians.shape[2])))
            )
            relative = all_jacobians[a] - all_jacobians[b]
            approach = -np.einsum("kd,kdj->kj", normals, relative)
            rows.append(approach)
            predicted = distances.self[near] - np.maximum(approach @ arm_velocity, 0.0) * horizon
            bounds.append(
                self._allowed(predicted, p.self_safety_distance, p.self_influence_distance)
            )
        return np.vstack(rows), np.concatenate(bounds)

    def _allowed(self, distance: FloatArray, safety: float, influence: float) -> FloatArray:
        """Approach speed allowed at ``distance`` [m/s] (negative: separation required): zero
        ``damper_margin`` outside the safety distance."""
        p = self.params
        rest = safety + p.damper_margin
        allowed = p.approach_speed * (distance - rest) / (influence - rest)
        return np.asarray(np.maximum(allowed, -p.max_separation_speed), dtype=np.float64)


class ClearanceLayer:
    """Projects the fields' joint velocity onto the velocity dampers (one small QP per tick)."""

    def __init__(self, robot: RobotModel, params: ClearanceParams, limits: MotionLimits) -> None:
        self.robot = robot
        self.params = params
        self.pairs = ArmClearance(robot, params)
        self._lower = robot.lower_limits + limits.position_margin
        self._upper = robot.upper_limits - limits.position_margin
        self._cap = np.array(limits.max_velocity, dtype=np.float64)

    def joint_bounds(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Box bounds on the joint velocity [rad/s]: speed cap and joint-limit dampers."""
        cap = self._cap
        gain = cap / self.params.joint_limit_distance
        lower = np.maximum(-cap, -gain * (q - self._lower))
        upper = np.minimum(cap, gain * (self._upper - q))
        # Outside the margin the damper asks to come back; never more than the cap.
        return np.minimum(lower, cap), np.maximum(upper, -cap)

    def filter(
        self,
        config: Configuration,
        velocity: FloatArray,
        obstacles: ObstacleArrays,
        arm_velocity: FloatArray | None = None,
    ) -> ClearanceResult:
        """The joint velocity closest to ``velocity`` [rad/s] that every damper allows;
        ``arm_velocity``: the joint velocity commanded now [rad/s] (``None``: at rest)."""
        A, b, distances = self.pairs.damper_rows(config, obstacles, arm_velocity)
        clearance = self.pairs.summarize(distances, obstacles)
        lower, upper = self.joint_bounds(config.q)
        desired = np.asarray(velocity, dtype=np.float64)
        if not self.params.enabled:
            return ClearanceResult(desired, 0, 0, False, clearance, distances, config.q)
        tolerance = 1e-9
        inside_box = bool(
            np.all(desired >= lower - tolerance) and np.all(desired <= upper + tolerance)
        )
        if inside_box and (len(b) == 0 or bool(np.all(A @ desired <= b + tolerance))):
            return ClearanceResult(desired, len(b), 0, False, clearance, distances, config.q)
        solution = self._solve(desired, A, b, lower, upper)
        relaxed = False
        if solution is None:
            relaxed = True
            solution = self._solve_softly(desired, A, b, lower, upper)
        binding = int(np.count_nonzero(A @ solution >= b - 1e-6)) if len(b) else 0
        return ClearanceResult(solution, len(b), binding, relaxed, clearance, distances, config.q)

    @staticmethod
    def _solve_softly(
        desired: FloatArray, A: FloatArray, b: FloatArray, lower: FloatArray, upper: FloatArray
    ) -> FloatArray:
        """The dampers cannot all be met (an obstacle faster than the arm can move away, the
        arm squeezed): the velocity that violates them least, ``A v <= b + s`` with slacks
        ``s >= 0`` weighted ``SLACK_WEIGHT``, within the box. Always feasible; zero velocity
        if the solver fails even so."""
        n, k = len(desired), len(b)
        hessian = np.diag(np.concatenate((np.ones(n), np.full(k, SLACK_WEIGHT))))
        solution = _dense_qp(
            hessian,
            np.concatenate((-desired, np.zeros(k))),
            np.hstack((A, -np.eye(k))),
            b,
            np.concatenate((lower, np.zeros(k))),
            np.concatenate((upper, np.full(k, UNBOUNDED))),
        )
        if solution is None:
            return np.zeros(n)
        return np.clip(solution[:n], lower, upper)

    @staticmethod
    def _solve(
        desired: FloatArray, A: FloatArray, b: FloatArray, lower: FloatArray, upper: FloatArray
    ) -> FloatArray | None:
        n = len(desired)
        x = _dense_qp(np.eye(n), -desired, A, b, lower, upper)
        if x is None:
            return None
        # Accept only a solution that really meets the constraints (to round-off).
        if np.any(x < lower - 1e-6) or np.any(x > upper + 1e-6):
            return None
        if len(b) and np.any(A @ x > b + 1e-6):
            return None
        return np.clip(x, lower, upper)


def _dense_qp(
    hessian: FloatArray,
    linear: FloatArray,
    A: FloatArray,
    b: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
) -> FloatArray | None:
    """``argmin 1/2 x^T H x + g^T x`` subject to ``A x <= b`` and ``lower <= x <= upper``, or
    ``None`` when infeasible or not solved.

    DAQP (a dual active-set solver for small dense QPs, as in real-time MPC): some ten to
    three hundred damper rows on six joints. It replaced proxsuite's dense ProxQP, which took
    about 2 ms a tick on the printer approach (DAQP 0.08 ms) and reported 11 of 1,069 feasible
    problems there as unsolved, sending them to the slack QP (60-77 ms each); where both solved,
    the solutions agree to 1e-6 rad/s.
    """
    n = len(linear)
    rows = np.ascontiguousarray(A, dtype=np.float64).reshape(-1, n)
    upper_bounds = np.concatenate((upper, b))
    lower_bounds = np.concatenate((lower, np.full(len(b), -UNBOUNDED)))
    sense = np.zeros(len(upper_bounds), dtype=np.int32)
    x, _, exitflag, _ = daqp.solve(
        np.ascontiguousarray(hessian, dtype=np.float64),
        np.ascontiguousarray(linear, dtype=np.float64),
        rows,
        upper_bounds,
        lower_bounds,
        sense,
    )
    if exitflag != DAQP_OPTIMAL:
        return None
    return np.asarray(x, dtype=np.float64)
