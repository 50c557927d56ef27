"""The live status line for people: rewritten in place on a terminal, plain lines in a log.

On a terminal a carriage return redraws one line as the status changes. Piped into a file or a
journal, that would be thousands of carriage-return fragments on one line; there the line is
printed as a plain line at most once per ``interval`` [s], and at once when its ``key`` (the
planner's state) changes, so a log keeps every transition and one line a second besides.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Callable
from typing import TextIO


class LiveLine:
    """One status line that follows the latest status.

    Args:
        stream: Where to write (default: standard output).
        interval: Shortest time between two plain lines in a log [s].
        clock: Monotonic time [s].
        terminal: Whether ``stream`` is a terminal (default: ask it).
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        interval: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        terminal: bool | None = None,
    ) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.interval = interval
        self.clock = clock
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = terminal if terminal is not None else bool(isatty and isatty())
        self._printed_at = -float("inf")
        self._key: str | None = None
        self._pending: str | None = None
        self._drawn = False

    def show(self, line: str, key: str = "") -> None:
        """The latest status as ``line``; ``key`` changing (the state) is always printed."""
        if self.terminal:
            width = max(shutil.get_terminal_size((160, 24)).columns - 1, 20)
            self.stream.write("\r" + line[:width].ljust(width))
            self.stream.flush()
            self._drawn = True
            return
        now = self.clock()
        if key != self._key or now - self._printed_at >= self.interval:
            self.stream.write(line + "\n")
            self.stream.flush()
            self._printed_at, self._key, self._pending = now, key, None
        else:
            self._pending = line

    def close(self) -> None:
        """End the line: a newline on a terminal; in a log, the latest line if not printed."""
        if self.terminal:
            if self._drawn:
                self.stream.write("\n")
        elif self._pending is not None:
            self.stream.write(self._pending + "\n")
        self._pending, self._drawn = None, False
        self.stream.flush()
