"""A perception stand-in: publishes a scene's spheres on ``{ns}/obstacles/{source}``.

Like a real perception process it publishes at a steady rate with a ttl, so the planner sees the
set expire if the process dies. It can also move one sphere back and forth along a segment, for
dynamic-obstacle tests.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from aapf_service.errors import ConfigError
from aapf_service.obstacles import Obstacle
from aapf_service.processes import Stoppable
from aapf_service.protocol import MAX_SPHERES, Keys, ObstacleSet, Sphere, encode_obstacles
from aapf_service.rate import Rate


@dataclass(frozen=True)
class MovingSphere:
    """A sphere going back and forth between two points (cosine profile).

    Attributes:
        id: Its id.
        start: One end [m]; the sphere is there at ``t = delay``.
        end: The other end [m].
        period: Time for a full back-and-forth [s].
        radius: [m].
        influence: rho0 [m].
        gain: eta [N m^3], or ``None`` for the planner's default.
        delay: Time before it starts moving [s] (it waits at ``start``).
    """

    id: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    period: float
    radius: float
    influence: float
    gain: float | None = None
    delay: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and self.period > 0.0):
            raise ConfigError("moving.period", self.period, "> 0 s")

    def center_at(self, elapsed: float) -> tuple[float, float, float]:
        """Centre [m] ``elapsed`` seconds after the stand-in started."""
        t = max(0.0, elapsed - self.delay)
        phase = 0.5 - 0.5 * math.cos(2.0 * math.pi * t / self.period)
        a, b = np.array(self.start), np.array(self.end)
        x, y, z = (float(v) for v in a + phase * (b - a))
        return (x, y, z)

    def velocity_at(self, elapsed: float) -> tuple[float, float, float]:
        """Velocity of the centre [m/s] ``elapsed`` seconds after the stand-in started."""
        t = elapsed - self.delay
        if t <= 0.0:
            return (0.0, 0.0, 0.0)
        rate = math.pi / self.period * math.sin(2.0 * math.pi * t / self.period)
        x, y, z = (float(v) for v in rate * (np.array(self.end) - np.array(self.start)))
        return (x, y, z)


@dataclass(frozen=True)
class PerceptionParams:
    """What the stand-in publishes.

    Attributes:
        source: The ``{source}`` of the topic; a scene with more spheres than one message
            takes is published as the sources ``{source}_0``, ``{source}_1``, ...
        rate: Messages per second [Hz].
        ttl: Time to live of each message [s].
        spheres_per_message: Most spheres in one message (the wire allows
            ``protocol.MAX_SPHERES`` and 64 KiB: about 110 bytes a sphere).
    """

    source: str = "perception"
    rate: float = 20.0
    ttl: float = 0.5
    spheres_per_message: int = 256

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0.5 <= self.rate <= 200.0):
            raise ConfigError("perception.rate", self.rate, "a rate in [0.5, 200] Hz")
        if not (math.isfinite(self.ttl) and self.ttl > 1.0 / self.rate):
            raise ConfigError("perception.ttl", self.ttl, "longer than one period")
        if not (1 <= self.spheres_per_message <= MAX_SPHERES):
            raise ConfigError(
                "perception.spheres_per_message", self.spheres_per_message, f"1 to {MAX_SPHERES}"
            )


def as_spheres(obstacles: tuple[Obstacle, ...]) -> tuple[Sphere, ...]:
    """Scene obstacles as wire spheres."""
    return tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in obstacles
    )


class PerceptionStandIn:
    """Publishes a fixed set of spheres, plus optionally a moving one, at a steady rate."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        params: PerceptionParams,
        spheres: tuple[Sphere, ...],
        moving: MovingSphere | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.params = params
        self.spheres = spheres
        self.moving = moving
        self._clock = clock
        self._start = clock()
        count = len(spheres) + (moving is not None)
        chunks = max(1, math.ceil(count / params.spheres_per_message))
        self.sources = (
            (params.source,)
            if chunks == 1
            else tuple(f"{params.source}_{k}" for k in range(chunks))
        )
        self._publishers = [session.declare_publisher(keys.obstacles(s)) for s in self.sources]

    def messages(self, now: float) -> list[tuple[str, ObstacleSet]]:
        """Every source's set at ``now``; the moving sphere, with its velocity, comes last."""
        spheres = self.spheres
        if self.moving is not None:
            m = self.moving
            elapsed = now - self._start
            moving = Sphere(
                m.id,
                m.center_at(elapsed),
                m.radius,
                m.influence,
                m.gain,
                velocity=m.velocity_at(elapsed),
            )
            spheres = (*spheres, moving)
        size = self.params.spheres_per_message
        return [
            (source, ObstacleSet(now, self.params.ttl, spheres[k * size : (k + 1) * size]))
            for k, source in enumerate(self.sources)
        ]

    def run(self, stop: Stoppable) -> None:
        rate = Rate(1.0 / self.params.rate, self._clock)
        while not stop.is_set():
            for publisher, (_, message) in zip(
                self._publishers, self.messages(self._clock()), strict=True
            ):
                publisher.put(encode_obstacles(message))
            rate.sleep()
