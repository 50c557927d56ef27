"""Obstacle clouds for the benchmarks: spheres on the surfaces of a cell, as a depth camera
reports them, in numbers from ten to a hundred thousand."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from aapf_service.protocol import Sphere

FloatArray = npt.NDArray[np.float64]

SURFACES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((-1.3, -1.2, -0.06), (1.2, 1.2, -0.06)),  # the floor, 6 cm under the base
    (
        (-1.3, -1.2, -0.06),
        (-1.3, 1.2, 1.6),
    ),  # a wall beyond the printer (its goal is at x = -0.9 m)
    ((-1.3, 1.1, -0.06), (1.2, 1.1, 1.6)),  # a wall to the left
    ((0.95, -1.2, -0.06), (0.95, 1.2, 1.6)),  # a wall in front of the robot
    ((-1.3, -1.2, 1.6), (1.2, 1.2, 1.6)),  # the ceiling
)
"""Axis-aligned rectangles (two opposite corners) of a cell around the arm [m]."""


def surface_cloud(count: int, seed: int = 0, radius: float = 0.02) -> tuple[Sphere, ...]:
    """``count`` spheres of ``radius`` [m] spread over :data:`SURFACES` by area (seeded)."""
    rng = np.random.default_rng(seed)
    corners = np.array(SURFACES, dtype=np.float64)
    extents = np.abs(corners[:, 1] - corners[:, 0])
    areas = np.array([np.prod(np.sort(e)[1:]) for e in extents])
    which = rng.choice(len(SURFACES), size=count, p=areas / areas.sum())
    low, high = corners[which, 0], corners[which, 1]
    centres = low + rng.uniform(size=(count, 3)) * (high - low)
    return tuple(
        Sphere(f"p{k}", (float(c[0]), float(c[1]), float(c[2])), radius, 0.05)
        for k, c in enumerate(centres)
    )
