"""``python -m sim_robot`` / ``aapf-sim``: the simulated UR5 on the wire contract."""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from aapf_service.blas import single_blas_thread
from aapf_service.errors import AapfError
from aapf_service.heap import freeze_startup_heap
from aapf_service.kinematics import urdf_joint_limits
from aapf_service.processes import add_log_argument, configure_logging, exit_status, stop_on_signals
from aapf_service.protocol import SimContacts, encode_sim_bodies, encode_sim_contacts
from aapf_service.rate import Rate
from aapf_service.scene import SceneFile, load_scene
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)
from robot_bridge.command_rules import add_speed_limit_argument, speed_limits
from robot_bridge.node import NodeParams, NodeRunner, RobotNode
from sim_robot.pybullet_backend import PyBulletUR5, SimParams
from sim_robot.throw import ThrownBall, ThrowParams

log = logging.getLogger("sim_robot")
CONTACT_RATE = 25.0
"""Contact reports per second [Hz]."""


@dataclass(frozen=True)
class SimConfig:
    """Everything the sim process runs with.

    Attributes:
        zenoh: Network options.
        node: Robot rate and command timeout.
        sim: Physics.
        scene: Scene name or file whose bodies are loaded ("" for none).
        start: Start joint positions [rad] (empty: the scene's, else upright).
        throw: A ball thrown at the arm once it moves, or ``None``.
    """

    zenoh: ZenohOptions
    node: NodeParams
    sim: SimParams
    scene: str
    start: tuple[float, ...]
    throw: ThrowParams | None = None


UPRIGHT = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)


def main(config: SimConfig) -> int:
    """Run the simulated robot until SIGINT or SIGTERM."""
    scene: SceneFile | None = load_scene(config.scene) if config.scene else None
    start = config.start or (scene.scene.start if scene is not None else UPRIGHT)
    backend = PyBulletUR5(config.sim, np.array(start), scene.bodies if scene is not None else ())
    lower, upper = urdf_joint_limits()  # the limits only: no collision model to build
    stop = stop_on_signals()
    session = client_options(config.zenoh).open()
    keys = config.zenoh.keys
    try:
        node = NodeRunner(
            RobotNode(backend, config.node, np.array(lower), np.array(upper)), session, keys
        )
        contacts_publisher = session.declare_publisher(keys.sim_contacts)
        ball = ThrownBall(backend, config.throw) if config.throw is not None else None
        bodies_publisher = session.declare_publisher(keys.sim_bodies) if ball else None
        rate = Rate(1.0 / config.node.rate)
        every = max(1, round(config.node.rate / CONTACT_RATE))
        ever = math.inf
        cycles = 0
        thrown_said = False
        log.info(
            "sim robot: scene %s, %d bodies, %.0f Hz",
            config.scene or "none",
            len(backend.bodies),
            config.node.rate,
        )
        single_blas_thread()
        freeze_startup_heap()
        while not stop.is_set():
            node.cycle()
            cycles += 1
            if ball is not None and bodies_publisher is not None:
                _, velocity = backend.read()
                bodies = ball.cycle(time.monotonic(), velocity)
                bodies_publisher.put(encode_sim_bodies(bodies))
                if ball.throw.flight is not None and not bodies.bodies and not thrown_said:
                    thrown_said = True
                    log.info("the ball is gone: closest to the robot %.3f m", ball.closest)
            if cycles % every == 0:
                closest = backend.closest()
                distance = closest.distance if closest is not None else math.inf
                ever = min(ever, distance)
                report = SimContacts(
                    stamp=rate.tick_started(),
                    contacts=tuple((c.link, c.body, c.distance) for c in backend.contacts()),
                    min_distance=distance,
                    closest_link=closest.link if closest else "",
                    closest_body=closest.body if closest else "",
                    contact_steps=backend.contact_steps,
                    steps=backend.steps,
                    min_distance_ever=ever,
                )
                contacts_publisher.put(encode_sim_contacts(report))
            rate.sleep()
    finally:
        session.close()
        backend.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-sim", description="the simulated UR5 (PyBullet)")
    parser.add_argument("--scene", default="", help="scene name (e.g. printer) or file")
    parser.add_argument("--start", type=float, nargs=6, metavar="Q", help="start joints [rad]")
    parser.add_argument("--rate", type=float, default=125.0, help="robot rate [Hz]: 125 or 500")
    parser.add_argument("--command-timeout", type=float, default=0.1, help="[s]")
    add_speed_limit_argument(parser, "is not followed, as the UR bridge does")
    parser.add_argument("--time-step", type=float, default=0.001, help="physics step [s]")
    parser.add_argument("--gui", action="store_true", help="open PyBullet's window")
    parser.add_argument(
        "--floor-height", type=float, default=0.0, help="the surface the robot stands on [m]"
    )
    parser.add_argument(
        "--no-floor", action="store_true", help="no floor: the arm below it is no contact"
    )
    throw = parser.add_argument_group("a ball thrown at the arm once it moves")
    throw_defaults = ThrowParams((0.0, 0.0, 0.0))
    throw.add_argument("--throw-from", type=float, nargs=3, metavar="X", help="origin [m]")
    throw.add_argument("--throw-at", default=throw_defaults.link, help="the link aimed at")
    throw.add_argument("--throw-flight", type=float, default=throw_defaults.flight, help="[s]")
    throw.add_argument(
        "--throw-after", type=float, default=throw_defaults.after, help="after motion starts [s]"
    )
    throw.add_argument("--throw-radius", type=float, default=throw_defaults.radius, help="[m]")
    throw.add_argument(
        "--throw-gravity", type=float, default=throw_defaults.gravity, help="[m/s^2]"
    )
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        config = SimConfig(
            zenoh=zenoh_options_from_args(args),
            node=NodeParams(
                rate=args.rate,
                command_timeout=args.command_timeout,
                max_velocity=speed_limits(args.max_velocity),
            ),
            sim=SimParams(
                time_step=args.time_step,
                gui=args.gui,
                floor=not args.no_floor,
                floor_height=args.floor_height,
            ),
            scene=args.scene,
            start=tuple(args.start) if args.start else (),
            throw=ThrowParams(
                origin=tuple(args.throw_from),
                link=args.throw_at,
                flight=args.throw_flight,
                after=args.throw_after,
                radius=args.throw_radius,
                gravity=args.throw_gravity,
            )
            if args.throw_from is not None
            else None,
        )
    except AapfError as error:
        parser.error(str(error))
    return exit_status("aapf-sim", lambda: main(config))


if __name__ == "__main__":
    sys.exit(cli())
