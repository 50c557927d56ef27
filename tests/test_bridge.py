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
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from support import ROOT, endpoint, free_port, running

from aapf_service.protocol import Keys, decode_joint_state, decode_robot_status
from aapf_service.session import ZenohOptions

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


@pytest.fixture()
def emulator(tmp_path: Path) -> Iterator[tuple[str, Path, subprocess.Popen[bytes]]]:
    host = next_host()
    log = tmp_path / "emulator.log"
    with running([str(ROOT / "tests" / "ur_emulator.py"), "--host", host], log) as process:
        wait_for_line(log, "listening")
        yield host, log, process


def test_a_dry_run_publishes_the_controllers_joint_states_at_its_rate_and_never_moves(
    emulator, tmp_path
):
    host, emulator_log, _ = emulator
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
        assert 2.0 * 125 * 0.9 <= len(window) <= 2.0 * 125 * 1.1, len(window)
        last = window[-1][1]
        assert last.position == pytest.approx(START) and last.velocity == pytest.approx((0.0,) * 6)
        seqs = [s.seq for _, s in window]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert any(reply.ok is not None for reply in alive)
    text = bridge_log.read_text()
    assert "robot mode running, safety mode normal" in text
    # never any motion: no input recipe (ur_rtde's control interface sets one up first)
    assert "input recipe" not in emulator_log.read_text()


def test_the_robot_status_reports_a_protective_stop_in_words_and_ready_once_it_is_cleared(
    tmp_path,
):
    """The controller reports a protective stop from 3 s to 5 s after its start: the bridge's
    ``{ns}/robot_status`` goes connecting -> ready -> error (the safety mode in words) ->
    ready, at about 10 Hz, and the joint states never stop."""
    host = next_host()
    emulator_log = tmp_path / "emulator.log"
    emulator_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
    emulator_args += ["--protective-stop", "3.0", "5.0"]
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


def test_without_a_dry_run_the_bridge_refuses_to_start(emulator, tmp_path):
    host, emulator_log, _ = emulator
    log = tmp_path / "bridge.log"
    with running(["-m", "robot_bridge", "--robot-ip", host], log) as bridge:
        assert bridge.wait(timeout=30) == 2
    assert "not built yet" in log.read_text()
    assert "RTDE client connected" not in emulator_log.read_text()


def test_an_address_without_a_controller_is_a_clear_error_and_a_nonzero_exit(tmp_path):
    """Within seconds: exit 1, the reason in the log, and on ``{ns}/robot_status`` first
    ``connecting``, then ``error`` with the same reason."""
    host = next_host()  # nothing listens there
    log = tmp_path / "bridge.log"
    port = free_port()
    keys = Keys("bridge_none")
    with ZenohOptions(listen=(endpoint(port),), ns=keys.ns).open() as session:
        heard: list[object] = []
        lock = threading.Lock()

        def on_status(sample: zenoh.Sample) -> None:
            status = decode_robot_status(str(sample.key_expr), sample.payload.to_bytes())
            with lock:
                heard.append(status)

        session.declare_subscriber(keys.robot_status, on_status)
        args = ["-m", "robot_bridge", "--robot-ip", host, "--dry-run"]
        args += ["--connect", endpoint(port), "--ns", keys.ns]
        started = time.monotonic()
        with running(args, log) as bridge:
            assert bridge.wait(timeout=30) == 1
        elapsed = time.monotonic() - started
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with lock:
                if len(heard) >= 2:
                    break
            time.sleep(0.05)
    assert elapsed < 15.0
    assert f"robot {host}: no RTDE connection" in log.read_text()
    with lock:
        states = [(s.state, s.reason) for s in heard]  # type: ignore[attr-defined]
    assert [state for state, _ in states] == ["connecting", "error"], states
    assert f"robot {host}: no RTDE connection" in states[1][1]


def test_a_controller_that_goes_away_ends_the_bridge_with_an_error(emulator, tmp_path):
    host, _, controller = emulator
    log = tmp_path / "bridge.log"
    args = ["-m", "robot_bridge", "--robot-ip", host, "--dry-run", "--listen"]
    with running([*args, endpoint(free_port())], log) as bridge:
        wait_for_line(log, "dry run")
        time.sleep(0.5)
        os.killpg(controller.pid, signal.SIGKILL)
        assert bridge.wait(timeout=30) == 1
    assert f"lost the RTDE connection to {host}" in log.read_text()
