"""Obstacles from perception sources: each message replaces its source's set; sets expire.

Several sources are merged into one obstacle set for the planner. Obstacle ids are prefixed with
their source (``camera/box_3``). A set not refreshed within its ``ttl`` expires; a source listed
as required must have a fresh set (an empty one counts) for the arm to move. Each source's set is
packed once when it arrives (:func:`pack_set`, off the tick's thread in the service); the tick
works on the obstacles near the arm (:mod:`aapf_service.culling`), the merged set is built only
when something needs all of it (a goal's checks, the status).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import numpy.typing as npt

from aapf_service.culling import CullParams, NearbyObstacles, SourceObstacles
from aapf_service.obstacles import Obstacle, ObstacleArrays
from aapf_service.protocol import (
    MAX_ID_LENGTH,
    MAX_SPHERES,
    ObstacleSet,
    SphereColumns,
    obstacle_header,
    obstacles_from_body,
    sphere_columns_from_body,
)

FloatArray = npt.NDArray[np.float64]


def pack_set(source: str, message: ObstacleSet, default_gain: float) -> ObstacleArrays:
    """A source's obstacle message packed for the fields, ids prefixed with the source."""
    return ObstacleArrays.pack(
        [
            Obstacle(
                id=f"{source}/{s.id}",
                center=s.center,
                influence=s.influence,
                radius=s.radius,
                gain=s.gain,
                adaptive=s.adaptive,
                velocity=s.velocity,
            )
            for s in message.spheres
        ],
        default_gain,
    )


@functools.lru_cache(maxsize=64)
def _index_ids(source: str) -> tuple[str, ...]:
    """``source/0`` ... ``source/{MAX_SPHERES - 1}``: the ids of spheres sent without ids."""
    return tuple(f"{source}/{i}" for i in range(MAX_SPHERES))


@functools.lru_cache(maxsize=256)
def _prefixed(source: str, ids: tuple[str, ...]) -> tuple[str, ...]:
    """``source/id`` for each of ``ids``: a camera sends the same ids frame after frame, and
    making 512 strings per set is a tenth of the set's decoding."""
    return tuple(f"{source}/{i}" for i in ids)


def pack_columns(source: str, columns: SphereColumns, default_gain: float) -> ObstacleArrays:
    """A message's validated :class:`~aapf_service.protocol.SphereColumns` packed for the
    fields, ids prefixed with the source (the compact layout: no work per sphere but its id)."""
    count = len(columns)
    ids = _index_ids(source)[:count] if columns.ids is None else _prefixed(source, columns.ids)
    return ObstacleArrays(
        ids=ids,
        centers=columns.centers,
        radii=columns.radii,
        influences=columns.influences,
        gains=np.full(count, default_gain) if columns.gains is None else columns.gains,
        adaptive=np.zeros(count, np.bool_) if columns.adaptive is None else columns.adaptive,
        velocities=np.zeros((count, 3)) if columns.velocities is None else columns.velocities,
    )


_NUMBERS = frozenset((int, float))
_NO_VELOCITY = (0.0, 0.0, 0.0)


def pack_body(
    topic: str, source: str, body: dict[str, Any], default_gain: float
) -> tuple[ObstacleArrays, float]:
    """An unpacked obstacle message of ``source`` (``protocol.unpack_message``) straight to
    its arrays and ``ttl`` [s]. The compact layout is validated and packed as columns
    (:func:`pack_columns`, 0.03 ms for 512 spheres here); a list of spheres gives what
    :func:`~aapf_service.protocol.obstacles_from_body` then :func:`pack_set` give, without a
    Python object per sphere (0.37 ms for 512 spheres in session 26, against 2.0-2.2 ms that
    way). A message this cannot take whole under the same rules goes that
    way instead, which raises the :class:`~aapf_service.protocol.ProtocolError` that says
    what is wrong (or packs it, if this was only stricter)."""
    _, ttl = obstacle_header(topic, body)
    if "sphere_columns" in body:
        return pack_columns(source, sphere_columns_from_body(topic, body), default_gain), ttl
    fast = _pack_fast(source, body.get("spheres"), default_gain)
    if fast is not None:
        return fast, ttl
    message = obstacles_from_body(topic, body)
    return pack_set(source, message, default_gain), message.ttl


def _pack_fast(source: str, raw: object, default_gain: float) -> ObstacleArrays | None:
    """``raw`` packed if every sphere is well formed (else ``None``: the slow path says why)."""
    if not isinstance(raw, list) or len(raw) > MAX_SPHERES:
        return None
    try:
        ids = [item["id"] for item in raw]
        centers = [item["center"] for item in raw]
        radii = [item["radius"] for item in raw]
        influences = [item["influence"] for item in raw]
        gains = [item.get("gain", default_gain) for item in raw]
        adaptive = [item.get("adaptive", False) for item in raw]
        velocities = [item.get("velocity", _NO_VELOCITY) for item in raw]
    except (TypeError, KeyError, AttributeError):  # not a map, or a field missing
        return None
    if (
        not set(map(type, ids)) <= {str}
        or len(set(ids)) != len(ids)
        or not all(0 < len(i) <= MAX_ID_LENGTH for i in ids)
        or not set(map(type, adaptive)) <= {bool}
        or not set(map(type, centers)) <= {list}
        or not set(map(type, velocities)) <= {list, tuple}
        or not set(map(len, centers)) <= {3}
        or not set(map(len, velocities)) <= {3}
    ):
        return None
    scalars = (radii, influences, gains)
    if not all(set(map(type, values)) <= _NUMBERS for values in scalars):
        return None
    if not all(
        set(map(type, chain.from_iterable(vectors))) <= _NUMBERS
        for vectors in (centers, velocities)
    ):
        return None
    count = len(raw)
    center_array = np.array(centers, dtype=np.float64).reshape(count, 3)
    velocity_array = np.array(velocities, dtype=np.float64).reshape(count, 3)
    radius_array, influence_array, gain_array = (
        np.array(values, dtype=np.float64) for values in scalars
    )
    every = (center_array, velocity_array, radius_array, influence_array, gain_array)
    if not all(np.isfinite(a).all() for a in every):
        return None
    if (radius_array < 0.0).any() or (influence_array <= 0.0).any() or (gain_array < 0.0).any():
        return None
    return ObstacleArrays(
        ids=tuple(f"{source}/{i}" for i in ids),
        centers=center_array,
        radii=radius_array,
        influences=influence_array,
        gains=gain_array,
        adaptive=np.array(adaptive, dtype=np.bool_),
        velocities=velocity_array,
    )


@dataclass(frozen=True, eq=False)
class _Entry:
    received: float
    ttl: float
    source: SourceObstacles


def _same(a: ObstacleArrays, b: ObstacleArrays) -> bool:
    """Whether two sets hold the same obstacles (the centres first: what a camera's frames
    change; the ids last, 512 string comparisons when they match)."""
    return (
        len(a) == len(b)
        and np.array_equal(a.centers, b.centers)
        and np.array_equal(a.radii, b.radii)
        and np.array_equal(a.influences, b.influences)
        and np.array_equal(a.gains, b.gains)
        and np.array_equal(a.adaptive, b.adaptive)
        and np.array_equal(a.velocities, b.velocities)
        and a.ids == b.ids
    )


class ObstacleStore:
    """The latest obstacle set of every source, packed per source when it arrives."""

    def __init__(
        self,
        default_gain: float,
        required_sources: Sequence[str] = (),
        cull: CullParams | None = None,
    ) -> None:
        self.default_gain = default_gain
        self.required_sources = tuple(required_sources)
        self._entries: dict[str, _Entry] = {}
        self._merged: tuple[int, ObstacleArrays] | None = None
        self._cull = cull
        self._near: dict[str, NearbyObstacles] = {}
        self._near_stops = NearbyObstacles((cull if cull is not None else CullParams()).for_stops())
        self.version = 0
        """Incremented whenever the merged set changes."""

    def update(self, source: str, message: ObstacleSet, now: float) -> None:
        """Replace ``source``'s set with ``message``, received at ``now`` [s]."""
        self.update_packed(source, pack_set(source, message, self.default_gain), message.ttl, now)

    def update_packed(self, source: str, arrays: ObstacleArrays, ttl: float, now: float) -> None:
        """Replace ``source``'s set with ``arrays`` (from :func:`pack_set`), ttl [s]."""
        previous = self._entries.get(source)
        if previous is not None and _same(previous.source.arrays, arrays):
            self._entries[source] = _Entry(now, ttl, previous.source)  # refreshed, unchanged
            return
        self.version += 1
        self._entries[source] = _Entry(now, ttl, SourceObstacles(arrays, self.version))

    def expire(self, now: float) -> list[str]:
        """Drop the sets whose ttl ran out at ``now`` [s]; returns their sources."""
        expired = [s for s, e in self._entries.items() if now - e.received > e.ttl]
        for source in expired:
            del self._entries[source]
        if expired:
            self.version += 1
        return expired

    def missing_required(self) -> list[str]:
        """Required sources without a fresh set (call :meth:`expire` first)."""
        return [s for s in self.required_sources if s not in self._entries]

    @property
    def arrays(self) -> ObstacleArrays:
        """Every source's obstacles, merged (built when first asked after a change)."""
        if self._merged is None or self._merged[0] != self.version:
            parts = [self._entries[s].source.arrays for s in sorted(self._entries)]
            self._merged = (self.version, ObstacleArrays.concatenate(parts))
        return self._merged[1]

    def count(self) -> int:
        """How many obstacles all sources hold."""
        return sum(len(e.source.arrays) for e in self._entries.values())

    def near(
        self, positions: FloatArray, radii: FloatArray, place: str = "arm"
    ) -> tuple[ObstacleArrays, float]:
        """The obstacles near control spheres at ``positions`` (N, 3) with ``radii``, and a
        lower bound of every other one's distance to them [m] (see
        :class:`~aapf_service.culling.NearbyObstacles`). ``place`` names the selection: the
        arm as commanded (``"arm"``), and the places it is checked at whenever the obstacles
        change (the whole-arm goal configuration, the goal pose) each keep their own, so that
        none is rebuilt for another. A camera's sets change every frame: checking the goal
        against every sphere of every source then cost more than the tick's own fields."""
        selection = self._near.get(place)
        if selection is None:
            selection = self._near[place] = NearbyObstacles(self._cull)
        sources = {name: entry.source for name, entry in self._entries.items()}
        return selection.select(sources, positions, radii)

    def covering(
        self, positions: FloatArray, radii: FloatArray, distance: float, place: str
    ) -> ObstacleArrays:
        """A set holding every obstacle that may be within ``distance`` [m] of a control sphere
        at ``positions`` (N, 3) with ``radii`` (N,): :meth:`near` at ``place`` when its bound on
        the obstacles it leaves out is beyond ``distance``, else every obstacle."""
        near, omitted = self.near(positions, radii, place)
        return near if omitted > distance else self.arrays

    def within(self, positions: FloatArray, radii: FloatArray, reach: float) -> ObstacleArrays:
        """A set holding every obstacle whose surface is within ``reach`` [m] of a control
        sphere at ``positions`` (N, 3) with ``radii`` (N,): the wider list kept for the
        shield's stops (``culling.stop_skin``) when that reaches far enough, else everything.
        The same object is returned while the selection holds."""
        sources = {name: entry.source for name, entry in self._entries.items()}
        wider, omitted = self._near_stops.select(sources, positions, radii)
        return wider if reach < omitted else self.arrays

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(sorted(self._entries))
