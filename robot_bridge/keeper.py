"""The bridge's keeper: the bridge runs as a child process, started again when it crashes.

ur_rtde can kill the process it runs in: when the controller's connection drops, its control
interface reconnects from its own receive thread (and from inside a call of the bridge's that
was under way: a servoJ, a watchdog kick), and the process dies of SIGSEGV in that
reconnection (against the emulator, in 1 of 17 controller deaths, then 1 of 40; issue 10,
``docs/robot-bridge.md``). Nothing in the bridge's Python can catch that, so ``aapf-bridge``
is this small parent, which owns no connection at all: it starts the bridge, and when the
bridge dies of a signal (SIGALRM included: a call into ur_rtde outlasted its deadline,
:mod:`robot_bridge.hang`) it starts it again after :data:`RESTART_DELAY`, telling it why
(``--restarted-after``), so the new bridge tries to reach the controller every second instead
of exiting when it is away. The controller's watchdog has stopped the arm by then (its period
is 0.1 s by default), and a new bridge servos only fresh commands that start where the arm is.

A bridge that exits with a status (0 after a stop signal, 1 when the controller cannot be
reached at the start, 2 for a bad argument) is not started again: the keeper exits with that
status (an address where nothing answers is found by the bridge's probe at the start: exit
1). Nor is one that crashed more than :data:`MAX_CRASHES` times within :data:`CRASH_WINDOW`.
SIGINT or SIGTERM to the keeper are passed on to the bridge, and the keeper exits once it has;
a keeper killed (SIGKILL) takes the bridge with it (:func:`die_with_keeper`).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable, Sequence

from aapf_service.processes import STOP_TIMEOUT, Stoppable, sleep_unless
from robot_bridge.hang import DEADLINE_SIGNAL

log = logging.getLogger("robot_bridge.keeper")

RESTART_DELAY = 1.0
"""How long after a crash the bridge is started again [s]."""
MAX_CRASHES = 5
CRASH_WINDOW = 60.0
"""More than ``MAX_CRASHES`` crashes within ``CRASH_WINDOW`` [s]: the keeper gives up (exit 1)."""
PR_SET_PDEATHSIG = 1
"""prctl's option: the signal a process gets when its parent dies (Linux)."""
KEPT_FLAG = "--kept"
"""The bridge's (hidden) argument that says a keeper runs it, and the keeper's pid."""
RESTARTED_FLAG = "--restarted-after"
"""The bridge's (hidden) argument that says it was started again, and why."""


def die_with_keeper(keeper_pid: int) -> None:
    """In the bridge: be killed (SIGKILL) when the keeper dies, as if the two were one
    process: ``kill -9`` on ``aapf-bridge`` ends the bridge, and the controller's watchdog
    stops the arm. Linux's ``PR_SET_PDEATHSIG``; a keeper already gone ends the bridge now."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != keeper_pid:
        os._exit(1)


def death_of(returncode: int) -> str:
    """Why a child with this return code died, in words (``""``: it exited with a status)."""
    if returncode == -DEADLINE_SIGNAL:
        return f"signal {-returncode} (SIGALRM: a call into ur_rtde outlasted its deadline)"
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = "an unknown signal"
        return f"signal {-returncode} ({name})"
    return ""


def keep(
    command: Sequence[str],
    stop: Stoppable,
    delay: float = RESTART_DELAY,
    max_crashes: int = MAX_CRASHES,
    window: float = CRASH_WINDOW,
    started: Callable[[subprocess.Popen[bytes]], None] = lambda _child: None,
) -> int:
    """Run ``command`` (the bridge) until it exits with a status or ``stop`` is set, starting
    it again after each crash with ``--restarted-after REASON`` appended; returns the exit
    status to leave with. ``started``: told of each child started (tests)."""
    crashes: deque[float] = deque()
    reason = ""
    while True:
        args = [*command, *((RESTARTED_FLAG, reason) if reason else ())]
        child: subprocess.Popen[bytes] = subprocess.Popen(args)
        started(child)
        returncode = _wait(child, stop)
        death = death_of(returncode)
        if stop.is_set() or not death:
            return returncode if returncode >= 0 else 128 - returncode
        now = time.monotonic()
        crashes.append(now)
        while crashes and crashes[0] < now - window:
            crashes.popleft()
        if len(crashes) > max_crashes:
            log.critical(
                "the bridge died of %s, its %d-th crash within %.0f s: not starting it again",
                death,
                len(crashes),
                window,
            )
            return 1
        log.error(
            "the bridge (pid %d) died of %s: the controller's watchdog stops the arm; "
            "starting the bridge again in %.1f s",
            child.pid,
            death,
            delay,
        )
        reason = death
        if sleep_unless(stop, delay):
            return 0


def _wait(child: subprocess.Popen[bytes], stop: Stoppable) -> int:
    """The child's return code; on ``stop`` it gets SIGINT (as a terminal's Ctrl-C gives
    both), then SIGKILL if it has not exited within ``STOP_TIMEOUT``."""
    while True:
        try:
            return child.wait(timeout=0.05)
        except subprocess.TimeoutExpired:
            if stop.is_set():
                break
    child.send_signal(signal.SIGINT)
    try:
        return child.wait(timeout=STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        log.error("the bridge did not stop within %.0f s: killing it", STOP_TIMEOUT)
        child.kill()
        return child.wait()
