"""Guards on the bridge's calls into ur_rtde: a call that does not return ends the process.

Some of ur_rtde's calls wait on the controller without a bound the bridge can set: a command
sent while the connection drops reconnects and sends it again from inside the call (so a
servoJ stuck there would reach the controller after it came back, to a target from before it
went away); servoStop and stopScript wait for the controller's acknowledgement for up to
minutes, also when it is gone and its last data still say the script runs (a bridge stopped
with Ctrl-C after its controller died sat in stopScript until it was killed, session 34). The
bridge's thread cannot be freed from such a call, and while it is stuck nothing is published.

A :class:`HangGuard`'s thread watches the stretch between :meth:`HangGuard.enter` and
:meth:`HangGuard.leave`: one that lasts longer than its ``timeout`` is logged and ends the
process at once with the guard's exit status (the stuck thread cannot unwind). The bridge
guards its cycle (:data:`CYCLE_TIMEOUT`, exit :data:`robot_bridge.keeper.EXIT_HUNG`, for the
keeper to start a new bridge) and its closing on exit (:data:`CLOSE_TIMEOUT`, exit 0: it was
asked to stop). The controller's watchdog stops the arm once the process is gone. The
reconnection attempts between cycles are not guarded: their calls have bounds of their own
(seconds: a new control interface uploads its script and waits for it to run).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable

log = logging.getLogger("robot_bridge")

CYCLE_TIMEOUT = 2.0
"""A cycle longer than this is stuck [s] (a cycle takes at most a few milliseconds: a read,
a servoJ or servoStop, a watchdog kick)."""
CLOSE_TIMEOUT = 3.0
"""Closing the controller's connections on exit longer than this is stuck [s]."""


class HangGuard:
    """Watches the stretches between :meth:`enter` and :meth:`leave` from a thread of its own.

    Args:
        what: What is watched, in words (for the log).
        timeout: A stretch longer than this is stuck [s].
        status: The exit status of a stuck process.
        on_stuck: What a stuck stretch does, told how long it has lasted [s] (the default
            logs and exits with ``status`` at once).
        interval: How often the thread looks [s].
    """

    def __init__(
        self,
        what: str,
        timeout: float,
        status: int,
        on_stuck: Callable[[float], None] | None = None,
        interval: float = 0.05,
    ) -> None:
        self.what, self.timeout, self.status = what, timeout, status
        self._on_stuck = on_stuck if on_stuck is not None else self._exit
        self._interval = interval
        self._entered: float | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="hang-guard", daemon=True)
        self._thread.start()

    def enter(self) -> None:
        """A stretch of calls to the controller starts."""
        self._entered = time.monotonic()

    def leave(self) -> None:
        """It is done."""
        self._entered = None

    def close(self) -> None:
        self._done.set()
        self._thread.join()

    def _watch(self) -> None:
        while not self._done.wait(self._interval):
            entered = self._entered
            if entered is None:
                continue
            inside = time.monotonic() - entered
            if inside > self.timeout:
                self._on_stuck(inside)
                self._entered = None  # told once per stuck stretch

    def _exit(self, inside: float) -> None:
        log.critical(
            "%s has been inside a call to the controller for %.1f s (ur_rtde waits on it "
            "without a bound): exiting with status %d; the controller's watchdog stops the arm",
            self.what,
            inside,
            self.status,
        )
        logging.shutdown()
        os._exit(self.status)
