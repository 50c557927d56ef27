"""The sim's thrown ball: its timing, its ballistic path through the led aim, its place in the
robot's world and the camera's, and the ``{ns}/sim/bodies`` message that carries it."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from aapf_service.errors import ConfigError
from aapf_service.protocol import (
    ProtocolError,
    SimBodies,
    SimBody,
    decode_sim_bodies,
    encode_sim_bodies,
)
from sim_robot.throw import MOVING_SPEED, Throw, ThrowParams

STILL = np.zeros(6)
MOVING = np.array([0.0, 0.0, 2.0 * MOVING_SPEED, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("gravity", [0.0, 9.81])
@pytest.mark.parametrize("lead", [False, True])
def test_the_ball_is_thrown_after_the_arm_moves_and_meets_the_led_aim(gravity, lead):
    params = ThrowParams((1.0, 0.5, 0.2), flight=0.8, after=0.4, gravity=gravity, lead=lead)
    throw = Throw(params)
    link = (np.array([0.3, 0.1, 0.6]), np.array([0.2, -0.1, 0.05]))
    assert throw.update(0.0, STILL, link) is None  # the arm still: nothing thrown
    assert throw.update(1.0, MOVING, link) is None  # moving since 1.0 s
    assert throw.update(1.39, STILL, link) is None  # it counts from the first motion
    first = throw.update(1.4, STILL, link)
    assert first is not None and np.allclose(first, params.origin)
    assert throw.flight is not None and throw.flight.stamp == 1.4
    aim = link[0] + link[1] * params.flight if lead else link[0]
    # the link's later motion does not change a ball in the air
    later = (np.array([9.0, 9.0, 9.0]), np.zeros(3))
    assert np.allclose(throw.update(1.4 + params.flight, MOVING, later), aim)
    # the path is ballistic: the centre's second difference is gravity
    h = 0.01
    c = [np.array(throw.update(1.8 + k * h, MOVING, later)) for k in range(3)]
    assert np.allclose((c[0] - 2 * c[1] + c[2]) / h**2, (0.0, 0.0, -gravity), atol=1e-6)
    assert throw.update(1.4 + params.lifetime + 1e-6, MOVING, later) is None  # gone


def test_throw_parameters_are_checked():
    for bad in (
        {"flight": 0.0},
        {"after": -1.0},
        {"radius": 0.0},
        {"gravity": math.nan},
        {"lifetime": 0.5, "flight": 1.0},
    ):
        with pytest.raises(ConfigError):
            ThrowParams((0.0, 0.0, 0.0), **bad)
    with pytest.raises(ConfigError):
        ThrowParams((math.inf, 0.0, 0.0))


def test_sim_bodies_round_trip_and_malformed_ones_are_rejected():
    message = SimBodies(3.0, (SimBody("ball", (0.1, 0.2, 0.3), 0.05, math.inf),))
    assert decode_sim_bodies("t", encode_sim_bodies(message)) == message
    assert decode_sim_bodies("t", encode_sim_bodies(SimBodies(1.0, ()))) == SimBodies(1.0, ())
    body = {"name": "ball", "center": [0.0, 0.0, 0.0], "radius": 0.05, "min_distance": 0.1}
    for change, field in (
        ({"radius": -0.1}, "bodies[0].radius"),
        ({"center": [0.0, 0.0]}, "bodies[0].center"),
        ({"min_distance": math.nan}, "bodies[0].min_distance"),
        ({"name": ""}, "bodies[0].name"),
    ):
        payload = msgpack.packb({"v": 1, "stamp": 1.0, "bodies": [{**body, **change}]})
        with pytest.raises(ProtocolError) as error:
            decode_sim_bodies("t", payload)
        assert error.value.field == field
    with pytest.raises(ProtocolError):
        decode_sim_bodies("t", msgpack.packb({"v": 1, "stamp": 1.0, "bodies": {}}))


def test_the_ball_is_in_the_robots_world_while_it_flies_and_hits_an_arm_that_keeps_going():
    """In the PyBullet world the ball is added at the throw, moved, reported with its distance to
    the robot, and removed when gone; aimed at a link that does not move, it touches it: the
    touch is a contact (every physics step it lasts), and it does not push the arm."""
    from sim_robot.pybullet_backend import PyBulletUR5, SimParams
    from sim_robot.throw import ThrownBall

    start = np.array([0.0, -1.2, 1.0, -1.4, -1.57, 0.0])
    world = PyBulletUR5(SimParams(), start)
    try:
        params = ThrowParams((0.8, 0.6, 0.5), link="wrist_2_link", flight=0.5, after=0.0)
        ball = ThrownBall(world, params)
        assert ball.cycle(0.0, STILL).bodies == ()
        distances, touching = [], []
        for k in range(80):
            message = ball.cycle(0.01 * k, MOVING)
            assert len(message.bodies) == 1 and message.bodies[0].name == "ball"
            assert len(world.bodies) == 1
            distances.append(message.bodies[0].min_distance)
            touching.append(any(c.body == "ball" for c in world.contacts()))
            world.advance(0.01)
        assert min(distances) < 0.0  # it went into the wrist
        assert touching == [d <= 0.0 for d in distances]
        assert world.contact_steps >= 10 * sum(touching) - 10
        position, _ = world.read()
        assert np.max(np.abs(position - start)) < 0.01  # held, not pushed
        assert ball.closest == min(distances)
        assert ball.cycle(params.lifetime + 0.1, MOVING).bodies == ()
        assert world.bodies == {}
        with pytest.raises(ConfigError):
            ThrownBall(world, ThrowParams((0.0, 0.0, 0.0), link="no_such_link"))
    finally:
        world.close()
