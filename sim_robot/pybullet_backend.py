"""The UR5 in PyBullet, as a :class:`robot_bridge.backend.RobotBackend`.

It loads example-robot-data's ``ur5_robot.urdf`` (its ``package://`` mesh paths resolved), adds a
simple gripper body from the flange to the grasp point (a cylinder along tool0's z axis, so the
tool itself can collide), fixes the base at the origin, and loads a scene's bodies as static
collision boxes and spheres. The joints track commanded positions and velocities with position
motors limited to the URDF's efforts. Contacts and closest distances between the robot and the
scene come from PyBullet's collision queries.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pybullet

from aapf_service import JOINT_NAMES
from aapf_service.collision_model import ToolParams
from aapf_service.errors import ConfigError
from aapf_service.kinematics import default_urdf_path, example_robot_data_dir
from aapf_service.scene import Body

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SimParams:
    """The simulation.

    Attributes:
        time_step: Physics step [s].
        gui: Open PyBullet's window (needs a screen) instead of running headless (DIRECT).
        tool: The gripper body on the flange: the planner's tool model (its body cylinder from
            the flange to the tip, the fingers' envelope beyond when it has fingers).
        position_gain: ``k`` of the joint drives' position correction [1/s].
        max_correction: Largest speed the position correction adds to the commanded velocity
            [rad/s]: after the sim process stalled (the machine paused it), the arm comes back
            to its reference this fast at most, as a servo with bounded catch-up would, instead
            of overshooting the command's speed.
        contact_query_distance: Closest points are searched up to this distance [m].
        floor: The surface the robot stands on, a plane at ``floor_height``: the links from the
            upper arm to the tool touching it are contacts (named ``floor``), as the planner's
            ``[clearance] floor`` keeps them off it. The base and the shoulder stand on it and
            are not counted. It never pushes the arm and is not rendered (cameras see what
            they saw without it; perception drops points near it anyway).
        floor_height: The floor's height in the world (the base's frame) [m].
    """

    time_step: float = 0.001
    gui: bool = False
    tool: ToolParams = field(default_factory=ToolParams)
    position_gain: float = 20.0
    max_correction: float = 0.05
    contact_query_distance: float = 0.3
    floor: bool = True
    floor_height: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_step) and 1e-4 <= self.time_step <= 0.01):
            raise ConfigError("sim.time_step", self.time_step, "a step in [0.0001, 0.01] s")
        if not (math.isfinite(self.floor_height) and abs(self.floor_height) <= 1.0):
            raise ConfigError("sim.floor_height", self.floor_height, "a height in [-1, 1] m")


FLOOR = "floor"
"""The floor's name in contacts."""

MOUNTED_LINKS = ("base_link", "shoulder_link", "base")
"""Links that stand on the floor: their touching it is no contact."""


@dataclass(frozen=True)
class Contact:
    """A contact or the closest approach between a robot link and a scene body.

    Attributes:
        link: Robot link name.
        body: Scene body name.
        distance: Signed distance [m]; <= 0 is a contact (penetration depth).
    """

    link: str
    body: str
    distance: float


GRIPPER_LINK = "gripper"


def _prepared_urdf(params: SimParams, directory: Path) -> Path:
    """The UR5 URDF with absolute mesh paths and a gripper link, written to ``directory``."""
    text = default_urdf_path().read_text()
    share = example_robot_data_dir().parent.parent
    text = text.replace("package://", f"{share}/")
    tool = params.tool
    radius = tool.finger_radius if tool.finger_length > 0.0 else tool.radius
    half = tool.length / 2.0
    cylinder = f'<cylinder radius="{radius}" length="{tool.length}"/>'
    gripper = f"""
  <link name="{GRIPPER_LINK}">
    <visual>
      <origin xyz="0 0 {half}" rpy="0 0 0"/>
      <geometry>{cylinder}</geometry>
    </visual>
    <collision>
      <origin xyz="0 0 {half}" rpy="0 0 0"/>
      <geometry>{cylinder}</geometry>
    </collision>
    <inertial>
      <mass value="0.3"/>
      <origin xyz="0 0 {half}" rpy="0 0 0"/>
      <inertia ixx="0.0006" ixy="0" ixz="0" iyy="0.0006" iyz="0" izz="0.0001"/>
    </inertial>
  </link>
  <joint name="tool0-{GRIPPER_LINK}_fixed_joint" type="fixed">
    <parent link="tool0"/>
    <child link="{GRIPPER_LINK}"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>"""
    text = text.replace("</robot>", gripper, 1)
    path = directory / "ur5_with_gripper.urdf"
    path.write_text(text)
    return path


class PyBulletUR5:
    """A simulated UR5 with a gripper in a static scene."""

    def __init__(self, params: SimParams, start: FloatArray, bodies: tuple[Body, ...] = ()) -> None:
        self.params = params
        self._client = pybullet.connect(pybullet.GUI if params.gui else pybullet.DIRECT)
        cid = self._client
        pybullet.setTimeStep(params.time_step, physicsClientId=cid)
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        with tempfile.TemporaryDirectory() as directory:
            urdf = _prepared_urdf(params, Path(directory))
            self.robot = pybullet.loadURDF(
                str(urdf),
                useFixedBase=True,
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        names = {}
        self.link_names = {-1: "base_link"}
        for index in range(pybullet.getNumJoints(self.robot, physicsClientId=cid)):
            info = pybullet.getJointInfo(self.robot, index, physicsClientId=cid)
            names[info[1].decode()] = index
            self.link_names[index] = info[12].decode()
        missing = [n for n in JOINT_NAMES if n not in names]
        if missing:
            raise ConfigError("sim urdf", missing, "the six UR5 joints")
        self.joints = [names[n] for n in JOINT_NAMES]
        self.efforts = [
            pybullet.getJointInfo(self.robot, j, physicsClientId=cid)[10] for j in self.joints
        ]
        for joint, q in zip(self.joints, start, strict=True):
            pybullet.resetJointState(self.robot, joint, float(q), 0.0, physicsClientId=cid)
        self.bodies: dict[int, str] = {}
        self._ghosts: set[int] = set()
        for body in bodies:
            self.add_body(body)
        self._floor = self._add_floor(params.floor_height) if params.floor else None
        self._mounted = {i for i, name in self.link_names.items() if name in MOUNTED_LINKS}
        self.contact_steps = 0
        self.steps = 0
        self._owed = 0.0
        self.command(np.array(start, dtype=np.float64), np.zeros(6), 0.0)

    def add_body(self, body: Body, solid: bool = True) -> int:
        """Add a static collision body; returns its PyBullet id. A body that is not ``solid``
        (a ghost: one moved by a script) never pushes the arm, which physics would throw about
        when a moved body lands inside it; its overlaps with the arm are contacts all the
        same, found by distance."""
        cid = self._client
        if body.shape == "box":
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_BOX, halfExtents=list(body.half_extents), physicsClientId=cid
            )
            visual = pybullet.createVisualShape(
                pybullet.GEOM_BOX,
                halfExtents=list(body.half_extents),
                rgbaColor=[0.6, 0.6, 0.7, 0.8],
                physicsClientId=cid,
            )
        else:
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_SPHERE, radius=body.radius, physicsClientId=cid
            )
            visual = pybullet.createVisualShape(
                pybullet.GEOM_SPHERE,
                radius=body.radius,
                rgbaColor=[0.8, 0.3, 0.3, 0.8],
                physicsClientId=cid,
            )
        body_id = pybullet.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=shape,
            baseVisualShapeIndex=visual,
            basePosition=list(body.center),
            physicsClientId=cid,
        )
        self.bodies[body_id] = body.name
        if not solid:
            pybullet.setCollisionFilterGroupMask(body_id, -1, 0, 0, physicsClientId=cid)
            self._ghosts.add(int(body_id))
        return int(body_id)

    def _add_floor(self, height: float) -> int:
        """A plane at ``height`` [m]: a ghost (no physics) with an invisible visual shape (the
        tiny renderer would draw its collision shape otherwise)."""
        cid = self._client
        shape = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=cid)
        visual = pybullet.createVisualShape(
            pybullet.GEOM_PLANE, rgbaColor=[0.0, 0.0, 0.0, 0.0], physicsClientId=cid
        )
        floor = pybullet.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=shape,
            baseVisualShapeIndex=visual,
            basePosition=[0.0, 0.0, height],
            physicsClientId=cid,
        )
        pybullet.setCollisionFilterGroupMask(floor, -1, 0, 0, physicsClientId=cid)
        return int(floor)

    def _floor_touches(self) -> list[tuple]:
        """Closest points of the floor and the links that do not stand on it, in contact."""
        if self._floor is None:
            return []
        return [point for point in self._overlaps(self._floor) if point[3] not in self._mounted]

    def move_body(self, body_id: int, center: tuple[float, float, float]) -> None:
        """Put a body's centre at ``center`` [m] (a body moved by a script, not by physics)."""
        pybullet.resetBasePositionAndOrientation(
            body_id, list(center), [0.0, 0.0, 0.0, 1.0], physicsClientId=self._client
        )

    def remove_body(self, body_id: int) -> None:
        """Take a body out of the world."""
        pybullet.removeBody(body_id, physicsClientId=self._client)
        del self.bodies[body_id]
        self._ghosts.discard(body_id)

    def link_motion(self, link: str) -> tuple[FloatArray, FloatArray]:
        """A robot link's centre of mass [m] and its linear velocity [m/s] in the world."""
        index = next((i for i, name in self.link_names.items() if name == link), None)
        if index is None or index < 0:
            known = sorted(n for i, n in self.link_names.items() if i >= 0)
            raise ConfigError("link", link, f"a link of the robot: {', '.join(known)}")
        state = pybullet.getLinkState(
            self.robot, index, computeLinkVelocity=1, physicsClientId=self._client
        )
        return np.array(state[0], dtype=np.float64), np.array(state[6], dtype=np.float64)

    def distance_to(self, body_id: int) -> float:
        """The robot's closest distance to one body [m] (inf beyond the query distance)."""
        points = pybullet.getClosestPoints(
            self.robot, body_id, self.params.contact_query_distance, physicsClientId=self._client
        )
        return min((float(point[8]) for point in points), default=math.inf)

    @property
    def client(self) -> int:
        """The PyBullet client (physics server) of this world."""
        return int(self._client)

    def place(self, position: FloatArray) -> None:
        """Put the arm at joint positions [rad] at rest, without simulating (a camera's world
        shows the arm where the robot reported it)."""
        for joint, q in zip(self.joints, position, strict=True):
            pybullet.resetJointState(self.robot, joint, float(q), 0.0, physicsClientId=self._client)

    # -- RobotBackend -----------------------------------------------------------------------------
    def read(self) -> tuple[FloatArray, FloatArray]:
        states = pybullet.getJointStates(self.robot, self.joints, physicsClientId=self._client)
        return (
            np.array([s[0] for s in states], dtype=np.float64),
            np.array([s[1] for s in states], dtype=np.float64),
        )

    def command(self, position: FloatArray, velocity: FloatArray, lead: float) -> None:
        self._target = np.asarray(position, dtype=np.float64)
        self._target_velocity = np.asarray(velocity, dtype=np.float64)
        self._target_time = self.steps * self.params.time_step + lead

    def _drive(self) -> None:
        """Joint velocity motors tracking the command, with the URDF's effort limits.

        The reference is the commanded position at its due time, followed on along the commanded
        velocity, ``q_ref(t) = q_cmd + v_cmd (t - t_due)``, and the drive is
        ``v = v_cmd + clip(k (q_ref - q), +-max_correction)``.
        """
        position, _ = self.read()
        since = self.steps * self.params.time_step - self._target_time
        reference = self._target + self._target_velocity * since
        correction = self.params.position_gain * (reference - position)
        limit = self.params.max_correction
        velocity = self._target_velocity + np.clip(correction, -limit, limit)
        pybullet.setJointMotorControlArray(
            self.robot,
            self.joints,
            pybullet.VELOCITY_CONTROL,
            targetVelocities=[float(v) for v in velocity],
            forces=self.efforts,
            physicsClientId=self._client,
        )

    def advance(self, duration: float) -> None:
        self._owed += duration
        steps = int(self._owed / self.params.time_step + 1e-9)
        self._owed -= steps * self.params.time_step
        for _ in range(steps):
            self._drive()
            pybullet.stepSimulation(physicsClientId=self._client)
            self.steps += 1
            if (
                self.bodies
                and (
                    pybullet.getContactPoints(bodyA=self.robot, physicsClientId=self._client)
                    or any(self._overlaps(ghost) for ghost in self._ghosts)
                )
            ) or self._floor_touches():
                self.contact_steps += 1

    def close(self) -> None:
        if pybullet.isConnected(self._client):
            pybullet.disconnect(self._client)

    # -- collision queries ------------------------------------------------------------------------
    def contacts(self) -> list[Contact]:
        """Current contacts between the robot and the scene."""
        found = []
        for point in pybullet.getContactPoints(bodyA=self.robot, physicsClientId=self._client):
            body = self.bodies.get(point[2])
            if body is not None:
                found.append(Contact(self.link_names.get(point[3], "?"), body, float(point[8])))
        for ghost in self._ghosts:
            for point in self._overlaps(ghost):
                link = self.link_names.get(point[3], "?")
                found.append(Contact(link, self.bodies[ghost], float(point[8])))
        for point in self._floor_touches():
            found.append(Contact(self.link_names.get(point[3], "?"), FLOOR, float(point[8])))
        return found

    def _overlaps(self, body_id: int) -> list[tuple]:
        """Closest points of the robot and a body that are in contact (distance <= 0)."""
        points = pybullet.getClosestPoints(self.robot, body_id, 0.0, physicsClientId=self._client)
        return [point for point in points if point[8] <= 0.0]

    def closest(self) -> Contact | None:
        """The closest robot link-scene body pair within the query distance, or ``None``."""
        best: Contact | None = None
        for body_id, name in self.bodies.items():
            for point in pybullet.getClosestPoints(
                self.robot,
                body_id,
                self.params.contact_query_distance,
                physicsClientId=self._client,
            ):
                distance = float(point[8])
                if best is None or distance < best.distance:
                    best = Contact(self.link_names.get(point[3], "?"), name, distance)
        return best
