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
one in fifteen still has one: a piece of the printer's back wall whose visible part the arm,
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
class Track:
    """An object of the last frame: its voxel count, and its centroids [m] at the stamps [s]
    of the frames it was seen in, oldest first, at most ``window``."""

    voxels: int
    stamps: tuple[float, ...]
    centroids: tuple[FloatArray, ...]

    @property
    def centroid(self) -> FloatArray:
        return self.centroids[-1]

    def velocity(self, params: TrackParams) -> FloatArray | None:
        """Its velocity [m/s] over the window, or ``None`` while it does not move."""
        if len(self.centroids) < params.window:
            return None
        travel = self.centroids[-1] - self.centroids[0]
        velocity = travel / (self.stamps[-1] - self.stamps[0])
        speed = float(np.linalg.norm(velocity))
        if speed < params.min_speed:
            return None
        steps = np.diff(np.array(self.centroids), axis=0) / np.diff(self.stamps)[:, None]
        if np.max(np.linalg.norm(steps - velocity, axis=1)) > params.max_deviation * speed:
            return None
        return np.asarray(velocity, dtype=np.float64)


class ObjectTracker:
    """Velocities of a frame's voxels (see the module's documentation)."""

    def __init__(self, params: TrackParams, voxel_size: float) -> None:
        self.params = params
        self.voxel_size = voxel_size
        self._tracks: list[Track] = []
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
        velocities = np.zeros((len(cells), 3))
        self.moving = 0
        if not p.enabled or len(cells) == 0:
            self._tracks, self._stamp = [], stamp
            return velocities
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
        object_centroids = sums / weights[:, None]
        small = np.flatnonzero(sizes <= p.max_voxels)
        dt = None if self._stamp is None else stamp - self._stamp
        previous = self._tracks if dt is not None and 0.0 < dt <= p.max_gap else []
        matches = self._match(object_centroids[small], sizes[small], previous, dt)
        tracks = []
        for k, label in enumerate(small):
            before = matches.get(k)
            stamps: tuple[float, ...] = (stamp,)
            centres: tuple[FloatArray, ...] = (object_centroids[label],)
            if before is not None:
                stamps = (*before.stamps, stamp)[-p.window :]
                centres = (*before.centroids, object_centroids[label])[-p.window :]
            track = Track(int(sizes[label]), stamps, centres)
            velocity = track.velocity(p)
            if velocity is not None:
                velocities[voxel_labels == label] = velocity
                self.moving += 1
            tracks.append(track)
        self._tracks, self._stamp = tracks, stamp
        return velocities

    def _match(
        self,
        centroids: FloatArray,
        sizes: IntArray,
        previous: list[Track],
        dt: float | None,
    ) -> dict[int, Track]:
        """Each object (its index in ``centroids``) matched to the previous frame's object it
        came from: nearest first, each used once, within reach and of similar size."""
        if not previous or dt is None or len(centroids) == 0:
            return {}
        before = np.array([t.centroid for t in previous])
        gaps = np.linalg.norm(centroids[:, None, :] - before[None, :, :], axis=2)
        reach = self.params.max_speed * dt + self.voxel_size
        matches: dict[int, Track] = {}
        used: set[int] = set()
        for flat in np.argsort(gaps, axis=None):
            k, j = divmod(int(flat), len(previous))
            if gaps[k, j] > reach:
                break
            if k in matches or j in used:
                continue
            ratio = sizes[k] / previous[j].voxels
            if 0.5 <= ratio <= 2.0:
                matches[k] = previous[j]
                used.add(j)
        return matches
