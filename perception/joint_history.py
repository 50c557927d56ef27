"""The robot's recent joint positions, to know where the arm was when a frame was captured."""

from __future__ import annotations

from collections import deque

import numpy as np
import numpy.typing as npt

from aapf_service.protocol import JointState

FloatArray = npt.NDArray[np.float64]


class JointHistory:
    """Joint states by stamp over the last ``span`` seconds, interpolated at a frame's stamp.

    A frame is matched to the joint positions at its capture time (both on the robot's clock):
    linearly between the two states around it if one of them is within ``tolerance`` [s],
    else the nearest state within ``tolerance`` (a frame a little newer than the newest state);
    none if no state is that near.
    """

    def __init__(self, span: float = 2.0, tolerance: float = 0.05) -> None:
        self.span = span
        self.tolerance = tolerance
        self._stamps: deque[float] = deque()
        self._positions: deque[FloatArray] = deque()

    def add(self, state: JointState) -> None:
        if self._stamps and state.stamp <= self._stamps[-1]:
            if state.stamp < self._stamps[-1] - self.span:  # the robot's clock restarted
                self._stamps.clear()
                self._positions.clear()
            else:
                return  # out of order or repeated: the history keeps increasing stamps
        self._stamps.append(state.stamp)
        self._positions.append(np.array(state.position, dtype=np.float64))
        while self._stamps and self._stamps[0] < state.stamp - self.span:
            self._stamps.popleft()
            self._positions.popleft()

    @property
    def newest_stamp(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    def at(self, stamp: float) -> FloatArray | None:
        """Joint positions [rad] at ``stamp`` [s], or ``None`` if no state is near enough."""
        if not self._stamps:
            return None
        stamps = np.fromiter(self._stamps, dtype=np.float64, count=len(self._stamps))
        k = int(np.searchsorted(stamps, stamp))
        if 0 < k < len(stamps):
            before, after = stamps[k - 1], stamps[k]
            if min(stamp - before, after - stamp) <= self.tolerance:
                w = (stamp - before) / (after - before)
                return np.asarray(
                    (1.0 - w) * self._positions[k - 1] + w * self._positions[k], dtype=np.float64
                )
        nearest = min(
            (k - 1, k), key=lambda i: abs(stamps[i] - stamp) if 0 <= i < len(stamps) else np.inf
        )
        if abs(stamps[nearest] - stamp) <= self.tolerance:
            return self._positions[nearest].copy()
        return None
