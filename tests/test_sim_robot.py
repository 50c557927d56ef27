"""The PyBullet UR5 (headless) and the robot-side node, without other processes."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import zenoh
from support import endpoint, free_port

from aapf_service.protocol import (
    CommandStop,
    JointCommand,
    Keys,
    RobotStatus,
    decode_joint_state,
    decode_robot_status,
    encode_joint_command,
)
from aapf_service.scene import Body, load_scene
from aapf_service.session import ZenohOptions
from aapf_service.smoothing import (
    MotionLimits,
    MotionSmoother,
    SmoothedState,
    StopPlanner,
    state_at,
)
from robot_bridge.inbox import Received
from robot_bridge.node import NodeParams, NodeRunner, RobotNode
from sim_robot.pybullet_backend import PyBulletUR5, SimParams

pytestmark = pytest.mark.integration  # processes and Zenoh in real time: run alone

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


ELBOW_DOWN = np.array([0.0, 0.6, 0.0, -1.5707, 1.5707, 0.0])  # the upper arm 0.6 rad below level


def test_the_arm_through_the_floor_is_a_contact_and_the_base_on_it_is_not():
    """The floor is a contact surface for the links from the upper arm on: the elbow below the
    base's plane touches it (named ``floor``); the base and the shoulder standing on it do not;
    without the floor nothing touches."""
    backend = PyBulletUR5(SimParams(), ELBOW_DOWN)
    try:
        backend.advance(0.01)
        contacts = backend.contacts()
        assert contacts and {c.body for c in contacts} == {"floor"}
        links = {c.link for c in contacts}
        assert "forearm_link" in links and not links & {"base_link", "shoulder_link"}
        assert all(c.distance <= 0.0 for c in contacts)
        assert backend.contact_steps == backend.steps > 0
        backend.place(START)
        assert backend.contacts() == []
    finally:
        backend.close()
    without = PyBulletUR5(SimParams(floor=False), ELBOW_DOWN)
    try:
        without.advance(0.01)
        assert without.contacts() == [] and without.contact_steps == 0
    finally:
        without.close()
    raised = PyBulletUR5(SimParams(floor_height=0.5), START)  # the upper arm stands up to 0.51 m
    try:
        assert {c.link for c in raised.contacts()} >= {"upper_arm_link"}
    finally:
        raised.close()


class WiredNode(NodeRunner):
    """A node on the wire (``NodeRunner``), with what the tests read of the node and its
    inbox."""

    @property
    def mode(self) -> str:
        return self.node.mode

    @property
    def reason(self) -> str:
        return self.node.reason

    @property
    def refused(self) -> int:
        return self.node.refused

    @property
    def seq(self) -> int:
        return self.node.seq

    @property
    def rejected(self) -> int:
        return self.inbox.rejected


def node_on_robot_time(
    backend, session, keys, params: NodeParams | None = None, start: float = 0.0
) -> tuple[WiredNode, list[float]]:
    """A node on ``backend`` whose clock is ``clock[0]``: robot time the test advances, not
    the wall clock."""
    clock = [start]
    node = RobotNode(
        backend,
        params if params is not None else NodeParams(),
        -np.full(6, 6.28),
        np.full(6, 6.28),
    )
    return WiredNode(node, session, keys, clock=lambda: clock[0]), clock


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


def command_with_stop(
    stamp: float, seq: int, state: SmoothedState, origin: SmoothedState, elapsed: float
) -> JointCommand:
    limits = MotionLimits()
    return JointCommand(
        stamp,
        seq,
        -1,
        tuple(state.position),
        tuple(state.velocity),
        tuple(state.acceleration),
        CommandStop(
            tuple(origin.position),
            tuple(origin.velocity),
            tuple(origin.acceleration),
            elapsed,
            limits.max_velocity,
            limits.max_acceleration,
            limits.max_jerk,
        ),
    )


def drive_then_go_silent(sim, ns: str, last: int, make) -> tuple[list[np.ndarray], WiredNode]:
    """Send ``make(seq, smoother_state, clock)`` commands for ``last`` cycles while the elbow
    speeds up, then nothing; the arm's positions on every cycle after the last command."""
    keys = Keys(ns)
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        node, clock = node_on_robot_time(sim, session, keys)
        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(START)
        for seq in range(last):
            state = smoother.track(np.array([0.0, 0.0, 0.8, 0.0, 0.0, 0.0]))
            commands.put(encode_joint_command(make(seq, state, clock[0])))
            time.sleep(0.002)
            node.cycle()
            clock[0] += 0.008
        after = []
        for _ in range(150):
            node.cycle()
            clock[0] += 0.008
            after.append(sim.read()[0])
        return after, node
    finally:
        session.close()


def test_without_commands_the_node_follows_the_stop_that_came_with_the_last_one(sim):
    """The planner verified the stop from its last command: a robot side that hears nothing
    more brings the arm to rest along that stop (not from wherever it drifted by the time a
    timeout fires; that old behaviour ended 0.077 rad off this stop)."""
    sent: list[SmoothedState] = []

    def make(seq: int, state: SmoothedState, stamp: float) -> JointCommand:
        sent.append(state)
        return command_with_stop(stamp, seq, state, state, 0.0)

    after, node = drive_then_go_silent(sim, "stop_follow", 100, make)
    assert node.mode == "command_stop"
    stop = StopPlanner(MotionLimits()).plan(sent[-1])
    # The last command is due one period after it was sent, i.e. at the first silent cycle;
    # the arm at cycle k is where the stop is k periods later (up to the sim's tracking).
    expected = np.array([state_at(stop, 0.008 * k).position for k in range(1, 151)])
    deviation = np.max(np.abs(np.array(after) - expected), axis=1)
    assert np.max(deviation) < 5e-3, np.max(deviation)
    # The stop is a real one: from 0.8 rad/s the elbow travels some 0.2 rad before it rests.
    assert expected[-1][2] - sent[-1].position[2] > 0.15
    assert np.max(np.abs(after[-1] - after[-20])) < 1e-3  # at rest, holding


@pytest.mark.parametrize("pause", [0.2, 0.24])
def test_a_paused_sim_catches_up_along_the_last_commands_stop(sim, pause):
    """The sim process is paused (a loaded machine) right after a command while the elbow
    moves at 0.8 rad/s, and no command comes during the pause: the time that passed is
    stepped as the node would have run it, on to the command and then along its stop (the
    one the planner verified), never on along the command's velocity (which ran the arm
    0.05-0.15 rad off the stop in loaded test runs)."""
    keys = Keys(f"pause_{int(pause * 1000)}")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        node, clock = node_on_robot_time(sim, session, keys)
        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(START)
        state = smoother.state()
        for seq in range(100):
            state = smoother.track(np.array([0.0, 0.0, 0.8, 0.0, 0.0, 0.0]))
            commands.put(encode_joint_command(command_with_stop(clock[0], seq, state, state, 0.0)))
            time.sleep(0.002)
            node.cycle()
            clock[0] += 0.008
        assert abs(state.velocity[2]) > 0.75  # the elbow really moves
        clock[0] += pause  # the process sleeps through ``pause``, then cycles again
        node.cycle()
        stop = StopPlanner(MotionLimits()).plan(state)
        # The last command was due at the first cycle after it; the sim now stands where the
        # stop is ``pause`` + one period later (up to its tracking).
        expected = state_at(stop, pause + 0.008).position
        extrapolated = state.position + state.velocity * (pause + 0.008)
        assert np.max(np.abs(expected - extrapolated)) > 0.01  # the two differ measurably
        assert np.max(np.abs(sim.read()[0] - expected)) < 5e-3
        assert node.mode == "command_stop"
    finally:
        session.close()


def test_the_stop_of_an_intervened_command_starts_at_its_origin(sim):
    """A command the shield replaced by a state ``elapsed`` into an earlier verified stop
    carries that stop's origin: the node goes on along the same stop."""
    origins: list[tuple[SmoothedState, float]] = []
    planner = StopPlanner(MotionLimits())

    def make(seq: int, state: SmoothedState, stamp: float) -> JointCommand:
        if seq < 80:
            origins.append((state, 0.0))
            return command_with_stop(stamp, seq, state, state, 0.0)
        origin = origins[79][0]  # from seq 80 on, the commands are the stop from seq 79's state
        elapsed = 0.008 * (seq - 79)
        on_stop = state_at(planner.plan(origin), elapsed)
        origins.append((origin, elapsed))
        return command_with_stop(stamp, seq, on_stop, origin, elapsed)

    after, node = drive_then_go_silent(sim, "stop_origin", 90, make)
    assert node.mode == "command_stop"
    stop = planner.plan(origins[79][0])
    expected = np.array([state_at(stop, 0.008 * (10 + k)).position for k in range(1, 151)])
    assert np.max(np.abs(np.array(after) - expected)) < 5e-3


def test_an_arm_off_the_commands_stop_is_stopped_from_where_it_is(sim):
    """A stop that does not start where the arm is (the arm did not track, or the message is
    inconsistent) is not followed: the node stops from the measured state, without a jump."""

    def make(seq: int, state: SmoothedState, stamp: float) -> JointCommand:
        elsewhere = SmoothedState(
            state.position + np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]),
            state.velocity,
            state.acceleration,
        )
        return command_with_stop(stamp, seq, state, elsewhere, 0.0)

    after, node = drive_then_go_silent(sim, "stop_off", 100, make)
    assert node.mode == "own_stop"
    steps = np.max(np.abs(np.diff(np.array(after), axis=0)), axis=1)
    assert np.max(steps) < 0.008 * 1.05  # never faster than the commanded speed: no jump
    assert abs(after[-1][1] - START[1]) < 1e-2  # the shoulder stayed where it was


class RecordingBackend:
    """A backend that stays where it is and records what it was commanded."""

    def __init__(self) -> None:
        self.commands: list[tuple[np.ndarray, float]] = []

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return START.copy(), np.zeros(6)

    def command(self, position: np.ndarray, velocity: np.ndarray, lead: float) -> None:
        self.commands.append((np.array(position), lead))

    def advance(self, duration: float) -> None:
        pass

    def close(self) -> None:
        pass


def test_the_node_cycle_is_one_way_and_takes_a_command_once():
    """No wire: the cycle gets the newest command already decoded and returns the joint state
    (measured before the command) and the status; the same command handed in again is the
    one already taken (not followed twice), a new one is followed."""
    backend = RecordingBackend()
    node = RobotNode(backend, NodeParams(), -np.full(6, 6.28), np.full(6, 6.28))
    output = node.cycle(None, 1.0)  # no command yet: held where it is
    assert output.joint_state.seq == 1 and output.joint_state.position == tuple(START)
    assert output.status.state == "ready" and np.allclose(backend.commands[-1][0], START)
    node.advance()
    target = START + np.array([0.0, 0.004, 0.0, 0.0, 0.0, 0.0])
    command = JointCommand(1.008, 1, 1, tuple(target), (0.0,) * 6, (0.0,) * 6)
    received = Received(command, 1.008)
    output = node.cycle(received, 1.008)
    assert output.joint_state.seq == 2 and output.status.state == "servoing"
    assert np.allclose(backend.commands[-1][0], target)
    sent = len(backend.commands)
    node.advance()
    node.cycle(received, 1.016)  # the same one again: on its way, nothing new sent
    assert len(backend.commands) == sent and node.mode == "following"
    node.advance()
    again = START + np.array([0.0, 0.008, 0.0, 0.0, 0.0, 0.0])
    newer = JointCommand(1.016, 2, 2, tuple(again), (0.0,) * 6, (0.0,) * 6)
    node.cycle(Received(newer, 1.024), 1.024)
    assert len(backend.commands) == sent + 1 and np.allclose(backend.commands[-1][0], again)


@pytest.mark.parametrize(("period", "due_in"), [(0.002, 0.002), (None, 0.008)])
def test_a_command_is_due_one_planner_period_after_its_stamp(period, due_in):
    """A planner at 500 Hz says so in its commands: each is due 2 ms after its stamp, not the
    configured 8 ms (which would have the arm follow 500 Hz commands three ticks late); a
    command without a period falls back to the configured one."""
    keys = Keys(f"period_test_{'none' if period is None else int(1 / period)}")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        backend = RecordingBackend()
        node, clock = node_on_robot_time(backend, session, keys, NodeParams(rate=500.0), 1.0)
        leads = []
        for k in range(20):
            command = JointCommand(
                clock[0], k, -1, tuple(START + 0.001 * k), (0.0,) * 6, (0.0,) * 6, period=period
            )
            commands.put(encode_joint_command(command))
            deadline = time.monotonic() + 2.0
            before = len(backend.commands)
            while len(backend.commands) == before and time.monotonic() < deadline:
                time.sleep(0.002)
                node.cycle()
                if len(backend.commands) > before:
                    leads.append(backend.commands[-1][1])
            clock[0] += 0.002
        assert len(leads) == 20
        assert leads == pytest.approx([due_in] * 20, abs=1e-9)
    finally:
        session.close()


def test_after_a_silence_commands_from_before_it_are_not_jumped_to():
    """The link comes back after a silence: commands the planner sent while it could not hear
    the robot (from an older joint state, from where it believed the arm to be) are refused;
    one computed from a state published since the silence, or starting at the arm, is
    followed. The first command ever is followed only if it starts at the arm."""
    keys = Keys("resume_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        backend = RecordingBackend()
        node, clock = node_on_robot_time(backend, session, keys, start=1.0)

        def send(offset: float, state_seq: int) -> np.ndarray:
            target = START + offset
            command = JointCommand(
                clock[0], node.seq, state_seq, tuple(target), (0.0,) * 6, (0.0,) * 6
            )
            before = node.rejected + node.refused + len(backend.commands)
            commands.put(encode_joint_command(command))
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:  # until the node has taken it (or refused it)
                time.sleep(0.002)
                taken_before = node.refused
                node.cycle()
                clock[0] += 0.008
                if node.mode == "following" or node.refused > taken_before:
                    break
            assert node.rejected + node.refused + len(backend.commands) > before
            return target

        def followed(target: np.ndarray) -> bool:
            return bool(np.allclose(backend.commands[-1][0], target))

        far = send(0.07, -1)  # the first command, far from the arm
        assert node.refused == 1 and node.mode != "following"
        near = send(0.005, -1)
        assert followed(near) and node.mode == "following"
        for _ in range(30):  # silence: beyond the command timeout
            node.cycle()
            clock[0] += 0.008
        assert node.mode in ("command_stop", "own_stop")
        silence_seq = node.seq
        stale = send(0.07, silence_seq - 20)  # sent during the silence, from an older state
        assert node.refused == 2 and not followed(stale) and node.mode != "following"
        fresh = send(0.02, silence_seq + 1)  # computed from a state since the silence
        assert followed(fresh) and node.mode == "following"
        assert not followed(far)
    finally:
        session.close()


def send_until_handled(
    node, clock, commands, backend, target: np.ndarray, stamp=None, seq=None
) -> None:
    """Publish a command to ``target`` [rad] from the node's newest state (stamped ``stamp``,
    numbered ``seq``; by default the robot's time and newest state) and cycle the node on robot
    time until it followed or refused it (at most 2 s)."""
    stamp = clock[0] if stamp is None else stamp
    seq = node.seq if seq is None else seq
    command = JointCommand(stamp, seq, node.seq, tuple(target), (0.0,) * 6, (0.0,) * 6)
    before = node.refused + len(backend.commands)
    commands.put(encode_joint_command(command))
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and node.refused + len(backend.commands) == before:
        time.sleep(0.002)
        node.cycle()
        clock[0] += 0.008


def test_a_command_far_from_the_arm_is_not_followed():
    """While following, a command that starts further than ``stop_tracking_tolerance`` from
    the measured arm (computed for an arm elsewhere) is not driven to: counted as refused;
    one near the arm is followed again."""
    keys = Keys("far_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        commands = session.declare_publisher(keys.joint_command)
        backend = RecordingBackend()
        node, clock = node_on_robot_time(backend, session, keys, start=1.0)

        def send(offset: float) -> np.ndarray:
            target = START + np.array([0.0, offset, 0.0, 0.0, 0.0, 0.0])
            send_until_handled(node, clock, commands, backend, target)
            return target

        def followed(target: np.ndarray) -> bool:
            return bool(np.allclose(backend.commands[-1][0], target))

        near = send(0.004)
        assert followed(near) and node.mode == "following" and node.refused == 0
        far = send(NodeParams().stop_tracking_tolerance + 0.02)
        assert node.refused == 1 and not followed(far)
        again = send(0.008)
        assert followed(again) and node.refused == 1
    finally:
        session.close()


def test_a_command_that_jumps_further_than_the_speed_limit_allows_is_not_followed():
    """The UR bridge's jump rule, in the sim too (``command_rules.JumpRule``): a command that
    steps further from the previous one than the speed limit allows over the time between
    their stamps is refused (counted, said in the status's reason), though it lies within the
    node's other tolerances; the next one that continues the stream is followed."""
    keys = Keys("jump_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        statuses = session.declare_subscriber(keys.robot_status, zenoh.handlers.FifoChannel(10000))
        commands = session.declare_publisher(keys.joint_command)
        backend = RecordingBackend()
        node, clock = node_on_robot_time(backend, session, keys, start=1.0)

        def send(offset: float, stamp: float, seq: int) -> np.ndarray:
            target = START + np.array([0.0, offset, 0.0, 0.0, 0.0, 0.0])
            send_until_handled(node, clock, commands, backend, target, stamp, seq)
            return target

        def followed(target: np.ndarray) -> bool:
            return bool(np.allclose(backend.commands[-1][0], target))

        near = send(0.004, 1.0, 1)
        assert followed(near) and node.refused == 0
        # 0.041 rad in 8 ms: five times the 1 rad/s limit, but within 0.05 rad of the arm
        jump = send(0.045, 1.008, 2)
        assert node.refused == 1 and not followed(jump)
        assert "jumps joint 1" in node.reason, node.reason
        time.sleep(0.2)
        assert any("jumps joint 1" in s.reason for s in statuses_of(statuses))
        on = send(0.012, 1.016, 3)  # 8 mm in 16 ms since the last one followed
        assert followed(on) and node.refused == 1 and node.mode == "following"
    finally:
        session.close()


def statuses_of(subscriber) -> list[RobotStatus]:
    out = []
    while (sample := subscriber.try_recv()) is not None:
        out.append(decode_robot_status(str(sample.key_expr), sample.payload.to_bytes()))
    return out


def test_the_node_says_its_state_in_the_bridges_words(sim):
    """``{ns}/robot_status`` from the simulated robot, as the real robot's bridge publishes
    it: ``ready`` before any command, ``servoing`` while commands come, ``stopping`` with the
    reason once they stop, ``ready`` again at rest; the controller always running normally."""
    keys = Keys("status_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        statuses = session.declare_subscriber(keys.robot_status, zenoh.handlers.FifoChannel(10000))
        commands = session.declare_publisher(keys.joint_command)
        node, clock = node_on_robot_time(sim, session, keys)

        def cycle() -> None:
            node.cycle()
            clock[0] += 0.008

        for _ in range(5):
            cycle()
        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(START)
        for seq in range(100):
            state = smoother.track(np.array([0.0, 0.0, 0.8, 0.0, 0.0, 0.0]))
            command = JointCommand(
                clock[0], seq, -1, tuple(state.position), tuple(state.velocity), (0.0,) * 6
            )
            commands.put(encode_joint_command(command))
            time.sleep(0.002)
            cycle()
        for _ in range(250):  # no more commands: the node's own stop, then at rest
            cycle()
        time.sleep(0.2)
        seen = statuses_of(statuses)
        order = [s.state for s in seen]
        changes = [state for state, _ in itertools.groupby(order)]
        assert changes == ["ready", "servoing", "stopping", "ready"], changes
        stopping = next(s for s in seen if s.state == "stopping")
        assert "no fresh joint command" in stopping.reason
        assert seen[-1].reason.startswith("at rest after: no fresh joint command")
        assert all(s.robot_mode == "running" and s.safety_mode == "normal" for s in seen)
        assert not any(s.dry_run for s in seen) and seen[-1].refused == 0
        # 10 Hz of robot time while nothing changes, and at once on each change
        periodic = (seen[-1].stamp - seen[0].stamp) / 0.1
        assert periodic - 2 <= len(seen) <= periodic + 5, (len(seen), periodic)
    finally:
        session.close()


def test_a_command_outside_the_joint_limits_is_not_followed():
    """As the bridge refuses one: counted, said on the status, never sent to the arm; the
    next command inside the limits is followed."""
    keys = Keys("limits_test")
    session = ZenohOptions(listen=(endpoint(free_port()),), ns=keys.ns).open()
    try:
        statuses = session.declare_subscriber(keys.robot_status, zenoh.handlers.FifoChannel(10000))
        commands = session.declare_publisher(keys.joint_command)
        backend = RecordingBackend()
        node, clock = node_on_robot_time(backend, session, keys, start=1.0)

        def send(target: np.ndarray) -> None:
            send_until_handled(node, clock, commands, backend, target)

        inside = START + np.array([0.0, 0.004, 0.0, 0.0, 0.0, 0.0])
        send(inside)
        assert node.refused == 0 and np.allclose(backend.commands[-1][0], inside)
        outside = inside.copy()
        outside[5] = 6.3  # the node's limits are +-6.28 rad here
        send(outside)
        assert node.refused == 1
        assert not any(np.allclose(position, outside) for position, _ in backend.commands)
        for _ in range(3):
            node.cycle()
            clock[0] += 0.008
        time.sleep(0.1)
        reasons = [s.reason for s in statuses_of(statuses)]
        assert any("joint 5 at 6.3000 rad is outside its limits" in r for r in reasons), reasons
        again = inside + np.array([0.0, 0.002, 0.0, 0.0, 0.0, 0.0])
        send(again)
        assert np.allclose(backend.commands[-1][0], again) and node.refused == 1
    finally:
        session.close()
