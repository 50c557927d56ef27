"""World points -> obstacle spheres: the crop box, the self-filter, the voxel reduction, the
velocities of the small objects (:mod:`perception.tracking`) and the memory of what the arm
hides (:mod:`perception.memory`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import Sphere
from perception.memory import MemoryParams, RayView, VoxelMemory
from perception.self_filter import RobotSurface
from perception.spheres import SphereParams, voxel_spheres
from perception.tracking import ObjectTracker, TrackParams

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CloudParams:
    """What of a cloud counts as obstacles.

    Attributes:
        crop_min: Lower corner of the workspace box in the world [m]; points outside it are
            dropped (the default keeps the floor out: a point 2 cm above the base's plane).
        crop_max: Its upper corner [m].
        max_range: Depth beyond this is dropped [m] (returns get noisy far away).
        self_margin: Points within this of the robot's surface are the robot's [m].
        surface_step: Sampling step of the robot's surface for the self-filter [m].
        spheres: The voxel reduction.
        tracking: The velocities of small objects from frame to frame.
        memory: The voxels kept while the arm hides them.
    """

    crop_min: tuple[float, float, float] = (-1.2, -1.2, 0.02)
    crop_max: tuple[float, float, float] = (1.2, 1.2, 1.5)
    max_range: float = 4.0
    self_margin: float = 0.03
    surface_step: float = 0.005
    spheres: SphereParams = field(default_factory=SphereParams)
    tracking: TrackParams = field(default_factory=TrackParams)
    memory: MemoryParams = field(default_factory=MemoryParams)

    def __post_init__(self) -> None:
        if not all(lo < hi for lo, hi in zip(self.crop_min, self.crop_max, strict=True)):
            raise ConfigError(
                "perception.crop", (self.crop_min, self.crop_max), "crop_min < crop_max"
            )
        if not (math.isfinite(self.max_range) and self.max_range > 0.0):
            raise ConfigError("perception.max_range", self.max_range, "a range > 0 m")
        if not 0.0 < self.self_margin <= 0.2:
            raise ConfigError("perception.self_margin", self.self_margin, "in (0, 0.2] m")
        if self.surface_step / math.sqrt(3.0) >= self.self_margin:
            raise ConfigError(
                "perception.surface_step",
                self.surface_step,
                f"below self_margin * sqrt(3) = {self.self_margin * math.sqrt(3.0):.4f} m",
            )


@dataclass(frozen=True)
class FrameResult:
    """One frame's obstacles and what became of its points.

    Attributes:
        spheres: The obstacle spheres.
        points: Points in the frame.
        cropped: Dropped outside the workspace box.
        on_robot: Removed as the robot's.
        sparse_voxels: Voxels dropped as noise.
        over_budget: Voxels dropped beyond the sphere budget.
        moving: Objects given a velocity.
        held: Spheres of voxels the frame lacks, kept by the memory (among ``spheres``).
        seconds: Wall time of the frame's processing [s], by stage (``crop``, ``self``,
            ``voxels``, ``memory``).
    """

    spheres: tuple[Sphere, ...]
    points: int
    cropped: int
    on_robot: int
    sparse_voxels: int
    over_budget: int
    moving: int
    held: int
    seconds: dict[str, float]


class CloudPipeline:
    """Turns a frame's world points, at the joint positions of its capture, into spheres."""

    def __init__(self, surface: RobotSurface, params: CloudParams) -> None:
        self.surface = surface
        self.params = params
        self._low = np.array(params.crop_min)
        self._high = np.array(params.crop_max)
        self.tracker = ObjectTracker(params.tracking, params.spheres.voxel_size)
        self.memory = VoxelMemory(params.memory, params.spheres.voxel_size)

    def process(
        self,
        points_in_world: FloatArray,
        q: npt.ArrayLike,
        stamp: float = 0.0,
        sensor: tuple[FloatArray, FloatArray] | None = None,
    ) -> FrameResult:
        """``points_in_world`` (N, 3): every return of the frame [m]; ``q`` the joint positions
        at capture [rad]; ``stamp`` the capture time [s] (frames must come in order of it for
        the velocities and the memory); ``sensor`` the sensor frame's rotation and origin in
        the world, where the rays start (``None``: held voxels are never seen free, they
        only expire)."""
        t0 = time.perf_counter()
        points = np.asarray(points_in_world, dtype=np.float64).reshape(-1, 3)
        inside = np.all((points >= self._low) & (points <= self._high), axis=1)
        kept = points[inside]
        t1 = time.perf_counter()
        robot = self.surface.on_robot(kept, q, self.params.self_margin)
        robot_points = kept[robot]
        kept = kept[~robot]
        t2 = time.perf_counter()
        tracker = self.tracker

        def velocity_of(
            cells: npt.NDArray[np.int64], means: FloatArray, counts: npt.NDArray[np.int64]
        ) -> FloatArray:
            return tracker.velocities(stamp, cells, means, counts)

        reduced = voxel_spheres(kept, self.params.spheres, velocity_of)
        t3 = time.perf_counter()
        memory = self.params.memory
        view = robot_view = None
        if sensor is not None and memory.enabled:
            rotation, origin = sensor
            view = RayView(points, rotation, origin, memory.ray_bin)
            robot_view = RayView(robot_points, rotation, origin, memory.ray_bin)
        filtered_cells = np.floor(robot_points / self.params.spheres.voxel_size).astype(np.int64)
        recalled = self.memory.recall(
            stamp, reduced.spheres, reduced.cells, reduced.means, filtered_cells, view, robot_view
        )
        t4 = time.perf_counter()
        return FrameResult(
            spheres=recalled.spheres,
            points=len(points),
            cropped=int(len(points) - np.count_nonzero(inside)),
            on_robot=int(np.count_nonzero(robot)),
            sparse_voxels=reduced.sparse,
            over_budget=reduced.over_budget,
            moving=tracker.moving,
            held=recalled.held,
            seconds={"crop": t1 - t0, "self": t2 - t1, "voxels": t3 - t2, "memory": t4 - t3},
        )
