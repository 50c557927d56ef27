"""The robot's true surfaces for the perception's tests: coal's collision meshes and the tool's
cylinders placed at a configuration (not the self-filter's samples), points on them and
distances to them."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin

from aapf_service.collision_model import load_collision_geometry
from aapf_service.kinematics import example_robot_data_dir


def robot_shapes(robot, q):
    """The arm's collision meshes and the tool's envelope cylinders, placed at ``q``: the truth
    the self-filter is checked against (coal's own geometry, not the filter's samples)."""
    model, data = robot.model, robot.model.createData()
    geometry = load_collision_geometry(
        model, robot.urdf_path, example_robot_data_dir().parent.parent
    )
    geometry_data = geometry.createData()
    pin.forwardKinematics(model, data, np.asarray(q, float))
    pin.updateGeometryPlacements(model, data, geometry, geometry_data)
    shapes = [
        (item.geometry, geometry_data.oMg[k]) for k, item in enumerate(geometry.geometryObjects)
    ]
    tool = robot.params.tool
    tool0 = model.frames[model.getFrameId("tool0")]
    flange = data.oMi[tool0.parentJoint] * tool0.placement
    body_end = tool.length - tool.finger_length
    for z0, z1, radius in (
        (0.0, body_end, tool.radius),
        (body_end, tool.length, tool.finger_radius),
    ):
        if z1 - z0 > 1e-9:
            centre = flange * pin.SE3(np.eye(3), np.array([0.0, 0.0, (z0 + z1) / 2]))
            shapes.append((coal.Cylinder(radius, z1 - z0), centre))
    return shapes


def distance_to_robot(shapes, point) -> float:
    probe = coal.Sphere(1e-9)
    where = coal.Transform3s(np.eye(3), np.asarray(point, float))
    best = math.inf
    for shape, placement in shapes:
        result = coal.DistanceResult()
        best = min(
            best,
            coal.distance(
                shape,
                coal.Transform3s(placement.rotation, placement.translation),
                probe,
                where,
                coal.DistanceRequest(),
                result,
            ),
        )
    return best


def points_on_surfaces(shapes, rng, per_shape: int) -> np.ndarray:
    """Random points on the triangles of the meshes (and on the tool cylinders' sides)."""
    points = []
    for shape, placement in shapes:
        if hasattr(shape, "vertices"):
            vertices = np.array(shape.vertices())
            triangles = np.array(
                [[shape.tri_indices(i)[k] for k in range(3)] for i in range(shape.num_tris)]
            )
            chosen = triangles[rng.integers(0, len(triangles), per_shape)]
            a, b = rng.random((2, per_shape, 1))
            flip = (a + b) > 1
            a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
            v0, v1, v2 = (vertices[chosen[:, k]] for k in range(3))
            local = v0 + a * (v1 - v0) + b * (v2 - v0)
        elif isinstance(shape, coal.Cylinder):
            angle = rng.uniform(0, 2 * np.pi, per_shape)
            z = rng.uniform(-shape.halfLength, shape.halfLength, per_shape)
            local = np.column_stack((shape.radius * np.cos(angle), shape.radius * np.sin(angle), z))
        else:
            continue
        points.append(local @ placement.rotation.T + placement.translation)
    return np.vstack(points)
