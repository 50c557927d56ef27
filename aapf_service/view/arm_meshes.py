"""The arm as the view draws it: example-robot-data's meshes of the UR5 and the tool, posed at
a joint state through the project's kinematics (:class:`~aapf_service.kinematics.Configuration`).

Two sets: the collision meshes (STL, 5,300 triangles in all: what the planner's spheres and
mesh pieces are fitted to, and light enough for a browser without a GPU, which renders in
software) or the visual ones (COLLADA through trimesh and pycollada, 96,000 triangles). The
meshes are read once; each is rigid in its joint's frame, so a pose is that joint's placement
times the mesh's placement in it. The tool is the planner's own (``model.tool_*``): a cylinder
on ``tool0``'s z axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin
import trimesh

from aapf_service.errors import ModelError
from aapf_service.kinematics import Configuration, RobotModel, example_robot_data_dir

FloatArray = npt.NDArray[np.float64]
FLANGE_FRAME = "tool0"
MeshKind = Literal["collision", "visual"]
MESH_KINDS: tuple[MeshKind, ...] = ("collision", "visual")


@dataclass(frozen=True, eq=False)
class ArmMesh:
    """One rigid mesh of the arm.

    Attributes:
        name: Its name in the scene.
        joint: The Pinocchio joint that carries it (0: the fixed base).
        in_joint: Its placement in that joint's frame, shape (4, 4).
        vertices: Shape (V, 3) [m], in its own frame.
        faces: Shape (F, 3), vertex indices.
    """

    name: str
    joint: int
    in_joint: FloatArray
    vertices: FloatArray
    faces: npt.NDArray[np.int64]

    def placement(self, configuration: Configuration) -> FloatArray:
        """Its placement in the world at ``configuration``, shape (4, 4)."""
        return configuration.joint_placements[self.joint] @ self.in_joint


def _load(path: str, scale: FloatArray) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many kinds for files it cannot read
        raise ModelError(path, f"cannot read the mesh ({type(error).__name__}: {error})") from error
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ModelError(path, "holds no triangles")
    mesh.apply_scale(scale)
    return mesh


def _primitive(shape: object) -> trimesh.Trimesh | None:
    """A URDF primitive (box, cylinder, sphere) as triangles; ``None`` for a mesh file."""
    if isinstance(shape, coal.Box):
        return trimesh.creation.box(extents=2.0 * np.asarray(shape.halfSide))
    if isinstance(shape, coal.Cylinder):
        return trimesh.creation.cylinder(shape.radius, 2.0 * shape.halfLength)
    if isinstance(shape, coal.Sphere):
        return trimesh.creation.icosphere(subdivisions=2, radius=shape.radius)
    return None


def arm_meshes(robot: RobotModel, kind: MeshKind = "collision") -> tuple[ArmMesh, ...]:
    """The UR5's meshes of ``kind`` and the planner's tool."""
    if kind not in MESH_KINDS:
        raise ModelError("meshes", f"{kind!r} is not one of {', '.join(MESH_KINDS)}")
    package_root = str(example_robot_data_dir().parent.parent)
    geometry_type = pin.GeometryType.VISUAL if kind == "visual" else pin.GeometryType.COLLISION
    model = pin.buildGeomFromUrdf(
        robot.model, str(robot.urdf_path), geometry_type, package_dirs=[package_root]
    )
    meshes = []
    for geometry in model.geometryObjects:
        mesh = _primitive(geometry.geometry)
        if mesh is None:
            if not geometry.meshPath or not Path(geometry.meshPath).is_file():
                raise ModelError(geometry.name, f"{kind} mesh {geometry.meshPath!r} not found")
            mesh = _load(geometry.meshPath, np.asarray(geometry.meshScale, dtype=np.float64))
        meshes.append(
            ArmMesh(
                name=geometry.name,
                joint=int(geometry.parentJoint),
                in_joint=np.asarray(geometry.placement.homogeneous, dtype=np.float64),
                vertices=np.asarray(mesh.vertices, dtype=np.float64),
                faces=np.asarray(mesh.faces, dtype=np.int64),
            )
        )
    meshes.append(tool_mesh(robot))
    return tuple(meshes)


def tool_mesh(robot: RobotModel) -> ArmMesh:
    """The tool's envelope: a cylinder of ``tool.radius`` from the flange along its z axis, then
    the fingers' envelope to ``tool.length``."""
    model = robot.model
    if not model.existFrame(FLANGE_FRAME):
        raise ModelError(FLANGE_FRAME, "the URDF has no flange frame")
    flange = model.frames[model.getFrameId(FLANGE_FRAME)]
    tool = robot.params.tool
    body_length = tool.length - tool.finger_length
    parts = []
    for start, end, radius in (
        (0.0, body_length, tool.radius),
        (body_length, tool.length, tool.finger_radius),
    ):
        if end - start > 1e-6:
            lift = np.eye(4)
            lift[2, 3] = 0.5 * (start + end)
            parts.append(trimesh.creation.cylinder(radius, end - start, transform=lift))
    mesh = trimesh.util.concatenate(parts)
    assert isinstance(mesh, trimesh.Trimesh)
    return ArmMesh(
        name="tool",
        joint=int(flange.parentJoint),
        in_joint=np.asarray(flange.placement.homogeneous, dtype=np.float64),
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
    )
