"""What the paper experiment measures on a path: clearances, wall crossings, lengths.

The measurements use one fixed model of the arm for every method (the dense control point
layout with the link radii, ``ModelParams()``), whatever points a method's fields act on, so that
a method with six point-sized control points cannot hide a collision of its links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.fields import surface_distance_matrix
from aapf_service.kinematics import RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.scene import PanelWindow

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PanelCrossing:
    """Where a piece of the arm crossed a wall outside its opening.

    Attributes:
        sample: Index of the path sample.
        segment: Name of the arm segment (between two neighbouring control points).
        y, z: Where its centre line crossed the wall's plane [m].
    """

    sample: int
    segment: str
    y: float
    z: float


class ArmProbe:
    """Measures one configuration with a fixed model of the arm's volume."""

    def __init__(self, robot: RobotModel | None = None) -> None:
        self.robot = robot if robot is not None else RobotModel()
        points = self.robot.control_points
        # Neighbouring control points of the chain, from the upper arm to the grasp point.
        self._pairs = [(i, i + 1) for i in range(len(points) - 1)]
        self._pair_names = [f"{points[i].name}-{points[j].name}" for i, j in self._pairs]
        self._pair_radii = np.array(
            [max(points[i].radius, points[j].radius) for i, j in self._pairs]
        )

    def positions(self, q: FloatArray) -> FloatArray:
        """Control point centres at ``q`` [m], shape (N, 3)."""
        return self.robot.configuration(q, jacobians=False).point_positions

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
