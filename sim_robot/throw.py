"""A ball thrown at the arm: a moving body of the sim's world, for dynamic-obstacle tests.

Once the arm has been moving for ``after`` seconds the ball leaves ``origin`` on the ballistic
path that reaches, ``flight`` seconds later, the point of a robot link, led by the link's
velocity (where the link will be if it keeps going: a thrower leading a runner). A planner that
ignores the ball is hit; one that sees it in time is not. The ball is gone ``lifetime`` seconds
after the throw. It has no mass: it follows its path whatever it meets, and any overlap with the
robot is a contact (it never pushes the arm: it is a ghost in the physics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import SimBodies, SimBody
from aapf_service.scene import Body
from sim_robot.pybullet_backend import PyBulletUR5

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

MOVING_SPEED = 0.05
"""The arm is moving when a joint is faster than this [rad/s]."""


@dataclass(frozen=True)
class ThrowParams:
    """The throw.

    Attributes:
        origin: Where the ball leaves the hand [m].
        link: The robot link aimed at (its centre of mass; a PyBullet link name such as
            ``wrist_3_link`` or ``gripper``).
        flight: Time from the throw to the aimed point [s].
        after: The throw comes this long after the arm started moving [s].
        radius: The ball's radius [m].
        gravity: Downward acceleration [m/s^2] (0: a straight line at constant speed).
        lead: Aim at where the link will be after ``flight`` at its present velocity, instead
            of where it is at the throw.
        lifetime: The ball leaves the world this long after the throw [s].
        name: The ball's name (contacts and ``{ns}/sim/bodies`` name it).
    """

    origin: Vec3
    link: str = "wrist_3_link"
    flight: float = 1.0
    after: float = 0.5
    radius: float = 0.05
    gravity: float = 9.81
    lead: bool = True
    lifetime: float = 3.0
    name: str = "ball"

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in self.origin):
            raise ConfigError("throw.origin", self.origin, "a finite point [m]")
        if not (math.isfinite(self.flight) and 0.05 <= self.flight <= 10.0):
            raise ConfigError("throw.flight", self.flight, "in [0.05, 10] s")
        if not (math.isfinite(self.after) and self.after >= 0.0):
            raise ConfigError("throw.after", self.after, ">= 0 s")
        if not (math.isfinite(self.radius) and 0.005 <= self.radius <= 0.5):
            raise ConfigError("throw.radius", self.radius, "in [0.005, 0.5] m")
        if not (math.isfinite(self.gravity) and 0.0 <= self.gravity <= 20.0):
            raise ConfigError("throw.gravity", self.gravity, "in [0, 20] m/s^2")
        if not (math.isfinite(self.lifetime) and self.lifetime >= self.flight):
            raise ConfigError("throw.lifetime", self.lifetime, f">= the flight, {self.flight} s")

    def launch_velocity(self, aim: FloatArray) -> FloatArray:
        """The velocity [m/s] at the origin that reaches ``aim`` [m] after ``flight``."""
        g = np.array((0.0, 0.0, -self.gravity))
        t = self.flight
        return np.asarray((aim - np.array(self.origin) - 0.5 * g * t * t) / t, dtype=np.float64)


@dataclass(frozen=True)
class Flight:
    """A ball in the air: thrown at ``stamp`` [s] from ``origin`` with ``velocity`` [m/s],
    aimed at ``aim`` [m]."""

    stamp: float
    origin: FloatArray
    velocity: FloatArray
    aim: FloatArray
    gravity: float

    def center(self, now: float) -> Vec3:
        """Where the ball is at ``now`` [s]."""
        t = now - self.stamp
        g = np.array((0.0, 0.0, -self.gravity))
        x, y, z = (float(v) for v in self.origin + self.velocity * t + 0.5 * g * t * t)
        return (x, y, z)


class Throw:
    """When the ball is thrown and where it is: fed the arm's joint velocities and the aimed
    link's motion every cycle, it says where the ball is (``None``: not thrown, or gone)."""

    def __init__(self, params: ThrowParams) -> None:
        self.params = params
        self._moving_since: float | None = None
        self.flight: Flight | None = None
        """The throw, once it happened."""

    def update(
        self, now: float, joint_velocity: FloatArray, link: tuple[FloatArray, FloatArray]
    ) -> Vec3 | None:
        """The ball's centre [m] at ``now`` [s]; ``link`` is the aimed link's position [m]
        and velocity [m/s] now."""
        p = self.params
        if self.flight is None:
            if self._moving_since is None:
                if float(np.max(np.abs(joint_velocity))) <= MOVING_SPEED:
                    return None
                self._moving_since = now
            if now < self._moving_since + p.after:
                return None
            position, velocity = link
            aim = np.asarray(position, dtype=np.float64)
            if p.lead:
                aim = aim + np.asarray(velocity, dtype=np.float64) * p.flight
            self.flight = Flight(
                now, np.array(p.origin, dtype=np.float64), p.launch_velocity(aim), aim, p.gravity
            )
        if now > self.flight.stamp + p.lifetime:
            return None
        return self.flight.center(now)


class ThrownBall:
    """The throw in a sim world: the ball added at the throw, moved every cycle, removed when
    it is gone, and what ``{ns}/sim/bodies`` says about it."""

    def __init__(self, world: PyBulletUR5, params: ThrowParams) -> None:
        world.link_motion(params.link)  # a link the robot has, or a ConfigError now
        self.world = world
        self.throw = Throw(params)
        self._body: int | None = None
        self.closest = math.inf
        """The ball's closest distance to the robot over the whole flight [m]."""

    def cycle(self, now: float, joint_velocity: FloatArray) -> SimBodies:
        """Move the ball to ``now`` [s] (the robot clock); the bodies message of this cycle."""
        p = self.throw.params
        center = self.throw.update(now, joint_velocity, self.world.link_motion(p.link))
        if center is None:
            if self._body is not None:
                self.world.remove_body(self._body)
                self._body = None
            return SimBodies(now, ())
        if self._body is None:
            ball = Body(p.name, "sphere", center, radius=p.radius)
            self._body = self.world.add_body(ball, solid=False)
        else:
            self.world.move_body(self._body, center)
        distance = self.world.distance_to(self._body)
        self.closest = min(self.closest, distance)
        return SimBodies(now, (SimBody(p.name, center, p.radius, distance),))
