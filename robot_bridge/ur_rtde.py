"""The UR controller through ur_rtde: what the bridge reads from the robot, and how it moves it.

ur_rtde (``pip install 'aapf[ur]'``) is imported only here and only when a bridge starts, so
the rest of the project runs without it. The receive interface asks the controller for the
few variables the bridge needs (``VARIABLES``) at the controller's rate; the control interface
(:class:`URControl`) servos the arm (servoJ, servoStop) and keeps the controller's watchdog on.
"""

from __future__ import annotations

import logging
import re
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError, RobotError

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("robot_bridge")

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


CONTROLLER_RATES = {3: 125.0, 5: 500.0}
"""The controller's RTDE rate [Hz] by PolyScope's major version: 3 (CB3, the UR5 CB-series)
and 5 or later (e-series and later)."""


def rate_of_version(version: str) -> float:
    """The controller's rate [Hz] from its software version (the dashboard's
    ``PolyscopeVersion`` answer, ``URSoftware 5.11.1.108318 (Dec 06 2021)``, of which ur_rtde
    returns ``5.11.1.108318``); raises ``ConfigError`` on anything else."""
    found = re.search(r"(\d+)\.(\d+)", version)
    major = int(found.group(1)) if found else -1
    if major == 3:
        return CONTROLLER_RATES[3]
    if major >= 5:
        return CONTROLLER_RATES[5]
    raise ConfigError(
        "controller version", version, "PolyScope 3.x (CB3) or 5.x and later (e-series)"
    )


RTDE_PORT = 30004
RTDE_PROTOCOL_VERSION = 2


def probe(address: str, timeout: float) -> None:
    """Whether the controller's RTDE server answers, asked with a socket of our own within
    ``timeout`` [s] (ur_rtde's interfaces wait without a bound: for a server that accepts and
    sends nothing, forever, in ``recvmsg`` holding Python's interpreter lock, as seen; for an
    address that drops packets, the kernel's SYN retries, minutes by its defaults, not tried
    here). One protocol-version request, as RTDE
    clients begin (``V``, version 2), and the connection closed. Raises ``RobotError``
    saying what did not answer."""
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((address, RTDE_PORT), timeout=timeout) as connection:
            connection.sendall(struct.pack(">HBH", 5, ord("V"), RTDE_PROTOCOL_VERSION))
            reply = b""
            while len(reply) < 4:
                connection.settimeout(max(1e-3, deadline - time.monotonic()))
                chunk = connection.recv(4 - len(reply))
                if not chunk:
                    raise RobotError(address, "the RTDE server on port 30004 closed at once")
                reply += chunk
    except TimeoutError as error:
        raise RobotError(
            address,
            f"no answer on port 30004 within {timeout:g} s (nothing answers at that address, "
            "or something accepts connections there and sends nothing)",
        ) from error
    except OSError as error:
        raise RobotError(address, f"no RTDE connection on port 30004: {error}") from error
    _size, kind = struct.unpack(">HB", reply[:3])
    if kind != ord("V"):
        raise RobotError(address, f"port 30004 answers, but not as RTDE (message type {kind})")


def _ask_version(address: str, timeout: float) -> str:
    """The controller's software version, asked of its dashboard server (port 29999) through
    ur_rtde's dashboard client; raises ``RobotError`` when it does not answer within about
    ``timeout`` [s]."""
    try:
        import dashboard_client
    except ImportError as error:
        raise RobotError(address, "ur_rtde is not installed: pip install 'aapf[ur]'") from error
    client = dashboard_client.DashboardClient(address)
    try:
        client.connect(int(1000 * timeout))
        return str(client.polyscopeVersion())
    except RuntimeError as error:
        raise RobotError(address, f"no dashboard server on port 29999 ({error})") from error
    finally:
        try:
            client.disconnect()
        except RuntimeError as error:
            log.debug("closing the dashboard connection: %s", error)


def detect_rate(address: str, timeout: float = 2.0) -> tuple[float, str]:
    """The controller's rate [Hz] and its software version (its dashboard server asked);
    raises ``RobotError`` when it does not answer within about ``timeout`` [s] or gives a
    version this bridge does not know."""
    hint = "give the controller's rate with --rate 125 (CB3) or --rate 500 (e-series)"
    try:
        version = _ask_version(address, timeout)
    except RobotError as error:
        raise RobotError(address, f"{error.detail} to tell the rate; {hint}") from error
    try:
        return rate_of_version(version), version
    except ConfigError as error:
        raise RobotError(address, f"{error}; {hint}") from error


def check_rate(address: str, rate: float, timeout: float = 2.0) -> str:
    """Whether a controller can run the bridge at the ``rate`` [Hz] it was given: its RTDE
    interface serves no faster than its own cycle (a CB3's 125 Hz), so a rate above that
    raises ``RobotError``; a rate below it is allowed (servoJ interpolates over the longer
    period). Returns what was found, in words; a controller whose dashboard server does not
    answer (or whose version is not known) cannot be checked: said so, not an error."""
    try:
        controller_rate, version = detect_rate(address, timeout)
    except RobotError as error:
        return f"--rate {rate:g} not checked against the controller: {error.detail}"
    if rate > controller_rate:
        raise RobotError(
            address,
            f"--rate {rate:g} is faster than the controller, which runs PolyScope {version} "
            f"at {controller_rate:.0f} Hz: give --rate {controller_rate:.0f} (or none)",
        )
    return f"controller {address} runs PolyScope {version} at {controller_rate:.0f} Hz"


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

    def reconnect(self) -> bool:
        """Try once to connect again after the connection dropped."""
        try:
            return bool(self._interface.reconnect()) and self.connected
        except RuntimeError as error:
            log.debug("reconnecting the receive interface: %s", error)
            return False

    def close(self) -> None:
        self._interface.disconnect()


@dataclass(frozen=True)
class ServoParams:
    """How the bridge servos the arm through ur_rtde's control interface.

    Attributes:
        lookahead_time: servoJ's look-ahead [s], in ur_rtde's range [0.03, 0.2]: the
            controller smooths the target over this long, and the arm lags the commands by
            about as much (0.1 s: smooth, a tenth of a second late; 0.03 s: follows closely,
            rougher).
        gain: servoJ's proportional gain, in [100, 2000] (higher follows more stiffly).
        stop_deceleration: servoStop's deceleration, in ur_rtde's units [m/s^2 of the tool].
        watchdog_frequency: The controller's watchdog on the bridge [Hz]: if no input update
            arrives for longer than its period, the control script stops and the arm with it
            (the bridge process died or hangs).
    """

    lookahead_time: float = 0.1
    gain: float = 300.0
    stop_deceleration: float = 4.0
    watchdog_frequency: float = 10.0

    def __post_init__(self) -> None:
        if not 0.03 <= self.lookahead_time <= 0.2:
            raise ConfigError("lookahead-time", self.lookahead_time, "in [0.03, 0.2] s")
        if not 100.0 <= self.gain <= 2000.0:
            raise ConfigError("gain", self.gain, "in [100, 2000]")
        if not (0.0 < self.stop_deceleration <= 40.0):
            raise ConfigError("stop-deceleration", self.stop_deceleration, "in (0, 40] m/s^2")
        if not (1.0 <= self.watchdog_frequency <= 500.0):
            raise ConfigError("watchdog-frequency", self.watchdog_frequency, "in [1, 500] Hz")


class URControl:
    """ur_rtde's control interface as the bridge's ``Motion``: servoJ, servoStop and the
    controller-side watchdog.

    Connecting uploads ur_rtde's control script to the controller (the arm does not move) and
    turns the watchdog on. A servo after a stop first checks that the script still runs (a
    watchdog that expired, or someone on the pendant, stops it) and uploads it again if not;
    the arm is at rest then, since servoing starts only from rest. A call the controller
    refuses raises :class:`RobotError`, which the bridge turns into ``error`` and a stop.
    """

    def __init__(self, address: str, rate: float, params: ServoParams) -> None:
        try:
            import rtde_control
        except ImportError as error:
            raise RobotError(address, "ur_rtde is not installed: pip install 'aapf[ur]'") from error
        self.address, self.params, self.period = address, params, 1.0 / rate
        self._module: Any = rtde_control
        try:
            self._interface: Any = self._connect()
        except RuntimeError as error:
            raise RobotError(address, f"no control interface: {error}") from error
        self._watch()
        self._servoing = False

    def _connect(self) -> Any:
        return self._module.RTDEControlInterface(self.address, 1.0 / self.period)

    @property
    def connected(self) -> bool:
        """Whether the control interface's own RTDE connection is up (it can drop while the
        receive interface still reads: then every call would block in ur_rtde's attempts to
        connect again)."""
        try:
            return bool(self._interface.isConnected())
        except RuntimeError as error:  # a connection that cannot say is not one
            log.debug("asking the control interface's connection: %s", error)
            return False

    def _watch(self) -> None:
        if not self._interface.setWatchdog(self.params.watchdog_frequency):
            raise RobotError(self.address, "the controller refused to set the watchdog")

    def servo(self, target: FloatArray) -> None:
        """servoJ to ``target`` [rad] for one period. Servoing starts (the first servo after
        connecting or a stop) only with the control script running and the watchdog set:
        a protective stop, the pendant or an expired watchdog stops the script, and a
        reconnection starts a new one without the watchdog."""
        i = self._interface
        if not self._servoing:
            if not i.isProgramRunning():
                log.warning("the control script is not running on %s: uploading it", self.address)
                if not i.reuploadScript():
                    raise RobotError(self.address, "the control script could not be uploaded")
            self._watch()
        p = self.params
        if not i.servoJ(
            [float(v) for v in target], 0.0, 0.0, self.period, p.lookahead_time, p.gain
        ):
            raise RobotError(self.address, "servoJ refused (is the control script running?)")
        self._servoing = True

    def stop(self) -> None:
        """servoStop, once per stop (later calls while stopped do nothing; so does a stop
        after the controller stopped the script itself, e.g. in a protective stop)."""
        if not self._servoing:
            return
        self._servoing = False
        i = self._interface
        if i.isProgramRunning() and not i.servoStop(self.params.stop_deceleration):
            raise RobotError(self.address, "servoStop refused")

    def kick(self) -> None:
        """Kick the watchdog (of the running script; with none there is nothing to keep
        alive, and :meth:`servo` starts one with its watchdog before the arm moves)."""
        i = self._interface
        if i.isProgramRunning() and not i.kickWatchdog():
            raise RobotError(self.address, "the watchdog kick was refused")

    def init_period(self) -> object:
        """ur_rtde's ``initPeriod``: the start of a control cycle (its steady clock)."""
        return self._interface.initPeriod()

    def wait_period(self, started: object) -> None:
        """ur_rtde's ``waitPeriod``: wait until one period after ``started`` (it sleeps, then
        spins the last part; other threads run meanwhile)."""
        self._interface.waitPeriod(started)

    def reconnect(self) -> bool:
        """Try once to connect again after the connection dropped: a new control interface,
        as at the start (ur_rtde's own ``reconnect`` failed against our emulator's
        dashboard, "PolyScopeVersion::parse failed": the emulator understood only the
        spelling "PolyScopeVersion" until session 32, not UR's "PolyscopeVersion", which
        ur_rtde sends; its automatic reconnect loops and crashes whatever the dashboard
        says, issue 10), which uploads the control script; the watchdog set again. The arm
        moves only when the supervisor servos from ``ready``."""
        self._servoing = False
        try:
            self._interface.disconnect()
        except RuntimeError as error:
            log.debug("closing the dropped control interface: %s", error)
        try:
            self._interface = self._connect()
            self._watch()
        except (RuntimeError, RobotError) as error:
            log.debug("reconnecting the control interface: %s", error)
            return False
        return True

    def close(self) -> None:
        """Stop servoing and the control script, and disconnect. With the connection down
        nothing is sent (ur_rtde would try to reconnect inside each call, and stopScript waits
        minutes for a controller that went away)."""
        try:
            if self.connected:
                self.stop()
                self._interface.stopScript()
        finally:
            self._interface.disconnect()
