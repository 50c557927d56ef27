"""Scenes: obstacles for the planner, a start pose, a grasp goal and the walls they stand for.

The paper's printer scene (Section 5) is defined here; all coordinates are in ``base_link`` [m].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.obstacles import Obstacle

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PanelWindow:
    """A wall in the plane ``x = plane_x`` with a rectangular opening.

    The wall is physical: any part of the arm that crosses the plane outside the opening went
    through the wall. The wall is treated as unbounded in y and z.

    Attributes:
        plane_x: The wall's plane [m].
        y_min, y_max, z_min, z_max: The opening [m].
    """

    plane_x: float
    y_min: float
    y_max: float
    z_min: float
    z_max: float

    def contains(self, y: float, z: float, margin: float = 0.0) -> bool:
        """Whether ``(y, z)`` lies in the opening shrunk by ``margin`` [m] on every side."""
        return (
            self.y_min + margin <= y <= self.y_max - margin
            and self.z_min + margin <= z <= self.z_max - margin
        )


@dataclass(frozen=True)
class Scene:
    """A planning problem.

    Attributes:
        name: Short name.
        obstacles: Spheres for the planner.
        start: Start joint positions [rad], in the project's joint order.
        goal_position: Grasp point goal [m].
        goal_quaternion: Goal orientation ``[x, y, z, w]``, or ``None`` to use the grasp frame's
            orientation at ``start``.
        panel: A wall the arm must only cross through its opening, or ``None``.
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    start: tuple[float, ...]
    goal_position: tuple[float, float, float]
    goal_quaternion: tuple[float, float, float, float] | None
    panel: PanelWindow | None


PAPER_TRAY_GAIN = 5e-4
"""eta of the tray [N m^3]."""
PAPER_WINDOW_GAIN = 2e-4
"""eta of each front-window point [N m^3]."""


def paper_printer_scene() -> Scene:
    """The paper's 3D-printer approach: a tray (adaptive) and twelve front-window points.

    Point obstacles (radius 0), as in the paper: the tray at (-0.9, 0, 0.375) with influence
    0.15 m, AAPF; twelve points of the front window at x = -0.76 with influence 0.09 m, classic
    APF. Start ``[0, -1.5707, 0, -1.5707, 1.5707, 0]``; goal (-0.9, 0, 0.45), inside the tray's
    influence (the GNRON case), with the grasp frame's orientation at the start.
    """
    window_x = -0.76
    front = [(0.0, 0.55), (0.0925, 0.55), (-0.0925, 0.55), (0.185, 0.55), (-0.185, 0.55)]
    front += [(0.185, 0.455), (-0.185, 0.455)]
    front += [(0.0, 0.345), (0.0925, 0.345), (-0.0925, 0.345), (0.185, 0.345), (-0.185, 0.345)]
    obstacles = [
        Obstacle("tray", (-0.9, 0.0, 0.375), influence=0.15, gain=PAPER_TRAY_GAIN, adaptive=True)
    ]
    obstacles += [
        Obstacle(f"front_{i}", (window_x, y, z), influence=0.09, gain=PAPER_WINDOW_GAIN)
        for i, (y, z) in enumerate(front)
    ]
    return Scene(
        name="paper-printer",
        obstacles=tuple(obstacles),
        start=(0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0),
        goal_position=(-0.9, 0.0, 0.45),
        goal_quaternion=None,
        panel=PanelWindow(plane_x=window_x, y_min=-0.185, y_max=0.185, z_min=0.345, z_max=0.55),
    )
