"""The UR controller through ur_rtde: what the bridge reads from the robot.

ur_rtde (``pip install 'aapf[ur]'``) is imported only here and only when a bridge starts, so
the rest of the project runs without it. The receive interface asks the controller for the
few variables the bridge needs (``VARIABLES``) at the controller's rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from aapf_service.errors import RobotError

FloatArray = npt.NDArray[np.float64]

VARIABLES = ("actual_q", "actual_qd", "robot_mode", "safety_mode")
"""The RTDE output variables the bridge reads."""

ROBOT_MODES = {
    -1: "no controller",
    0: "disconnected",
    1: "confirm safety",
    2: "booting",
    3: "power off",
    4: "power on",
    5: "idle",
    6: "backdrive",
    7: "running",
    8: "updating firmware",
}
"""The controller's robot mode (RTDE ``robot_mode``), in words."""

SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined safety mode",
    12: "automatic mode safeguard stop",
    13: "system three-position enabling stop",
}
"""The controller's safety mode (RTDE ``safety_mode``), in words."""


@dataclass(frozen=True, eq=False)
class ControllerState:
    """One reading of the controller.

    Attributes:
        position: ``actual_q`` [rad], in the UR joint order (base to wrist 3).
        velocity: ``actual_qd`` [rad/s].
        robot_mode: The robot mode, in words.
        safety_mode: The safety mode, in words.
    """

    position: FloatArray
    velocity: FloatArray
    robot_mode: str
    safety_mode: str


class URReceiver:
    """ur_rtde's receive interface on the bridge's variables."""

    def __init__(self, address: str, rate: float) -> None:
        try:
            import rtde_receive
        except ImportError as error:
            raise RobotError(address, "ur_rtde is not installed: pip install 'aapf[ur]'") from error
        self.address = address
        try:
            self._interface: Any = rtde_receive.RTDEReceiveInterface(address, rate, list(VARIABLES))
        except RuntimeError as error:
            raise RobotError(address, f"no RTDE connection on port 30004: {error}") from error

    @property
    def connected(self) -> bool:
        return bool(self._interface.isConnected())

    def read(self) -> ControllerState:
        """The newest state the controller sent."""
        i = self._interface
        return ControllerState(
            position=np.array(i.getActualQ(), dtype=np.float64),
            velocity=np.array(i.getActualQd(), dtype=np.float64),
            robot_mode=ROBOT_MODES.get(int(i.getRobotMode()), f"unknown ({i.getRobotMode()})"),
            safety_mode=SAFETY_MODES.get(int(i.getSafetyMode()), f"unknown ({i.getSafetyMode()})"),
        )

    def close(self) -> None:
        self._interface.disconnect()
