"""What the paper experiment measures on a path: clearances, wall crossings, lengths.

The measurements use one fixed model of the arm for every method (the collision model's spheres,
``ModelParams()``), whatever points a method's fields act on, so that a method with six
point-sized control points cannot hide a collision of its links. Wall crossings are judged on the
chain of link origins, each piece as thick as its body's largest sphere.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from aapf_service.fields import surface_distance_matrix
from aapf_service.kinematics import RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.scene import PanelWindow

FloatArray = npt.NDArray[np.float64]


CHAIN_FRAMES: tuple[tuple[str, str], ...] = (
    ("upper_arm_link", "upper_arm"),
    ("forearm_link", "forearm"),
    ("wrist_1_link", "wrist_1"),
    ("wrist_2_link", "wrist_2"),
    ("wrist_3_link", "wrist_3"),
    ("tool0", "tool"),
    ("grasp", "tool"),
)
"""The arm's chain of frame origins from the upper arm to the grasp point, and the body each
piece of it (to the next origin) belongs to."""


class ArmProbe:
    """Measures one configuration with a fixed model of the arm's volume."""

    def __init__(self, robot: RobotModel | None = None) -> None:
        self.robot = robot if robot is not None else RobotModel()
        model = self.robot.model
        self._frames = [model.getFrameId(name) for name, _ in CHAIN_FRAMES]
        largest: dict[str, float] = {}
        for point in self.robot.control_points:
            largest[point.body] = max(largest.get(point.body, 0.0), point.radius)
        pieces = range(len(CHAIN_FRAMES) - 1)
        self._pairs = [(i, i + 1) for i in pieces]
        self._pair_names = [f"{CHAIN_FRAMES[i][1]}" for i in pieces]
        self._pair_radii = np.array([largest.get(CHAIN_FRAMES[i][1], 0.0) for i in pieces])

    def positions(self, q: FloatArray) -> FloatArray:
        """Control point centres at ``q`` [m], shape (N, 3)."""
        return self.robot.configuration(q).point_positions

    def chain(self, q: FloatArray) -> FloatArray:
        """The chain's frame origins at ``q`` [m], shape (7, 3) (:data:`CHAIN_FRAMES`)."""
        config = self.robot.configuration(q)
        return np.array([config.frame_position(f) for f in self._frames])

    def clearance(self, positions: FloatArray, obstacles: ObstacleArrays) -> float:
        """Smallest surface distance between the arm's spheres and the obstacles [m]."""
        if len(obstacles) == 0:
            return math.inf
        matrix = surface_distance_matrix(
            positions, self.robot.radii, obstacles.centers, obstacles.radii
        )
        return float(matrix.min())

    def wall_crossings(
        self, positions: FloatArray, panel: PanelWindow
    ) -> list[tuple[str, float, float]]:
        """Segments of the arm that cross the wall's plane outside its opening.

        ``positions`` is the chain of frame origins (:meth:`chain`).

        A segment crosses where its end points lie on opposite sides of the plane; the crossing
        must lie inside the opening shrunk by the segment's radius (a thick link through a thin
        frame). The chain starts at the upper arm, in front of the wall, so any part of the arm
        behind the wall implies a crossing.
        """
        x = positions[:, 0] - panel.plane_x
        found = []
        for (i, j), name, radius in zip(
            self._pairs, self._pair_names, self._pair_radii, strict=True
        ):
            if (x[i] < 0.0) == (x[j] < 0.0):
                continue
            t = x[i] / (x[i] - x[j])
            y, z = positions[i, 1:] + t * (positions[j, 1:] - positions[i, 1:])
            if not panel.contains(float(y), float(z), margin=float(radius)):
                found.append((name, float(y), float(z)))
        return found


def path_length(points: FloatArray) -> float:
    """Length of a polyline of points, shape (K, 3) [m]."""
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
