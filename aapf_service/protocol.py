"""The wire contract: key expressions, message layouts and their validation.

Every process of the project (planner, sim robot, bridge, tools) imports this module; nothing
else names a key or a field. ``docs/protocol.md`` describes the same contract for people.

All payloads are msgpack maps with string keys and ``"v": 1``; arrays are lists of floats, or
little-endian binary where a message carries many (depth images, point clouds, the compact
obstacle layout); SI units, radians; positions in the robot's world frame (the URDF's
``base_link``); joint order :data:`aapf_service.JOINT_NAMES`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final, Literal

import msgpack
import numpy as np
import numpy.typing as npt

from aapf_service import JOINT_NAMES
from aapf_service.errors import AapfError

VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Larger payloads are rejected before they are decoded."""
MAX_SPHERES: Final = 512
"""Most spheres one obstacle message may carry."""
MAX_SENSOR_PAYLOAD_BYTES: Final = 16 * 1024 * 1024
"""Larger depth images and point clouds are rejected before they are decoded."""
MAX_IMAGE_PIXELS: Final = 2048 * 2048
"""Most pixels a depth image may have."""
MAX_POINTS: Final = 1_000_000
"""Most points a point cloud may carry."""
DEPTH_ENCODINGS: Final = {"16UC1": ("<u2", 1e-3), "32FC1": ("<f4", 1.0)}
"""Depth image encodings (ROS's names): little-endian element type and metres per unit;
0 (and, in ``32FC1``, NaN or inf) is a pixel with no return."""
MAX_ID_LENGTH: Final = 128
MAX_TEXT_LENGTH: Final = 1024
"""Longest text (a reason, a mode in words) a status may carry."""
DEFAULT_NAMESPACE: Final = "ur5"
MESSAGE_KINDS: Final = (
    "joint_states",
    "joint_command",
    "obstacles",
    "goal",
    "status",
    "robot_status",
    "sim_contacts",
    "sim_bodies",
    "depth_image",
    "point_cloud",
)
"""The messages published on the topics of a namespace (:meth:`Keys.kind_of`)."""
SENSOR_KINDS: Final = ("depth_image", "point_cloud")
"""Raw sensor data: megabytes a second per sensor (a recording leaves them out unless asked)."""


class PlannerState(StrEnum):
    """The planner's states, as the status topic names them (``aapf_service.loop`` says what
    each means)."""

    WAITING_FOR_ROBOT = "waiting_for_robot"
    IDLE = "idle"
    MOVING = "moving"
    CONVERGED = "converged"
    STALLED = "stalled"
    HALTED = "halted"
    FAULT = "fault"


class RobotSideState(StrEnum):
    """The robot bridge's states, as ``{ns}/robot_status`` names them
    (:mod:`robot_bridge.supervisor` says when each is entered and left)."""

    CONNECTING = "connecting"
    READY = "ready"
    SERVOING = "servoing"
    STOPPING = "stopping"
    ERROR = "error"


STATES: Final = tuple(state.value for state in PlannerState)
"""Planner states reported on the status topic."""
METHODS: Final = ("aapf", "apf")


class ProtocolError(AapfError):
    """A message that does not follow the contract.

    Attributes:
        topic: Key expression it arrived on.
        field: The offending field (``""`` for the whole payload).
        reason: What was wrong and what would have been valid.
    """

    def __init__(self, topic: str, field: str, reason: str) -> None:
        where = f"{topic}: {field}" if field else topic
        super().__init__(f"{where}: {reason}")
        self.topic = topic
        self.field = field
        self.reason = reason


# -- key expressions ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot's namespace ``ns``."""

    ns: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        if not self.ns or any(c in self.ns for c in "*$?#") or self.ns.startswith("/"):
            raise ProtocolError("namespace", "ns", f"invalid namespace {self.ns!r}")

    @property
    def joint_states(self) -> str:
        return f"{self.ns}/joint_states"

    @property
    def joint_command(self) -> str:
        return f"{self.ns}/joint_command"

    @property
    def obstacles_prefix(self) -> str:
        return f"{self.ns}/obstacles/"

    def obstacles(self, source: str) -> str:
        return f"{self.ns}/obstacles/{source}"

    @property
    def obstacles_all(self) -> str:
        return f"{self.ns}/obstacles/*"

    @property
    def goal(self) -> str:
        return f"{self.ns}/goal"

    @property
    def status(self) -> str:
        return f"{self.ns}/status"

    @property
    def config(self) -> str:
        return f"{self.ns}/config"

    @property
    def alive_planner(self) -> str:
        return f"{self.ns}/alive/planner"

    @property
    def alive_robot(self) -> str:
        return f"{self.ns}/alive/robot"

    @property
    def alive_recorder(self) -> str:
        return f"{self.ns}/alive/recorder"

    @property
    def robot_status(self) -> str:
        return f"{self.ns}/robot_status"

    @property
    def sim_contacts(self) -> str:
        return f"{self.ns}/sim/contacts"

    @property
    def sim_bodies(self) -> str:
        return f"{self.ns}/sim/bodies"

    def camera_depth(self, camera: str) -> str:
        """Depth images of the camera ``camera``."""
        return f"{self.ns}/camera/{_chunk(camera, 'camera')}/depth"

    @property
    def camera_depth_all(self) -> str:
        return f"{self.ns}/camera/*/depth"

    def points(self, sensor: str) -> str:
        """Point clouds of the sensor ``sensor``."""
        return f"{self.ns}/points/{_chunk(sensor, 'sensor')}"

    @property
    def everything(self) -> str:
        """Every topic of the namespace (what a recording subscribes to)."""
        return f"{self.ns}/**"

    def kind_of(self, key: str) -> str:
        """Which of :data:`MESSAGE_KINDS` the topic ``key`` of this namespace carries, ``""``
        for a key the contract does not define."""
        if key.startswith(self.obstacles_prefix):
            return "obstacles"
        if key.startswith(f"{self.ns}/camera/") and key.endswith("/depth"):
            return "depth_image"
        if key.startswith(f"{self.ns}/points/"):
            return "point_cloud"
        return self._kinds.get(key, "")

    @property
    def _kinds(self) -> dict[str, str]:
        return {
            self.joint_states: "joint_states",
            self.joint_command: "joint_command",
            self.goal: "goal",
            self.status: "status",
            self.robot_status: "robot_status",
            self.sim_contacts: "sim_contacts",
            self.sim_bodies: "sim_bodies",
        }

    def source_of(self, key: str) -> str:
        """The ``{source}`` of an obstacle key expression."""
        if not key.startswith(self.obstacles_prefix):
            raise ProtocolError(key, "", "not an obstacle topic of this namespace")
        source = key[len(self.obstacles_prefix) :]
        if not source or "/" in source or len(source) > MAX_ID_LENGTH:
            raise ProtocolError(key, "source", "must be one non-empty chunk of <= 128 characters")
        return source


def _chunk(name: str, what: str) -> str:
    """``name`` if it is one key chunk (no ``/`` or wildcard), else a :class:`ProtocolError`."""
    if not name or len(name) > MAX_ID_LENGTH or any(c in name for c in "/*$?#"):
        raise ProtocolError(what, "name", f"{name!r} must be one key chunk of 1 to 128 characters")
    return name


# -- messages -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointState:
    """``{ns}/joint_states`` (robot -> planner).

    Attributes:
        stamp: Robot clock when measured [s].
        seq: Increasing sequence number.
        position: Joint positions [rad], in :data:`JOINT_NAMES` order.
        velocity: Joint velocities [rad/s].
    """

    stamp: float
    seq: int
    position: tuple[float, ...]
    velocity: tuple[float, ...]


@dataclass(frozen=True)
class JointCommand:
    """``{ns}/joint_command`` (planner -> robot), one per planner tick.

    Attributes:
        stamp: Planner clock [s]: the tick that computed it, or, answered with a command
            prepared the tick before (``loop.answer``), that tick's plus a period.
        seq: Increasing sequence number.
        state_seq: ``seq`` of the joint state it answers (-1: none): the newest when it was
            computed, or, answered with a prepared command (``loop.answer``), the state that
            confirmed it (the robot on the commanded path).
        position: Commanded joint positions [rad].
        velocity: Commanded joint velocities [rad/s].
        acceleration: Commanded joint accelerations [rad/s^2].
        stop: How the robot side stops if no further command comes (``None``: from its
            measured state, with its own limits).
        period: The planner's period [s]: the command is due this long after ``stamp``, and
            the next one comes a period later (``None``: the robot side's configured
            ``command_period``).
        resync: The planner resynchronised with the measured robot before this command (it
            re-seeded from the measured state, or went on along the stop the robot was found
            on): the command does not continue the previous one, and its velocity and
            acceleration may step against it (the robot's own motion does not).
    """

    stamp: float
    seq: int
    state_seq: int
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    acceleration: tuple[float, ...]
    stop: CommandStop | None = None
    period: float | None = None
    resync: bool = False


@dataclass(frozen=True)
class CommandStop:
    """The stop that goes with a joint command: the planner checked it against every obstacle
    and the arm itself before the command went out (``docs/safety.md``).

    It is Ruckig's jerk-limited stop (velocity interface, target velocity and acceleration
    zero, these limits) planned from the origin state; the command lies ``elapsed`` into it.
    A robot side that gets no new command follows it on from the command's due time.

    Attributes:
        position: Origin joint positions [rad].
        velocity: Origin joint velocities [rad/s].
        acceleration: Origin joint accelerations [rad/s^2].
        elapsed: Time from the origin to the command along the stop [s], >= 0.
        max_velocity: The stop's velocity limits [rad/s], > 0.
        max_acceleration: Its acceleration limits [rad/s^2], > 0.
        max_jerk: Its jerk limits [rad/s^3], > 0.
    """

    position: tuple[float, ...]
    velocity: tuple[float, ...]
    acceleration: tuple[float, ...]
    elapsed: float
    max_velocity: tuple[float, ...]
    max_acceleration: tuple[float, ...]
    max_jerk: tuple[float, ...]


@dataclass(frozen=True)
class Sphere:
    """One obstacle sphere of an obstacle message.

    Attributes:
        id: Identifier within its source.
        center: Centre in the world frame [m].
        radius: Radius [m], >= 0.
        influence: ``rho0`` beyond the surface [m], > 0.
        gain: ``eta`` [N m^3], or ``None`` for the planner's default.
        adaptive: AAPF on the grasp point (and tool) for this sphere.
        velocity: Velocity of the centre in the world frame [m/s] (optional, default zero):
            the clearance layer keeps the arm moving away from a sphere that moves onto it.
    """

    id: str
    center: tuple[float, float, float]
    radius: float
    influence: float
    gain: float | None = None
    adaptive: bool = False
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ObstacleSet:
    """``{ns}/obstacles/{source}`` (perception -> planner): replaces that source's spheres.

    Attributes:
        stamp: Perception clock [s].
        ttl: The set expires this long after it is received unless refreshed [s].
        spheres: The spheres; empty clears the source.
    """

    stamp: float
    ttl: float
    spheres: tuple[Sphere, ...]


SPHERE_COLUMNS: Final = {
    "centers": 3,
    "radii": 1,
    "influences": 1,
    "gains": 1,
    "velocities": 3,
}
"""The float columns of the compact obstacle layout (``sphere_columns``) and their widths:
little-endian float64 (the publisher's numbers exactly), one row per sphere. ``adaptive`` is
one byte per sphere (0 or 1)."""
REQUIRED_SPHERE_COLUMNS: Final = ("centers", "radii", "influences")


@dataclass(frozen=True, eq=False)
class SphereColumns:
    """An obstacle message's spheres as one array per field: the compact layout.

    A camera's perception publishes hundreds of spheres per message many times a second; as a
    list of maps each sphere is a dozen msgpack objects to build and to read, as columns each
    field is one binary string (``docs/protocol.md``). Validated when decoded.

    Attributes:
        centers: Centres in the world frame, shape (N, 3) [m], finite.
        radii: Shape (N,) [m], >= 0.
        influences: ``rho0`` beyond the surface, shape (N,) [m], > 0.
        ids: N distinct identifiers, or ``None``: the spheres are named by their index
            (``"0"``, ``"1"``, ...).
        gains: ``eta``, shape (N,) [N m^3] >= 0, or ``None``: the planner's default for all.
        adaptive: Shape (N,) bool, or ``None``: none is adaptive.
        velocities: Velocities of the centres, shape (N, 3) [m/s], or ``None``: all at rest.
    """

    centers: npt.NDArray[np.float64]
    radii: npt.NDArray[np.float64]
    influences: npt.NDArray[np.float64]
    ids: tuple[str, ...] | None = None
    gains: npt.NDArray[np.float64] | None = None
    adaptive: npt.NDArray[np.bool_] | None = None
    velocities: npt.NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.radii)

    @classmethod
    def of(cls, spheres: tuple[Sphere, ...]) -> SphereColumns:
        """``spheres`` as columns (the optional ones only where some sphere needs them).

        Raises:
            ValueError: Some spheres have a gain and some have none (the compact layout gives
                every sphere of a message one, or none of them).
        """
        count = len(spheres)
        gains = [s.gain for s in spheres]
        if None in gains and count and any(g is not None for g in gains):
            raise ValueError("the compact layout gives every sphere a gain or none")
        velocities = np.array([s.velocity for s in spheres], dtype=np.float64).reshape(count, 3)
        adaptive = np.array([s.adaptive for s in spheres], dtype=np.bool_)
        return cls(
            centers=np.array([s.center for s in spheres], dtype=np.float64).reshape(count, 3),
            radii=np.array([s.radius for s in spheres], dtype=np.float64),
            influences=np.array([s.influence for s in spheres], dtype=np.float64),
            ids=tuple(s.id for s in spheres),
            gains=None if not count or gains[0] is None else np.array(gains, dtype=np.float64),
            adaptive=adaptive if adaptive.any() else None,
            velocities=velocities if velocities.any() else None,
        )

    def names(self) -> tuple[str, ...]:
        """The spheres' ids (their indices as text when the message carries none)."""
        return self.ids if self.ids is not None else tuple(map(str, range(len(self))))

    def spheres(self) -> tuple[Sphere, ...]:
        """One :class:`Sphere` per row (for tools; the planner packs the columns directly)."""
        n = len(self)
        gains = [None] * n if self.gains is None else self.gains.tolist()
        adaptive = [False] * n if self.adaptive is None else self.adaptive.tolist()
        velocities = [(0.0, 0.0, 0.0)] * n if self.velocities is None else self.velocities.tolist()
        return tuple(
            Sphere(i, tuple(c), r, rho, g, a, tuple(v))
            for i, c, r, rho, g, a, v in zip(
                self.names(),
                self.centers.tolist(),
                self.radii.tolist(),
                self.influences.tolist(),
                gains,
                adaptive,
                velocities,
                strict=True,
            )
        )


@dataclass(frozen=True)
class GoalRequest:
    """``{ns}/goal`` (client -> planner): where the grasp point should go.

    Attributes:
        id: Goal identifier, echoed on the status topic.
        position: Grasp point goal [m].
        quaternion: Goal orientation ``[x, y, z, w]`` (normalised by the planner), or ``None``.
        rpy: Goal orientation as roll, pitch, yaw [rad], or ``None``.
        orientation_control: Whether the orientation attracts the grasp frame.
        method: ``"aapf"`` or ``"apf"``, or ``None`` for the planner's ``method.adaptive``.
        position_tolerance: [m], or ``None`` for the planner's default.
        orientation_tolerance: [rad], or ``None`` for the planner's default.
    """

    id: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] | None = None
    rpy: tuple[float, float, float] | None = None
    orientation_control: bool = True
    method: str | None = None
    position_tolerance: float | None = None
    orientation_tolerance: float | None = None


@dataclass(frozen=True)
class GoalCancel:
    """``{ns}/goal`` with ``"cancel": true``: stop smoothly and hold."""

    id: str


@dataclass(frozen=True)
class Status:
    """``{ns}/status`` (planner -> anyone), at least 20 Hz.

    Attributes:
        stamp: Planner clock [s].
        state: One of :class:`PlannerState`.
        goal_id: Current (or last) goal, ``""`` without one.
        position_error: Grasp point to goal [m] (nan without a goal).
        orientation_error: [rad] (nan without a goal orientation).
        attractive_force: Magnitude on the grasp point [N].
        repulsive_force: Root sum of squares over the control points [N].
        min_clearance: Smallest control point-obstacle surface distance [m] (inf: none).
        closest_pair: That pair, ``"sphere / obstacle"`` (``""``: none).
        self_clearance: Smallest distance between spheres of non-adjacent bodies [m].
        closest_self_pair: That pair, ``"sphere / sphere"``.
        constraints: Clearance-layer constraints inside their influence distance this tick.
        binding: Of those, how many limit the motion.
        shield_interventions: Commands replaced by the verified smooth stop since the start.
        period: Nominal loop period [s].
        compute_p50, compute_p99, compute_max: Tick compute time over the last second [s].
        slack_min: Smallest time left before a deadline over the last second [s].
        overruns: Ticks that missed their deadline since the start.
        rejected: Malformed or refused messages since the start.
        message: In words, whenever the state is not plainly fine.
    """

    stamp: float
    state: str
    goal_id: str
    position_error: float
    orientation_error: float
    attractive_force: float
    repulsive_force: float
    min_clearance: float
    period: float
    compute_p50: float
    compute_p99: float
    compute_max: float
    slack_min: float
    overruns: int
    rejected: int
    message: str = ""
    closest_pair: str = ""
    self_clearance: float = math.inf
    closest_self_pair: str = ""
    constraints: int = 0
    binding: int = 0
    shield_interventions: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RobotStatus:
    """``{ns}/robot_status`` (robot bridge -> anyone), 10 Hz and on every change.

    Attributes:
        stamp: Bridge clock [s].
        state: One of :class:`RobotSideState`.
        reason: Why it is in that state, in words (``""`` when plainly fine).
        robot_mode: The controller's robot mode in words (``"running"``, ``"power off"``...).
        safety_mode: The controller's safety mode in words (``"normal"``, ``"reduced"``,
            ``"protective stop"``...).
        dry_run: The bridge never commands motion.
        refused: Commands not followed since the start (stale, jumping, outside the limits,
            or starting away from the measured position).
    """

    stamp: float
    state: str
    reason: str
    robot_mode: str
    safety_mode: str
    dry_run: bool
    refused: int


@dataclass(frozen=True)
class SimContacts:
    """``{ns}/sim/contacts`` (sim robot -> tests, demo), about 25 Hz.

    Attributes:
        stamp: Sim clock [s].
        contacts: Current robot-scene contacts ``(link, body, distance)``, distance <= 0 [m].
        min_distance: Closest robot-scene distance now [m] (inf beyond the query distance).
        closest_link, closest_body: That pair ("" without one).
        contact_steps: Physics steps with any robot-scene contact since the sim started.
        steps: Physics steps since the sim started.
        min_distance_ever: Smallest ``min_distance`` seen since the sim started [m].
    """

    stamp: float
    contacts: tuple[tuple[str, str, float], ...]
    min_distance: float
    closest_link: str
    closest_body: str
    contact_steps: int
    steps: int
    min_distance_ever: float


@dataclass(frozen=True)
class SimBody:
    """A moving sphere of the sim's world (a thrown ball).

    Attributes:
        name: Its name (as contacts name it).
        center: Centre in the world [m].
        radius: [m].
        min_distance: Closest distance to the robot now [m] (inf beyond the query distance).
    """

    name: str
    center: tuple[float, float, float]
    radius: float
    min_distance: float


@dataclass(frozen=True)
class SimBodies:
    """``{ns}/sim/bodies`` (sim robot -> sim cameras, tests), every robot cycle while the sim
    has moving bodies: where they are, so that a camera's world shows them where the robot's
    world has them (the ground truth; a planner never reads it).

    Attributes:
        stamp: Robot clock [s] (the joint state of the same cycle has this stamp).
        bodies: The moving bodies now; one that is gone is no longer listed.
    """

    stamp: float
    bodies: tuple[SimBody, ...]


@dataclass(frozen=True)
class SensorPose:
    """Where a sensor's frame is in the world frame.

    Attributes:
        position: Origin of the sensor frame in the world [m].
        quaternion: Its orientation ``[x, y, z, w]`` (unit norm within 1e-3; normalised).
    """

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class DepthImage:
    """``{ns}/camera/{camera}/depth`` (camera -> perception): one depth image.

    Pixels are in the camera's optical frame (OpenCV's: x right, y down, z forward): pixel
    ``(u, v)`` (column, row) at depth ``z`` is the point
    ``((u - cx) z / fx, (v - cy) z / fy, z)``. On the wire ``depth`` is the image's rows as
    binary (``encoding``, :data:`DEPTH_ENCODINGS`), not a list of numbers.

    Attributes:
        stamp: Capture time, on the robot's clock (that of ``{ns}/joint_states``) [s].
        seq: Increasing sequence number.
        fx, fy, cx, cy: Pinhole intrinsics [px].
        pose: The optical frame in the world.
        depth: Depth along z [m], shape (height, width), float32; NaN where no return.
    """

    stamp: float
    seq: int
    fx: float
    fy: float
    cx: float
    cy: float
    pose: SensorPose
    depth: npt.NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class PointCloud:
    """``{ns}/points/{sensor}`` (any sensor driver -> perception): points in a sensor frame.

    On the wire ``points`` is binary little-endian float32, x y z per point.

    Attributes:
        stamp: Capture time, on the robot's clock [s].
        seq: Increasing sequence number.
        pose: The frame the points are given in, in the world.
        points: Shape (N, 3) float32 [m], finite (rows with NaN on the wire are dropped).
    """

    stamp: float
    seq: int
    pose: SensorPose
    points: npt.NDArray[np.float32]


# -- encoding -------------------------------------------------------------------------------------
def _pack(body: dict[str, Any]) -> bytes:
    data: bytes = msgpack.packb({"v": VERSION, **body}, use_bin_type=True)
    return data


def encode_joint_state(message: JointState) -> bytes:
    return _pack(
        {
            "stamp": message.stamp,
            "seq": message.seq,
            "position": list(message.position),
            "velocity": list(message.velocity),
        }
    )


def encode_joint_command(message: JointCommand) -> bytes:
    body: dict[str, Any] = {
        "stamp": message.stamp,
        "seq": message.seq,
        "state_seq": message.state_seq,
        "position": list(message.position),
        "velocity": list(message.velocity),
        "acceleration": list(message.acceleration),
    }
    stop = message.stop
    if stop is not None:
        body["stop"] = {
            "position": list(stop.position),
            "velocity": list(stop.velocity),
            "acceleration": list(stop.acceleration),
            "elapsed": stop.elapsed,
            "max_velocity": list(stop.max_velocity),
            "max_acceleration": list(stop.max_acceleration),
            "max_jerk": list(stop.max_jerk),
        }
    if message.period is not None:
        body["period"] = message.period
    if message.resync:
        body["resync"] = True
    return _pack(body)


def _pose_body(pose: SensorPose) -> dict[str, Any]:
    return {"position": list(pose.position), "quaternion": list(pose.quaternion)}


def encode_depth_image(message: DepthImage, encoding: str = "16UC1") -> bytes:
    """``encoding`` ``16UC1`` (millimetres, rounded; half the size) or ``32FC1`` (metres)."""
    if encoding not in DEPTH_ENCODINGS:
        raise ProtocolError("depth", "encoding", f"expected one of {', '.join(DEPTH_ENCODINGS)}")
    dtype, scale = DEPTH_ENCODINGS[encoding]
    depth = np.asarray(message.depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ProtocolError("depth", "depth", f"expected a 2-D image, got shape {depth.shape}")
    if encoding == "16UC1":
        units = np.where(np.isfinite(depth) & (depth > 0.0), np.rint(depth / scale), 0.0)
        data = np.clip(units, 0, 65535).astype(dtype).tobytes()
    else:
        data = np.where(np.isfinite(depth), depth, np.nan).astype(dtype).tobytes()
    return _pack(
        {
            "stamp": message.stamp,
            "seq": message.seq,
            "width": int(depth.shape[1]),
            "height": int(depth.shape[0]),
            "intrinsics": [message.fx, message.fy, message.cx, message.cy],
            "pose": _pose_body(message.pose),
            "encoding": encoding,
            "depth": data,
        }
    )


def encode_point_cloud(message: PointCloud) -> bytes:
    points = np.asarray(message.points, dtype="<f4").reshape(-1, 3)
    return _pack(
        {
            "stamp": message.stamp,
            "seq": message.seq,
            "pose": _pose_body(message.pose),
            "count": len(points),
            "points": points.tobytes(),
        }
    )


ObstacleLayout = Literal["maps", "columns"]
"""How an obstacle message carries its spheres: a list of maps, or columns (compact)."""


def encode_obstacles(message: ObstacleSet, layout: ObstacleLayout = "maps") -> bytes:
    """``layout``: ``"maps"``, a list of one map per sphere (readable by any msgpack tool), or
    ``"columns"``, the compact layout (:func:`encode_obstacle_columns`; for many spheres)."""
    if layout == "columns":
        columns = SphereColumns.of(message.spheres)
        return encode_obstacle_columns(message.stamp, message.ttl, columns)
    if layout != "maps":
        raise ValueError(f"unknown obstacle layout {layout!r}: expected maps or columns")
    spheres = []
    for s in message.spheres:
        sphere: dict[str, Any] = {
            "id": s.id,
            "center": list(s.center),
            "radius": s.radius,
            "influence": s.influence,
            "adaptive": s.adaptive,
        }
        if s.gain is not None:
            sphere["gain"] = s.gain
        if any(s.velocity):
            sphere["velocity"] = list(s.velocity)
        spheres.append(sphere)
    return _pack({"stamp": message.stamp, "ttl": message.ttl, "spheres": spheres})


def encode_obstacle_columns(stamp: float, ttl: float, columns: SphereColumns) -> bytes:
    """An obstacle message (``stamp`` and ``ttl`` [s] as in :class:`ObstacleSet`) in the compact
    layout: ``sphere_columns`` instead of ``spheres``."""
    count = len(columns)
    body: dict[str, Any] = {"count": count}
    for name, width in SPHERE_COLUMNS.items():
        values = getattr(columns, name)
        if values is not None:
            body[name] = np.asarray(values, dtype="<f8").reshape(count, width).tobytes()
    if columns.adaptive is not None:
        body["adaptive"] = np.asarray(columns.adaptive, dtype=np.uint8).reshape(count).tobytes()
    if columns.ids is not None:
        body["ids"] = list(columns.ids)
    return _pack({"stamp": stamp, "ttl": ttl, "sphere_columns": body})


def encode_goal(message: GoalRequest) -> bytes:
    body: dict[str, Any] = {
        "id": message.id,
        "position": list(message.position),
        "orientation_control": message.orientation_control,
    }
    if message.method is not None:
        body["method"] = message.method
    if message.quaternion is not None:
        body["orientation"] = {"quaternion": list(message.quaternion)}
    elif message.rpy is not None:
        body["orientation"] = {"rpy": list(message.rpy)}
    tolerance = {}
    if message.position_tolerance is not None:
        tolerance["position"] = message.position_tolerance
    if message.orientation_tolerance is not None:
        tolerance["orientation"] = message.orientation_tolerance
    if tolerance:
        body["tolerance"] = tolerance
    return _pack(body)


def encode_cancel(message: GoalCancel) -> bytes:
    return _pack({"id": message.id, "cancel": True})


def encode_status(message: Status) -> bytes:
    body = {
        "stamp": message.stamp,
        "state": message.state,
        "goal_id": message.goal_id,
        "position_error": message.position_error,
        "orientation_error": message.orientation_error,
        "attractive_force": message.attractive_force,
        "repulsive_force": message.repulsive_force,
        "min_clearance": message.min_clearance,
        "period": message.period,
        "compute_p50": message.compute_p50,
        "compute_p99": message.compute_p99,
        "compute_max": message.compute_max,
        "slack_min": message.slack_min,
        "overruns": message.overruns,
        "rejected": message.rejected,
        "message": message.message,
        "closest_pair": message.closest_pair,
        "self_clearance": message.self_clearance,
        "closest_self_pair": message.closest_self_pair,
        "constraints": message.constraints,
        "binding": message.binding,
        "shield_interventions": message.shield_interventions,
    }
    body.update(message.extra)
    return _pack(body)


def encode_robot_status(message: RobotStatus) -> bytes:
    return _pack(
        {
            "stamp": message.stamp,
            "state": message.state,
            "reason": message.reason,
            "robot_mode": message.robot_mode,
            "safety_mode": message.safety_mode,
            "dry_run": message.dry_run,
            "refused": message.refused,
        }
    )


def encode_sim_contacts(message: SimContacts) -> bytes:
    return _pack(
        {
            "stamp": message.stamp,
            "contacts": [
                {"link": link, "body": body, "distance": distance}
                for link, body, distance in message.contacts
            ],
            "min_distance": message.min_distance,
            "closest_link": message.closest_link,
            "closest_body": message.closest_body,
            "contact_steps": message.contact_steps,
            "steps": message.steps,
            "min_distance_ever": message.min_distance_ever,
        }
    )


def encode_sim_bodies(message: SimBodies) -> bytes:
    return _pack(
        {
            "stamp": message.stamp,
            "bodies": [
                {
                    "name": body.name,
                    "center": list(body.center),
                    "radius": body.radius,
                    "min_distance": body.min_distance,
                }
                for body in message.bodies
            ],
        }
    )


def encode_map(body: Mapping[str, Any]) -> bytes:
    """Any map with the version field (the config reply)."""
    return _pack(dict(body))


# -- decoding and validation ----------------------------------------------------------------------
class _Reader:
    """Typed access to a decoded map, raising :class:`ProtocolError` naming the field."""

    def __init__(self, topic: str, body: dict[str, Any], prefix: str = "") -> None:
        self.topic = topic
        self.body = body
        self.prefix = prefix
        """Put before every field name in errors (the map is nested in another)."""

    @classmethod
    def decode(cls, topic: str, payload: bytes, limit: int = MAX_PAYLOAD_BYTES) -> _Reader:
        """Check size, msgpack, map and version of a payload."""
        if len(payload) > limit:
            raise ProtocolError(topic, "", f"payload of {len(payload)} bytes exceeds {limit}")
        try:
            body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as error:  # msgpack raises several unrelated types
            raise ProtocolError(topic, "", f"not msgpack ({type(error).__name__})") from None
        if not isinstance(body, dict):
            raise ProtocolError(topic, "", f"expected a map, got {type(body).__name__}")
        version = body.get("v")
        if version != VERSION:
            raise ProtocolError(topic, "v", f"unknown version {version!r}, expected {VERSION}")
        return cls(topic, body)

    def error(self, name: str, reason: str) -> ProtocolError:
        return ProtocolError(self.topic, self.prefix + name, reason)

    def has(self, name: str) -> bool:
        return name in self.body

    def number(
        self, name: str, default: float | None = None, body: dict[str, Any] | None = None
    ) -> float:
        source = self.body if body is None else body
        if name not in source:
            if default is None:
                raise self.error(name, "missing")
            return default
        value = source[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, f"expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise self.error(name, f"must be finite, got {value}")
        return float(value)

    def integer(self, name: str) -> int:
        value = self.body.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, "expected an integer" if name in self.body else "missing")
        return value

    def string(self, name: str, body: dict[str, Any] | None = None) -> str:
        source = self.body if body is None else body
        value = source.get(name)
        if not isinstance(value, str):
            raise self.error(name, "expected a string" if name in source else "missing")
        if not value or len(value) > MAX_ID_LENGTH:
            raise self.error(name, f"must have 1 to {MAX_ID_LENGTH} characters")
        return value

    def boolean(self, name: str, default: bool, body: dict[str, Any] | None = None) -> bool:
        source = self.body if body is None else body
        if name not in source:
            return default
        value = source[name]
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {type(value).__name__}")
        return value

    def vector(
        self, name: str, length: int, body: dict[str, Any] | None = None
    ) -> tuple[float, ...]:
        source = self.body if body is None else body
        if name not in source:
            raise self.error(name, "missing")
        value = source[name]
        if not isinstance(value, list | tuple):
            raise self.error(name, f"expected a list of {length} numbers")
        if len(value) != length:
            raise self.error(name, f"expected {length} numbers, got {len(value)}")
        out = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise self.error(name, f"expected numbers, got {type(item).__name__}")
            if not math.isfinite(item):
                raise self.error(name, f"must be finite, got {item}")
            out.append(float(item))
        return tuple(out)


def decode_joint_state(topic: str, payload: bytes) -> JointState:
    r = _Reader.decode(topic, payload)
    n = len(JOINT_NAMES)
    return JointState(
        stamp=r.number("stamp"),
        seq=r.integer("seq"),
        position=r.vector("position", n),
        velocity=r.vector("velocity", n),
    )


def decode_joint_command(topic: str, payload: bytes) -> JointCommand:
    r = _Reader.decode(topic, payload)
    n = len(JOINT_NAMES)
    return JointCommand(
        stamp=r.number("stamp"),
        seq=r.integer("seq"),
        state_seq=r.integer("state_seq"),
        position=r.vector("position", n),
        velocity=r.vector("velocity", n),
        acceleration=r.vector("acceleration", n),
        stop=_command_stop(r) if r.has("stop") else None,
        period=_command_period(r) if r.has("period") else None,
        resync=r.boolean("resync", False),
    )


def _command_period(r: _Reader) -> float:
    period = r.number("period")
    if not 0.0 < period <= 1.0:
        raise r.error("period", f"must be in (0, 1] s, got {period}")
    return period


def _command_stop(r: _Reader) -> CommandStop:
    body = r.body["stop"]
    if not isinstance(body, dict):
        raise r.error("stop", f"expected a map, got {type(body).__name__}")
    sub = _Reader(r.topic, body, prefix="stop.")
    n = len(JOINT_NAMES)
    elapsed = sub.number("elapsed")
    if elapsed < 0.0:
        raise sub.error("elapsed", f"must be >= 0 s, got {elapsed}")

    def limit(name: str) -> tuple[float, ...]:
        values = sub.vector(name, n)
        if min(values) <= 0.0:
            raise sub.error(name, f"must all be > 0, got {values}")
        return values

    return CommandStop(
        position=sub.vector("position", n),
        velocity=sub.vector("velocity", n),
        acceleration=sub.vector("acceleration", n),
        elapsed=elapsed,
        max_velocity=limit("max_velocity"),
        max_acceleration=limit("max_acceleration"),
        max_jerk=limit("max_jerk"),
    )


def decode_obstacles(topic: str, payload: bytes) -> ObstacleSet:
    return obstacles_from_body(topic, unpack_message(topic, payload))


def unpack_message(topic: str, payload: bytes) -> dict[str, Any]:
    """A message's map, after the checks every message passes (size, msgpack, map,
    version); its fields are not validated yet."""
    return _Reader.decode(topic, payload).body


def obstacle_header(topic: str, body: dict[str, Any]) -> tuple[float, float]:
    """``(stamp, ttl)`` of an unpacked obstacle message, validated."""
    r = _Reader(topic, body)
    ttl = r.number("ttl", default=1.0)
    if ttl <= 0.0:
        raise r.error("ttl", f"must be > 0 s, got {ttl}")
    return r.number("stamp"), ttl


def obstacles_from_body(topic: str, body: dict[str, Any]) -> ObstacleSet:
    """An unpacked obstacle message, validated field by field (either layout)."""
    r = _Reader(topic, body)
    _, ttl = obstacle_header(topic, body)
    if "sphere_columns" in body:
        columns = sphere_columns_from_body(topic, body)
        return ObstacleSet(stamp=r.number("stamp"), ttl=ttl, spheres=columns.spheres())
    raw = r.body.get("spheres")
    if not isinstance(raw, list):
        raise r.error("spheres", "expected a list" if "spheres" in r.body else "missing")
    if len(raw) > MAX_SPHERES:
        raise r.error("spheres", f"{len(raw)} spheres exceed the limit of {MAX_SPHERES}")
    spheres = []
    seen: set[str] = set()
    for index, item in enumerate(raw):
        if not isinstance(item, dict):
            raise r.error(f"spheres[{index}]", "expected a map")
        sub = _Reader(topic, item)
        try:
            sphere_id = sub.string("id")
            center = sub.vector("center", 3)
            radius = sub.number("radius")
            influence = sub.number("influence")
            gain = sub.number("gain") if "gain" in item else None
            adaptive = sub.boolean("adaptive", False)
            velocity = sub.vector("velocity", 3) if "velocity" in item else (0.0, 0.0, 0.0)
        except ProtocolError as error:
            raise r.error(f"spheres[{index}].{error.field}", error.reason) from None
        if radius < 0.0:
            raise r.error(f"spheres[{index}].radius", f"must be >= 0 m, got {radius}")
        if influence <= 0.0:
            raise r.error(f"spheres[{index}].influence", f"must be > 0 m, got {influence}")
        if gain is not None and gain < 0.0:
            raise r.error(f"spheres[{index}].gain", f"must be >= 0, got {gain}")
        if sphere_id in seen:
            raise r.error(f"spheres[{index}].id", f"duplicate id {sphere_id!r}")
        seen.add(sphere_id)
        spheres.append(Sphere(sphere_id, center, radius, influence, gain, adaptive, velocity))  # type: ignore[arg-type]
    return ObstacleSet(stamp=r.number("stamp"), ttl=ttl, spheres=tuple(spheres))


def sphere_columns_from_body(topic: str, body: dict[str, Any]) -> SphereColumns:
    """The ``sphere_columns`` of an unpacked obstacle message (the compact layout), validated:
    every column the right size, every number finite and in range, the ids distinct."""
    r = _Reader(topic, body)
    if "spheres" in body:
        raise r.error("spheres", "a message carries spheres or sphere_columns, not both")
    raw = body.get("sphere_columns")
    if not isinstance(raw, dict):
        raise r.error("sphere_columns", "expected a map of columns")
    sub = _Reader(topic, raw, prefix="sphere_columns.")
    count = sub.integer("count")
    if not 0 <= count <= MAX_SPHERES:
        raise sub.error("count", f"expected 0 to {MAX_SPHERES} spheres, got {count}")
    unknown = sorted(set(raw) - {"count", "ids", "adaptive", *SPHERE_COLUMNS})
    if unknown:
        raise sub.error(unknown[0], "unknown column")
    floats: dict[str, npt.NDArray[np.float64] | None] = {}
    for name, width in SPHERE_COLUMNS.items():
        if name not in raw:
            if name in REQUIRED_SPHERE_COLUMNS:
                raise sub.error(name, "missing")
            floats[name] = None
            continue
        data = _binary(sub, name, count * width * 8)
        values = np.frombuffer(data, dtype="<f8").astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            raise sub.error(name, f"row {bad[0] // width} is not finite")
        floats[name] = values.reshape(count, 3) if width == 3 else values
    checks = (("radii", ">= 0 m", np.less), ("influences", "> 0 m", np.less_equal))
    for name, rule, wrong in (*checks, ("gains", ">= 0 N m^3", np.less)):
        column = floats[name]
        if column is not None and (bad := np.flatnonzero(wrong(column, 0.0))).size:
            raise sub.error(name, f"must be {rule}, row {bad[0]} is {column[bad[0]]}")
    adaptive = None
    if "adaptive" in raw:
        flags = np.frombuffer(_binary(sub, "adaptive", count), dtype=np.uint8)
        if (flags > 1).any():
            raise sub.error("adaptive", "expected bytes 0 or 1")
        adaptive = flags.astype(np.bool_)
    ids = None
    if "ids" in raw:
        ids = raw["ids"]
        if not isinstance(ids, list) or len(ids) != count:
            raise sub.error("ids", f"expected a list of {count} strings")
        if not set(map(type, ids)) <= {str} or not all(0 < len(i) <= MAX_ID_LENGTH for i in ids):
            raise sub.error("ids", f"expected strings of 1 to {MAX_ID_LENGTH} characters")
        if len(set(ids)) != count:
            raise sub.error("ids", "must be distinct")
        ids = tuple(ids)
    return SphereColumns(
        centers=floats["centers"],  # type: ignore[arg-type]
        radii=floats["radii"],  # type: ignore[arg-type]
        influences=floats["influences"],  # type: ignore[arg-type]
        ids=ids,
        gains=floats["gains"],
        adaptive=adaptive,
        velocities=floats["velocities"],
    )


def decode_goal(topic: str, payload: bytes) -> GoalRequest | GoalCancel:
    r = _Reader.decode(topic, payload)
    goal_id = r.string("id")
    if r.boolean("cancel", False):
        return GoalCancel(goal_id)
    position = r.vector("position", 3)
    quaternion = rpy = None
    if "orientation" in r.body and r.body["orientation"] is not None:
        orientation = r.body["orientation"]
        if not isinstance(orientation, dict) or len(orientation) != 1:
            raise r.error(
                "orientation", 'expected {"quaternion": [x, y, z, w]} or {"rpy": [r, p, y]}'
            )
        if "quaternion" in orientation:
            quaternion = r.vector("quaternion", 4, body=orientation)
            if math.sqrt(sum(c * c for c in quaternion)) < 1e-6:
                raise r.error("orientation.quaternion", "has zero norm")
        elif "rpy" in orientation:
            rpy = r.vector("rpy", 3, body=orientation)
        else:
            raise r.error("orientation", 'expected the key "quaternion" or "rpy"')
    has_orientation = quaternion is not None or rpy is not None
    orientation_control = r.boolean("orientation_control", has_orientation)
    if orientation_control and not has_orientation:
        raise r.error("orientation_control", "needs an orientation")
    method = r.body.get("method")
    if method is not None and method not in METHODS:
        raise r.error("method", f"expected one of {', '.join(METHODS)}, got {method!r}")
    position_tolerance = orientation_tolerance = None
    if "tolerance" in r.body:
        tolerance = r.body["tolerance"]
        if not isinstance(tolerance, dict):
            raise r.error("tolerance", 'expected {"position": m, "orientation": rad}')
        if "position" in tolerance:
            position_tolerance = r.number("position", body=tolerance)
            if position_tolerance <= 0.0:
                raise r.error("tolerance.position", "must be > 0 m")
        if "orientation" in tolerance:
            orientation_tolerance = r.number("orientation", body=tolerance)
            if orientation_tolerance <= 0.0:
                raise r.error("tolerance.orientation", "must be > 0 rad")
    return GoalRequest(
        id=goal_id,
        position=position,  # type: ignore[arg-type]
        quaternion=quaternion,  # type: ignore[arg-type]
        rpy=rpy,  # type: ignore[arg-type]
        orientation_control=orientation_control,
        method=method,
        position_tolerance=position_tolerance,
        orientation_tolerance=orientation_tolerance,
    )


def decode_status(topic: str, payload: bytes) -> dict[str, Any]:
    """The status as a plain map (readers keep fields they do not know)."""
    r = _Reader.decode(topic, payload)
    state = r.body.get("state")
    if state not in STATES:
        raise r.error("state", f"expected one of {', '.join(STATES)}, got {state!r}")
    return r.body


def decode_robot_status(topic: str, payload: bytes) -> RobotStatus:
    r = _Reader.decode(topic, payload)
    state = r.body.get("state")
    robot_states = tuple(s.value for s in RobotSideState)
    if state not in robot_states:
        raise r.error("state", f"expected one of {', '.join(robot_states)}, got {state!r}")
    words = {}
    for name in ("reason", "robot_mode", "safety_mode"):
        value = r.body.get(name)
        if not isinstance(value, str) or len(value) > MAX_TEXT_LENGTH:
            raise r.error(name, f"expected a string of at most {MAX_TEXT_LENGTH} characters")
        words[name] = value
    if not isinstance(r.body.get("dry_run"), bool):
        raise r.error("dry_run", "expected true or false")
    refused = r.integer("refused")
    if refused < 0:
        raise r.error("refused", f"expected a count >= 0, got {refused}")
    return RobotStatus(
        stamp=r.number("stamp"),
        state=str(state),
        reason=words["reason"],
        robot_mode=words["robot_mode"],
        safety_mode=words["safety_mode"],
        dry_run=bool(r.body["dry_run"]),
        refused=refused,
    )


def decode_sim_contacts(topic: str, payload: bytes) -> SimContacts:
    r = _Reader.decode(topic, payload)
    raw = r.body.get("contacts")
    if not isinstance(raw, list):
        raise r.error("contacts", "expected a list")
    contacts = []
    for index, item in enumerate(raw):
        if not isinstance(item, dict):
            raise r.error(f"contacts[{index}]", "expected a map")
        sub = _Reader(topic, item)
        contacts.append((sub.string("link"), sub.string("body"), sub.number("distance")))
    min_distance = r.body.get("min_distance")
    ever = r.body.get("min_distance_ever")
    if not isinstance(min_distance, float | int) or not isinstance(ever, float | int):
        raise r.error("min_distance", "expected numbers (inf allowed)")
    return SimContacts(
        stamp=r.number("stamp"),
        contacts=tuple(contacts),
        min_distance=float(min_distance),
        closest_link=str(r.body.get("closest_link", "")),
        closest_body=str(r.body.get("closest_body", "")),
        contact_steps=r.integer("contact_steps"),
        steps=r.integer("steps"),
        min_distance_ever=float(ever),
    )


def decode_sim_bodies(topic: str, payload: bytes) -> SimBodies:
    r = _Reader.decode(topic, payload)
    raw = r.body.get("bodies")
    if not isinstance(raw, list) or len(raw) > MAX_SPHERES:
        raise r.error("bodies", f"expected a list of at most {MAX_SPHERES}")
    bodies = []
    for index, item in enumerate(raw):
        if not isinstance(item, dict):
            raise r.error(f"bodies[{index}]", "expected a map")
        sub = _Reader(topic, item, prefix=f"bodies[{index}].")
        radius = sub.number("radius")
        if radius <= 0.0:
            raise sub.error("radius", f"must be > 0 m, got {radius}")
        distance = item.get("min_distance")
        if (
            isinstance(distance, bool)
            or not isinstance(distance, float | int)
            or math.isnan(distance)
            or distance == -math.inf
        ):
            raise sub.error("min_distance", "expected a number (+inf allowed)")
        x, y, z = sub.vector("center", 3)
        bodies.append(SimBody(sub.string("name"), (x, y, z), radius, float(distance)))
    return SimBodies(stamp=r.number("stamp"), bodies=tuple(bodies))


def decode_map(topic: str, payload: bytes) -> dict[str, Any]:
    """Any versioned map (the config reply)."""
    return _Reader.decode(topic, payload).body


def _sensor_pose(r: _Reader) -> SensorPose:
    body = r.body.get("pose")
    if not isinstance(body, dict):
        raise r.error("pose", "expected a map with position and quaternion")
    sub = _Reader(r.topic, body, prefix="pose.")
    position = sub.vector("position", 3)
    quaternion = sub.vector("quaternion", 4)
    norm = math.sqrt(sum(q * q for q in quaternion))
    if abs(norm - 1.0) > 1e-3:
        raise sub.error("quaternion", f"must have unit norm (x, y, z, w), got norm {norm:.4f}")
    unit = tuple(q / norm for q in quaternion)
    return SensorPose(position, unit)  # type: ignore[arg-type]


def _binary(r: _Reader, name: str, size: int) -> bytes:
    data = r.body.get(name)
    if not isinstance(data, bytes):
        raise r.error(name, f"expected binary data, got {type(data).__name__}")
    if len(data) != size:
        raise r.error(name, f"expected {size} bytes, got {len(data)}")
    return data


def decode_depth_image(topic: str, payload: bytes) -> DepthImage:
    """A depth image, validated (the pixels of no return become NaN)."""
    r = _Reader.decode(topic, payload, MAX_SENSOR_PAYLOAD_BYTES)
    width, height = r.integer("width"), r.integer("height")
    if width < 1 or height < 1 or width * height > MAX_IMAGE_PIXELS:
        raise r.error("width", f"{width} x {height}: expected 1 to {MAX_IMAGE_PIXELS} pixels")
    fx, fy, cx, cy = r.vector("intrinsics", 4)
    if fx <= 0.0 or fy <= 0.0:
        raise r.error("intrinsics", f"focal lengths must be > 0 px, got {fx}, {fy}")
    encoding = r.body.get("encoding")
    if encoding not in DEPTH_ENCODINGS:
        raise r.error("encoding", f"expected one of {', '.join(DEPTH_ENCODINGS)}, got {encoding!r}")
    dtype, scale = DEPTH_ENCODINGS[str(encoding)]
    data = _binary(r, "depth", width * height * np.dtype(dtype).itemsize)
    raw = np.frombuffer(data, dtype=dtype).reshape(height, width)
    depth = raw.astype(np.float32) * np.float32(scale)
    depth[~np.isfinite(depth) | (depth <= 0.0)] = np.nan
    return DepthImage(
        stamp=r.number("stamp"),
        seq=r.integer("seq"),
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        pose=_sensor_pose(r),
        depth=depth,
    )


def decode_point_cloud(topic: str, payload: bytes) -> PointCloud:
    """A point cloud, validated (rows that are not finite are dropped)."""
    r = _Reader.decode(topic, payload, MAX_SENSOR_PAYLOAD_BYTES)
    count = r.integer("count")
    if not 0 <= count <= MAX_POINTS:
        raise r.error("count", f"expected 0 to {MAX_POINTS} points, got {count}")
    data = _binary(r, "points", count * 12)
    points = np.frombuffer(data, dtype="<f4").reshape(count, 3)
    return PointCloud(
        stamp=r.number("stamp"),
        seq=r.integer("seq"),
        pose=_sensor_pose(r),
        points=points[np.all(np.isfinite(points), axis=1)],
    )
