"""Velocities of the small objects in view, from frame to frame.

A frame's occupied voxels are grouped into objects (voxels that touch, 26-connected). An object
of at most ``max_voxels`` voxels (a ball, a hand, a box being carried; larger ones are the cell's
structure and stand still) is matched to the nearest object of the previous frame that it can
have come from (within ``max_speed`` of travel, at most halving or doubling its voxels); its
velocity is the motion of its centroid (the mean of its points) over the last ``window``
frames, and every sphere of the object carries it. An object moves only when it was seen in
all of those frames, went at least ``min_speed`` over them and went steadily (every frame's
step within ``max_deviation`` of the mean step): the centroid of something at rest wanders with
noise and with what of it the arm hides, and fragments of a surface seen through a gap flicker
in and out. (On the printer scene, with velocities from one frame to the next, nine frames in
ten had such "moving" fragments, and the arm, braking for them, stalled; with these rules about
one in ten still has one: a piece of the printer's back wall whose visible part the arm,
inside the window, shifts as it moves. Telling such occlusion from motion needs the robot's
silhouette in the image; not done.)

The planner's clearance layer uses the velocities: a sphere moving toward the arm counts as
closer by its approach over the prediction horizon, so the arm moves out of the way before the
object is there (a ball at 0.6 m/s crosses the 8 cm influence of a camera's spheres in two
frames at 15 Hz; without velocities the arm was hit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.spatial import cKDTree

from aapf_service.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

NEIGHBOURS = np.ones((3, 3, 3), dtype=bool)
"""Voxels that share a face, an edge or a corner are of one object."""


@dataclass(frozen=True)
class TrackParams:
    """Tracking (``[tracking]`` of the perception file).

    Attributes:
        enabled: Whether spheres get velocities at all.
        max_voxels: Objects of more voxels are structure and stand still.
        max_speed: Fastest motion an object is matched across [m/s].
        min_speed: Slower objects stand still [m/s].
        window: Frames the velocity is measured over (the first velocity comes with the
            ``window``-th sighting).
        max_deviation: Largest difference of one frame's step from the mean step, as a
            fraction of the mean step.
        max_gap: Frames further apart than this start the tracks over [s].
    """

    enabled: bool = True
    max_voxels: int = 64
    max_speed: float = 2.5
    min_speed: float = 0.15
    window: int = 3
    max_deviation: float = 0.35
    max_gap: float = 0.3

    def __post_init__(self) -> None:
        if not 1 <= self.max_voxels <= 100_000:
            raise ConfigError("tracking.max_voxels", self.max_voxels, "1 to 100000")
        for name, low, high in (
            ("max_speed", 0.01, 50.0),
            ("min_speed", 0.0, 10.0),
            ("max_gap", 0.001, 10.0),
            ("max_deviation", 0.0, 10.0),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"tracking.{name}", value, f"in [{low}, {high}]")
        if not 2 <= self.window <= 30:
            raise ConfigError("tracking.window", self.window, "2 to 30 frames")


@dataclass(frozen=True)
class Tracks:
    """The small objects of the last frame, as arrays (T objects, a window of W frames).

    Attributes:
        centroids: (T, W, 3) centroids [m], oldest first; NaN where the object was not yet
            seen.
        stamps: (T, W) the frames' stamps [s], NaN likewise.
        voxels: (T,) voxel counts in the last frame.
    """

    centroids: FloatArray
    stamps: FloatArray
    voxels: IntArray

    @classmethod
    def empty(cls, window: int) -> Tracks:
        return cls(np.zeros((0, window, 3)), np.zeros((0, window)), np.zeros(0, np.int64))

    def velocities(self, params: TrackParams) -> tuple[IntArray, FloatArray]:
        """The objects that move (indices) and their velocities [m/s] over the window."""
        full = np.flatnonzero(~np.isnan(self.stamps[:, 0]))
        centroids, stamps = self.centroids[full], self.stamps[full]
        velocity = (centroids[:, -1] - centroids[:, 0]) / (stamps[:, -1] - stamps[:, 0])[:, None]
        speed = np.linalg.norm(velocity, axis=1)
        steps = np.diff(centroids, axis=1) / np.diff(stamps, axis=1)[:, :, None]
        deviation = np.linalg.norm(steps - velocity[:, None, :], axis=2).max(axis=1, initial=0.0)
        moving = (speed >= params.min_speed) & (deviation <= params.max_deviation * speed)
        return full[moving], velocity[moving]


class ObjectTracker:
    """Velocities of a frame's voxels (see the module's documentation)."""

    def __init__(self, params: TrackParams, voxel_size: float) -> None:
        self.params = params
        self.voxel_size = voxel_size
        self._tracks = Tracks.empty(params.window)
        self._stamp: float | None = None
        self.moving = 0
        """Objects given a velocity in the last frame."""

    def velocities(
        self, stamp: float, cells: IntArray, centroids: FloatArray, counts: IntArray
    ) -> FloatArray:
        """Per voxel (``cells`` (K, 3) grid indices, ``centroids`` (K, 3) the mean of its
        points [m], ``counts`` (K,) its points) of the frame captured at ``stamp`` [s], the
        velocity [m/s] of the object it belongs to (zero for structure and still objects)."""
        p = self.params
        self.moving = 0
        dt = None if self._stamp is None else stamp - self._stamp
        previous = self._tracks
        self._tracks, self._stamp = Tracks.empty(p.window), stamp
        if not p.enabled or len(cells) == 0:
            return np.zeros((len(cells), 3))
        low = cells.min(axis=0)
        grid = np.zeros(tuple(cells.max(axis=0) - low + 1), dtype=bool)
        index = tuple((cells - low).T)
        grid[index] = True
        labels, found = ndimage.label(grid, structure=NEIGHBOURS)
        voxel_labels = labels[index] - 1
        sizes = np.bincount(voxel_labels, minlength=found)
        weights = np.bincount(voxel_labels, counts.astype(np.float64), minlength=found)
        sums = np.stack(
            [
                np.bincount(voxel_labels, centroids[:, d] * counts, minlength=found)
                for d in range(3)
            ],
            axis=1,
        )
        small = np.flatnonzero(sizes <= p.max_voxels)
        object_centroids = sums[small] / weights[small, None]
        tracks = Tracks(
            np.full((len(small), p.window, 3), np.nan),
            np.full((len(small), p.window), np.nan),
            sizes[small],
        )
        tracks.centroids[:, -1] = object_centroids
        tracks.stamps[:, -1] = stamp
        if dt is not None and 0.0 < dt <= p.max_gap and len(previous.voxels) and len(small):
            now, before = self._match(object_centroids, tracks.voxels, previous, dt)
            tracks.centroids[now, :-1] = previous.centroids[before, 1:]
            tracks.stamps[now, :-1] = previous.stamps[before, 1:]
        self._tracks = tracks
        moving, velocity = tracks.velocities(p)
        self.moving = len(moving)
        object_velocities = np.zeros((found, 3))
        object_velocities[small[moving]] = velocity
        return np.asarray(object_velocities[voxel_labels], dtype=np.float64)

    def _match(
        self, centroids: FloatArray, voxels: IntArray, previous: Tracks, dt: float
    ) -> tuple[IntArray, IntArray]:
        """The objects (indices into ``centroids``) that are objects of the previous frame
        (indices into ``previous``): each the previous one nearest to it, within reach and of
        similar size; one taken by several goes to the nearest."""
        reach = self.params.max_speed * dt + self.voxel_size
        tree = cKDTree(previous.centroids[:, -1])
        gaps, nearest = tree.query(centroids, distance_upper_bound=reach)
        found = np.flatnonzero(np.isfinite(gaps))
        nearest = nearest[found]
        ratio = voxels[found] / previous.voxels[nearest]
        similar = (ratio >= 0.5) & (ratio <= 2.0)
        found, nearest = found[similar], nearest[similar]
        order = np.argsort(gaps[found], kind="stable")
        _, first = np.unique(nearest[order], return_index=True)
        chosen = order[first]
        return found[chosen], nearest[chosen]
