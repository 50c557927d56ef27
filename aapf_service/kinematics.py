"""The UR5 model and its control points, behind one object per configuration.

``RobotModel`` loads ``ur5_robot.urdf`` from example-robot-data with Pinocchio and adds one
operational frame per control point and one for the grasp point (TCP). ``Configuration`` runs
forward kinematics (and, when asked, the frame Jacobians) once for a joint vector; the fields read
poses and Jacobians only through it. Nothing here is hand-derived: every position and Jacobian
comes from Pinocchio.

Frames: the world frame is the URDF's ``base_link``. Jacobians are ``LOCAL_WORLD_ALIGNED``: the
linear rows give the velocity of the point in the world frame [m/s per rad/s], the angular rows
the angular velocity of the frame in the world frame [rad/s per rad/s].
"""

from __future__ import annotations

import itertools
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service import JOINT_NAMES
from aapf_service.errors import ConfigError, ModelError

FloatArray = npt.NDArray[np.float64]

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


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Segment:
    """A rigid piece of the arm, approximated by spheres along a polyline.

    Attributes:
        name: Human-readable name, used to name its control points.
        polyline: Points ``(frame, offset)``: the origin of the URDF frame ``frame`` moved by
            ``offset`` [m] expressed in that frame. All points must be rigidly attached to the
            body that carries the first one (checked by the tests at random configurations).
        radius: Radius of the spheres on this segment [m].
    """

    name: str
    polyline: tuple[tuple[str, Vec3], ...]
    radius: float


# Geometry of the UR5 (CB3) read off ur5_robot.urdf: the upper arm runs along the upper-arm
# frame's z axis for 0.425 m, then the elbow housing steps back 0.1197 m to the forearm frame.
# Radii are those of the link housings (about 0.12 m wide at the shoulder and elbow, 0.09 m at
# the wrists), rounded up.
UR5_SEGMENTS: tuple[Segment, ...] = (
    Segment(
        "upper_arm",
        (
            ("upper_arm_link", (0.0, 0.0, 0.0)),
            ("upper_arm_link", (0.0, 0.0, 0.425)),
            ("forearm_link", (0.0, 0.0, 0.0)),
        ),
        0.06,
    ),
    Segment(
        "forearm", (("forearm_link", (0.0, 0.0, 0.0)), ("wrist_1_link", (0.0, 0.0, 0.0))), 0.05
    ),
    Segment(
        "wrist_1", (("wrist_1_link", (0.0, 0.0, 0.0)), ("wrist_2_link", (0.0, 0.0, 0.0))), 0.045
    ),
    Segment(
        "wrist_2", (("wrist_2_link", (0.0, 0.0, 0.0)), ("wrist_3_link", (0.0, 0.0, 0.0))), 0.045
    ),
    Segment("wrist_3", (("wrist_3_link", (0.0, 0.0, 0.0)), ("tool0", (0.0, 0.0, 0.0))), 0.045),
    Segment("tool", (("tool0", (0.0, 0.0, 0.0)), (GRASP_FRAME, (0.0, 0.0, 0.0))), 0.025),
)
"""The arm from the upper arm to the grasp point. The base and shoulder are not covered."""

PAPER_POINT_FRAMES: tuple[str, ...] = (
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
    GRASP_FRAME,
)
"""The paper's six control points: the link frame origins and the grasp point."""


@dataclass(frozen=True)
class ModelParams:
    """How the UR5 is modelled.

    Attributes:
        urdf_path: URDF file; empty means example-robot-data's ``ur5_robot.urdf``.
        tcp_offset: Grasp point along tool0's z axis [m] (0.15 m: the paper's gripper).
        layout: ``"dense"``: spheres along every segment of ``UR5_SEGMENTS`` so that no segment
            can sweep through an obstacle between two control points; ``"paper"``: the paper's
            six points (``PAPER_POINT_FRAMES``).
        spacing_ratio: Dense layout: largest distance between neighbouring spheres on a segment,
            as a fraction of their radius. With a ratio of 1 the spheres overlap and their union
            contains the capsule of radius ``radius * sqrt(3)/2`` around the segment.
        paper_point_radius: Paper layout: radius of every control point [m] (the paper treats
            them as points: 0).
    """

    urdf_path: str = ""
    tcp_offset: float = 0.15
    layout: Literal["dense", "paper"] = "dense"
    spacing_ratio: float = 1.0
    paper_point_radius: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tcp_offset) and 0.0 <= self.tcp_offset <= 0.5):
            raise ConfigError("model.tcp_offset", self.tcp_offset, "a length in [0, 0.5] m")
        if self.layout not in ("dense", "paper"):
            raise ConfigError("model.layout", self.layout, '"dense" or "paper"')
        if not (math.isfinite(self.spacing_ratio) and 0.1 <= self.spacing_ratio <= 2.0):
            raise ConfigError("model.spacing_ratio", self.spacing_ratio, "a ratio in [0.1, 2]")
        if not (math.isfinite(self.paper_point_radius) and 0.0 <= self.paper_point_radius < 0.2):
            raise ConfigError("model.paper_point_radius", self.paper_point_radius, "[0, 0.2) m")


@dataclass(frozen=True)
class ControlPoint:
    """A sphere attached to the arm on which the fields act.

    Attributes:
        name: Unique name, e.g. ``forearm_3``.
        frame_id: Pinocchio frame at the sphere's centre.
        radius: Sphere radius [m].
        segment: Name of the segment it belongs to.
        offset_in_grasp: Centre in the grasp frame [m] when the point is rigidly attached to the
            grasp frame (the wrist-3 body: flange and tool), else ``None``. Such a point has a
            known goal position once the grasp pose is given.
    """

    name: str
    frame_id: int
    radius: float
    segment: str
    offset_in_grasp: Vec3 | None


def _polyline_samples(points: list[FloatArray], max_spacing: float) -> list[FloatArray]:
    """Points along a polyline, both ends included, never more than ``max_spacing`` apart."""
    samples = [points[0]]
    for start, end in itertools.pairwise(points):
        length = float(np.linalg.norm(end - start))
        count = max(1, math.ceil(length / max_spacing - 1e-9))
        samples.extend(start + (end - start) * (k / count) for k in range(1, count + 1))
    return samples


class RobotModel:
    """The UR5 as Pinocchio sees it, with the grasp frame and the control point frames added.

    Attributes:
        model: The Pinocchio model (do not modify).
        joint_names: Joint names in the project's order.
        lower_limits: Lower joint position limits [rad].
        upper_limits: Upper joint position limits [rad].
        velocity_limits: Joint velocity limits from the URDF [rad/s].
        control_points: The spheres on which the fields act.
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
        self.control_points = self._add_control_points()
        self.data = self.model.createData()
        frames = [self.model.frames[p.frame_id] for p in self.control_points]
        self._point_joints = np.array([f.parentJoint for f in frames], dtype=np.int64)
        self._point_local = np.array([f.placement.translation for f in frames], dtype=np.float64)
        self._joint_groups = tuple(
            (int(j), np.flatnonzero(self._point_joints == j)) for j in np.unique(self._point_joints)
        )

    def _frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise ModelError(name, "frame not in the URDF")
        return int(self.model.getFrameId(name))

    def _add_control_points(self) -> tuple[ControlPoint, ...]:
        model = self.model
        data = model.createData()  # frames added below do not invalidate the existing ones
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        # (name, segment, parent joint, centre in the parent joint's frame, radius)
        specs: list[tuple[str, str, int, FloatArray, float]] = []
        if self.params.layout == "paper":
            for name in PAPER_POINT_FRAMES:
                frame = model.frames[self._frame_id(name)]
                centre = np.array(frame.placement.translation, dtype=np.float64)
                radius = self.params.paper_point_radius
                specs.append((f"paper_{name}", name, frame.parentJoint, centre, radius))
        else:
            previous_end: FloatArray | None = None
            for segment in UR5_SEGMENTS:
                joint = model.frames[self._frame_id(segment.polyline[0][0])].parentJoint
                to_joint = data.oMi[joint].inverse()
                corners = [
                    to_joint.act(data.oMf[self._frame_id(frame)].act(np.array(offset)))
                    for frame, offset in segment.polyline
                ]
                samples = _polyline_samples(corners, self.params.spacing_ratio * segment.radius)
                numbered = list(enumerate(samples))
                start = data.oMi[joint].act(samples[0])
                if previous_end is not None and np.allclose(start, previous_end, atol=1e-9):
                    numbered = numbered[1:]  # the joint between two segments is already covered
                previous_end = data.oMi[joint].act(samples[-1])
                specs += [
                    (f"{segment.name}_{k}", segment.name, joint, centre, segment.radius)
                    for k, centre in numbered
                ]
        wrist_3 = model.frames[self.grasp_frame_id].parentJoint
        grasp_inverse = data.oMf[self.grasp_frame_id].inverse()
        points = []
        for name, segment_name, joint, centre, radius in specs:
            placement = pin.SE3(np.eye(3), centre)
            frame_id = model.addFrame(pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME))
            offset: Vec3 | None = None
            if joint == wrist_3:
                x, y, z = (float(v) for v in grasp_inverse.act(data.oMi[joint].act(centre)))
                offset = (x, y, z)
            points.append(ControlPoint(name, int(frame_id), float(radius), segment_name, offset))
        return tuple(points)

    @property
    def grasp_point_index(self) -> int:
        """Index in ``control_points`` of the control point at the grasp point."""
        for index, point in enumerate(self.control_points):
            if point.offset_in_grasp is not None and np.allclose(point.offset_in_grasp, 0.0):
                return index
        raise ModelError(GRASP_FRAME, "no control point at the grasp point")

    @property
    def radii(self) -> FloatArray:
        """Control point radii [m], in the order of ``control_points``."""
        return np.array([p.radius for p in self.control_points])

    def configuration(self, q: npt.ArrayLike, jacobians: bool = True) -> Configuration:
        """Forward kinematics (and Jacobians when asked) at joint positions ``q`` [rad]."""
        return Configuration(self, q, jacobians)

    def clip_to_limits(self, q: FloatArray, margin: float = 0.0) -> FloatArray:
        """``q`` [rad] clipped into the joint limits shrunk by ``margin`` [rad]."""
        return np.clip(q, self.lower_limits + margin, self.upper_limits - margin)


class Configuration:
    """Kinematic quantities of the arm at one joint vector, computed once.

    Attributes:
        q: Joint positions [rad].
        point_positions: Control point centres in the world frame, shape (N, 3) [m].
        point_jacobians: Linear Jacobians of the control point centres, shape (N, 3, 6)
            [m/rad]; ``None`` when built without Jacobians.
        grasp_position: Grasp point in the world frame [m].
        grasp_rotation: Rotation of the grasp frame in the world frame.
        grasp_jacobian: 6x6 Jacobian of the grasp frame (linear rows first, then angular),
            ``LOCAL_WORLD_ALIGNED``; ``None`` when built without Jacobians.
    """

    __slots__ = (
        "grasp_jacobian",
        "grasp_position",
        "grasp_rotation",
        "point_jacobians",
        "point_positions",
        "q",
        "robot",
    )

    def __init__(self, robot: RobotModel, q: npt.ArrayLike, jacobians: bool = True) -> None:
        q_array = np.array(q, dtype=np.float64).reshape(-1)
        if q_array.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q_array)):
            raise ConfigError("q", q, f"{len(JOINT_NAMES)} finite joint positions [rad]")
        self.robot = robot
        self.q: FloatArray = q_array
        model, data = robot.model, robot.data
        if jacobians:
            pin.computeJointJacobians(model, data, q_array)
        else:
            pin.forwardKinematics(model, data, q_array)
        points = robot.control_points
        # Each control point frame is a fixed translation in its parent joint's frame, so its
        # position is that joint's placement applied to it (what updateFramePlacements does),
        # here once per joint rather than once per frame.
        positions = np.empty((len(points), 3))
        local = robot._point_local
        for joint, rows in robot._joint_groups:
            placement = data.oMi[joint]
            positions[rows] = local[rows] @ placement.rotation.T + placement.translation
        self.point_positions: FloatArray = positions
        grasp = pin.updateFramePlacement(model, data, robot.grasp_frame_id)
        self.grasp_position: FloatArray = grasp.translation.copy()
        self.grasp_rotation: FloatArray = grasp.rotation.copy()
        self.point_jacobians: FloatArray | None = None
        self.grasp_jacobian: FloatArray | None = None
        if jacobians:
            frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            self.point_jacobians = np.array(
                [pin.getFrameJacobian(model, data, p.frame_id, frame)[:3] for p in points]
            )
            self.grasp_jacobian = pin.getFrameJacobian(model, data, robot.grasp_frame_id, frame)
