"""The PyBullet UR5 (headless) and the robot-side node, without other processes."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import zenoh
from support import endpoint, free_port

from aapf_service.protocol import JointCommand, Keys, decode_joint_state, encode_joint_command
from aapf_service.scene import Body, load_scene
from aapf_service.session import ZenohOptions
from aapf_service.smoothing import MotionLimits, MotionSmoother
from robot_bridge.node import NodeParams, RobotNode
from sim_robot.pybullet_backend import PyBulletUR5, SimParams

START = np.array([0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0])


@pytest.fixture()
def sim():
    backend = PyBulletUR5(SimParams(), START)
    yield backend
    backend.close()


def test_holds_its_pose_under_gravity_without_commands(sim):
    sim.advance(2.0)
    position, velocity = sim.read()
    assert np.max(np.abs(position - START)) < 1e-3
    assert np.max(np.abs(velocity)) < 1e-2


def test_tracks_a_smooth_command_stream(sim):
    smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
    smoother.reset(START)
    errors = []
    for tick in range(300):
        target = np.array([0.3, 0.5, -0.8, 0.6, -0.4, 0.2]) if tick < 200 else np.zeros(6)
        state = smoother.track(target)
        sim.command(state.position, state.velocity, 0.008)
        sim.advance(0.008)
        errors.append(np.max(np.abs(sim.read()[0] - state.position)))
    assert max(errors) < 0.01
    assert errors[-1] < 1e-3


def test_reports_contacts_of_the_gripper_and_the_closest_distance():
    # The gripper at the start pose runs along -x from (-0.082, 0.109, 1.001) to (-0.232, ...).
    box = Body("block", "box", (-0.2, 0.109, 1.001), half_extents=(0.02, 0.02, 0.02))
    far = Body("far", "sphere", (1.5, 1.5, 0.2), radius=0.1)
    backend = PyBulletUR5(SimParams(), START, (box, far))
    try:
        backend.advance(0.01)
        contacts = backend.contacts()
        assert contacts and all(c.body == "block" for c in contacts)
        assert {c.link for c in contacts} == {"gripper"}
        assert backend.contact_steps > 0
        closest = backend.closest()
        assert closest is not None and closest.distance <= 0.0 and closest.body == "block"
    finally:
        backend.close()


def test_printer_scene_at_start_is_clear():
    scene = load_scene("printer")
    backend = PyBulletUR5(SimParams(), np.array(scene.scene.start), scene.bodies)
    try:
        backend.advance(0.05)
        assert backend.contacts() == [] and backend.contact_steps == 0
        assert len(backend.bodies) == len(scene.bodies)
    finally:
        backend.close()


def node_on_robot_time(sim, session, keys) -> tuple[RobotNode, list[float]]:
    """A node whose clock is ``clock[0]``: robot time the test advances, not the wall clock."""
    clock = [0.0]
    node = RobotNode(
        sim,
        session,
        keys,
        NodeParams(),
        -np.full(6, 6.28),
        np.full(6, 6.28),
        clock=lambda: clock[0],
    )
    return node, clock


def test_node_applies_fresh_commands_and_stops_smoothly_on_stale_ones(sim):
    keys = Keys("node_test")
    port = free_port()
    session = ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open()
    try:
        states = session.declare_subscriber(keys.joint_states, zenoh.handlers.FifoChannel(10000))
        commands = session.declare_publisher(keys.joint_command)
        node, clock = node_on_robot_time(sim, session, keys)

        def cycle() -> None:
            node.cycle()
            clock[0] += 0.008

        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(START)
        for seq in range(150):
            state = smoother.track(np.array([0.0, 0.0, 0.8, 0.0, 0.0, 0.0]))
            commands.put(
                encode_joint_command(
                    JointCommand(
                        clock[0],  # the planner's tick, on a clock the node has to map
                        seq,
                        -1,
                        tuple(state.position),
                        tuple(state.velocity),
                        (0.0,) * 6,
                    )
                )
            )
            time.sleep(0.002)  # let it arrive
            cycle()
        moving = sim.read()[1][2]
        assert moving > 0.5  # the elbow follows the commands
        # No more commands: after the timeout the node stops the arm by itself, smoothly.
        velocities = []
        for _ in range(200):
            cycle()
            velocities.append(sim.read()[1][2])
        assert abs(velocities[-1]) < 1e-2
        decelerations = np.diff(velocities) / 0.008
        assert np.max(np.abs(decelerations)) < 2.5  # within the stop's 2 rad/s^2, plus tracking
        held = sim.read()[0]
        for _ in range(50):
            cycle()
        assert np.max(np.abs(sim.read()[0] - held)) < 1e-3
        received = []
        while (sample := states.try_recv()) is not None:
            received.append(decode_joint_state(str(sample.key_expr), sample.payload.to_bytes()))
        assert len(received) >= 390
        assert all(b.seq == a.seq + 1 for a, b in itertools.pairwise(received))
    finally:
        session.close()


def test_jitter_in_command_arrival_does_not_jerk_the_arm(sim, rng):
    """The planner ticks on its own 8 ms grid; each command arrives 0.5 to 12 ms later (network
    and scheduling jitter), so a robot cycle sees 0, 1 or 2 new ones. The arm follows without
    speed spikes beyond the commanded speed."""
    keys = Keys("jitter_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        node, clock = node_on_robot_time(sim, session, keys)
        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(START)
        pending = []
        for k in range(320):
            stamp = 0.003 + 0.008 * k
            state = smoother.track(np.array([0.0, 0.0, 0.9, 0.0, 0.0, 0.0]))
            command = JointCommand(
                stamp, k, -1, tuple(state.position), tuple(state.velocity), (0.0,) * 6
            )
            pending.append((stamp + rng.uniform(0.0005, 0.012), command))
        pending.sort(key=lambda item: item[0])
        peak, counts = 0.0, []
        for _ in range(300):
            arrived = [c for t, c in pending if t <= clock[0]]
            pending = [(t, c) for t, c in pending if t > clock[0]]
            for command in arrived:
                commands.put(encode_joint_command(command))
            counts.append(len(arrived))
            time.sleep(0.002)
            node.cycle()
            clock[0] += 0.008
            peak = max(peak, abs(sim.read()[1][2]))
        assert {0, 1, 2} <= set(counts)  # the jitter really happened
        assert 0.85 < peak <= 1.03 * 0.9, peak
    finally:
        session.close()
