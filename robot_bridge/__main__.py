"""``python -m robot_bridge`` / ``aapf-bridge``: a real UR5 on the wire contract, through ur_rtde.

Every cycle of the controller (125 Hz CB3, 500 Hz e-series: asked of its dashboard server
unless ``--rate`` says) the bridge publishes the measured joint states (``actual_q``,
``actual_qd``) on ``{ns}/joint_states``, with the ``{ns}/alive/robot`` token, and its state on
``{ns}/robot_status`` (:mod:`robot_bridge.supervisor`); it takes the newest
``{ns}/joint_command`` (a latest-value channel, decoded in the cycle; a malformed one is
counted, logged and ignored) and servos the arm to it with servoJ when the supervisor says so,
or stops it with servoStop (a stale stream, a jump, a joint outside its limits, the arm not
following). The controller's watchdog stops the arm if the bridge stops kicking it
(:class:`robot_bridge.ur_rtde.URControl`).

When the connection to the controller drops, the bridge says so (``error``, no connection),
publishes no joint states, and tries to connect again every ``RECONNECT_PERIOD``; the arm
moves again only on fresh commands that start where it is (the supervisor's ``ready``). At
start, an address where no controller answers is an error and exit status 1 (its RTDE server
asked first with a socket of the bridge's own, :func:`robot_bridge.ur_rtde.probe`).

``aapf-bridge`` runs the bridge as the child of a keeper (:mod:`robot_bridge.keeper`) that
starts it again when it dies of a signal: ur_rtde can crash it, and every call into ur_rtde
runs under a deadline that ends the process (:mod:`robot_bridge.hang`).

``--dry-run`` connects the receive interface only: joint states and status, no control script
uploaded, joint commands not even subscribed to; nothing can move the arm.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from aapf_service.blas import single_blas_thread
from aapf_service.errors import AapfError, ConfigError, RobotError
from aapf_service.heap import freeze_startup_heap
from aapf_service.kinematics import urdf_joint_limits
from aapf_service.processes import (
    add_log_argument,
    configure_logging,
    exit_status,
    sleep_unless,
    stop_on_signals,
)
from aapf_service.protocol import encode_joint_state
from aapf_service.rate import Rate
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)
from robot_bridge.bridge import BridgeLoop
from robot_bridge.command_rules import add_speed_limit_argument, speed_limits
from robot_bridge.hang import CLOSE_TIMEOUT, CONNECT_TIMEOUT, CYCLE_TIMEOUT, Deadline
from robot_bridge.inbox import CommandInbox
from robot_bridge.keeper import KEPT_FLAG, RESTARTED_FLAG, die_with_keeper, keep
from robot_bridge.status import StatusPublisher
from robot_bridge.supervisor import BridgeSupervisor, SupervisorParams
from robot_bridge.ur_rtde import (
    CONTROLLER_RATES,
    ServoParams,
    URControl,
    URReceiver,
    check_rate,
    detect_rate,
    probe,
)

log = logging.getLogger("robot_bridge")
PROBE_TIMEOUT = 5.0
"""Longest the bridge waits for the controller's RTDE server to answer its first request, before
each connection attempt [s] (:func:`robot_bridge.ur_rtde.probe`)."""
RECONNECT_PERIOD = 1.0
"""After the connection to the controller dropped, try again this often [s]."""
PACINGS = ("deadline", "rtde")
"""How the bridge may pace its cycle (``BridgeConfig.pacing``)."""


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge runs with.

    Attributes:
        robot: The controller's address (its RTDE interface listens on port 30004).
        rate: The controller's rate [Hz]: 125 (CB3, the UR5) or 500 (e-series); ``None``
            (the default): asked of the controller (its software version, from the
            dashboard server: :func:`robot_bridge.ur_rtde.detect_rate`). A rate given is
            checked the same way where the dashboard answers: one faster than the
            controller's is an error (:func:`robot_bridge.ur_rtde.check_rate`).
        dry_run: Publish joint states only, never command motion.
        command_timeout: A command that arrived longer ago than this is stale: stop [s].
        max_velocity: Joint speed limit of the command stream [rad/s]: a command stepping
            further than this allows is a jump (stop); at least the planner's.
        servo: servoJ's parameters and the controller's watchdog.
        pacing: How the cycle keeps the rate: ``"deadline"``, the project's absolute
            deadlines (``aapf_service.rate.Rate``, as the planner); ``"rtde"``, ur_rtde's
            ``initPeriod``/``waitPeriod`` (with motion only: it needs the control interface).
            The default measured better against the emulator at 500 Hz
            (``docs/robot-bridge.md``): ``waitPeriod`` waits a period from each cycle's start,
            so the cycles drift (2.014-2.017 ms against 2.000), and under a busy Python
            thread its cycles were longer (p50 7.1 ms, p99 12.3, against 6.0 and 7.0).
        connect_timeout: Longest a connection attempt to the controller may take [s]: the
            start (asking its version, the receive interface, the control interface with its
            script) or a reconnection. ur_rtde's own waits are not all bounded (a TCP connect
            to an address that drops packets waits for the kernel's SYN retries, minutes by
            its defaults;
            a controller that accepts a connection and sends nothing, forever): past this the
            process ends (SIGALRM, :mod:`robot_bridge.hang`) and its keeper starts a new
            bridge. An address where nothing answers is found before that by the bridge's
            probe (5 s): exit 1 at the start, said on ``{ns}/robot_status`` first.
        zenoh: Network options.
    """

    robot: str
    rate: float | None = None
    dry_run: bool = True
    command_timeout: float = 0.1
    max_velocity: tuple[float, ...] = (1.0,) * 6
    servo: ServoParams = field(default_factory=ServoParams)
    pacing: str = "deadline"
    connect_timeout: float = CONNECT_TIMEOUT
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)

    def __post_init__(self) -> None:
        if not self.robot:
            raise ConfigError("robot-ip", self.robot, "the controller's address")
        if self.pacing not in PACINGS:
            raise ConfigError("pacing", self.pacing, " or ".join(PACINGS))
        if self.rate is not None and self.rate not in (125.0, 500.0):
            raise ConfigError("rate", self.rate, "125 (CB3) or 500 (e-series) Hz")
        if not (math.isfinite(self.command_timeout) and 0.0 < self.command_timeout <= 1.0):
            raise ConfigError("command-timeout", self.command_timeout, "in (0, 1] s")
        if not (math.isfinite(self.connect_timeout) and 2.0 <= self.connect_timeout <= 300.0):
            raise ConfigError("connect-timeout", self.connect_timeout, "in [2, 300] s")


class RtdePacer:
    """The cycle paced by ur_rtde's ``initPeriod``/``waitPeriod`` (``pacing = "rtde"``), with
    :class:`Rate`'s two calls."""

    def __init__(self, control: URControl) -> None:
        self.control = control
        self._started: object | None = None

    def tick_started(self) -> float:
        self._started = self.control.init_period()
        return time.monotonic()

    def sleep(self) -> None:
        if self._started is not None:
            self.control.wait_period(self._started)


def _connect_once(
    config: BridgeConfig,
    supervisor_at: Callable[[float], BridgeSupervisor],
    supervisor: BridgeSupervisor,
) -> tuple[float, str, BridgeSupervisor]:
    """The controller's rate [Hz] (asked of it, or the given one checked against it), what was
    found in words, and the supervisor at that rate."""
    if config.rate is None:
        hz, version = detect_rate(config.robot)
        found = f"controller {config.robot} runs PolyScope {version}: {hz:.0f} Hz"
        return hz, found, supervisor_at(hz)
    hz = config.rate
    return hz, f"{check_rate(config.robot, hz)}; the bridge at the given {hz:.0f} Hz", supervisor


def main(config: BridgeConfig, restarted: str = "") -> int:
    """The bridge, until a stop signal. ``restarted``: why the keeper started it again (a
    crash, :mod:`robot_bridge.keeper`); then a controller that does not answer at the start
    is tried again every ``RECONNECT_PERIOD``, as after a connection lost, not an exit."""
    stop = stop_on_signals()
    connecting_again = False
    if restarted:
        log.warning("bridge started again by its keeper after %s", restarted)
    keys = config.zenoh.keys
    session = client_options(config.zenoh).open()
    robot: URReceiver | None = None
    control: URControl | None = None
    try:
        states = session.declare_publisher(keys.joint_states, express=True)
        statuses = session.declare_publisher(keys.robot_status)
        lower, upper = urdf_joint_limits()

        def supervisor_at(hz: float) -> BridgeSupervisor:
            return BridgeSupervisor(
                SupervisorParams(
                    lower,
                    upper,
                    period=1.0 / hz,
                    command_timeout=config.command_timeout,
                    max_velocity=config.max_velocity,
                    dry_run=config.dry_run,
                )
            )

        # (the controller's rate is not known before it says: the CB3's, until it does)
        supervisor = supervisor_at(config.rate or CONTROLLER_RATES[3])
        publish = StatusPublisher(statuses).publish

        # Say so on the wire while connecting, and why if it fails, before exiting.
        publish(supervisor.step(None, None, time.monotonic()).status)
        # before connecting: its one full collection (0.1 s) would expire the controller's
        # watchdog, which the connection sets
        single_blas_thread()
        freeze_startup_heap()
        # ur_rtde's waits for a controller that does not answer are not all bounded: asked
        # with a socket of our own first, and every attempt under a deadline
        connecting = Deadline(config.connect_timeout)
        while True:
            try:
                with connecting:  # the dashboard: its client's own timeouts, and the deadline
                    hz, found, supervisor = _connect_once(config, supervisor_at, supervisor)
                probe(config.robot, min(PROBE_TIMEOUT, config.connect_timeout))
                with connecting:
                    robot = URReceiver(config.robot, hz)
                    if not config.dry_run:
                        control = URControl(config.robot, hz, config.servo)
                log.info("%s", found)  # once connected (not at every attempt after a restart)
                break
            except RobotError as error:
                if robot is not None:
                    robot.close()
                    robot = None
                if not restarted:
                    publish(supervisor.fail(str(error), time.monotonic()).status)
                    return 1
                # started again after a crash: the controller may be away for a while
                reason = (
                    f"no connection to the controller since the bridge's restart after {restarted}"
                )
                publish(supervisor.fail(f"{reason}: {error.detail}", time.monotonic()).status)
                if not connecting_again:
                    connecting_again = True
                    log.error(
                        "lost the RTDE connection to %s (%s): reconnecting every %.0f s",
                        config.robot,
                        reason,
                        RECONNECT_PERIOD,
                    )
                if sleep_unless(stop, RECONNECT_PERIOD):
                    return 0
        if connecting_again:
            log.info("reconnected to %s", config.robot)
        inbox = CommandInbox(session, keys.joint_command) if control is not None else None
        token = session.liveliness().declare_token(keys.alive_robot)
        if control is None:
            log.info(
                "bridge to %s at %.0f Hz (dry run: joint states only, no motion) on namespace %s",
                config.robot,
                hz,
                keys.ns,
            )
        else:
            servo = config.servo
            log.info(
                "bridge to %s at %.0f Hz on namespace %s: servoJ lookahead %.3f s, gain %.0f, "
                "controller watchdog %.0f Hz, command timeout %.3f s",
                config.robot,
                hz,
                keys.ns,
                servo.lookahead_time,
                servo.gain,
                servo.watchdog_frequency,
                config.command_timeout,
            )
        deadlines = Rate(1.0 / hz)
        pacer: Rate | RtdePacer = deadlines
        if config.pacing == "rtde":
            if control is None:
                log.info("dry run: paced by deadlines (ur_rtde's waitPeriod needs control)")
            else:
                pacer = RtdePacer(control)
        log.info(
            "paced by %s",
            "ur_rtde's initPeriod/waitPeriod" if pacer is not deadlines else "deadlines",
        )
        loop = BridgeLoop(supervisor, robot, control)
        # a cycle stuck inside ur_rtde ends the bridge, for its keeper to start a new one
        cycle_deadline = Deadline(CYCLE_TIMEOUT)
        modes = ("", "")
        lost, next_attempt = False, -math.inf
        while not stop.is_set():
            now = pacer.tick_started()
            received = inbox.take(now) if inbox is not None else None
            with cycle_deadline:
                output = loop.cycle(received, now)
            publish(output.status)
            if not loop.connected:
                if not lost:
                    lost = True
                    # The cycle that finds the connection down may have decided its status just
                    # before (its reason still empty): the next one says "no connection".
                    log.error(
                        "lost the RTDE connection to %s (%s): reconnecting every %.0f s",
                        config.robot,
                        output.status.reason or "no connection to the controller",
                        RECONNECT_PERIOD,
                    )
                if now >= next_attempt:
                    next_attempt = now + RECONNECT_PERIOD
                    # the control interface first: readings alone would let the supervisor
                    # servo through a control interface that is not there
                    with connecting:
                        back = (control is None or control.connected or control.reconnect()) and (
                            robot.connected or robot.reconnect()
                        )
                    if back:
                        log.info("reconnected to %s", config.robot)
                        lost = False
            if output.joint_state is None:  # no connection, or the reading failed (logged)
                pacer.sleep()
                continue
            status = output.status
            if (status.robot_mode, status.safety_mode) != modes:
                modes = (status.robot_mode, status.safety_mode)
                log.info("robot mode %s, safety mode %s", *modes)
            states.put(encode_joint_state(output.joint_state))
            pacer.sleep()
        token.undeclare()
    finally:
        # ur_rtde's stopScript waits minutes on a controller that went away: bounded
        with Deadline(CLOSE_TIMEOUT):
            try:
                if control is not None:
                    control.close()
            finally:
                session.close()
                if robot is not None:
                    robot.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-bridge", description="a UR5 through ur_rtde")
    parser.add_argument("--robot-ip", required=True, help="the controller's address")
    parser.add_argument(
        "--rate",
        choices=("auto", "125", "500"),
        default="auto",
        help="the controller's rate [Hz]: 125 (CB3), 500 (e-series), or auto (the default: "
        "asked of the controller's dashboard server)",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="publish joint states only, never move"
    )
    defaults = ServoParams()
    parser.add_argument(
        "--lookahead-time",
        type=float,
        default=defaults.lookahead_time,
        help="servoJ look-ahead in [0.03, 0.2] s (the arm lags about this much) [s]",
    )
    parser.add_argument(
        "--gain", type=float, default=defaults.gain, help="servoJ gain in [100, 2000]"
    )
    parser.add_argument(
        "--stop-deceleration",
        type=float,
        default=defaults.stop_deceleration,
        help="servoStop deceleration [m/s^2]",
    )
    parser.add_argument(
        "--watchdog-frequency",
        type=float,
        default=defaults.watchdog_frequency,
        help="the controller stops the arm if the bridge is silent for one period [Hz]",
    )
    parser.add_argument(
        "--command-timeout",
        type=float,
        default=BridgeConfig.command_timeout,
        help="a command older than this is stale: stop [s]",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=BridgeConfig.connect_timeout,
        help="longest a connection attempt to the controller may take; past it the bridge is "
        "started again by its keeper [s]",
    )
    add_speed_limit_argument(parser, "is a jump (servoStop)")
    parser.add_argument(
        "--pacing",
        choices=PACINGS,
        default=BridgeConfig.pacing,
        help="deadline: absolute deadlines (the default, measured better); rtde: ur_rtde's "
        "initPeriod/waitPeriod",
    )
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    # the keeper's arguments to the bridge it runs (robot_bridge.keeper)
    parser.add_argument(KEPT_FLAG, type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument(RESTARTED_FLAG, default="", help=argparse.SUPPRESS)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        config = BridgeConfig(
            robot=args.robot_ip,
            rate=None if args.rate == "auto" else float(args.rate),
            dry_run=args.dry_run,
            command_timeout=args.command_timeout,
            max_velocity=speed_limits(args.max_velocity),
            pacing=args.pacing,
            connect_timeout=args.connect_timeout,
            servo=ServoParams(
                lookahead_time=args.lookahead_time,
                gain=args.gain,
                stop_deceleration=args.stop_deceleration,
                watchdog_frequency=args.watchdog_frequency,
            ),
            zenoh=zenoh_options_from_args(args),
        )
    except AapfError as error:
        parser.error(str(error))
    if not args.kept:  # the keeper: the bridge in a child process, started again on a crash
        command = [sys.executable, "-m", "robot_bridge", *argv, KEPT_FLAG, str(os.getpid())]
        return keep(command, stop_on_signals())
    die_with_keeper(args.kept)
    return exit_status("aapf-bridge", lambda: main(config, args.restarted_after))


if __name__ == "__main__":
    sys.exit(cli())
