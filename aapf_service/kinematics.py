"""The UR5 model and its control points, behind one object per configuration.

``RobotModel`` loads ``ur5_robot.urdf`` from example-robot-data with Pinocchio, fits the
collision model's spheres to its collision meshes (:mod:`aapf_service.collision_model`) and adds
one operational frame per control point and one for the grasp point (TCP). ``Configuration`` runs
forward kinematics (and, when asked, the frame Jacobians) once for a joint vector; the fields read
poses and Jacobians only through it. They come from one compiled pass over the serial chain
(:func:`aapf_service.kernels.chain_kinematics`, built from Pinocchio's model: its joint
placements and axes), which the tests compare with Pinocchio's own ``computeJointJacobians`` and
``getFrameJacobian`` (:func:`pinocchio_kinematics`) to round-off.

Frames: the world frame is the URDF's ``base_link``. Jacobians are ``LOCAL_WORLD_ALIGNED``: the
linear rows give the velocity of the point in the world frame [m/s per rad/s], the angular rows
the angular velocity of the frame in the world frame [rad/s per rad/s].
"""

from __future__ import annotations

import functools
import math
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service import JOINT_NAMES, kernels
from aapf_service.collision_model import (
    BASE_BODY,
    SELF_COLLISION_CHAIN_DISTANCE,
    TOOL_BODY,
    BodySpheres,
    ToolParams,
    chain_distance,
    fit_link_spheres,
    load_collision_geometry,
    tool_spheres,
)
from aapf_service.errors import ConfigError, ModelError
from aapf_service.fields import surface_distance_matrix
from aapf_service.obstacles import ObstacleArrays
from aapf_service.self_collision import NearPairs, near_pairs_for

FloatArray = npt.NDArray[np.float64]

RECENT_CONFIGURATIONS = 4
"""How many computed configurations a robot model remembers (see ``configuration``)."""
URDF_RELATIVE_PATH = Path("ur_description") / "urdf" / "ur5_robot.urdf"
GRASP_FRAME = "grasp"
"""Name of the operational frame added at the grasp point (TCP)."""


def example_robot_data_dir() -> Path:
    """Directory of example-robot-data's robots (the root of its ``package://`` paths)."""
    for entry in sys.path:
        candidate = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if (candidate / URDF_RELATIVE_PATH).is_file():
            return candidate
    raise ModelError("example-robot-data", "ur5_robot.urdf not found on sys.path; is it installed?")


def default_urdf_path() -> Path:
    """Path of the UR5 URDF shipped with example-robot-data."""
    return example_robot_data_dir() / URDF_RELATIVE_PATH


def urdf_joint_limits(urdf_path: Path | None = None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Lower and upper joint position limits [rad] of a URDF (default: the UR5's), read with
    Pinocchio (for processes that need the limits but not a :class:`RobotModel`)."""
    model = pin.buildModelFromUrdf(str(urdf_path if urdf_path is not None else default_urdf_path()))
    return tuple(float(v) for v in model.lowerPositionLimit), tuple(
        float(v) for v in model.upperPositionLimit
    )


Vec3 = tuple[float, float, float]

PAPER_POINT_FRAMES: tuple[str, ...] = (
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
    GRASP_FRAME,
)
"""The paper's six control points: the link frame origins and the grasp point."""

SELF_COLLISION_SAMPLES = 256
"""Random configurations that decide which sphere pairs of two bodies always touch."""
HOME = (0.0, -math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, 0.0)
"""The arm upright, the UR5's usual home pose [rad]."""


@dataclass(frozen=True)
class ModelParams:
    """How the UR5 and its tool are modelled.

    Attributes:
        urdf_path: URDF file; empty means example-robot-data's ``ur5_robot.urdf``.
        tcp_offset: Grasp point along tool0's z axis [m] (0.15 m: the tip of the default tool).
        layout: ``"collision"``: the control points are the collision model's spheres, fitted to
            every link's collision mesh plus the tool (:mod:`aapf_service.collision_model`);
            ``"paper"``: the paper's six points (``PAPER_POINT_FRAMES``), for the paper's
            experiment.
        sphere_spacing: Collision model: about one sphere per this length of a link's largest
            extent [m]; smaller fits tighter with more spheres.
        paper_point_radius: Paper layout: radius of every control point [m] (the paper treats
            them as points: 0).
        tool_length, tool_radius, tool_finger_length, tool_finger_opening,
        tool_finger_thickness: The tool on the flange (:class:`ToolParams`) [m].
    """

    urdf_path: str = ""
    tcp_offset: float = 0.15
    layout: Literal["collision", "paper"] = "collision"
    sphere_spacing: float = 0.045
    paper_point_radius: float = 0.0
    tool_length: float = 0.15
    tool_radius: float = 0.025
    tool_finger_length: float = 0.0
    tool_finger_opening: float = 0.0
    tool_finger_thickness: float = 0.01

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tcp_offset) and 0.0 <= self.tcp_offset <= 0.5):
            raise ConfigError("model.tcp_offset", self.tcp_offset, "a length in [0, 0.5] m")
        if self.layout not in ("collision", "paper"):
            raise ConfigError("model.layout", self.layout, '"collision" or "paper"')
        if not (math.isfinite(self.sphere_spacing) and 0.01 <= self.sphere_spacing <= 0.3):
            raise ConfigError("model.sphere_spacing", self.sphere_spacing, "[0.01, 0.3] m")
        if not (math.isfinite(self.paper_point_radius) and 0.0 <= self.paper_point_radius < 0.2):
            raise ConfigError("model.paper_point_radius", self.paper_point_radius, "[0, 0.2) m")
        self.tool  # noqa: B018 - validates the tool's parameters

    @property
    def tool(self) -> ToolParams:
        """The tool's geometry."""
        return ToolParams(
            length=self.tool_length,
            radius=self.tool_radius,
            finger_length=self.tool_finger_length,
            finger_opening=self.tool_finger_opening,
            finger_thickness=self.tool_finger_thickness,
        )


@dataclass(frozen=True)
class ControlPoint:
    """A sphere attached to the arm on which the fields act.

    Attributes:
        name: Unique name, e.g. ``forearm_3``.
        frame_id: Pinocchio frame at the sphere's centre.
        radius: Sphere radius [m].
        body: Name of the body it belongs to (:data:`collision_model.BODY_CHAIN`).
        offset_in_grasp: Centre in the grasp frame [m] when the point is rigidly attached to the
            grasp frame (the wrist-3 body: flange and tool), else ``None``. Such a point has a
            known goal position once the grasp pose is given.
    """

    name: str
    frame_id: int
    radius: float
    body: str
    offset_in_grasp: Vec3 | None


MESH_SAMPLE_STEP = 0.004
"""Grid on the collision meshes' triangles for the sphere fit [m] (the spheres are padded by
this over sqrt(3), 2.3 mm)."""


@functools.lru_cache(maxsize=4)
def fitted_link_spheres(urdf_path: str, sphere_spacing: float) -> tuple[BodySpheres, ...]:
    """The collision model's link spheres for a URDF, fitted once per process (about 1 s)."""
    model = pin.buildModelFromUrdf(urdf_path)
    geometry = load_collision_geometry(
        model, Path(urdf_path), example_robot_data_dir().parent.parent
    )
    return fit_link_spheres(model, geometry, sphere_spacing, MESH_SAMPLE_STEP)


class RobotModel:
    """The UR5 as Pinocchio sees it, with the grasp frame and the control point frames added.

    Attributes:
        model: The Pinocchio model (do not modify).
        joint_names: Joint names in the project's order.
        lower_limits: Lower joint position limits [rad].
        upper_limits: Upper joint position limits [rad].
        velocity_limits: Joint velocity limits from the URDF [rad/s].
        control_points: The moving spheres on which the fields act (shoulder to tool).
        base_centers: Spheres of the fixed base in the world frame, shape (B, 3) [m] (collision
            layout; they only take part in self-collision).
        base_radii: Their radii, shape (B,) [m].
        self_pairs: Sphere pairs checked for self-collision, shape (P, 2): indices into the
            control points followed by the base spheres (``N + b`` is base sphere ``b``);
            bodies at least ``SELF_COLLISION_CHAIN_DISTANCE`` apart.
        near_pairs: The bodies closer in the chain, checked on their meshes' convex pieces.
        grasp_frame_id: Pinocchio frame id of the grasp point.
    """

    def __init__(self, params: ModelParams | None = None) -> None:
        self.params = params if params is not None else ModelParams()
        path = Path(self.params.urdf_path) if self.params.urdf_path else default_urdf_path()
        if not path.is_file():
            raise ModelError(str(path), "URDF file not found")
        self.model = pin.buildModelFromUrdf(str(path))
        names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        if names != JOINT_NAMES or self.model.nq != len(JOINT_NAMES):
            raise ModelError(str(path), f"expected the joints {JOINT_NAMES}, found {names}")
        self.urdf_path = path
        self.joint_names = JOINT_NAMES
        self.lower_limits: FloatArray = self.model.lowerPositionLimit.copy()
        self.upper_limits: FloatArray = self.model.upperPositionLimit.copy()
        self.velocity_limits: FloatArray = self.model.velocityLimit.copy()

        tool0 = self.model.frames[self._frame_id("tool0")]
        grasp_placement = tool0.placement * pin.SE3(
            np.eye(3), np.array([0.0, 0.0, self.params.tcp_offset])
        )
        self.grasp_frame_id = self.model.addFrame(
            pin.Frame(GRASP_FRAME, tool0.parentJoint, grasp_placement, pin.FrameType.OP_FRAME)
        )
        self.grasp_parent_joint = int(tool0.parentJoint)
        """The joint the grasp frame is fixed to (Pinocchio joint index)."""
        self.grasp_in_parent: FloatArray = grasp_placement.homogeneous.copy()
        """The grasp frame's placement in that joint's frame, homogeneous (4, 4) [m]."""
        self.base_centers: FloatArray = np.zeros((0, 3))
        self.base_radii: FloatArray = np.zeros(0)
        self.control_points = self._add_control_points(path)
        self.data = self.model.createData()
        frames = [self.model.frames[p.frame_id] for p in self.control_points]
        self.point_joints = np.array([f.parentJoint for f in frames], dtype=np.int64)
        """Parent joint of every control point (Pinocchio joint index, 1-based)."""
        self.point_local = np.array([f.placement.translation for f in frames], dtype=np.float64)
        """Every control point's centre in its parent joint's frame [m]."""
        # Serial chain: joint column c moves a point on joint j iff c < j (columns are 0-based).
        self.point_support = np.arange(self.model.nv)[None, :] < self.point_joints[:, None]
        self.radii: FloatArray = np.array([p.radius for p in self.control_points])
        """Control point radii [m], in the order of ``control_points``."""
        self.joint_axes = self._joint_axes()
        """Each joint's rotation axis in its own frame: 0, 1, 2 for x, y, z."""
        self._parents = np.array(self.model.parents, dtype=np.int64)
        self._joint_rotations = np.array([p.rotation for p in self.model.jointPlacements])
        self._joint_translations = np.array([p.translation for p in self.model.jointPlacements])
        self._recent: deque[Configuration] = deque(maxlen=RECENT_CONFIGURATIONS)
        self.self_pairs = self._self_collision_pairs()
        self.near_pairs: NearPairs | None = (
            near_pairs_for(str(path), str(example_robot_data_dir().parent.parent), self.params.tool)
            if self.params.layout == "collision"
            else None
        )
        """Bodies two or three joints apart, on convex pieces of their meshes (collision
        layout only)."""
        self.lever_bounds = self._lever_bounds()
        """Upper bound of every sphere centre's distance from each joint's axis, shape
        (N + B, 6) [m] (0 where the joint does not move it): a motion ``dq`` moves sphere ``s``
        by at most ``lever_bounds[s] @ |dq|``."""

    def _joint_axes(self) -> npt.NDArray[np.int64]:
        axes = []
        for i in range(1, self.model.njoints):
            short = self.model.joints[i].shortname()
            if short not in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                raise ModelError(
                    self.model.names[i], f"a revolute joint about x, y or z, not {short}"
                )
            axes.append("XYZ".index(short[-1]))
        return np.array(axes, dtype=np.int64)

    def _lever_bounds(self) -> FloatArray:
        model = self.model
        step = [
            float(np.linalg.norm(model.jointPlacements[j].translation))
            for j in range(model.njoints)
        ]
        bounds = np.zeros((len(self.control_points) + len(self.base_radii), model.nv))
        for s, (joint, local) in enumerate(zip(self.point_joints, self.point_local, strict=True)):
            for column in range(joint):  # joint index column + 1 moves the sphere
                bounds[s, column] = sum(step[column + 2 : joint + 1]) + float(np.linalg.norm(local))
        return bounds

    def point_positions_batch(self, qs: FloatArray) -> FloatArray:
        """Control point centres at K configurations, shape (K, N, 3) [m]; batched forward
        kinematics of the serial chain (compiled; checked against Pinocchio in the tests)."""
        return self.point_positions_at(self.joint_placements_batch(qs))

    def point_positions_at(self, joint_placements: FloatArray) -> FloatArray:
        """Control point centres from joint placements (K, njoints, 4, 4), shape (K, N, 3)."""
        return np.asarray(
            kernels.points_at(
                np.ascontiguousarray(joint_placements), self.point_joints, self.point_local
            )
        )

    def joint_placements_batch(self, qs: FloatArray) -> FloatArray:
        """Every joint's placement in the world at K configurations, shape (K, njoints, 4, 4)
        (homogeneous; what Pinocchio's ``data.oMi`` holds). Compiled
        (:func:`aapf_service.kernels.chain_placements`); :meth:`joint_placements_reference`
        is its NumPy twin."""
        qs = np.ascontiguousarray(qs, dtype=np.float64).reshape(-1, self.model.nq)
        return np.asarray(
            kernels.chain_placements(
                qs, self._parents, self._joint_rotations, self._joint_translations, self.joint_axes
            )
        )

    def kinematics(
        self, q: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Joint placements, control point positions and Jacobians, joint Jacobian, grasp
        placement and grasp Jacobian at ``q`` [rad], in one compiled pass
        (:func:`aapf_service.kernels.chain_kinematics`; :func:`pinocchio_kinematics` is its
        reference)."""
        return kernels.chain_kinematics(
            np.ascontiguousarray(q, dtype=np.float64),
            self._parents,
            self._joint_rotations,
            self._joint_translations,
            self.joint_axes,
            self.point_joints,
            self.point_local,
            self.grasp_parent_joint,
            self.grasp_in_parent,
        )

    def joint_placements_reference(self, qs: FloatArray) -> FloatArray:
        """:meth:`joint_placements_batch` in NumPy (the reference the tests compare with)."""
        rotations, translations = self._joint_poses_batch(qs)
        placements = np.zeros((*rotations.shape[:2], 4, 4))
        placements[..., :3, :3] = rotations
        placements[..., :3, 3] = translations
        placements[..., 3, 3] = 1.0
        return placements

    def _joint_poses_batch(self, qs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Joint rotations (K, njoints, 3, 3) and translations (K, njoints, 3) at K
        configurations: forward kinematics of the serial chain, vectorised over K."""
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, self.model.nq)
        count = len(qs)
        rotations = [np.broadcast_to(np.eye(3), (count, 3, 3))]
        translations = [np.zeros((count, 3))]
        for i in range(1, self.model.njoints):
            placement = self.model.jointPlacements[i]
            parent = self.model.parents[i]
            c, s = np.cos(qs[:, i - 1]), np.sin(qs[:, i - 1])
            axis_rotation = np.zeros((count, 3, 3))
            a = int(self.joint_axes[i - 1])
            b, d = (a + 1) % 3, (a + 2) % 3
            axis_rotation[:, a, a] = 1.0
            axis_rotation[:, b, b] = c
            axis_rotation[:, d, d] = c
            axis_rotation[:, b, d] = -s
            axis_rotation[:, d, b] = s
            parent_rotation = rotations[parent]
            rotations.append(parent_rotation @ placement.rotation @ axis_rotation)
            translations.append(translations[parent] + parent_rotation @ placement.translation)
        return np.stack(rotations, axis=1), np.stack(translations, axis=1)

    def _frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise ModelError(name, "frame not in the URDF")
        return int(self.model.getFrameId(name))

    def _add_control_points(self, urdf_path: Path) -> tuple[ControlPoint, ...]:
        model = self.model
        data = model.createData()  # frames added below do not invalidate the existing ones
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        # (name, body, parent joint, centre in the parent joint's frame, radius)
        specs: list[tuple[str, str, int, FloatArray, float]] = []
        if self.params.layout == "paper":
            for name in PAPER_POINT_FRAMES:
                frame = model.frames[self._frame_id(name)]
                centre = np.array(frame.placement.translation, dtype=np.float64)
                radius = self.params.paper_point_radius
                specs.append((f"paper_{name}", name, frame.parentJoint, centre, radius))
        else:
            for link in fitted_link_spheres(str(urdf_path), self.params.sphere_spacing):
                if link.joint == 0:
                    self.base_centers = link.centers.copy()
                    self.base_radii = link.radii.copy()
                    continue
                specs += [
                    (f"{link.body}_{k}", link.body, link.joint, centre, float(radius))
                    for k, (centre, radius) in enumerate(zip(link.centers, link.radii, strict=True))
                ]
            tool0 = model.frames[self._frame_id("tool0")]
            centers, radii = tool_spheres(self.params.tool)
            specs += [
                (f"{TOOL_BODY}_{k}", TOOL_BODY, tool0.parentJoint, tool0.placement.act(c), float(r))
                for k, (c, r) in enumerate(zip(centers, radii, strict=True))
            ]
        wrist_3 = model.frames[self.grasp_frame_id].parentJoint
        grasp_inverse = data.oMf[self.grasp_frame_id].inverse()
        points = []
        for name, body, joint, centre, radius in specs:
            placement = pin.SE3(np.eye(3), centre)
            frame_id = model.addFrame(pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME))
            offset: Vec3 | None = None
            if joint == wrist_3:
                x, y, z = (float(v) for v in grasp_inverse.act(data.oMi[joint].act(centre)))
                offset = (x, y, z)
            points.append(ControlPoint(name, int(frame_id), float(radius), body, offset))
        return tuple(points)

    def _self_collision_pairs(self) -> npt.NDArray[np.int64]:
        """Sphere pairs of non-adjacent bodies checked for self-collision.

        The rule of MoveIt's default collision matrix, applied to sphere pairs: pairs of bodies
        closer than ``SELF_COLLISION_CHAIN_DISTANCE`` in the chain, pairs that touch in at least
        half of ``SELF_COLLISION_SAMPLES`` random configurations (a structural overlap) and
        pairs that touch at the home pose are left out. Deterministic.
        """
        if self.params.layout == "paper":
            return np.zeros((0, 2), dtype=np.int64)
        bodies = [p.body for p in self.control_points] + [BASE_BODY] * len(self.base_radii)
        candidates = np.array(
            [
                (i, j)
                for i in range(len(bodies))
                for j in range(i + 1, len(bodies))
                if chain_distance(bodies[i], bodies[j]) >= SELF_COLLISION_CHAIN_DISTANCE
            ],
            dtype=np.int64,
        ).reshape(-1, 2)
        radii = np.concatenate((self.radii, self.base_radii))
        rng = np.random.default_rng(0)
        touching = np.zeros(len(candidates))
        for q in rng.uniform(self.lower_limits, self.upper_limits, (SELF_COLLISION_SAMPLES, 6)):
            centres = self.sphere_centers(self.configuration(q).point_positions)
            gaps = (
                np.linalg.norm(centres[candidates[:, 0]] - centres[candidates[:, 1]], axis=1)
                - radii[candidates[:, 0]]
                - radii[candidates[:, 1]]
            )
            touching += gaps <= 0.0
        centres = self.sphere_centers(self.configuration(HOME).point_positions)
        home_gaps = (
            np.linalg.norm(centres[candidates[:, 0]] - centres[candidates[:, 1]], axis=1)
            - radii[candidates[:, 0]]
            - radii[candidates[:, 1]]
        )
        keep = (touching < SELF_COLLISION_SAMPLES / 2) & (home_gaps > 0.0)
        return candidates[keep]

    def sphere_centers(self, point_positions: FloatArray) -> FloatArray:
        """Control point centres followed by the base spheres' (the ``self_pairs`` indexing)."""
        return np.concatenate((point_positions, self.base_centers))

    @property
    def sphere_radii(self) -> FloatArray:
        """Control point radii followed by the base spheres' (the ``self_pairs`` indexing)."""
        return np.concatenate((self.radii, self.base_radii))

    @property
    def grasp_point_index(self) -> int:
        """Index in ``control_points`` of the control point closest to the grasp point."""
        attached = [
            (float(np.linalg.norm(p.offset_in_grasp)), k)
            for k, p in enumerate(self.control_points)
            if p.offset_in_grasp is not None
        ]
        if not attached:
            raise ModelError(GRASP_FRAME, "no control point on the grasp frame's body")
        return min(attached)[1]

    def configuration(self, q: npt.ArrayLike) -> Configuration:
        """Forward kinematics and Jacobians at joint positions ``q`` [rad].

        The last few are remembered: one tick asks for the commanded configuration from
        several places (the obstacle selection, the fields, the shield), and a configuration
        never changes once computed."""
        key = np.asarray(q, dtype=np.float64).tobytes()
        for known in self._recent:
            if known.key == key:
                return known
        config = Configuration(self, q)
        config.key = key
        self._recent.appendleft(config)
        return config

    def clip_to_limits(self, q: FloatArray, margin: float = 0.0) -> FloatArray:
        """``q`` [rad] clipped into the joint limits shrunk by ``margin`` [rad]."""
        return np.clip(q, self.lower_limits + margin, self.upper_limits - margin)


class Configuration:
    """Kinematic quantities of the arm at one joint vector, computed once.

    Attributes:
        q: Joint positions [rad].
        point_positions: Control point centres in the world frame, shape (N, 3) [m].
        point_jacobians: Linear Jacobians of the control point centres, shape (N, 3, 6)
            [m/rad].
        grasp_position: Grasp point in the world frame [m].
        grasp_rotation: Rotation of the grasp frame in the world frame.
        joint_placements: Every joint's placement in the world, shape (njoints, 4, 4).
        joint_jacobian: Pinocchio's ``data.J`` at ``q`` (world frame: the velocity of the point
            at the world origin, then the angular velocity, per joint), shape (6, 6).
        grasp_jacobian: 6x6 Jacobian of the grasp frame (linear rows first, then angular),
            ``LOCAL_WORLD_ALIGNED``.
    """

    __slots__ = (
        "_distances",
        "grasp_jacobian",
        "grasp_position",
        "grasp_rotation",
        "joint_jacobian",
        "joint_placements",
        "key",
        "point_jacobians",
        "point_positions",
        "q",
        "robot",
    )

    def __init__(self, robot: RobotModel, q: npt.ArrayLike) -> None:
        q_array = np.array(q, dtype=np.float64).reshape(-1)
        if q_array.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q_array)):
            raise ConfigError("q", q, f"{len(JOINT_NAMES)} finite joint positions [rad]")
        self.robot = robot
        self.key = b""
        self.q: FloatArray = q_array
        self._distances: tuple[ObstacleArrays, FloatArray] | None = None
        # One compiled pass (equal to Pinocchio's to round-off: pinocchio_kinematics, tested);
        # the Jacobians cost little more than the placements in it, so they are always kept:
        # one configuration then serves every caller of a tick (the shield asks for the
        # candidate's placements, the next tick's fields for its Jacobians: one pass, not two).
        placements, positions, point_jacobians, joint_jacobian, grasp, grasp_jacobian = (
            robot.kinematics(q_array)
        )
        self.point_jacobians: FloatArray = point_jacobians
        self.joint_jacobian: FloatArray = joint_jacobian
        self.grasp_jacobian: FloatArray = grasp_jacobian
        self.joint_placements: FloatArray = placements
        self.point_positions: FloatArray = positions
        self.grasp_position: FloatArray = grasp[:3, 3].copy()
        self.grasp_rotation: FloatArray = grasp[:3, :3].copy()

    def frame_position(self, frame_id: int) -> FloatArray:
        """Position of a Pinocchio frame of the model in the world frame [m]."""
        frame = self.robot.model.frames[frame_id]
        joint = self.joint_placements[frame.parentJoint]
        return np.asarray(joint[:3, :3] @ frame.placement.translation + joint[:3, 3])

    def obstacle_distances(self, obstacles: ObstacleArrays) -> FloatArray:
        """Surface distances of every (control point, obstacle) pair, shape (N, M) [m]; computed
        once per configuration and obstacle set (the fields and the clearance layer share it)."""
        if self._distances is None or self._distances[0] is not obstacles:
            matrix = surface_distance_matrix(
                self.point_positions, self.robot.radii, obstacles.centers, obstacles.radii
            )
            self._distances = (obstacles, matrix)
        return self._distances[1]


def pinocchio_kinematics(
    robot: RobotModel, q: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:meth:`RobotModel.kinematics` by Pinocchio and NumPy (the reference the tests compare
    the compiled pass with): ``computeJointJacobians``, the frames' placements, and each point
    moving at ``v + w x p`` with ``data.J``'s columns, masked by the chain's support."""
    model, data = robot.model, robot.data
    q = np.asarray(q, dtype=np.float64)
    pin.computeJointJacobians(model, data, q)
    placements = np.array([data.oMi[j].homogeneous for j in range(model.njoints)])
    positions = robot.point_positions_at(placements[None])[0]
    joint_jacobian = np.array(data.J)
    w = joint_jacobian[3:]
    x, y, z = positions[:, 0:1], positions[:, 1:2], positions[:, 2:3]
    w_cross_p = np.stack((w[1] * z - w[2] * y, w[2] * x - w[0] * z, w[0] * y - w[1] * x), 1)
    point_jacobians = np.where(
        robot.point_support[:, None, :], joint_jacobian[:3][None] + w_cross_p, 0.0
    )
    pin.updateFramePlacements(model, data)
    grasp = data.oMf[robot.grasp_frame_id].homogeneous.copy()
    frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    grasp_jacobian = pin.getFrameJacobian(model, data, robot.grasp_frame_id, frame)
    return placements, positions, point_jacobians, joint_jacobian, grasp, grasp_jacobian
