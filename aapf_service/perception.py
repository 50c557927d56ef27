"""Obstacles from perception sources: each message replaces its source's set; sets expire.

Several sources are merged into one obstacle set for the planner. Obstacle ids are prefixed with
their source (``camera/box_3``). A set not refreshed within its ``ttl`` expires; a source listed
as required must have a fresh set (an empty one counts) for the arm to move.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from aapf_service.obstacles import Obstacle, ObstacleArrays
from aapf_service.protocol import ObstacleSet


@dataclass(frozen=True)
class _Entry:
    received: float
    message: ObstacleSet


class ObstacleStore:
    """The latest obstacle set of every source, merged and packed when it changes."""

    def __init__(self, default_gain: float, required_sources: Sequence[str] = ()) -> None:
        self.default_gain = default_gain
        self.required_sources = tuple(required_sources)
        self._entries: dict[str, _Entry] = {}
        self._packed = ObstacleArrays.pack((), default_gain)
        self.version = 0
        """Incremented whenever the merged set changes."""

    def update(self, source: str, message: ObstacleSet, now: float) -> None:
        """Replace ``source``'s set with ``message``, received at ``now`` [s]."""
        previous = self._entries.get(source)
        self._entries[source] = _Entry(now, message)
        if previous is None or previous.message.spheres != message.spheres:
            self._repack()

    def expire(self, now: float) -> list[str]:
        """Drop the sets whose ttl ran out at ``now`` [s]; returns their sources."""
        expired = [s for s, e in self._entries.items() if now - e.received > e.message.ttl]
        for source in expired:
            del self._entries[source]
        if expired:
            self._repack()
        return expired

    def missing_required(self) -> list[str]:
        """Required sources without a fresh set (call :meth:`expire` first)."""
        return [s for s in self.required_sources if s not in self._entries]

    @property
    def arrays(self) -> ObstacleArrays:
        """The merged obstacles, packed for the fields."""
        return self._packed

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(sorted(self._entries))

    def _repack(self) -> None:
        obstacles = [
            Obstacle(
                id=f"{source}/{s.id}",
                center=s.center,
                influence=s.influence,
                radius=s.radius,
                gain=s.gain,
                adaptive=s.adaptive,
                velocity=s.velocity,
            )
            for source, entry in sorted(self._entries.items())
            for s in entry.message.spheres
        ]
        self._packed = ObstacleArrays.pack(obstacles, self.default_gain)
        self.version += 1
