"""The planner service as its own process over Zenoh on loopback, against an echo robot."""

from __future__ import annotations

import math
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from support import EchoRobot, endpoint, free_port, open_session, running

from aapf_service.client import PlannerClient
from aapf_service.kinematics import RobotModel
from aapf_service.loop import MAX_PERIODS_PER_TICK
from aapf_service.protocol import (
    GoalRequest,
    Keys,
    ObstacleSet,
    Sphere,
    encode_obstacles,
)
from aapf_service.session import ZenohOptions
from aapf_service.smoothing import MotionLimits
from aapf_service.tools.__main__ import cancel

pytestmark = pytest.mark.integration  # processes and Zenoh in real time: run alone

START = [0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0]
GOAL = GoalRequest("free", (0.4, 0.2, 0.3), rpy=(math.pi, 0.0, 0.0))
TIMEOUT = 60.0  # generous: a shared 2-core machine


@dataclass
class System:
    process: subprocess.Popen
    session: zenoh.Session
    keys: Keys
    client: PlannerClient
    start_robot: Callable[..., EchoRobot]
    log: Path
    port: int


@pytest.fixture()
def system(tmp_path):
    """A planner process, a session connected to it, an echo robot and a client; all stopped."""
    port = free_port()
    keys = Keys("ur5")
    with running(
        ["-m", "aapf_service", "--listen", endpoint(port), "--log-level", "INFO"],
        tmp_path / "planner.log",
    ) as process:
        session = open_session(port)
        robots: list[EchoRobot] = []

        def start_robot(position=START):
            robot = EchoRobot(session, keys, list(position)).start()
            robots.append(robot)
            return robot

        client = PlannerClient(session, keys)
        try:
            yield System(
                process, session, keys, client, start_robot, tmp_path / "planner.log", port
            )
        finally:
            for robot in robots:
                robot.stop()
            session.close()


def wait_state(client, states, timeout=TIMEOUT):
    status = client.wait_for(lambda s: s["state"] in states, timeout)
    assert status is not None, f"no status in {states} within {timeout} s: {client.last_status}"
    return status


def check_command_stream(
    commands, limits: MotionLimits | None = None, period=0.008, max_resyncs: int = 0
):
    """Limits of the recorded stream. A command is the reference at its stamp: one Ruckig step
    of one period after the previous command, or several after missed ticks (as many whole
    periods as its stamp is later, at most MAX_PERIODS_PER_TICK), except into one of at most
    ``max_resyncs`` commands marked resync."""
    limits = limits if limits is not None else MotionLimits()
    commands = list(commands)  # the echo robot's thread may still be appending
    seqs = np.array([c.seq for _, c in commands])
    positions = np.array([c.position for _, c in commands])
    velocities = np.array([c.velocity for _, c in commands])
    accelerations = np.array([c.acceleration for _, c in commands])
    assert np.all(np.diff(seqs) > 0)
    assert np.all(np.abs(velocities) <= np.array(limits.max_velocity) + 1e-9)
    assert np.all(np.abs(accelerations) <= np.array(limits.max_acceleration) + 1e-9)
    stamps = np.array([c.stamp for _, c in commands])
    periods = np.clip(np.round(np.diff(stamps) / period), 1, MAX_PERIODS_PER_TICK)
    intervals = periods * period
    jerk = np.diff(accelerations, axis=0) / intervals[:, None]
    # A command marked resync goes on from the measured robot (a re-seed, or the stop it was
    # found on), not from the previous command: the stream may step there, the robot does not.
    resynced = np.array([c.resync for _, c in commands])
    assert np.count_nonzero(resynced) <= max_resyncs, np.flatnonzero(resynced)
    continued = ~resynced[1:]
    assert np.all(np.abs(jerk[continued]) <= np.array(limits.max_jerk) * 1.001 + 1e-6)
    robot = RobotModel()
    assert np.all(positions >= robot.lower_limits + limits.position_margin - 1e-9)
    assert np.all(positions <= robot.upper_limits - limits.position_margin + 1e-9)


def test_reaches_a_free_space_goal_within_the_limits(system):
    client, keys = system.client, system.keys
    wait_state(client, ["waiting_for_robot", "idle"])
    robot = system.start_robot()
    wait_state(client, ["idle"])
    config = client.config()
    assert config is not None and config["loop"]["rate"] == 125.0
    alive = [
        str(r.ok.key_expr)
        for r in system.session.liveliness().get(f"{keys.ns}/alive/**", timeout=5)
        if r.ok
    ]
    assert keys.alive_planner in alive and keys.alive_robot in alive
    client.send_goal(GOAL)
    status = wait_state(client, ["converged", "stalled", "fault"])
    assert status["state"] == "converged", status
    assert status["goal_id"] == "free"
    assert status["position_error"] <= 0.01 and status["orientation_error"] <= 0.05
    time.sleep(1.0)
    # converged it stays; a pause of this process's echo robot over the state timeout (0.1 s,
    # seen on a loaded 2-core host) halts the planner and it converges again when the states
    # return, as it should: what is checked is the converged status after that
    status = wait_state(client, ["converged"], 5)
    assert status["period"] == pytest.approx(0.008)
    # the states are answered with prepared commands; a tick computes one after its state
    # only at the start and where the robot was found off the commanded path
    assert status["answer"] == "prepared"
    assert status["prepared_answers"] > 200 and status["computed_answers"] <= 5, status
    check_command_stream(robot.commands)
    assert len(robot.commands) > 200


def test_cancel_brings_the_arm_to_a_smooth_stop(system):
    client = system.client
    robot = system.start_robot()
    wait_state(client, ["idle"])
    client.send_goal(GOAL)
    wait_state(client, ["moving"])
    time.sleep(1.5)
    client.cancel("free")
    status = wait_state(client, ["idle"])
    assert "cancelled" in status["message"]
    time.sleep(1.0)
    commands = robot.commands
    assert np.allclose(commands[-1][1].velocity, 0.0, atol=1e-9)
    check_command_stream(commands)
    moving = max(np.max(np.abs(c.velocity)) for _, c in commands)
    assert moving > 0.1  # it was really moving before the cancel


def test_aapf_cancel_says_whether_the_planner_cancelled_the_goal(system, capsys):
    """The tool waits for the planner's token, sends the cancel and reports its answer: the
    goal cancelled (exit 0), or refused with the planner's reason (exit 1)."""
    client = system.client
    system.start_robot()
    wait_state(client, ["idle"])
    client.send_goal(GOAL)
    wait_state(client, ["moving"])
    options = ZenohOptions(connect=(endpoint(system.port),), ns=system.keys.ns)
    assert cancel(options, GOAL.id) == 0
    assert f"goal {GOAL.id} cancelled" in capsys.readouterr().out
    wait_state(client, ["idle"])
    assert cancel(options, GOAL.id) == 1  # nothing to cancel now
    assert f"cancel of goal {GOAL.id}: current goal is none" in capsys.readouterr().err


HALT_BOUND = 0.25
"""The state timeout (0.1 s), a tick, and this machine's pauses of a process (up to 91 ms
measured on an idle machine): typical halts here take 0.101 to 0.124 s, one full run saw 0.157 s.
The exact property (halted at the first tick past the timeout) is test_loop's, on a simulated
clock."""


def test_halts_soon_after_the_state_timeout_when_the_robot_stops_and_resumes_when_it_returns(
    system,
):
    client = system.client
    robot = system.start_robot()
    wait_state(client, ["idle"])
    client.send_goal(GOAL)
    wait_state(client, ["moving"])
    time.sleep(1.0)
    robot.stop()
    stopped = time.monotonic()  # no state is published after stop() returns
    status = wait_state(client, ["halted"], timeout=5.0)
    halted_after = time.monotonic() - stopped
    # not before the timeout (less one robot period: the last state may precede stop())
    assert 0.09 <= halted_after <= HALT_BOUND, f"halted after {halted_after:.3f} s"
    assert "no joint state" in status["message"]
    position = robot.position
    system.start_robot(position)
    status = wait_state(client, ["moving", "converged"], timeout=10.0)
    status = wait_state(client, ["converged"])
    assert status["goal_id"] == "free"


def pack(body):
    return msgpack.packb(body, use_bin_type=True)


def test_malformed_messages_are_rejected_counted_and_harmless(system):
    client, keys = system.client, system.keys
    robot = system.start_robot()
    wait_state(client, ["idle"])
    good_state = {"v": 1, "stamp": 0.0, "seq": 1, "position": START, "velocity": [0.0] * 6}
    bad = [
        (keys.goal, b"\xc1 definitely not msgpack"),
        (keys.goal, pack({"v": 2, "id": "g", "position": [0.3, 0.2, 0.3]})),
        (keys.goal, pack({"v": 1, "id": "g", "position": [0.3, math.nan, 0.3]})),
        (keys.goal, pack({"v": 1, "id": "g", "position": [0.3, 0.2]})),
        (
            keys.goal,
            pack(
                {
                    "v": 1,
                    "id": "g",
                    "position": [0.3, 0.2, 0.3],
                    "orientation": {"quaternion": [0, 0, 0, 0]},
                }
            ),
        ),
        (keys.goal, pack({"v": 1, "id": "far", "position": [3.0, 0.0, 0.3]})),
        (
            keys.goal,
            pack({"v": 1, "id": "g", "position": [0.3, 0.2, 0.3], "padding": "x" * 70_000}),
        ),
        (
            keys.obstacles("cam"),
            pack(
                {
                    "v": 1,
                    "stamp": 0.0,
                    "spheres": [{"id": "a", "center": [0, 0, 1], "radius": -0.1, "influence": 0.1}],
                }
            ),
        ),
        (
            keys.obstacles("cam"),
            pack(
                {
                    "v": 1,
                    "stamp": 0.0,
                    "spheres": [
                        {"id": "a", "center": [0, 0, math.inf], "radius": 0.1, "influence": 0.1}
                    ],
                }
            ),
        ),
        (keys.obstacles("cam"), b"\x00\x01\x02"),
    ]
    bad_states = [
        (keys.joint_states, pack({**good_state, "position": START[:5]})),
        (keys.joint_states, pack({**good_state, "velocity": [math.nan] * 6})),
        (keys.joint_states, pack({**good_state, "seq": "one"})),
    ]
    publisher = {
        key: system.session.declare_publisher(key) for key in {k for k, _ in bad + bad_states}
    }
    before = client.wait_for(lambda s: True, 5)["rejected"]

    def send_and_count(key: str, payload: bytes, count: int) -> None:
        # One at a time, each counted before the next: joint states are read as latest
        # values, so a second one sent while the loop is paused would overwrite the first.
        publisher[key].put(payload)
        counted = client.wait_for(lambda s: s["rejected"] >= count, 10)
        assert counted is not None, (key, payload[:40], client.last_status)

    expected = before
    for key, payload in bad:
        expected += 1
        send_and_count(key, payload, expected)
    # With the robot publishing, a bad joint state may be overtaken before the loop reads it:
    # send them while the robot is quiet.
    robot.stop()
    for key, payload in bad_states:
        expected += 1
        send_and_count(key, payload, expected)
    robot = system.start_robot(robot.position)
    status = client.wait_for(lambda s: True, 5)
    assert status is not None and status["rejected"] == expected, client.last_status
    status = wait_state(client, ["idle"], timeout=10)
    assert system.process.poll() is None
    log_text = system.log.read_text()
    assert "out of reach" in log_text and "not msgpack" in log_text and "radius" in log_text
    # ... and it still works: a valid obstacle set and a goal.
    system.session.put(
        keys.obstacles("cam"),
        encode_obstacles(ObstacleSet(0.0, 30.0, (Sphere("far", (-0.8, -0.8, 0.2), 0.05, 0.1),))),
    )
    client.send_goal(GOAL)
    status = wait_state(client, ["converged", "stalled", "fault"])
    assert status["state"] == "converged", status
    assert status["obstacle_sources"] == ["cam"] and status["obstacles"] == 1
    assert status["min_clearance"] > 0.3


def test_multicast_scouting_is_off_in_the_default_session(tmp_path):
    from aapf_service.session import ZenohOptions

    config = ZenohOptions(listen=(endpoint(free_port()),)).zenoh_config()
    assert '"enabled":false' in config.get_json("scouting/multicast").replace(" ", "")
    assert '"enabled":false' in config.get_json("scouting/gossip").replace(" ", "")
    assert config.get_json("connect/endpoints") == "[]"  # nothing but what it was given


def test_the_planner_exits_cleanly_on_a_storm_of_signals(tmp_path):
    """SIGTERM then SIGINT, several times: it once deadlocked in its signal handler."""
    port = free_port()
    with running(["-m", "aapf_service", "--listen", endpoint(port)], tmp_path / "p.log") as process:
        with open_session(port) as session:
            client = PlannerClient(session, Keys("ur5"))
            assert client.wait_for(lambda s: True, TIMEOUT) is not None
        for _ in range(3):
            for signum in (signal.SIGTERM, signal.SIGINT):
                process.send_signal(signum)
        assert process.wait(timeout=10) == 0
    assert "planner stopped" in (tmp_path / "p.log").read_text()


def test_a_client_started_before_the_planner_listens_joins_it_within_a_moment():
    """Processes are started side by side, the planner listening only after its imports: a
    client retries every quarter of a second at most (Zenoh's default retries after one
    second, then two, then four)."""
    from aapf_service.session import ZenohOptions

    port = free_port()
    listening_at: list[float] = []
    peers: list[zenoh.Session] = []

    def listen_later() -> None:
        time.sleep(1.2)
        peers.append(ZenohOptions(listen=(endpoint(port),), mode="peer").open())
        listening_at.append(time.monotonic())

    listener = threading.Thread(target=listen_later)
    listener.start()
    try:
        session = open_session(port)  # blocks until it is connected
        joined = time.monotonic()
        session.close()
    finally:
        listener.join()
        for peer in peers:
            peer.close()
    assert listening_at, "the listener never opened"
    # (the default schedule would join at 3 s, 1.8 s after the listener; generous for a
    # shared machine, where opening the peer itself takes a moment)
    assert joined - listening_at[0] < 1.0
