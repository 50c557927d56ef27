"""``python -m robot_bridge`` / ``aapf-bridge``: a real UR5 on the wire contract, through ur_rtde.

Built so far: ``--dry-run``, which connects to the controller's RTDE interface and publishes
the measured joint states (``actual_q``, ``actual_qd``) on ``{ns}/joint_states`` at the
controller's rate, with the ``{ns}/alive/robot`` token, and the bridge's state on
``{ns}/robot_status`` (:mod:`robot_bridge.supervisor`: ready, or error with the controller's
robot and safety mode in words), and never commands motion: joint commands are not even
subscribed to. Commanding motion (servoJ through ur_rtde's control interface, driven by the
supervisor's decisions) is not built yet, and the bridge refuses to start without
``--dry-run``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass, field, replace

from aapf_service.errors import AapfError, ConfigError, RobotError
from aapf_service.kinematics import urdf_joint_limits
from aapf_service.processes import add_log_argument, configure_logging, stop_on_signals
from aapf_service.protocol import RobotStatus, encode_joint_state, encode_robot_status
from aapf_service.rate import Rate
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)
from robot_bridge.bridge import BridgeLoop
from robot_bridge.supervisor import BridgeSupervisor, SupervisorParams
from robot_bridge.ur_rtde import URReceiver

log = logging.getLogger("robot_bridge")
STATUS_PERIOD = 0.1
"""``{ns}/robot_status`` goes out this often [s], and at once on every change."""


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge runs with.

    Attributes:
        robot: The controller's address (its RTDE interface listens on port 30004).
        rate: The controller's rate [Hz]: 125 (CB3, the UR5) or 500 (e-series).
        dry_run: Publish joint states only, never command motion.
        zenoh: Network options.
    """

    robot: str
    rate: float = 125.0
    dry_run: bool = True
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)

    def __post_init__(self) -> None:
        if not self.robot:
            raise ConfigError("robot-ip", self.robot, "the controller's address")
        if self.rate not in (125.0, 500.0):
            raise ConfigError("rate", self.rate, "125 (CB3) or 500 (e-series) Hz")


def main(config: BridgeConfig) -> int:
    if not config.dry_run:
        log.error(
            "commanding motion through ur_rtde is not built yet: run with --dry-run "
            "(joint states only)"
        )
        return 2
    stop = stop_on_signals()
    keys = config.zenoh.keys
    session = client_options(config.zenoh).open()
    robot: URReceiver | None = None
    try:
        states = session.declare_publisher(keys.joint_states, express=True)
        statuses = session.declare_publisher(keys.robot_status)
        rate = Rate(1.0 / config.rate)
        lower, upper = urdf_joint_limits()
        supervisor = BridgeSupervisor(
            SupervisorParams(lower, upper, period=1.0 / config.rate, dry_run=True)
        )
        last: tuple[RobotStatus | None, float] = (None, -math.inf)

        def publish(status: RobotStatus) -> None:
            """On any change but the stamp at once, else every STATUS_PERIOD."""
            nonlocal last
            previous, sent = last
            changed = previous is None or replace(previous, stamp=status.stamp) != status
            if changed and status.state == "error":
                log.error("robot status: error: %s", status.reason)
            if changed or status.stamp - sent >= STATUS_PERIOD:
                statuses.put(encode_robot_status(status))
                last = (status, status.stamp)

        # Say so on the wire while connecting, and why if it fails, before exiting.
        publish(supervisor.step(None, None, time.monotonic()).status)
        try:
            robot = URReceiver(config.robot, config.rate)
        except RobotError as error:
            publish(supervisor.fail(str(error), time.monotonic()).status)
            return 1
        token = session.liveliness().declare_token(keys.alive_robot)
        log.info(
            "bridge to %s at %.0f Hz (dry run: joint states only, no motion) on namespace %s",
            config.robot,
            config.rate,
            keys.ns,
        )
        loop = BridgeLoop(supervisor, robot, None)
        modes = ("", "")
        while not stop.is_set():
            output = loop.cycle(None, rate.tick_started())
            publish(output.status)
            if output.joint_state is None:
                log.error("lost the RTDE connection to %s: stopping", config.robot)
                return 1
            status = output.status
            if (status.robot_mode, status.safety_mode) != modes:
                modes = (status.robot_mode, status.safety_mode)
                log.info("robot mode %s, safety mode %s", *modes)
            states.put(encode_joint_state(output.joint_state))
            rate.sleep()
        token.undeclare()
    finally:
        session.close()
        if robot is not None:
            robot.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-bridge", description="a UR5 through ur_rtde")
    parser.add_argument("--robot-ip", required=True, help="the controller's address")
    parser.add_argument("--rate", type=float, default=125.0, help="125 (CB3) or 500 [Hz]")
    parser.add_argument(
        "--dry-run", action="store_true", help="publish joint states only, never move"
    )
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        config = BridgeConfig(
            robot=args.robot_ip,
            rate=args.rate,
            dry_run=args.dry_run,
            zenoh=zenoh_options_from_args(args),
        )
    except AapfError as error:
        parser.error(str(error))
    return main(config)


if __name__ == "__main__":
    sys.exit(cli())
