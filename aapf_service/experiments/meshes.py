"""An independent judge of contact: distances between the URDF's collision meshes (coal).

The planner works on spheres; this module does not. It loads the UR5's collision meshes with
Pinocchio's collision library, adds the tool as the cylinder the sim robot carries and the
scene's bodies as coal boxes and spheres, and measures, at a joint configuration, the smallest
distance between the arm and the scene and between non-adjacent bodies of the arm. Tests and
benchmarks use it to judge outcomes; the planner never imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service.collision_model import BODY_CHAIN, LINK_BODIES, TOOL_BODY, load_collision_geometry
from aapf_service.errors import ConfigError
from aapf_service.kinematics import ModelParams, RobotModel, example_robot_data_dir
from aapf_service.scene import Body

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MeshDistances:
    """Closest approaches at one configuration [m] (negative: penetration).

    Attributes:
        scene: Arm (meshes and tool) to the scene's bodies (inf without bodies).
        scene_pair: ``(arm body, scene body)`` of that approach.
        self: Between bodies of the arm at least two apart in the chain.
        self_pair: That pair of bodies.
    """

    scene: float
    scene_pair: tuple[str, str]
    self: float
    self_pair: tuple[str, str]


class MeshJudge:
    """Mesh distances of the UR5 with its tool, against a scene's bodies and itself."""

    def __init__(self, bodies: tuple[Body, ...] = (), params: ModelParams | None = None) -> None:
        params = params if params is not None else ModelParams()
        robot = RobotModel(params)
        self.model = robot.model
        self.data = self.model.createData()
        geometry = load_collision_geometry(
            self.model, robot.urdf_path, example_robot_data_dir().parent.parent
        )
        link_body = dict(LINK_BODIES)
        wrist_3 = int(self.model.frames[self.model.getFrameId("tool0")].parentJoint)
        self.body_of: list[str] = []
        for item in geometry.geometryObjects:
            name = self.model.frames[item.parentFrame].name
            self.body_of.append(
                link_body.get(name, "wrist_3" if item.parentJoint == wrist_3 else "")
            )
        tool = params.tool
        tool0 = self.model.frames[self.model.getFrameId("tool0")]
        placement = tool0.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, tool.length / 2.0]))
        geometry.addGeometryObject(
            pin.GeometryObject(
                TOOL_BODY,
                tool0.parentJoint,
                tool0.parentFrame,
                placement,
                coal.Cylinder(
                    tool.finger_radius if tool.finger_length else tool.radius, tool.length
                ),
            )
        )
        self.body_of.append(TOOL_BODY)
        arm = len(self.body_of)
        self.scene_names = []
        for body in bodies:
            shape = (
                coal.Box(*(2.0 * np.array(body.half_extents)))
                if body.shape == "box"
                else coal.Sphere(body.radius)
            )
            geometry.addGeometryObject(
                pin.GeometryObject(
                    f"scene_{body.name}", 0, 0, pin.SE3(np.eye(3), np.array(body.center)), shape
                )
            )
            self.scene_names.append(body.name)
        self.scene_pairs: list[int] = []
        self.self_pairs: list[int] = []
        index = 0
        for i in range(arm):
            for j in range(arm, arm + len(bodies)):
                if self.body_of[i] != "base":
                    geometry.addCollisionPair(pin.CollisionPair(i, j))
                    self.scene_pairs.append(index)
                    index += 1
        for i in range(arm):
            for j in range(i + 1, arm):
                a, b = self.body_of[i], self.body_of[j]
                if abs(BODY_CHAIN.index(a) - BODY_CHAIN.index(b)) >= 2:
                    geometry.addCollisionPair(pin.CollisionPair(i, j))
                    self.self_pairs.append(index)
                    index += 1
        self.geometry = geometry
        self.geometry_data = pin.GeometryData(geometry)
        self._pairs = [(p.first, p.second) for p in geometry.collisionPairs]
        self._pair_index = np.array(self._pairs, dtype=np.int64).reshape(-1, 2)
        self._scene_index = np.array(self.scene_pairs, dtype=np.int64)
        self._self_index = np.array(self.self_pairs, dtype=np.int64)
        self._floor_vertices: list[tuple[int, FloatArray | None]] = []
        """The arm's geometries that the floor is judged on, with their vertices in their
        own frames (``None``: the tool's cylinder)."""
        for index in range(arm):
            if self.body_of[index] in ("base", "shoulder", ""):
                continue
            shape = geometry.geometryObjects[index].geometry
            if hasattr(shape, "vertices"):
                self._floor_vertices.append((index, np.array(shape.vertices(), dtype=float)))
            elif hasattr(shape, "halfSide"):
                half = np.array(shape.halfSide, dtype=float)
                corners = np.array(np.meshgrid(*([-1.0, 1.0],) * 3)).reshape(3, -1).T * half
                self._floor_vertices.append((index, corners))
            else:
                self._floor_vertices.append((index, None))
        for item in geometry.geometryObjects:
            item.geometry.computeLocalAABB()
        self._local_centers = [np.array(o.geometry.aabb_center) for o in geometry.geometryObjects]
        self._radii = np.array([o.geometry.aabb_radius for o in geometry.geometryObjects])

    def lowest_points(self, q: npt.ArrayLike) -> dict[str, float]:
        """The height of the lowest point [m, world z] of each of the arm's bodies whose height
        can change (the upper arm to the tool: the mounting fixes the base and the turning
        shoulder) at joint positions ``q`` [rad]: the meshes' vertices, the tool's cylinder
        exactly."""
        pin.updateGeometryPlacements(
            self.model, self.data, self.geometry, self.geometry_data, np.asarray(q, float)
        )
        lowest: dict[str, float] = {}
        for index, vertices in self._floor_vertices:
            placement = self.geometry_data.oMg[index]
            rotation, translation = placement.rotation, placement.translation
            if vertices is not None:
                low = float(np.min(vertices @ rotation[2]) + translation[2])
            else:  # the tool's cylinder, on its z axis
                shape = self.geometry.geometryObjects[index].geometry
                axis_z = float(rotation[2, 2])
                low = float(
                    translation[2]
                    - shape.halfLength * abs(axis_z)
                    - shape.radius * math.sqrt(max(0.0, 1.0 - axis_z**2))
                )
            body = self.body_of[index]
            lowest[body] = min(lowest.get(body, math.inf), low)
        return lowest

    def floor_clearance(self, q: npt.ArrayLike, height: float = 0.0) -> tuple[float, str]:
        """The lowest of :meth:`lowest_points` above the plane ``z = height`` [m], and its
        body."""
        lowest = self.lowest_points(q).items()
        body, low = min(lowest, key=lambda item: item[1], default=("", math.inf))
        return low - height, body

    def move_body(self, name: str, center: npt.ArrayLike) -> None:
        """Place the scene body ``name`` with its centre at ``center`` [m] (a moving body)."""
        if name not in self.scene_names:
            raise ConfigError("body", name, ", ".join(self.scene_names) or "a scene body")
        index = self.geometry.getGeometryId(f"scene_{name}")
        self.geometry.geometryObjects[index].placement = pin.SE3(
            np.eye(3), np.asarray(center, dtype=np.float64)
        )

    def _name(self, index: int) -> str:
        return (
            self.body_of[index]
            if index < len(self.body_of)
            else self.scene_names[index - len(self.body_of)]
        )

    def distances(self, q: npt.ArrayLike) -> MeshDistances:
        """The closest approaches at joint positions ``q`` [rad].

        Exact, but only the pairs that can matter are measured: each geometry's bounding
        sphere (its local box's) gives every pair a lower bound on its distance, and the pairs
        are measured in the order of their bounds until the next bound is no smaller than the
        closest distance found (no unmeasured pair can come closer than its bound)."""
        pin.updateGeometryPlacements(
            self.model,
            self.data,
            self.geometry,
            self.geometry_data,
            np.asarray(q, dtype=np.float64),
        )
        centers = np.array(
            [
                placement.act(center)
                for placement, center in zip(
                    self.geometry_data.oMg, self._local_centers, strict=True
                )
            ]
        )
        first, second = self._pair_index.T
        bounds = (
            np.linalg.norm(centers[first] - centers[second], axis=1)
            - self._radii[first]
            - self._radii[second]
        )
        out = []
        for indices in (self._scene_index, self._self_index):
            best, pair = math.inf, ("", "")
            for k in indices[np.argsort(bounds[indices], kind="stable")]:
                if bounds[k] >= best:
                    break
                distance = float(
                    pin.computeDistance(self.geometry, self.geometry_data, int(k)).min_distance
                )
                if distance < best:
                    a, b = self._pairs[k]
                    best, pair = distance, (self._name(a), self._name(b))
            out.append((best, pair))
        return MeshDistances(out[0][0], out[0][1], out[1][0], out[1][1])

    def distances_of_every_pair(self, q: npt.ArrayLike) -> MeshDistances:
        """As :meth:`distances`, measuring every pair (the reference it is tested against)."""
        pin.computeDistances(
            self.model,
            self.data,
            self.geometry,
            self.geometry_data,
            np.asarray(q, dtype=np.float64),
        )
        results = self.geometry_data.distanceResults
        out = []
        for indices in (self.scene_pairs, self.self_pairs):
            best, pair = math.inf, ("", "")
            for k in indices:
                distance = float(results[k].min_distance)
                if distance < best:
                    first, second = self._pairs[k]
                    best, pair = distance, (self._name(first), self._name(second))
            out.append((best, pair))
        return MeshDistances(out[0][0], out[0][1], out[1][0], out[1][1])
