"""How the project's processes run: their log setup and stop signals, child processes that
are always stopped, and free loopback ports (demo and tests)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Protocol

import zenoh

from aapf_service.errors import AapfError

STOP_TIMEOUT = 10.0
"""How long a process gets to exit after SIGINT before it is killed [s]."""
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def add_log_argument(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` on a process's command line."""
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING"))


def configure_logging(args: argparse.Namespace) -> None:
    """Log at ``args.log_level`` (see :func:`add_log_argument`), one line per record."""
    logging.basicConfig(level=args.log_level, format=LOG_FORMAT)


def exit_status(prog: str, main: Callable[[], int]) -> int:
    """``main()``'s exit status; an error of the project's or a Zenoh session that cannot be
    opened (a client finding nothing at its endpoints within its timeout, a port to listen on
    that is taken) is said in one line on stderr and gives status 2, not a traceback."""
    try:
        return main()
    except AapfError as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    except zenoh.ZError as error:
        print(
            f"{prog}: Zenoh error: {error} (at the start: nothing answered at the --connect "
            "endpoints within a client's timeout, or a --listen port is taken)",
            file=sys.stderr,
        )
        return 2


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def child_process(
    args: list[str], log: Path, cwd: Path | None = None, prefix: Sequence[str] = ()
) -> Iterator[subprocess.Popen[bytes]]:
    """Run ``python args...`` (its own process group, output in ``log``); on leaving, however
    that happens, it gets SIGINT, then SIGKILL if it has not exited within STOP_TIMEOUT.
    ``prefix``: a command that runs it, e.g. ``ip netns exec NAME`` (it must exec the
    command in its place, so that the signals reach it)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("wb") as out:
        child = subprocess.Popen(
            [*prefix, sys.executable, *args],
            cwd=cwd,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            yield child
        finally:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGINT)
                try:
                    child.wait(timeout=STOP_TIMEOUT)
                except subprocess.TimeoutExpired:
                    os.killpg(child.pid, signal.SIGKILL)
                    child.wait(timeout=STOP_TIMEOUT)


class Stoppable(Protocol):
    """What the run loops check: a :class:`StopFlag` or a :class:`threading.Event`."""

    def is_set(self) -> bool: ...


class StopFlag:
    """Set from signal handlers, read by the loops.

    A plain attribute, not a :class:`threading.Event`: ``Event.set`` takes a lock, and a second
    signal arriving while a handler is inside it deadlocks the process (seen with SIGTERM then
    SIGINT on the planner).
    """

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set


def sleep_unless(stop: Stoppable, seconds: float, step: float = 0.05) -> bool:
    """Sleep ``seconds`` [s], or less once ``stop`` is set (looked at every ``step`` [s]);
    returns whether it is."""
    end = time.monotonic() + seconds
    while not stop.is_set() and time.monotonic() < end:
        time.sleep(min(step, max(0.0, end - time.monotonic())))
    return stop.is_set()


def stop_on_signals() -> StopFlag:
    """A flag that SIGINT and SIGTERM set."""
    flag = StopFlag()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: flag.set())
    return flag


def unwind_on_sigterm() -> None:
    """Let SIGTERM (a service manager's stop, ``kill``, ``timeout``) end the process as Ctrl-C
    does: by an exception in the main thread, so that every ``with`` block unwinds and the
    child processes it started (:func:`child_process`, each in a session of its own) are
    stopped. The default action ends the process at once and leaves them running. A second
    SIGTERM during the unwinding is ignored, so that it cannot cut the children's stop short."""

    def terminate(signum: int, _frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, terminate)
