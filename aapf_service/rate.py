"""Fixed-rate scheduling on absolute deadlines, and the loop's timing statistics.

Deadlines are ``start + k * period``. After an overrun the next deadline is the next one on that
grid that still lies in the future: missed ticks are skipped, never run back to back to catch up.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aapf_service.errors import ConfigError


@dataclass(frozen=True)
class TimingSummary:
    """Timing of the recent ticks [s], and the overruns since the start."""

    compute_p50: float
    compute_p99: float
    compute_max: float
    slack_min: float
    overruns: int


class TickStatistics:
    """Compute time and slack of the recent ticks, and the overruns since the start.

    Args:
        period: [s].
        window: How many recent ticks the statistics cover.
    """

    def __init__(self, period: float, window: int = 125) -> None:
        self.period = period
        self.overruns = 0
        self._compute: deque[float] = deque(maxlen=window)
        self._slack: deque[float] = deque(maxlen=window)

    def record(self, compute: float, slack: float) -> None:
        """A tick computed for ``compute`` [s] and had ``slack`` [s] left (< 0: overrun)."""
        self._compute.append(compute)
        self._slack.append(slack)
        if slack < 0.0:
            self.overruns += 1

    def summary(self) -> TimingSummary:
        """Statistics over the recent ticks."""
        if not self._compute:
            return TimingSummary(0.0, 0.0, 0.0, self.period, self.overruns)
        compute = np.array(self._compute)
        return TimingSummary(
            compute_p50=float(np.percentile(compute, 50)),
            compute_p99=float(np.percentile(compute, 99)),
            compute_max=float(compute.max()),
            slack_min=float(min(self._slack)),
            overruns=self.overruns,
        )


class Rate:
    """Sleeps until absolute deadlines ``start + k * period``.

    Args:
        period: [s].
        clock: Monotonic clock [s].
        sleep: Sleeps for a duration [s].
        window: How many recent ticks the statistics cover.
    """

    def __init__(
        self,
        period: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        window: int = 125,
    ) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ConfigError("period", period, "a finite period > 0 s")
        self.period = period
        self._clock = clock
        self._sleep = sleep
        self._start = clock()
        self._tick = 0
        self._tick_start = self._start
        self.skipped = 0
        self.stats = TickStatistics(period, window)

    @property
    def overruns(self) -> int:
        """Ticks that ended after their deadline."""
        return self.stats.overruns

    @property
    def deadline(self) -> float:
        """The end of the current tick [s, clock time]."""
        return self._start + (self._tick + 1) * self.period

    def tick_started(self) -> float:
        """Time the current tick started [s, clock time]."""
        return self._tick_start

    def sleep(self) -> float:
        """End the current tick: record its compute time, wait for its deadline.

        Returns:
            The slack: time that was left before the deadline [s]; negative on an overrun.
        """
        now = self._clock()
        deadline = self.deadline
        slack = deadline - now
        self.stats.record(now - self._tick_start, slack)
        if slack >= 0.0:
            self._sleep(slack)
            self._tick += 1
        else:
            following = math.ceil((now - self._start) / self.period)
            self.skipped += following - (self._tick + 1)
            self._tick = following
            wait = self._start + following * self.period - now
            if wait > 0.0:
                self._sleep(wait)
        self._tick_start = self._clock()
        return slack

    def summary(self) -> TimingSummary:
        """Statistics over the recent ticks."""
        return self.stats.summary()
