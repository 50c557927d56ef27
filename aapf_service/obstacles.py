"""Spherical obstacles, as perception reports them and as the fields consume them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Obstacle:
    """A sphere the arm must keep away from.

    Attributes:
        id: Identifier, unique within its source.
        center: Centre in the world frame (``base_link``) [m].
        radius: Sphere radius [m]; 0 for a point obstacle.
        influence: ``rho0``: distance from the obstacle's surface beyond which it has no effect [m].
        gain: ``eta`` [N m^3]; ``None`` uses the planner's default.
        adaptive: Whether AAPF (rather than classic APF) applies between this obstacle and the
            control points that have a goal (the grasp point and the tool).
        velocity: Velocity of the centre in the world frame [m/s].
    """

    id: str
    center: tuple[float, float, float]
    influence: float
    radius: float = 0.0
    gain: float | None = None
    adaptive: bool = False
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if len(self.center) != 3 or not all(math.isfinite(c) for c in self.center):
            raise ConfigError(f"obstacle {self.id}.center", self.center, "3 finite numbers [m]")
        if not (math.isfinite(self.radius) and self.radius >= 0.0):
            raise ConfigError(f"obstacle {self.id}.radius", self.radius, "a finite radius >= 0 m")
        if not (math.isfinite(self.influence) and self.influence > 0.0):
            raise ConfigError(
                f"obstacle {self.id}.influence", self.influence, "a finite distance > 0 m"
            )
        if self.gain is not None and not (math.isfinite(self.gain) and self.gain >= 0.0):
            raise ConfigError(f"obstacle {self.id}.gain", self.gain, "a finite gain >= 0 N m^3")
        if len(self.velocity) != 3 or not all(math.isfinite(v) for v in self.velocity):
            raise ConfigError(f"obstacle {self.id}.velocity", self.velocity, "3 finite m/s")


@dataclass(frozen=True, eq=False)
class ObstacleArrays:
    """Obstacles packed as arrays for the fields; built once per obstacle set, not per tick.

    Attributes:
        ids: Obstacle identifiers, in order.
        centers: Shape (M, 3) [m].
        radii: Shape (M,) [m].
        influences: ``rho0``, shape (M,) [m].
        gains: ``eta``, shape (M,) [N m^3].
        adaptive: Shape (M,), True where AAPF applies.
        velocities: Shape (M, 3) [m/s].
    """

    ids: tuple[str, ...]
    centers: FloatArray
    radii: FloatArray
    influences: FloatArray
    gains: FloatArray
    adaptive: BoolArray
    velocities: FloatArray

    @classmethod
    def pack(cls, obstacles: Sequence[Obstacle], default_gain: float) -> ObstacleArrays:
        """Pack ``obstacles``, using ``default_gain`` [N m^3] where an obstacle has none."""
        return cls(
            ids=tuple(o.id for o in obstacles),
            centers=np.array([o.center for o in obstacles], dtype=np.float64).reshape(-1, 3),
            radii=np.array([o.radius for o in obstacles], dtype=np.float64),
            influences=np.array([o.influence for o in obstacles], dtype=np.float64),
            gains=np.array(
                [default_gain if o.gain is None else o.gain for o in obstacles], dtype=np.float64
            ),
            adaptive=np.array([o.adaptive for o in obstacles], dtype=np.bool_),
            velocities=np.array([o.velocity for o in obstacles], dtype=np.float64).reshape(-1, 3),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, indices: npt.NDArray[np.int64]) -> ObstacleArrays:
        """The obstacles at ``indices``, in that order."""
        ids = self.ids
        return ObstacleArrays(
            ids=tuple([ids[k] for k in indices.tolist()]),  # a third of a generator's time
            centers=self.centers[indices],
            radii=self.radii[indices],
            influences=self.influences[indices],
            gains=self.gains[indices],
            adaptive=self.adaptive[indices],
            velocities=self.velocities[indices],
        )

    @classmethod
    def concatenate(cls, parts: Sequence[ObstacleArrays]) -> ObstacleArrays:
        """The obstacles of ``parts``, one after the other."""
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return cls.pack((), 0.0)
        ids: list[str] = []
        for part in parts:  # extending a list: 2.5 times as fast as chaining 20 parts
            ids += part.ids
        return cls(
            ids=tuple(ids),
            centers=np.concatenate([p.centers for p in parts]).reshape(-1, 3),
            radii=np.concatenate([p.radii for p in parts]),
            influences=np.concatenate([p.influences for p in parts]),
            gains=np.concatenate([p.gains for p in parts]),
            adaptive=np.concatenate([p.adaptive for p in parts]),
            velocities=np.concatenate([p.velocities for p in parts]).reshape(-1, 3),
        )
