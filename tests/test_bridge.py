"""The UR5 bridge through the real ur_rtde client, against the controller emulator
(``tests/ur_emulator.py``, its own process on a loopback address of its own: ur_rtde's RTDE
port is fixed at 30004)."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import ROOT, accepting, endpoint, free_port, open_session, running
from test_service_integration import GOAL

from aapf_service.client import PlannerClient
from aapf_service.kinematics import RobotModel
from aapf_service.protocol import (
    CommandStop,
    JointCommand,
    JointState,
    Keys,
    RobotStatus,
    decode_joint_state,
    decode_robot_status,
    encode_joint_command,
)
from aapf_service.session import ZenohOptions
from robot_bridge.command_stop import PlannedStop
from robot_bridge.hang import CLOSE_TIMEOUT

pytestmark = pytest.mark.integration  # processes and Zenoh in real time: run alone

# ur_rtde is installed by make test ('.[dev,ur]'): its absence is a failure here, never a skip
import rtde_receive  # noqa: E402, F401

START = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
_hosts = itertools.count(20 + os.getpid() % 200)


def next_host() -> str:
    """A loopback address of this test's own (127.0.0.20 and up)."""
    return f"127.0.0.{next(_hosts) % 230 + 20}"


def wait_for_line(log: Path, text: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and text in log.read_text():
            return
        time.sleep(0.05)
    raise AssertionError(f"{text!r} never appeared in {log}")


def assert_published_at(
    window: list[tuple[float, JointState]], rate: float, seconds: float
) -> None:
    """The joint states of ``window`` (``seconds`` of listening) come at ``rate`` [Hz], one a
    cycle, in order. The rate is the median spacing of the bridge's own stamps (within 10 %):
    this machine pauses busy processes now and then (some 0.5 s lost in 2 s was seen under load,
    with three processes sharing two cores at 500 Hz), a pause drops those cycles rather than
    bursting them (absolute deadlines), and a few samples can be lost behind one (a gap of 4
    sequence numbers seen); so the count need only be 60 % of the nominal, and 99 % of the
    sequence numbers between the first and the last heard."""
    assert seconds * rate * 0.6 <= len(window) <= seconds * rate * 1.1, len(window)
    stamps = np.array([state.stamp for _, state in window])
    spacing = float(np.median(np.diff(stamps)))
    assert spacing == pytest.approx(1.0 / rate, rel=0.1), spacing
    seqs = [state.seq for _, state in window]
    assert all(b > a for a, b in itertools.pairwise(seqs)), "out of order"
    assert len(seqs) >= 0.99 * (seqs[-1] - seqs[0] + 1), (len(seqs), seqs[0], seqs[-1])


@contextmanager
def controller_emulator(
    tmp_path: Path, major: int = 3
) -> Iterator[tuple[str, Path, subprocess.Popen[bytes]]]:
    """The emulator on a loopback address of its own, as a controller of PolyScope ``major``
    (3: a CB3 at 125 Hz; 5: an e-series at 500 Hz)."""
    host = next_host()
    log = tmp_path / "emulator.log"
    args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host, "--major", str(major)]
    with running(args, log) as process:
        wait_for_line(log, "listening")
        yield host, log, process


@pytest.fixture()
def emulator(tmp_path: Path) -> Iterator[tuple[str, Path, subprocess.Popen[bytes]]]:
    """A CB3's controller."""
    with controller_emulator(tmp_path) as running_emulator:
        yield running_emulator


@pytest.fixture()
def e_series_emulator(tmp_path: Path) -> Iterator[tuple[str, Path, subprocess.Popen[bytes]]]:
    """An e-series' controller (500 Hz)."""
    with controller_emulator(tmp_path, major=5) as running_emulator:
        yield running_emulator


@pytest.mark.parametrize(
    ("major", "rate", "given"),
    [
        (3, 125.0, True),
        (5, 500.0, True),
        (5, 125.0, True),
        (3, 125.0, False),
        (5, 500.0, False),
    ],
    ids=["cb3-125hz", "e-series-500hz", "e-series-125hz", "cb3-asked", "e-series-asked"],
)
def test_a_dry_run_publishes_the_controllers_joint_states_at_its_rate_and_never_moves(
    tmp_path, major, rate, given
):
    """At the rate given (checked against the controller's: an e-series may run slower than
    its 500 Hz), or, without ``--rate``, at the rate of the controller's software version
    (PolyScope 3: 125 Hz, 5: 500 Hz, asked of its dashboard server)."""
    host = next_host()
    emulator_log = tmp_path / "emulator.log"
    with running(
        [str(ROOT / "tests" / "ur_emulator.py"), "--host", host, "--major", str(major)],
        emulator_log,
    ):
        wait_for_line(emulator_log, "listening")
        _dry_run_at(host, emulator_log, tmp_path, major, rate, given)


def _dry_run_at(
    host: str, emulator_log: Path, tmp_path: Path, major: int, rate: float, given: bool
) -> None:
    port = free_port()
    keys = Keys("bridge_dry")
    with ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session:
        received: list[tuple[float, object]] = []
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            state = decode_joint_state(str(sample.key_expr), sample.payload.to_bytes())
            with lock:
                received.append((time.monotonic(), state))

        session.declare_subscriber(keys.joint_states, on_state)
        args = ["-m", "robot_bridge", "--robot-ip", host, "--dry-run"]
        args += ["--rate", f"{rate:g}"] if given else []
        args += ["--connect", endpoint(port), "--ns", keys.ns]
        bridge_log = tmp_path / "bridge.log"
        with running(args, bridge_log) as bridge:
            wait_for_line(bridge_log, "dry run")
            time.sleep(1.0)
            with lock:
                first = len(received)
            time.sleep(2.0)
            with lock:
                window = received[first:]
            alive = list(session.liveliness().get(keys.alive_robot, timeout=5.0))
            assert bridge.poll() is None, bridge_log.read_text()
        assert_published_at(window, rate, 2.0)
        last = window[-1][1]
        assert last.position == pytest.approx(START) and last.velocity == pytest.approx((0.0,) * 6)
        assert any(reply.ok is not None for reply in alive)
    text = bridge_log.read_text()
    assert "robot mode running, safety mode normal" in text
    assert f"controller {host} runs PolyScope {major}." in text
    if given:
        controller = 125 if major == 3 else 500
        assert f"at {controller} Hz; the bridge at the given {rate:.0f} Hz" in text, text
    else:
        assert f": {rate:.0f} Hz" in text
    # never any motion: no input recipe (ur_rtde's control interface sets one up first)
    assert "input recipe" not in emulator_log.read_text()


def test_the_robot_status_reports_a_protective_stop_in_words_and_ready_once_it_is_cleared(
    tmp_path,
):
    """The controller reports a protective stop from 3 s to 5 s after the bridge connected: its
    ``{ns}/robot_status`` goes connecting -> ready -> error (the safety mode in words) ->
    ready, at about 10 Hz, and the joint states never stop."""
    host = next_host()
    emulator_log = tmp_path / "emulator.log"
    emulator_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
    # counted from the bridge's connection: from the emulator's start, a bridge that took 3 s
    # to start (a fresh environment's first imports) saw the stop before it saw ready
    emulator_args += ["--protective-stop", "3.0", "5.0", "--after-connect"]
    port = free_port()
    keys = Keys("bridge_stop")
    with (
        running(emulator_args, emulator_log),
        ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session,
    ):
        wait_for_line(emulator_log, "listening")
        statuses: list[tuple[float, object]] = []
        states: list[float] = []
        lock = threading.Lock()

        def on_status(sample: zenoh.Sample) -> None:
            status = decode_robot_status(str(sample.key_expr), sample.payload.to_bytes())
            with lock:
                statuses.append((time.monotonic(), status))

        def on_state(sample: zenoh.Sample) -> None:
            with lock:
                states.append(time.monotonic())

        session.declare_subscriber(keys.robot_status, on_status)
        session.declare_subscriber(keys.joint_states, on_state)
        args = ["-m", "robot_bridge", "--robot-ip", host, "--dry-run"]
        args += ["--connect", endpoint(port), "--ns", keys.ns]
        bridge_log = tmp_path / "bridge.log"
        with running(args, bridge_log) as bridge:
            deadline = time.monotonic() + 30.0
            seen: list[str] = []
            while time.monotonic() < deadline:
                with lock:
                    seen = [s.state for _, s in statuses]  # type: ignore[attr-defined]
                if "error" in seen and seen[-1] == "ready" and seen.index("error") > 0:
                    break
                time.sleep(0.1)
            assert bridge.poll() is None, bridge_log.read_text()
    with lock:
        history = list(statuses)
        state_times = list(states)
    names = [s.state for _, s in history]  # type: ignore[attr-defined]
    assert names[:2] == ["connecting", "ready"], names[:3]
    errors = [s for _, s in history if s.state == "error"]  # type: ignore[attr-defined]
    assert errors, names
    assert all("protective stop" in s.reason and s.safety_mode == "protective stop" for s in errors)
    assert names[-1] == "ready"
    # the error lasted about the emulator's 2 s window, reported at about 10 Hz
    times = [t for t, s in history if s.state == "error"]  # type: ignore[attr-defined]
    assert 1.5 <= times[-1] - times[0] <= 2.5, times[-1] - times[0]
    assert len(errors) >= 12, len(errors)
    assert all(s.dry_run and s.refused == 0 for _, s in history)  # type: ignore[attr-defined]
    # and the joint states went on throughout (no gap of more than 0.1 s)
    inside = [t for t in state_times if times[0] <= t <= times[-1]]
    assert inside and max(b - a for a, b in itertools.pairwise(inside)) < 0.1
    assert "robot status: error: the controller stopped the arm: protective stop" in (
        bridge_log.read_text()
    )


class Listener:
    """The bridge's joint states and statuses, heard by the test."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.states: list[tuple[float, JointState]] = []
        self.statuses: list[RobotStatus] = []
        self._seen = 0

        def on_state(sample: zenoh.Sample) -> None:
            state = decode_joint_state(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.states.append((time.monotonic(), state))

        def on_status(sample: zenoh.Sample) -> None:
            status = decode_robot_status(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.statuses.append(status)

        self._subscribers = [
            session.declare_subscriber(keys.joint_states, on_state),
            session.declare_subscriber(keys.robot_status, on_status),
        ]

    def wait_for(self, state: str, timeout: float = 20.0, reason: str = "") -> RobotStatus:
        """The first status in ``state`` (with ``reason`` in its reason) heard since the last
        one this returned."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for k in range(self._seen, len(self.statuses)):
                    status = self.statuses[k]
                    if status.state == state and reason in status.reason:
                        self._seen = k + 1
                        return self.statuses[k]
            time.sleep(0.01)
        with self.lock:
            raise AssertionError(f"never {state}: {[s.state for s in self.statuses][-10:]}")

    @property
    def position(self) -> np.ndarray:
        """The newest measured position (waiting for the first: the status may come first)."""
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            with self.lock:
                if self.states:
                    return np.array(self.states[-1][1].position)
            time.sleep(0.01)
        raise AssertionError("no joint state from the bridge")


LIMITS = ((1.0,) * 6, (2.0,) * 6, (15.0,) * 6)
"""The planner's default limits [rad/s, rad/s^2, rad/s^3]: those of the stops in a stream."""


def stream(
    session: zenoh.Session, keys: Keys, start: np.ndarray, duration: float, stops: bool = True
) -> JointCommand:
    """Commands at 125 Hz for ``duration`` [s]: the base joint from ``start`` speeding up to
    0.5 rad/s over 0.5 s, then at that speed (a stream cut mid-motion), each with its stop
    as the planner sends it (``stops``). Returns the last."""
    publisher = session.declare_publisher(keys.joint_command)
    t0 = time.monotonic()
    seq = 0
    command = None
    try:
        while (t := time.monotonic() - t0) < duration:
            speed = 0.5 * min(t / 0.5, 1.0)
            offset = 0.5 * t * t / 2.0 if t < 0.5 else 0.0625 + 0.5 * (t - 0.5)
            position = tuple(start + np.array([offset, 0.0, 0.0, 0.0, 0.0, 0.0]))
            velocity = (speed, 0.0, 0.0, 0.0, 0.0, 0.0)
            acceleration = (1.0 if t < 0.5 else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            seq += 1
            stop = CommandStop(position, velocity, acceleration, 0.0, *LIMITS) if stops else None
            command = JointCommand(
                time.monotonic(), seq, -1, position, velocity, acceleration, stop, 0.008
            )
            publisher.put(encode_joint_command(command))
            time.sleep(0.008 - (time.monotonic() - t0) % 0.008)
    finally:
        publisher.undeclare()
    assert command is not None
    return command


def start_bridge(
    host: str, port: int, keys: Keys, log: Path, rate: float = 125.0, extra: list[str] | None = None
) -> AbstractContextManager[subprocess.Popen[bytes]]:
    args = ["-m", "robot_bridge", "--robot-ip", host, "--connect", endpoint(port)]
    return running([*args, "--ns", keys.ns, "--rate", f"{rate:g}", *(extra or [])], log)


@contextmanager
def servo_cell(
    host: str, tmp_path: Path, ns: str
) -> Iterator[tuple[zenoh.Session, Keys, Listener, subprocess.Popen[bytes], Path]]:
    """A session listening, the bridge with motion connected to it and ready: the session,
    the keys, what the test hears, the bridge process and its log. All stopped on leaving."""
    port = free_port()
    keys = Keys(ns)
    bridge_log = tmp_path / "bridge.log"
    with ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session:
        heard = Listener(session, keys)
        with start_bridge(host, port, keys, bridge_log) as bridge:
            heard.wait_for("ready")
            yield session, keys, heard, bridge, bridge_log


@pytest.mark.parametrize("stops", [True, False], ids=["with-stops", "without-stops"])
def test_a_command_stream_is_servoed_and_a_stream_cut_mid_motion_ends_at_rest(
    emulator, tmp_path, stops
):
    """Without ``--dry-run`` the bridge uploads ur_rtde's control script (the emulator plays
    its part), turns the controller's watchdog on and goes ready; a command stream that starts
    at the arm is servoed (the arm follows it). Cut while the arm moves at 0.5 rad/s: with the
    planner's stops in the commands, the arm goes on along the last one's stop (servoJ, no
    servoStop) and comes to rest at its end; without them, the bridge holds the last command
    until it is stale (0.1 s) and sends servoStop. Stopping, then ready; no error."""
    host, emulator_log, _ = emulator
    with servo_cell(host, tmp_path, "bridge_servo") as (session, keys, heard, bridge, bridge_log):
        assert "watchdog set: 10 Hz" in emulator_log.read_text()
        start = heard.position
        last = stream(session, keys, start, 1.5, stops)
        moving = heard.position
        stopping = heard.wait_for("stopping", timeout=5.0)
        ready = heard.wait_for("ready", timeout=5.0)
        time.sleep(0.2)
        rest = heard.position
        text = emulator_log.read_text()  # before the bridge's own stop on leaving
        with heard.lock:
            states = [s.state for s in heard.statuses]
            speeds = [abs(s.velocity[0]) for _, s in heard.states]
        assert bridge.poll() is None, bridge_log.read_text()
    assert "servoJ started" in text
    # the arm followed the stream: at the cut it was within a period or two of the command
    assert abs(moving[0] - last.position[0]) < 0.03, (moving[0], last.position[0])
    assert np.allclose(moving[1:], start[1:], atol=1e-9)
    assert "servoing" in states and "error" not in states, states
    assert speeds[-1] == 0.0  # at rest
    assert "no fresh command" in stopping.reason and "at rest after" in ready.reason
    if stops:
        assert "following the planner's stop" in stopping.reason
        assert "servoStop" not in text  # the verified stop, not the controller's
        assert last.stop is not None
        end = PlannedStop(last.stop).at(10.0).position
        assert rest == pytest.approx(end, abs=2e-3)
        assert end[0] - last.position[0] > 0.05  # it did go on past the last command
    else:
        assert "servoStop" in text
        assert rest[0] == pytest.approx(last.position[0], abs=2e-3)


def test_a_bridge_killed_mid_motion_is_stopped_by_the_controllers_watchdog(emulator, tmp_path):
    """The bridge process dies (SIGKILL) while the arm moves: nothing kicks the controller's
    watchdog any more, the control script stops within its period (0.1 s at 10 Hz) and the
    arm decelerates to rest."""
    host, emulator_log, _ = emulator
    with servo_cell(host, tmp_path, "bridge_kill") as (session, keys, heard, bridge, _):
        publisher = threading.Thread(
            target=stream, args=(session, keys, heard.position, 3.0), daemon=True
        )
        publisher.start()
        heard.wait_for("servoing", timeout=5.0)
        time.sleep(0.8)
        bridge.kill()
        bridge.wait(timeout=10)
        killed = time.monotonic()
        wait_for_line(emulator_log, "watchdog expired", timeout=5.0)
        expired_after = time.monotonic() - killed
        wait_for_line(emulator_log, "arm at rest", timeout=5.0)
        publisher.join()
    text = emulator_log.read_text()
    assert "servoJ started" in text and "servoStop" not in text  # the watchdog, no one else
    assert text.index("watchdog expired") < text.index("arm at rest")
    assert expired_after < 1.0, expired_after


def test_a_first_command_away_from_the_arm_is_never_servoed(emulator, tmp_path):
    """Commands that start 0.05 rad from the measured position (the planner thinks the arm is
    elsewhere) are refused and counted; the arm never moves; the status says why."""
    host, emulator_log, _ = emulator
    with servo_cell(host, tmp_path, "bridge_far") as (session, keys, heard, bridge, bridge_log):
        away = heard.position + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
        stream(session, keys, away, 0.5)
        time.sleep(0.3)
        assert bridge.poll() is None, bridge_log.read_text()
        with heard.lock:
            last = heard.statuses[-1]
            positions = [s.position for _, s in heard.states]
    assert last.state == "ready" and last.refused > 0, last
    assert "starts" in last.reason and "from the measured position" in last.reason
    assert all(p == pytest.approx(START) for p in positions)
    assert "servoJ started" not in emulator_log.read_text()


def test_a_command_that_jumps_mid_motion_is_a_servo_stop_and_never_reached(emulator, tmp_path):
    """A stream at 0.5 rad/s, then a command 0.5 rad further on (60 times what 1 rad/s
    allows in a period, more than any gap within the 0.1 s timeout could allow): ``stopping``
    naming the jump, servoStop on the controller (the arm decelerates, it does not follow the
    command's stop), at rest short of the jump's target, ``ready``; the jumped commands that
    keep coming are refused, never servoed to."""
    host, emulator_log, _ = emulator
    with servo_cell(host, tmp_path, "bridge_jump") as (session, keys, heard, bridge, bridge_log):
        last = stream(session, keys, heard.position, 1.0)
        target = np.array(last.position) + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
        publisher = session.declare_publisher(keys.joint_command)
        try:
            for k in range(40):  # 0.32 s of the jumped command, fresh all along
                jumped = JointCommand(
                    time.monotonic(),
                    last.seq + 1 + k,
                    -1,
                    tuple(target),
                    (0.0,) * 6,
                    (0.0,) * 6,
                    None,
                    0.008,
                )
                publisher.put(encode_joint_command(jumped))
                time.sleep(0.008)
        finally:
            publisher.undeclare()
        stopping = heard.wait_for("stopping", timeout=5.0, reason="jumps joint 0")
        ready = heard.wait_for("ready", timeout=10.0)
        time.sleep(0.2)
        rest = heard.position
        assert bridge.poll() is None, bridge_log.read_text()
        text = emulator_log.read_text()
    assert "servoStop" in text
    assert rest[0] < target[0] - 0.1, (rest[0], target[0])  # decelerated, never got there
    assert ready.refused >= 1, ready
    assert "rad/s" in stopping.reason


def a_bridge_that_exits(
    args: list[str], ns: str, log: Path, enough: Callable[[list[RobotStatus]], bool]
) -> tuple[float, list[RobotStatus]]:
    """Run ``python -m robot_bridge args...`` on a Zenoh session of the test's own, which must
    exit 1 (within 30 s); its seconds to exit, and the statuses heard on
    ``{ns}/robot_status`` once ``enough`` of them (or 5 s after the exit)."""
    port = free_port()
    keys = Keys(ns)
    with ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session:
        heard: list[RobotStatus] = []
        lock = threading.Lock()

        def on_status(sample: zenoh.Sample) -> None:
            status = decode_robot_status(str(sample.key_expr), sample.payload.to_bytes())
            with lock:
                heard.append(status)

        session.declare_subscriber(keys.robot_status, on_status)
        started = time.monotonic()
        command = ["-m", "robot_bridge", *args, "--connect", endpoint(port), "--ns", keys.ns]
        with running(command, log) as bridge:
            assert bridge.wait(timeout=30) == 1, log.read_text()
        elapsed = time.monotonic() - started
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with lock:
                if enough(heard):
                    break
            time.sleep(0.05)
        with lock:
            return elapsed, list(heard)


@pytest.mark.parametrize(
    ("rate", "reason"),
    [("125", "no RTDE connection on port 30004"), ("auto", "no dashboard server on port 29999")],
    ids=["rate-given", "rate-asked"],
)
def test_an_address_without_a_controller_is_a_clear_error_and_a_nonzero_exit(
    tmp_path, rate, reason
):
    """Within seconds: exit 1, the reason in the log, and on ``{ns}/robot_status`` first
    ``connecting``, then ``error`` with the same reason (with the rate to be asked of the
    controller, its dashboard fails first; with a rate given, the RTDE server, asked with a
    socket of the bridge's own before ur_rtde's interfaces)."""
    host = next_host()  # nothing listens there
    log = tmp_path / "bridge.log"
    args = ["--robot-ip", host, "--dry-run", "--rate", rate]
    elapsed, heard = a_bridge_that_exits(args, "bridge_none", log, lambda h: len(h) >= 2)
    assert elapsed < 15.0
    assert f"robot {host}: {reason}" in log.read_text()
    states = [(s.state, s.reason) for s in heard]
    assert [state for state, _ in states] == ["connecting", "error"], states
    assert f"robot {host}: {reason}" in states[1][1]


@pytest.mark.parametrize("motion", [False, True], ids=["dry-run", "with-motion"])
def test_an_address_that_accepts_connections_and_never_answers_is_an_error_within_seconds(
    tmp_path, motion
):
    """Something at the address accepts connections on the controller's ports and sends
    nothing (ur_rtde's interfaces would wait for its answer forever, holding Python's
    interpreter lock, so that no thread of the bridge could even look): exit 1 within seconds,
    ``error`` on ``{ns}/robot_status`` saying nothing answered."""
    host = next_host()
    log = tmp_path / "bridge.log"
    args = ["--robot-ip", host, "--rate", "125", *([] if motion else ["--dry-run"])]
    with accepting(host, (29999, 30002, 30003, 30004), lambda _connection: None):
        elapsed, heard = a_bridge_that_exits(args, "bridge_silent", log, lambda h: len(h) >= 2)
    assert elapsed < 20.0, elapsed
    states = [(s.state, s.reason) for s in heard]
    assert [state for state, _ in states] == ["connecting", "error"], states
    assert "no answer on port 30004 within 5 s" in states[1][1], states


def test_a_rate_faster_than_the_controllers_is_a_clear_error_and_a_nonzero_exit(tmp_path):
    """``--rate 500`` for a CB3 (PolyScope 3, 125 Hz): exit 1 within seconds, naming both
    rates, ``error`` on ``{ns}/robot_status``, and no RTDE session was ever set up."""
    log = tmp_path / "bridge.log"
    with controller_emulator(tmp_path, major=3) as (host, emulator_log, _):
        elapsed, heard = a_bridge_that_exits(
            ["--robot-ip", host, "--rate", "500"],
            "bridge_rate",
            log,
            lambda h: any(s.state == "error" for s in h),
        )
    assert elapsed < 15.0
    reason = "--rate 500 is faster than the controller, which runs PolyScope 3."
    assert reason in log.read_text() and "at 125 Hz: give --rate 125" in log.read_text()
    errors = [s.reason for s in heard if s.state == "error"]
    assert errors and reason in errors[0], [(s.state, s.reason) for s in heard]
    assert "RTDE client connected" not in emulator_log.read_text()  # no RTDE session


def test_a_controller_that_goes_away_and_comes_back_is_reconnected_without_motion(
    emulator, tmp_path
):
    """The controller dies under a running bridge: ``error`` (no connection), no joint
    states, the bridge keeps running and tries again; the controller comes back on its
    address: the bridge reconnects, goes ``ready`` without moving the arm, and a stream that
    starts at the arm is servoed again (a new control script, its watchdog set)."""
    host, _, controller = emulator
    with servo_cell(host, tmp_path, "bridge_back") as (session, keys, heard, bridge, bridge_log):
        heard.position  # noqa: B018 (states flow)
        os.killpg(controller.pid, signal.SIGKILL)
        # A call under way when it dies can fail first as a refusal ("Timeout connecting to
        # UR dashboard server", seen under load); the next cycles find the connection down.
        heard.wait_for("error", timeout=10.0, reason="no connection")
        time.sleep(1.5)
        with heard.lock:
            silent_from = len(heard.states)
        time.sleep(0.5)
        with heard.lock:
            assert len(heard.states) == silent_from  # no joint states while away
        assert bridge.poll() is None, bridge_log.read_text()
        again_log = tmp_path / "emulator-again.log"
        again_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
        with running(again_args, again_log):
            back = heard.wait_for("ready", timeout=30.0)
            assert "no connection" not in back.reason or "at rest" in back.reason
            time.sleep(0.5)
            with heard.lock:
                assert len(heard.states) > silent_from + 20  # joint states again
            assert "servoJ started" not in again_log.read_text()  # nothing moved
            last = stream(session, keys, heard.position, 0.6)
            heard.wait_for("servoing", timeout=5.0)
            text = again_log.read_text()
            moved = heard.position
        assert bridge.poll() is None, bridge_log.read_text()
    log = bridge_log.read_text()
    assert f"lost the RTDE connection to {host} (no connection" in log
    assert f"reconnected to {host}" in log
    assert "control script running" in text and "watchdog set" in text
    assert "servoJ started" in text
    assert moved[0] - START[0] > 0.01 and abs(moved[0] - last.position[0]) < 0.05


def test_a_bridge_stopped_while_its_controller_is_away_exits_within_seconds(emulator, tmp_path):
    """Stopping a bridge whose controller died (Ctrl-C at the cell) ends it within seconds,
    with status 0: nothing is sent over the lost connection (ur_rtde's stopScript would wait
    minutes for a controller that is gone), and the closing is bounded."""
    host, _, controller = emulator
    with servo_cell(host, tmp_path, "bridge_gone") as (_, _, heard, bridge, bridge_log):
        os.killpg(controller.pid, signal.SIGKILL)
        heard.wait_for("error", timeout=30.0, reason="no connection")
        asked = time.monotonic()
        os.killpg(bridge.pid, signal.SIGINT)
        assert bridge.wait(timeout=30.0) == 0, bridge_log.read_text()
        took = time.monotonic() - asked
    assert took < CLOSE_TIMEOUT + 3.0, (took, bridge_log.read_text())


def bridge_child(keeper: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
    """The pid of the bridge its keeper runs (the keeper's one child)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:  # a process that ended meanwhile
                continue
            if int(fields[1]) == keeper.pid:
                return int(stat.parent.name)
        time.sleep(0.05)
    raise AssertionError(f"the keeper {keeper.pid} runs no bridge")


def test_a_bridge_that_crashes_is_started_again_by_its_keeper_and_reconnects_without_motion(
    emulator, tmp_path
):
    """ur_rtde can kill the bridge's process (SIGSEGV, when the controller's connection drops
    during a call): ``aapf-bridge`` is a keeper that starts the bridge again. A crash with the
    controller there: ``connecting``, then ``ready`` with the arm not moved. A crash as the
    controller dies: the new bridge says ``error`` (no connection since its restart) and
    keeps trying, instead of exiting as at a first start; the controller back, ``ready``
    without motion, and a fresh stream is servoed."""
    host, emulator_log, controller = emulator
    with servo_cell(host, tmp_path, "bridge_kept") as (session, keys, heard, bridge, bridge_log):
        start = heard.position
        first = bridge_child(bridge)
        os.kill(first, signal.SIGSEGV)
        heard.wait_for("connecting", timeout=30.0)
        heard.wait_for("ready", timeout=30.0)
        second = bridge_child(bridge)
        assert second != first
        assert "servoJ started" not in emulator_log.read_text()
        assert np.allclose(heard.position, start, atol=1e-9)
        # the controller dies and takes the bridge with it
        os.killpg(controller.pid, signal.SIGKILL)
        os.kill(second, signal.SIGSEGV)
        away = heard.wait_for("error", timeout=30.0, reason="since the bridge's restart")
        assert "signal 11 (SIGSEGV)" in away.reason
        time.sleep(1.5)  # it keeps trying, and keeps running
        assert bridge.poll() is None, bridge_log.read_text()
        again_log = tmp_path / "emulator-again.log"
        again_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
        with running(again_args, again_log):
            heard.wait_for("ready", timeout=30.0)
            assert "servoJ started" not in again_log.read_text()  # nothing moved
            last = stream(session, keys, heard.position, 0.6)
            heard.wait_for("servoing", timeout=5.0)
            moved = heard.position
            text = again_log.read_text()
        assert bridge.poll() is None, bridge_log.read_text()
    log = bridge_log.read_text()
    assert log.count("died of signal 11 (SIGSEGV)") == 2, log
    assert f"reconnected to {host}" in log
    assert "control script running" in text and "watchdog set" in text
    assert moved[0] - START[0] > 0.01 and abs(moved[0] - last.position[0]) < 0.05


def test_a_protective_stop_mid_motion_is_an_error_and_the_goal_completes_after_it_clears(
    tmp_path,
):
    """The controller protective-stops the arm 1 s into the planner's motion, for 1.5 s (and
    stops the control script, as a real one does): the bridge reports the error in words and
    sends nothing; once it clears, servoing resumes from where the arm stopped (the script
    uploaded again, its watchdog set), and the goal converges."""
    host = next_host()
    emulator_log = tmp_path / "emulator.log"
    emulator_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
    emulator_args += ["--protective-stop", "1.0", "2.5", "--after-servo"]
    port = free_port()
    keys = Keys("ur5")
    planner_args = ["-m", "aapf_service", "--listen", endpoint(port), "--log-level", "INFO"]
    with (
        running(emulator_args, emulator_log),
        running(planner_args, tmp_path / "planner.log"),
        open_session(port) as session,
    ):
        wait_for_line(emulator_log, "listening")
        heard = Listener(session, keys)
        client = PlannerClient(session, keys)
        with start_bridge(host, port, keys, tmp_path / "bridge.log") as bridge:
            heard.wait_for("ready", timeout=30.0)
            assert client.deliver_goal(GOAL) is not None, client.last_status
            stopped = heard.wait_for("error", timeout=30.0)
            resumed = heard.wait_for("servoing", timeout=30.0)
            with heard.lock:
                # the error's statuses up to servoing again: a servoJ that reached the
                # controller just after it stopped (before its data said so) may be reported
                # refused for a cycle, then the protective stop is named
                during = heard.statuses[
                    heard.statuses.index(stopped) : heard.statuses.index(resumed)
                ]
            status = client.wait_for(
                lambda s: (
                    s["state"] in ("converged", "stalled", "fault") and s.get("goal_id") == GOAL.id
                ),
                90.0,
            )
            assert status is not None and status["state"] == "converged", status
            time.sleep(0.5)
            measured = heard.position
            assert bridge.poll() is None
    assert all(s.state != "servoing" for s in during)
    assert any(
        "protective stop" in s.reason and s.safety_mode == "protective stop" for s in during
    ), [s.reason for s in during]
    text = emulator_log.read_text()
    assert "protective stop: control script stopped" in text
    assert text.count("control script received") == 2  # uploaded again after the stop
    grasp = RobotModel().configuration(tuple(measured)).grasp_position
    assert np.linalg.norm(grasp - np.array(GOAL.position)) < 0.015, grasp


@pytest.mark.parametrize("rate", [125.0, 500.0], ids=["cb3-125hz", "e-series-500hz"])
def test_the_planner_drives_the_emulated_ur5_through_the_bridge_to_a_goal(tmp_path, rate):
    """The whole real-robot chain on one machine: the planner process, the bridge (servoJ
    through ur_rtde) and the controller emulator, at a CB3's 125 Hz and an e-series' 500 Hz
    (planner and bridge at the controller's rate). A free-space goal converges on the arm's
    measured joint states, and the bridge never leaves servoing for an error on the way.

    At 500 Hz the bridge's command timeout and the controller's watchdog are 0.3 s here, not
    their 0.1 s defaults: on this 2-core machine the planner (a core at 500 Hz), the bridge,
    the emulated controller and this test stall each other for 0.1 s at times (session 21:
    2-3 runs in 10 of this test alone ended in the watchdog or the command timeout, with the
    goal solver idle-scheduled and the start-up heaps frozen). What the timeouts do is tested
    on their own (the stale stream, the killed bridge); this tests the chain at the rate.
    (Until session 33 the 500 Hz run had a CB3's emulator, stepping every 8 ms: the bridge now
    refuses a rate faster than its controller's.)"""
    with controller_emulator(tmp_path, major=3 if rate == 125.0 else 5) as emulator:
        _drive_to_the_goal(emulator, tmp_path, rate)


def _drive_to_the_goal(
    emulator: tuple[str, Path, subprocess.Popen[bytes]], tmp_path: Path, rate: float
) -> None:
    host, emulator_log, _ = emulator
    port = free_port()
    keys = Keys("ur5")
    planner_args = ["-m", "aapf_service", "--listen", endpoint(port), "--log-level", "INFO"]
    planner_args += ["--rate", f"{rate:g}"]
    slack = ["--command-timeout", "0.3", "--watchdog-frequency", "4"] if rate > 125.0 else []
    with running(planner_args, tmp_path / "planner.log"), open_session(port) as session:
        heard = Listener(session, keys)
        client = PlannerClient(session, keys)
        bridge_log = tmp_path / "bridge.log"
        with start_bridge(host, port, keys, bridge_log, rate, slack) as bridge:
            heard.wait_for("ready", timeout=30.0)
            assert client.deliver_goal(GOAL) is not None, client.last_status
            status = client.wait_for(
                lambda s: (
                    s["state"] in ("converged", "stalled", "fault") and s.get("goal_id") == GOAL.id
                ),
                90.0,
            )
            assert status is not None, client.last_status
            assert status["state"] == "converged", status
            time.sleep(0.5)
            measured = heard.position
            assert bridge.poll() is None
            with heard.lock:
                states = [s.state for s in heard.statuses]
    assert "servoing" in states and "error" not in states, states
    # the controller's own measurement puts the grasp point at the goal
    grasp = RobotModel().configuration(tuple(measured)).grasp_position
    assert np.linalg.norm(grasp - np.array(GOAL.position)) < 0.015, grasp
    assert "servoJ started" in emulator_log.read_text()
    assert "paced by deadlines" in bridge_log.read_text()


def test_paced_by_ur_rtdes_wait_period_the_bridge_keeps_an_e_series_rate(
    e_series_emulator, tmp_path
):
    """``--pacing rtde``: the cycle runs on ur_rtde's initPeriod/waitPeriod of the control
    interface, and the joint states still come at the controller's 500 Hz, one a cycle
    (:func:`assert_published_at`). (Not the default: docs/robot-bridge.md.)"""
    host, _, _ = e_series_emulator
    port = free_port()
    keys = Keys("bridge_pacing")
    with ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session:
        heard = Listener(session, keys)
        bridge_log = tmp_path / "bridge.log"
        with start_bridge(host, port, keys, bridge_log, 500.0, ["--pacing", "rtde"]) as bridge:
            heard.wait_for("ready", timeout=30.0)
            time.sleep(0.5)
            with heard.lock:
                first = len(heard.states)
            time.sleep(2.0)
            with heard.lock:
                window = list(heard.states[first:])
            assert bridge.poll() is None, bridge_log.read_text()
    assert_published_at(window, 500.0, 2.0)
    assert "paced by ur_rtde's initPeriod/waitPeriod" in bridge_log.read_text()


def test_a_pacing_the_bridge_does_not_have_is_a_clear_error():
    from aapf_service.errors import ConfigError
    from robot_bridge.__main__ import BridgeConfig

    with pytest.raises(ConfigError, match="pacing"):
        BridgeConfig(robot="127.0.0.1", pacing="busy-wait")
