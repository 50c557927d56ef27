"""Which obstacles can matter to the arm this tick: Verlet lists over each source's set.

A depth camera publishes thousands of spheres, most of them far from the arm. The tick works on
the ones near it: every sphere of a source whose surface is within ``skin`` plus its own
influence distance of a control sphere, at a reference configuration. The list is kept while
no control sphere has moved more than ``rebuild_distance`` from that reference, and rebuilt for
a source when its set changes: then every obstacle left out is still at least
``skin - moved`` from every control sphere (``omitted_clearance``), and beyond its own
influence. Spheres that move (a velocity on the wire) are always kept. A rebuild is one
compiled pass over the source's set (:func:`within_reach`). The shield keeps a second, wider
list of the same kind for the stops it checks (``stop_skin``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service import kernels
from aapf_service.errors import ConfigError
from aapf_service.obstacles import ObstacleArrays

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class CullParams:
    """The obstacle cull (``[culling]``).

    Attributes:
        skin: Obstacles within this of the arm (plus their influence) are kept [m].
        rebuild_distance: The list is rebuilt once a control sphere moved this far [m].
        stop_skin: A second, wider list for the shield, whose stops can carry a sphere
            further than ``skin`` (at speed, by tens of centimetres) [m]; only a stop that
            reaches beyond it makes the shield check every obstacle.
        stop_rebuild_distance: That list is rebuilt once a control sphere moved this far [m].
    """

    skin: float = 0.3
    rebuild_distance: float = 0.05
    stop_skin: float = 1.0
    stop_rebuild_distance: float = 0.15

    def __post_init__(self) -> None:
        if not (math.isfinite(self.skin) and 0.1 <= self.skin <= 5.0):
            raise ConfigError("culling.skin", self.skin, "a distance in [0.1, 5] m")
        if not (math.isfinite(self.rebuild_distance) and 0.0 < self.rebuild_distance < self.skin):
            raise ConfigError(
                "culling.rebuild_distance", self.rebuild_distance, "in (0, culling.skin) m"
            )
        if not (math.isfinite(self.stop_skin) and self.skin <= self.stop_skin <= 5.0):
            raise ConfigError(
                "culling.stop_skin", self.stop_skin, "a distance in [culling.skin, 5] m"
            )
        if not (
            math.isfinite(self.stop_rebuild_distance)
            and 0.0 < self.stop_rebuild_distance < self.stop_skin
        ):
            raise ConfigError(
                "culling.stop_rebuild_distance",
                self.stop_rebuild_distance,
                "in (0, culling.stop_skin) m",
            )

    def for_stops(self) -> CullParams:
        """The parameters of the shield's wider list."""
        return CullParams(
            self.stop_skin, self.stop_rebuild_distance, self.stop_skin, self.stop_rebuild_distance
        )


@dataclass(frozen=True, eq=False)
class SourceObstacles:
    """One source's packed set and its version (a new one for every changed set)."""

    arrays: ObstacleArrays
    version: int


class NearbyObstacles:
    """The obstacles near the arm, kept across ticks (see the module's documentation)."""

    def __init__(self, params: CullParams | None = None) -> None:
        self.params = params if params is not None else CullParams()
        self._reference: FloatArray | None = None
        self._kept: dict[str, tuple[int, ObstacleArrays]] = {}
        """Per source: the version screened and the obstacles it kept."""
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
                kept = (
                    entry.version,
                    entry.arrays.take(self._screen(entry, self._reference, radii)),
                )
                self._kept[name] = kept
            omitted = omitted or len(kept[1]) < len(entry.arrays)
            key.append((name, entry.version))
        signature = tuple(key)
        if self._merged is None or self._merged[0] != signature:
            parts = [self._kept[name][1] for name, _ in signature]
            self._merged = (signature, ObstacleArrays.concatenate(parts))
        return self._merged[1], (p.skin - moved) if omitted else math.inf

    def _screen(self, entry: SourceObstacles, positions: FloatArray, radii: FloatArray) -> IntArray:
        """Indices of the source's obstacles within ``skin`` + their influence of a sphere."""
        return within_reach(entry, positions, radii, self.params.skin, entry.arrays.influences)


def within_reach(
    entry: SourceObstacles,
    positions: FloatArray,
    radii: FloatArray,
    reach: float,
    reach_each: FloatArray | None = None,
) -> IntArray:
    """Indices of the source's obstacles whose surface is within ``reach`` [m] (plus
    ``reach_each`` (M,) [m], one value per obstacle, when given) of the surface of a sphere at
    ``positions`` (N, 3) with ``radii`` (N,), and every obstacle with a velocity. Exact, in
    one compiled pass over the set (:func:`aapf_service.kernels.within_reach_indices`: the
    spheres' bounding box rules out most of a cloud at once; 10,000 spheres against 42 in
    0.028 ms on session 25's machine, where computing every gap took 0.74 ms, and a rebuild
    with SciPy's k-d tree took 76 ms at the near skin and 0.5 s at the shield's wider one for
    100,000)."""
    arrays = entry.arrays
    each = np.zeros(len(arrays)) if reach_each is None else reach_each
    return kernels.within_reach_indices(
        arrays.centers, arrays.radii, each, float(reach), arrays.velocities, positions, radii
    )
