"""Which obstacles can matter to the arm this tick: a Verlet list over a k-d tree per source.

A depth camera publishes thousands of spheres, most of them far from the arm. The tick works on
the ones near it: every sphere of a source whose surface is within ``skin`` plus its own
influence distance of a control sphere, at a reference configuration. The list is kept while
no control sphere has moved more than ``rebuild_distance`` from that reference, and rebuilt for
a source when its set changes: then every obstacle left out is still at least
``skin - moved`` from every control sphere (``omitted_clearance``), and beyond its own
influence. Spheres that move (a velocity on the wire) are always kept. Each source's k-d tree
(SciPy) is built once per set, so a rebuild costs a few ball queries, not a distance matrix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from aapf_service.errors import ConfigError
from aapf_service.obstacles import ObstacleArrays

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BRUTE_FORCE_SIZE = 64
"""Sources with at most this many spheres are screened without a tree."""


@dataclass(frozen=True)
class CullParams:
    """The obstacle cull (``[culling]``).

    Attributes:
        skin: Obstacles within this of the arm (plus their influence) are kept [m].
        rebuild_distance: The list is rebuilt once a control sphere moved this far [m].
    """

    skin: float = 0.3
    rebuild_distance: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.skin) and 0.1 <= self.skin <= 5.0):
            raise ConfigError("culling.skin", self.skin, "a distance in [0.1, 5] m")
        if not (math.isfinite(self.rebuild_distance) and 0.0 < self.rebuild_distance < self.skin):
            raise ConfigError(
                "culling.rebuild_distance", self.rebuild_distance, "in (0, culling.skin) m"
            )


@dataclass(eq=False)
class SourceObstacles:
    """One source's packed set and its k-d tree (built on first use)."""

    arrays: ObstacleArrays
    version: int
    _tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.arrays.centers)
        return self._tree


class NearbyObstacles:
    """The obstacles near the arm, kept across ticks (see the module's documentation)."""

    def __init__(self, params: CullParams | None = None) -> None:
        self.params = params if params is not None else CullParams()
        self._reference: FloatArray | None = None
        self._kept: dict[str, tuple[int, IntArray]] = {}
        self._merged: tuple[tuple[tuple[str, int], ...], ObstacleArrays] | None = None
        self.rebuilds = 0
        """How many times the list was rebuilt for every source (the arm moved)."""

    def select(
        self, sources: Mapping[str, SourceObstacles], positions: FloatArray, radii: FloatArray
    ) -> tuple[ObstacleArrays, float]:
        """The obstacles near control spheres at ``positions`` (N, 3) with ``radii`` (N,), and
        a lower bound of every other obstacle's distance to every control sphere [m] (inf
        when none is left out). The same object is returned while the selection holds."""
        p = self.params
        moved = (
            math.inf
            if self._reference is None or self._reference.shape != positions.shape
            else float(np.max(np.linalg.norm(positions - self._reference, axis=1)))
        )
        if moved > p.rebuild_distance:
            self._reference = positions.copy()
            self._kept.clear()
            self._merged = None
            self.rebuilds += 1
            moved = 0.0
        assert self._reference is not None
        for name in [n for n in self._kept if n not in sources]:
            del self._kept[name]
        omitted = False
        key = []
        for name in sorted(sources):
            entry = sources[name]
            kept = self._kept.get(name)
            if kept is None or kept[0] != entry.version:
                kept = (entry.version, self._screen(entry, self._reference, radii))
                self._kept[name] = kept
            omitted = omitted or len(kept[1]) < len(entry.arrays)
            key.append((name, entry.version))
        signature = tuple(key)
        if self._merged is None or self._merged[0] != signature:
            parts = [sources[name].arrays.take(self._kept[name][1]) for name, _ in signature]
            self._merged = (signature, ObstacleArrays.concatenate(parts))
        return self._merged[1], (p.skin - moved) if omitted else math.inf

    def _screen(self, entry: SourceObstacles, positions: FloatArray, radii: FloatArray) -> IntArray:
        """Indices of the source's obstacles within ``skin`` + their influence of a sphere."""
        arrays = entry.arrays
        count = len(arrays)
        if count == 0:
            return np.zeros(0, dtype=np.int64)
        skin = self.params.skin
        if count <= BRUTE_FORCE_SIZE:
            candidates = np.arange(count)
        else:
            reach = skin + float(arrays.radii.max() + arrays.influences.max()) + radii
            found = entry.tree.query_ball_point(positions, reach)
            candidates = np.unique(np.concatenate([np.asarray(f, dtype=np.int64) for f in found]))
        centres = arrays.centers[candidates]
        gaps = (
            np.linalg.norm(centres[:, None] - positions[None], axis=2)
            - radii[None]
            - arrays.radii[candidates][:, None]
        ).min(axis=1)
        keep = gaps <= skin + arrays.influences[candidates]
        moving = np.any(arrays.velocities != 0.0, axis=1)
        selected = np.union1d(candidates[keep], np.flatnonzero(moving))
        return np.asarray(selected, dtype=np.int64)
