"""A cloud reduced to obstacle spheres: one per occupied voxel, covering its points."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import MAX_SPHERES, Sphere

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
VelocityOf = Callable[[IntArray, FloatArray, IntArray], FloatArray]
"""Velocities [m/s] (K, 3) of K voxels given their grid indices (K, 3), the means of their
points (K, 3) [m] and their point counts (K,) (:class:`perception.tracking.ObjectTracker`)."""


@dataclass(frozen=True)
class SphereParams:
    """How a cloud becomes spheres.

    Attributes:
        voxel_size: Edge of the grid's cubes [m]; one sphere per occupied cube.
        min_points: Cubes with fewer points are noise (flying pixels, speckle) and dropped.
        padding: Added to each sphere's radius beyond its farthest point [m] (sensor noise,
            and the surface between the samples).
        influence: Each sphere's ``rho0`` [m].
        gain: Each sphere's ``eta`` [N m^3] (``None``: the planner's default).
        max_spheres: Most spheres a frame gives; beyond it the cubes with the fewest points
            are dropped (and counted).
    """

    voxel_size: float = 0.04
    min_points: int = 4
    padding: float = 0.01
    influence: float = 0.08
    gain: float | None = None
    max_spheres: int = 4096

    def __post_init__(self) -> None:
        for name, low, high in (
            ("voxel_size", 0.005, 0.5),
            ("padding", 0.0, 0.2),
            ("influence", 1e-3, 1.0),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"perception.{name}", value, f"a length in [{low}, {high}] m")
        if self.min_points < 1:
            raise ConfigError("perception.min_points", self.min_points, "a count >= 1")
        if not 1 <= self.max_spheres <= 64 * MAX_SPHERES:
            raise ConfigError(
                "perception.max_spheres", self.max_spheres, f"1 to {64 * MAX_SPHERES}"
            )
        if self.gain is not None and not (math.isfinite(self.gain) and self.gain > 0.0):
            raise ConfigError("perception.gain", self.gain, "a gain > 0 N m^3, or none")


@dataclass(frozen=True)
class VoxelSpheres:
    """A frame's spheres, and what the reduction left out.

    Attributes:
        spheres: One per kept voxel, ids ``v{i}_{j}_{k}`` (the voxel's grid index).
        sparse: Voxels dropped for having fewer than ``min_points`` points.
        over_budget: Voxels dropped beyond ``max_spheres``.
        cells: The kept voxels' grid indices (K, 3), in the order of ``spheres``.
        means: The mean of each kept voxel's points (K, 3) [m].
    """

    spheres: tuple[Sphere, ...]
    sparse: int
    over_budget: int
    cells: IntArray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    means: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))


def voxel_spheres(
    points: FloatArray, params: SphereParams, velocity_of: VelocityOf | None = None
) -> VoxelSpheres:
    """Spheres covering ``points`` (N, 3) [m]: per occupied voxel, centred on its points'
    bounding box, radius their farthest distance plus ``padding``. Every point that is not in a
    dropped voxel lies inside a sphere. ``velocity_of`` gives the kept voxels' velocities
    (without it they stand still); it is called once per call, with no voxel when none is kept."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        if velocity_of is not None:  # once a frame, also an empty one (tracks end)
            velocity_of(np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))
        return VoxelSpheres((), 0, 0)
    cells = np.floor(points / params.voxel_size).astype(np.int64)
    # one integer per cell (a row-wise unique is several times slower than a flat one)
    low_cell = cells.min(axis=0)
    extent = cells.max(axis=0) - low_cell + 1
    flat = ((cells[:, 0] - low_cell[0]) * extent[1] + cells[:, 1] - low_cell[1]) * extent[2] + (
        cells[:, 2] - low_cell[2]
    )
    order = np.argsort(flat)  # one sort: cells become runs of equal keys
    ordered_keys = flat[order]
    starts = np.flatnonzero(np.concatenate(([True], ordered_keys[1:] != ordered_keys[:-1])))
    counts = np.diff(np.append(starts, len(flat)))
    keys = cells[order[starts]]
    ordered = points[order]
    low = np.minimum.reduceat(ordered, starts, axis=0)
    high = np.maximum.reduceat(ordered, starts, axis=0)
    centres = (low + high) / 2.0
    offsets = ordered - np.repeat(centres, counts, axis=0)
    radii = np.sqrt(np.maximum.reduceat(np.einsum("ij,ij->i", offsets, offsets), starts))
    dense = counts >= params.min_points
    sparse = int(np.count_nonzero(~dense))
    kept = np.flatnonzero(dense)
    over_budget = max(0, len(kept) - params.max_spheres)
    if over_budget:
        kept = kept[np.argsort(-counts[kept], kind="stable")[: params.max_spheres]]
        kept.sort()
    means = np.add.reduceat(ordered, starts, axis=0)[kept] / counts[kept, None]
    if velocity_of is not None:
        velocities = velocity_of(keys[kept], means, counts[kept])
    else:
        velocities = np.zeros((len(kept), 3))
    spheres = tuple(
        Sphere(
            id=f"v{keys[k, 0]}_{keys[k, 1]}_{keys[k, 2]}",
            center=(float(centres[k, 0]), float(centres[k, 1]), float(centres[k, 2])),
            radius=float(radii[k] + params.padding),
            influence=params.influence,
            gain=params.gain,
            velocity=(float(v[0]), float(v[1]), float(v[2])),
        )
        for k, v in zip(kept, velocities, strict=True)
    )
    return VoxelSpheres(spheres, sparse, over_budget, keys[kept], means)
