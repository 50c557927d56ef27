"""What the arm hides: occupied voxels kept until they are seen free.

The self-filter removes every point within its margin of the robot, so an obstacle the arm
comes near loses, voxel by voxel, the part that lies within that margin, and an obstacle the
arm passes in front of is not seen at all. Without a memory both vanish from the obstacle sets
exactly where they matter, and the planner, which keeps its safety distance to what it is
told, lets the arm go on towards them (a gripper closed to 0.01 mm of a shelf's board in the
end-to-end scenario run, its planner seeing 2.1 cm). No absence of points near the arm is
evidence of free space.

So a voxel seen occupied is kept (*held*) when a later frame lacks it, until the sensor shows
the space free: no return along the rays near the one through the voxel's points (their mean)
is nearer than ``see_through`` beyond that mean. A nearer return means the voxel is hidden
(something is in front of it: the arm, or another object) and it is kept; so is a voxel in
which the self-filter removed points (the arm is there, and what is left of it is not
evidence). Directions with no return at all are free: nothing within the sensor's range, or a
dropout (a voxel that the arm hides has the arm's returns in front of it or in it). A voxel is
kept for at most ``hold`` [s] since it was last seen once it was seen in ``settled`` frames
(what stands in the cell); for ``hold_moving`` if seen in fewer (it may be a passing object not
yet given a velocity: a ball's early voxels would otherwise stay on its path where the arm is
behind them) or if it had a velocity: then it is moved along it while held (a ball the arm
hides goes on flying) and forgotten when a voxel of the frame is where it has gone. A voxel
still seen but in part filtered out, or whose earlier points the arm now stands in front of
(the arm hides a part of it: the returns the self-filter removed are nearer along their
rays), is published as the sphere enclosing what was seen of it before and now. What left a
place is seen free within a frame or two, so what moves still disappears as it moves; what is
out of the sensor's view is not kept.

The rays are binned by direction in the sensor's frame (azimuth about the sensor's y axis,
elevation from its x-z plane; ``ray_bin`` wide), each bin keeping its nearest return, and a
voxel is looked up in its bin and the eight around it (a ray through the voxel may fall
between two of the sensor's). This is an occupancy memory in the spirit of OctoMap's, kept to
what the planner needs: nothing is ever published as occupied that a frame did not show
occupied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from aapf_service.errors import ConfigError
from aapf_service.protocol import Sphere

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_OFFSET = 1 << 20
"""Grid indices are shifted by this to pack into one integer (21 bits an axis)."""


def flat_keys(cells: IntArray) -> IntArray:
    """One integer per voxel grid index (K, 3) -> (K,)."""
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 3) + _OFFSET
    return np.asarray((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2], dtype=np.int64)


@dataclass(frozen=True)
class MemoryParams:
    """The memory of hidden voxels (``[memory]`` of the perception file).

    Attributes:
        enabled: Whether voxels no longer seen are kept at all (off, the default: each frame
            stands alone, and whatever the arm hides is gone). Off by default because the
            planner cannot yet work with what it keeps: the voxel spheres (4 cm cubes, 1 cm
            padding) stand up to 3.8 cm off a surface, and kept near the arm they held the
            printer approach on camera obstacles a few centimetres short (in 2 of 6 runs it did
            not converge within 90 s, one of them with a re-solve of the goal configuration at
            every stall, since taken out; without the memory it converged in every soak run).
            Finer spheres near the arm are needed first (3 cm cubes and 7 mm padding reached
            the printer in 12 s but touched it: the padding was below the points' spacing).
        hold: Longest a voxel at rest is kept since it was last seen [s].
        hold_moving: Longest a voxel that had a velocity, or was seen in fewer than ``settled``
            frames, is kept (one with a velocity is moved along it) [s].
        settled: Frames a voxel at rest must have been seen in to be kept for ``hold``.
        see_through: A return this much beyond a voxel's points shows it free [m].
        ray_bin: Width of the direction bins of the rays [deg] (wider than the sensor's spacing
            between rays).
    """

    enabled: bool = False
    hold: float = 30.0
    hold_moving: float = 0.5
    settled: int = 3
    see_through: float = 0.04
    ray_bin: float = 1.0

    def __post_init__(self) -> None:
        for name, low, high in (
            ("hold", 0.0, 3600.0),
            ("hold_moving", 0.0, 10.0),
            ("see_through", 0.0, 1.0),
            ("ray_bin", 0.05, 10.0),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"memory.{name}", value, f"in [{low}, {high}]")
        if not 1 <= self.settled <= 1000:
            raise ConfigError("memory.settled", self.settled, "1 to 1000 frames")


class RayView:
    """A frame's returns as the nearest range per direction bin, in the sensor's frame."""

    def __init__(
        self,
        points_in_world: FloatArray,
        rotation: FloatArray,
        origin: FloatArray,
        bin_degrees: float,
    ) -> None:
        """``points_in_world`` (N, 3): every return of the frame [m] (also those the crop box
        and the self-filter drop: they show what is in front of them free); ``rotation``,
        ``origin``: the sensor frame in the world."""
        self._rotation = np.asarray(rotation, dtype=np.float64)
        self._origin = np.asarray(origin, dtype=np.float64)
        self._bin = math.radians(bin_degrees)
        self._shape = (math.ceil(2.0 * math.pi / self._bin), math.ceil(math.pi / self._bin) + 1)
        nearest = np.full(self._shape, np.inf)  # per bin [m] (inf: no return in it)
        ranges, rows, columns = self._bins(points_in_world)
        np.minimum.at(nearest, (rows, columns), ranges)
        self._around = ndimage.minimum_filter(nearest, size=3, mode="nearest")

    def _bins(self, points_in_world: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
        local = (np.asarray(points_in_world, dtype=np.float64).reshape(-1, 3) - self._origin) @ (
            self._rotation
        )
        x, y, z = local[:, 0], local[:, 1], local[:, 2]
        ranges = np.sqrt(x * x + y * y + z * z)
        azimuth = np.arctan2(x, z)
        elevation = np.arctan2(y, np.hypot(x, z))
        rows = np.minimum(((azimuth + math.pi) / self._bin).astype(np.int64), self._shape[0] - 1)
        columns = np.minimum(
            ((elevation + math.pi / 2.0) / self._bin).astype(np.int64), self._shape[1] - 1
        )
        return ranges, rows, columns

    def seen_free(self, points_in_world: FloatArray, beyond: float) -> BoolArray:
        """Whether the frame saw past each point (N, 3) [m]: no return in its bin or the eight
        around it is nearer than ``beyond`` [m] past the point."""
        ranges, rows, columns = self._bins(points_in_world)
        return np.asarray(self._around[rows, columns] > ranges + beyond, dtype=np.bool_)


def enclosing(a: Sphere, b: Sphere) -> Sphere:
    """The smallest sphere around spheres ``a`` and ``b`` (``a``'s other fields)."""
    ca, cb = np.array(a.center), np.array(b.center)
    gap = float(np.linalg.norm(cb - ca))
    if gap + b.radius <= a.radius:
        return a
    if gap + a.radius <= b.radius:
        return replace(a, center=b.center, radius=b.radius)
    radius = (gap + a.radius + b.radius) / 2.0
    centre = ca + (cb - ca) * ((radius - a.radius) / gap)
    return replace(a, center=(float(centre[0]), float(centre[1]), float(centre[2])), radius=radius)


@dataclass(frozen=True)
class Recalled:
    """A frame's spheres with the memory's.

    Attributes:
        spheres: The frame's spheres (those the arm partly hides grown to what was seen of
            them before), then the held ones.
        held: Spheres kept though the frame lacks them.
        seen_free: Voxels forgotten this frame because the frame saw through them.
    """

    spheres: tuple[Sphere, ...]
    held: int
    seen_free: int


class VoxelMemory:
    """Occupied voxels kept while hidden (see the module's documentation)."""

    def __init__(self, params: MemoryParams, voxel_size: float) -> None:
        self.params = params
        self.voxel_size = voxel_size
        self._keys = np.zeros(0, np.int64)
        self._spheres: list[Sphere] = []
        self._means = np.zeros((0, 3))
        self._velocities = np.zeros((0, 3))
        self._seen = np.zeros(0)
        self._sightings = np.zeros(0, np.int64)

    def recall(
        self,
        stamp: float,
        spheres: tuple[Sphere, ...],
        cells: IntArray,
        means: FloatArray,
        filtered_cells: IntArray,
        view: RayView | None,
        robot_view: RayView | None = None,
    ) -> Recalled:
        """The spheres to publish for the frame captured at ``stamp`` [s] (frames in order):
        ``spheres`` seen in it, at voxels ``cells`` (K, 3) with point means ``means`` (K, 3)
        [m]; ``filtered_cells`` (F, 3) the voxels in which the self-filter removed points;
        ``view`` the frame's rays (``None``: nothing is ever seen free, held voxels expire),
        ``robot_view`` those of the points the self-filter removed (``None``: the arm is
        only where it removed points)."""
        p = self.params
        if not p.enabled:
            return Recalled(spheres, 0, 0)
        keys = flat_keys(cells)
        filtered = flat_keys(filtered_cells)
        published = list(spheres)
        velocities_seen = np.array([s.velocity for s in spheres], dtype=np.float64).reshape(-1, 3)
        # each of the frame's voxels in the memory (its index there, -1: new)
        order = np.argsort(self._keys)
        slots = np.minimum(np.searchsorted(self._keys[order], keys), max(len(order) - 1, 0))
        found = (self._keys[order][slots] == keys) if len(order) else np.zeros(len(keys), bool)
        previous = np.where(found, order[slots] if len(order) else 0, -1)
        again = np.flatnonzero(found)
        # the frame's voxels that the arm partly hides: what was seen of them before as well
        still = again[
            ~np.any(velocities_seen[again] != 0.0, axis=1)
            & ~np.any(self._velocities[previous[again]] != 0.0, axis=1)
        ]
        if len(still):
            arm_at = np.isin(keys[still], filtered)
            if robot_view is not None:
                arm_at |= ~robot_view.seen_free(self._means[previous[still]], p.see_through)
            for j in still[arm_at]:
                published[j] = enclosing(published[j], self._spheres[previous[j]])
        # the voxels the frame lacks: held until seen free or too old
        absent = np.flatnonzero(~np.isin(self._keys, keys))
        age = stamp - self._seen[absent]
        velocities = self._velocities[absent]
        moving = np.any(velocities != 0.0, axis=1)
        settled = ~moving & (self._sightings[absent] >= p.settled)
        young = age <= np.where(settled, p.hold, p.hold_moving)
        means_now = self._means[absent] + velocities * age[:, None]
        cells_now = flat_keys(np.floor(means_now / self.voxel_size))
        hidden = np.isin(cells_now, filtered)
        if view is not None:
            free = ~hidden & view.seen_free(means_now, p.see_through)
        else:
            free = np.zeros(len(absent), dtype=bool)
        free |= moving & np.isin(cells_now, keys)  # where it went, the frame sees it
        kept = absent[young & ~free]
        held = []
        for i, shift in zip(kept, (velocities * age[:, None])[young & ~free], strict=True):
            s = self._spheres[i]
            if np.any(shift):
                x, y, z = s.center
                s = replace(s, center=(x + shift[0], y + shift[1], z + shift[2]))
            held.append(s)
        # remember the frame's voxels as published now, and the held ones as they were seen
        self._keys = np.concatenate((keys, self._keys[kept]))
        self._spheres = published + [self._spheres[i] for i in kept]
        self._means = np.vstack((np.asarray(means).reshape(-1, 3), self._means[kept]))
        self._velocities = np.vstack((velocities_seen, self._velocities[kept]))
        self._seen = np.concatenate((np.full(len(keys), stamp), self._seen[kept]))
        sightings = np.ones(len(keys), np.int64)
        sightings[again] += self._sightings[previous[again]]
        self._sightings = np.concatenate((sightings, self._sightings[kept]))
        return Recalled(
            spheres=tuple(published + held),
            held=len(held),
            seen_free=int(np.count_nonzero(young & free)),
        )
