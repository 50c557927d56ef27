"""The bridge's keeper starts the bridge again when it crashes (ur_rtde can kill its process when
the controller's connection drops mid-call) and never when it exits with a status; a deadline
ends a process whose call does not return, even one that holds the interpreter lock."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support import process_alive

from aapf_service.processes import StopFlag
from robot_bridge.hang import DEADLINE_SIGNAL
from robot_bridge.keeper import RESTARTED_FLAG, death_of, keep

pytestmark = pytest.mark.integration

# A stand-in for the bridge: appends its arguments to a file, then does what the first
# argument says on its first start ("segv", "alarm", "status3", "wait") and exits 0 when
# started again ("always": crashes every time; "alarm-again": a deadline outlasted when started
# again, then exits 0).
CHILD = r"""
import os, signal, sys, time
signal.signal(signal.SIGINT, lambda *_: sys.exit(0))  # (before it says it started)
record, first = sys.argv[1], sys.argv[2]
with open(record, "a") as out:
    out.write(repr(sys.argv[3:]) + "\n")
starts = open(record).read().count("\n")
if first == "alarm-again" and starts == 1:
    os.kill(os.getpid(), signal.SIGSEGV)
if first == "alarm-again" and starts == 2:
    os.kill(os.getpid(), signal.SIGALRM)
if "--restarted-after" in sys.argv and first != "always":
    sys.exit(0)
if first in ("segv", "always"):
    os.kill(os.getpid(), signal.SIGSEGV)
if first == "alarm":
    os.kill(os.getpid(), signal.SIGALRM)
if first == "status3":
    sys.exit(3)
if first == "wait":
    while True:
        time.sleep(0.01)
"""


def child(tmp_path: Path, first: str) -> tuple[list[str], Path]:
    record = tmp_path / "starts.txt"
    return [sys.executable, "-c", CHILD, str(record), first, "--x", "1"], record


def starts(record: Path) -> list[str]:
    return record.read_text().splitlines()


def test_a_bridge_that_dies_of_a_signal_is_started_again_and_told_why(tmp_path):
    command, record = child(tmp_path, "segv")
    assert keep(command, StopFlag(), delay=0.05) == 0
    first, again = starts(record)
    assert first == repr(["--x", "1"])
    assert again == repr(["--x", "1", RESTARTED_FLAG, "signal 11 (SIGSEGV)"])


def test_a_bridge_whose_call_outlasted_its_deadline_is_started_again(tmp_path):
    """SIGALRM (a call into ur_rtde past its deadline, robot_bridge.hang): a crash like any
    other, also for the first bridge (which may have been running for hours)."""
    command, record = child(tmp_path, "alarm")
    assert keep(command, StopFlag(), delay=0.05) == 0
    _, again = starts(record)
    assert "SIGALRM: a call into ur_rtde outlasted its deadline" in again


def test_a_restarted_bridge_whose_call_outlasted_its_deadline_is_started_again(tmp_path):
    command, record = child(tmp_path, "alarm-again")
    assert keep(command, StopFlag(), delay=0.05) == 0
    _, second, third = starts(record)
    assert second.endswith(repr("signal 11 (SIGSEGV)") + "]")
    assert "SIGALRM: a call into ur_rtde outlasted its deadline" in third


def test_a_bridge_that_exits_with_a_status_is_not_started_again(tmp_path):
    command, record = child(tmp_path, "status3")
    assert keep(command, StopFlag(), delay=0.05) == 3
    assert len(starts(record)) == 1


def test_a_bridge_that_keeps_crashing_is_given_up_on(tmp_path):
    command, record = child(tmp_path, "always")
    assert keep(command, StopFlag(), delay=0.01, max_crashes=2, window=60.0) == 1
    assert len(starts(record)) == 3  # the first start and two restarts; the third crash ends it


def test_a_stop_is_passed_to_the_bridge_and_the_keeper_exits_with_its_status(tmp_path):
    command, record = child(tmp_path, "wait")
    stop = StopFlag()
    children: list[subprocess.Popen[bytes]] = []

    def started(process: subprocess.Popen[bytes]) -> None:
        children.append(process)
        deadline = time.monotonic() + 20.0
        while not (record.exists() and record.read_text()) and time.monotonic() < deadline:
            time.sleep(0.01)  # until it runs, its handler in place
        stop.set()  # as if SIGTERM reached the keeper while the bridge runs

    try:
        assert keep(command, stop, delay=0.05, started=started) == 0
    finally:
        for process in children:
            if process.poll() is None:
                process.kill()
                process.wait()
    assert len(starts(record)) == 1
    assert children[0].returncode == 0  # it stopped on the SIGINT the keeper passed on


def test_deaths_are_said_in_words():
    assert death_of(-signal.SIGSEGV) == "signal 11 (SIGSEGV)"
    assert death_of(-signal.SIGKILL) == "signal 9 (SIGKILL)"
    assert "outlasted its deadline" in death_of(-DEADLINE_SIGNAL)
    assert death_of(0) == death_of(1) == ""


# A call that holds the interpreter lock for 5 s (ctypes.PyDLL keeps it), under a deadline of
# 0.3 s: no thread of Python could interrupt it.
HELD = r"""
import ctypes, sys
from robot_bridge.hang import Deadline
with Deadline(float(sys.argv[1])):
    ctypes.PyDLL(None).sleep(int(sys.argv[2]))
print("returned")
"""


def test_a_deadline_ends_a_process_whose_call_holds_the_interpreter_lock():
    started = time.monotonic()
    held = subprocess.run([sys.executable, "-c", HELD, "0.3", "5"], capture_output=True, timeout=30)
    took = time.monotonic() - started
    assert held.returncode == -DEADLINE_SIGNAL and b"returned" not in held.stdout
    assert took < 4.0, took  # the 5 s call did not finish


def test_a_call_within_its_deadline_returns_and_the_timer_is_cancelled():
    # the process lives on past the deadline (3 s against 2): a timer left running would end it
    within = subprocess.run(
        [sys.executable, "-c", HELD + "import time; time.sleep(3.0)\n", "2.0", "0"],
        capture_output=True,
        timeout=30,
    )
    assert within.returncode == 0 and b"returned" in within.stdout, within


# A keeper of a stand-in bridge that follows it (die_with_keeper) and writes its pid.
KEEPER = r"""
import sys
from aapf_service.processes import StopFlag
from robot_bridge.keeper import keep
pid_file = sys.argv[1]
bridge = (
    "import os, sys, time; from robot_bridge.keeper import die_with_keeper; "
    "die_with_keeper(os.getppid()); open(sys.argv[1], 'w').write(str(os.getpid())); "
    "time.sleep(60)"
)
keep([sys.executable, "-c", bridge, pid_file], StopFlag())
"""


def test_a_keeper_killed_takes_its_bridge_with_it(tmp_path):
    pid_file = tmp_path / "bridge.pid"
    keeper = subprocess.Popen([sys.executable, "-c", KEEPER, str(pid_file)])
    bridge = 0
    try:
        deadline = time.monotonic() + 20.0
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.02)
        bridge = int(pid_file.read_text())
        assert process_alive(bridge)
        keeper.kill()
        keeper.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and process_alive(bridge):
            time.sleep(0.02)
        assert not process_alive(bridge)
    finally:
        if keeper.poll() is None:
            keeper.kill()
            keeper.wait()
        if bridge and process_alive(bridge):
            with contextlib.suppress(ProcessLookupError):
                os.kill(bridge, signal.SIGKILL)
