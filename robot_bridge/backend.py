"""The small interface every robot backend offers the robot node (simulated or real)."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class RobotBackend(Protocol):
    """A robot the node can read and command, one control cycle at a time.

    Joint arrays are in :data:`aapf_service.JOINT_NAMES` order, radians.
    """

    def read(self) -> tuple[FloatArray, FloatArray]:
        """Measured joint positions [rad] and velocities [rad/s]."""
        ...

    def command(self, position: FloatArray, velocity: FloatArray, lead: float) -> None:
        """A new command: be at ``position`` [rad] ``lead`` seconds from now, moving at
        ``velocity`` [rad/s]; until the next one, follow it on along that velocity."""
        ...

    def advance(self, duration: float) -> None:
        """Let ``duration`` [s] of robot time pass (a simulator steps; a real robot waits)."""
        ...

    def close(self) -> None:
        """Release the robot (the node has brought it to rest first)."""
        ...
