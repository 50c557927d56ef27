"""The robot's own points: which points of a cloud lie on the arm or the tool.

A depth camera that looks at the workspace sees the arm. Its points are removed before the
cloud becomes obstacles, with the robot model at the joint state of the capture: the surface of
every link's collision mesh (example-robot-data's, through Pinocchio and coal) and of the tool's
envelope is sampled densely in its joint's frame, one KD-tree per joint (scipy), and a point
is the robot's if it lies within ``margin`` of a sample.

Guarantee, with ``step`` the sampling step: every sub-triangle of the sampled surface has edges
of at most ``step``, so every surface point lies within ``step / sqrt(3)`` of a sample. A point
within ``margin - step / sqrt(3)`` of the surface is removed; a point more than ``margin`` away
is kept (``tests/test_perception.py`` checks both against coal's distances to the meshes).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.spatial import cKDTree

from aapf_service.collision_model import (
    ToolParams,
    geometry_surface_points,
    load_collision_geometry,
)
from aapf_service.errors import ConfigError
from aapf_service.kinematics import RobotModel, example_robot_data_dir

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def cylinder_surface_points(z0: float, z1: float, radius: float, step: float) -> FloatArray:
    """A closed cylinder on the z axis from ``z0`` to ``z1`` sampled at most ``step`` apart."""
    around = max(8, math.ceil(2.0 * math.pi * radius / step))
    angles = np.linspace(0.0, 2.0 * math.pi, around, endpoint=False)
    heights = np.linspace(z0, z1, max(2, math.ceil((z1 - z0) / step) + 1))
    ring = np.column_stack((np.cos(angles), np.sin(angles)))
    side = np.array([(radius * c, radius * s, z) for z in heights for c, s in ring])
    radii = np.linspace(0.0, radius, max(2, math.ceil(radius / step) + 1))
    disc = np.array([(r * c, r * s) for r in radii for c, s in ring])
    caps = [np.column_stack((disc, np.full(len(disc), z))) for z in (z0, z1)]
    return np.vstack((side, *caps))


def tool_surface_points(tool: ToolParams, step: float) -> FloatArray:
    """The tool's envelope (body, then fingers) sampled in tool0's frame [m]."""
    body_end = tool.length - tool.finger_length
    parts = []
    if body_end > 1e-9:
        parts.append(cylinder_surface_points(0.0, body_end, tool.radius, step))
    if tool.finger_length > 1e-9:
        parts.append(cylinder_surface_points(body_end, tool.length, tool.finger_radius, step))
    return np.vstack(parts)


class RobotSurface:
    """The arm's and the tool's surfaces, sampled per joint, for the self-filter."""

    def __init__(self, robot: RobotModel, step: float = 0.005) -> None:
        if not 0.0005 <= step <= 0.05:
            raise ConfigError("perception.surface_step", step, "a step in [0.0005, 0.05] m")
        self.step = step
        self._model = robot.model
        self._data = robot.model.createData()
        geometry = load_collision_geometry(
            robot.model, robot.urdf_path, example_robot_data_dir().parent.parent
        )
        samples: dict[int, list[FloatArray]] = {}
        for item in geometry.geometryObjects:
            local = geometry_surface_points(item.geometry, step)
            placed = local @ item.placement.rotation.T + item.placement.translation
            samples.setdefault(int(item.parentJoint), []).append(placed)
        tool0 = robot.model.frames[robot.model.getFrameId("tool0")]
        tool = tool_surface_points(robot.params.tool, step)
        placed = tool @ tool0.placement.rotation.T + tool0.placement.translation
        samples.setdefault(int(tool0.parentJoint), []).append(placed)
        self.joints = tuple(sorted(samples))
        """Pinocchio joints carrying surface (0: the fixed base)."""
        self.samples = {joint: np.vstack(samples[joint]) for joint in self.joints}
        """Surface samples in each joint's frame [m]."""
        self._trees = {joint: cKDTree(self.samples[joint]) for joint in self.joints}
        self._centres = {joint: self.samples[joint].mean(axis=0) for joint in self.joints}
        self._reach = {
            joint: float(np.max(np.linalg.norm(self.samples[joint] - self._centres[joint], axis=1)))
            for joint in self.joints
        }

    def placements(self, q: npt.ArrayLike) -> dict[int, pin.SE3]:
        """Every surface-carrying joint's placement in the world at ``q`` [rad]."""
        pin.forwardKinematics(self._model, self._data, np.asarray(q, dtype=np.float64))
        return {joint: self._data.oMi[joint] for joint in self.joints}

    def distances(self, points: FloatArray, q: npt.ArrayLike, reach: float) -> FloatArray:
        """Each point's distance to the nearest surface sample [m], ``inf`` beyond ``reach``.

        Only the points inside a joint's bounding sphere grown by ``reach`` are looked up in
        its tree: most of a camera's points are far from the arm and cost one distance each.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        nearest = np.full(len(points), np.inf)
        for joint, placement in self.placements(q).items():
            rotation, origin = placement.rotation, placement.translation
            centre = rotation @ self._centres[joint] + origin
            offsets = points - centre
            candidates = np.flatnonzero(
                np.einsum("ij,ij->i", offsets, offsets) <= (self._reach[joint] + reach) ** 2
            )
            if len(candidates) == 0:
                continue
            local = (points[candidates] - origin) @ rotation  # R^T (p - t), row-wise
            found, _ = self._trees[joint].query(local, distance_upper_bound=reach)
            nearest[candidates] = np.minimum(nearest[candidates], found)
        return nearest

    def on_robot(self, points: FloatArray, q: npt.ArrayLike, margin: float) -> BoolArray:
        """Which points lie within ``margin`` [m] of the robot's surface samples at ``q``."""
        return np.asarray(self.distances(points, q, margin) <= margin, dtype=np.bool_)
