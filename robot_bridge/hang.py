"""Deadlines on the bridge's calls into ur_rtde: a call that does not return ends the process.

Some of ur_rtde's calls wait on the controller without a bound the bridge can set, and some
hold Python's interpreter lock while they wait (its interfaces' constructors block in
``recvmsg`` with it: a thread of ours could not even look). A command sent while the
connection drops reconnects and sends it again from inside the call (so a servoJ stuck there
would reach the controller after it came back, to a target from before it went away);
servoStop and stopScript wait for the controller's acknowledgement for up to minutes, also when
it is gone and its last data still say the script runs (a bridge stopped with Ctrl-C after its
controller died sat in stopScript until it was killed, session 34); a controller that accepts
a connection and sends nothing is waited for forever.

So the bridge runs each stretch of such calls under a :class:`Deadline`: the kernel's interval
timer sends SIGALRM when the stretch outlasts it, SIGALRM's default action ends the process
whatever its threads hold, and the keeper (:mod:`robot_bridge.keeper`) starts a new bridge, as
after a crash. (An address where nothing answers at all is found before, by the bridge's own
probe of the RTDE server, with a clear error and exit 1 at the start.) The controller's
watchdog stops the arm once the process is gone. The deadlines: the cycle
(:data:`CYCLE_TIMEOUT`), a connection attempt (``--connect-timeout``, 15 s by default) and the
closing on exit (:data:`CLOSE_TIMEOUT`).
"""

from __future__ import annotations

import signal
from types import TracebackType

CYCLE_TIMEOUT = 2.0
"""A cycle longer than this is stuck [s] (a cycle is a read, a servoJ or servoStop and a
watchdog kick, each answered within a controller period when the controller is there)."""
CONNECT_TIMEOUT = 15.0
"""A connection attempt to the controller longer than this is stuck [s] (by ur_rtde's code, an
attempt that succeeds may wait up to 2 s for the dashboard, 5 s for its control script to run
and 0.5 s in a disconnect; not measured on a real controller)."""
CLOSE_TIMEOUT = 3.0
"""Closing the controller's connections on exit longer than this is stuck [s]."""
DEADLINE_SIGNAL = signal.SIGALRM
"""The signal an outlasted deadline ends the process with."""


class Deadline:
    """``with Deadline(seconds):`` the block must end within ``seconds`` [s], or the process
    ends (SIGALRM, its default action). One at a time (a process has one real-time timer)."""

    def __init__(self, seconds: float) -> None:
        if not seconds > 0.0:
            raise ValueError(f"a deadline > 0 s, not {seconds}")
        self.seconds = seconds
        # the default action, whatever was installed: nothing in Python could run to handle it
        # while a call holds the interpreter lock
        signal.signal(DEADLINE_SIGNAL, signal.SIG_DFL)

    def __enter__(self) -> Deadline:
        signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
