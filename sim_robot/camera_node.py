"""``aapf-sim-camera``: a simulated depth camera on ``{ns}/camera/{name}/depth``.

Its PyBullet world holds the scene's bodies and the arm (the sim robot's gripper included); each
frame puts the arm at the newest joint state on ``{ns}/joint_states`` and is stamped with it.
Without a joint state nothing is published (where the arm is would be a guess). The sim's moving
bodies (``{ns}/sim/bodies``: a thrown ball) are put where the sim's newest message has them.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass

import numpy as np
import zenoh

from aapf_service.blas import single_blas_thread
from aapf_service.errors import AapfError
from aapf_service.inbox import LatestSample
from aapf_service.processes import (
    Stoppable,
    add_log_argument,
    configure_logging,
    exit_status,
    stop_on_signals,
)
from aapf_service.protocol import (
    DEPTH_ENCODINGS,
    JointState,
    ProtocolError,
    decode_joint_state,
    decode_sim_bodies,
    encode_depth_image,
)
from aapf_service.rate import Rate
from aapf_service.scene import Body, load_scene
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)
from sim_robot.camera import CameraParams, DepthCamera
from sim_robot.pybullet_backend import PyBulletUR5, SimParams

log = logging.getLogger("sim_camera")


@dataclass(frozen=True)
class CameraNodeConfig:
    """The camera process.

    Attributes:
        zenoh: Network options.
        camera: The camera.
        sim: The robot's model in the camera's world (its gripper).
        scene: Scene name or file whose bodies are rendered (``""``: none).
        encoding: Depth encoding on the wire (:data:`aapf_service.protocol.DEPTH_ENCODINGS`).
    """

    zenoh: ZenohOptions
    camera: CameraParams
    sim: SimParams
    scene: str
    encoding: str = "16UC1"


class CameraNode:
    """Renders and publishes frames at the camera's rate."""

    def __init__(self, session: zenoh.Session, config: CameraNodeConfig) -> None:
        scene = load_scene(config.scene) if config.scene else None
        bodies = scene.bodies if scene is not None else ()
        self.world = PyBulletUR5(config.sim, np.zeros(6), bodies)
        self.camera = DepthCamera(self.world.client, config.camera)
        self.config = config
        keys = config.zenoh.keys
        self._states = LatestSample()
        self._subscriber = session.declare_subscriber(
            keys.joint_states,
            lambda sample: self._states.put(str(sample.key_expr), sample.payload.to_bytes()),
        )
        self._bodies = LatestSample()
        self._bodies_subscriber = session.declare_subscriber(
            keys.sim_bodies,
            lambda sample: self._bodies.put(str(sample.key_expr), sample.payload.to_bytes()),
        )
        self._moving: dict[str, int] = {}
        """The sim's moving bodies in this world: name -> PyBullet id."""
        self.key = keys.camera_depth(config.camera.name)
        self._publisher = session.declare_publisher(self.key)
        self._state: JointState | None = None
        self.frames = 0

    def _newest_state(self) -> JointState | None:
        sample = self._states.take()
        if sample is not None:
            try:
                self._state = decode_joint_state(*sample)
            except ProtocolError as error:
                log.warning("joint state rejected: %s", error)
        return self._state

    def _move_bodies(self) -> None:
        """The sim's moving bodies where its newest message has them."""
        sample = self._bodies.take()
        if sample is None:
            return
        try:
            message = decode_sim_bodies(*sample)
        except ProtocolError as error:
            log.warning("sim bodies rejected: %s", error)
            return
        listed = {body.name for body in message.bodies}
        for name in [n for n in self._moving if n not in listed]:
            self.world.remove_body(self._moving.pop(name))
        for body in message.bodies:
            if body.name in self._moving:
                self.world.move_body(self._moving[body.name], body.center)
            else:
                shape = Body(body.name, "sphere", body.center, radius=body.radius)
                self._moving[body.name] = self.world.add_body(shape)

    def frame(self) -> bool:
        """Render and publish one frame; False if no joint state came yet."""
        state = self._newest_state()
        if state is None:
            return False
        self.world.place(np.array(state.position))
        self._move_bodies()
        self.frames += 1
        image = self.camera.image(state.stamp, self.frames)
        self._publisher.put(encode_depth_image(image, self.config.encoding))
        return True

    def run(self, stop: Stoppable) -> None:
        rate = Rate(1.0 / self.config.camera.rate)
        while not stop.is_set():
            self.frame()
            rate.sleep()

    def close(self) -> None:
        self.world.close()


def main(config: CameraNodeConfig) -> int:
    single_blas_thread()
    stop = stop_on_signals()
    with client_options(config.zenoh).open() as session:
        node = CameraNode(session, config)
        try:
            c = config.camera
            log.info(
                "camera %s: %d x %d at %.0f Hz on %s, scene %s",
                c.name,
                c.width,
                c.height,
                c.rate,
                node.key,
                config.scene or "none",
            )
            node.run(stop)
        finally:
            node.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    defaults = CameraParams()
    parser = argparse.ArgumentParser(prog="aapf-sim-camera", description="simulated depth camera")
    parser.add_argument("--scene", default="", help="scene name (e.g. printer) or file")
    parser.add_argument("--name", default=defaults.name, help="the camera's name")
    parser.add_argument(
        "--position",
        type=float,
        nargs=3,
        help=f"[m] [the scene's camera of this name, else {defaults.position}]",
    )
    parser.add_argument(
        "--target",
        type=float,
        nargs=3,
        help=f"[m] [the scene's camera of this name, else {defaults.target}]",
    )
    parser.add_argument("--size", type=int, nargs=2, default=(defaults.width, defaults.height))
    parser.add_argument("--vertical-fov", type=float, default=defaults.vertical_fov, help="[rad]")
    parser.add_argument("--rate", type=float, default=defaults.rate, help="[Hz]")
    parser.add_argument("--noise", type=float, default=defaults.noise, help="std at 1 m [m]")
    parser.add_argument("--dropout", type=float, default=defaults.dropout, help="fraction")
    parser.add_argument("--encoding", choices=tuple(DEPTH_ENCODINGS), default="16UC1")
    add_log_argument(parser)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)
    try:
        position, target = defaults.position, defaults.target
        listed = {c.name: c for c in load_scene(args.scene).cameras} if args.scene else {}
        if args.name in listed:
            position, target = listed[args.name].position, listed[args.name].target
        if args.position is not None:
            position = tuple(args.position)
        if args.target is not None:
            target = tuple(args.target)
        config = CameraNodeConfig(
            zenoh=zenoh_options_from_args(args),
            camera=CameraParams(
                name=args.name,
                position=position,
                target=target,
                width=args.size[0],
                height=args.size[1],
                vertical_fov=args.vertical_fov,
                rate=args.rate,
                noise=args.noise,
                dropout=args.dropout,
            ),
            sim=SimParams(),
            scene=args.scene,
            encoding=args.encoding,
        )
    except AapfError as error:
        parser.error(str(error))
    return exit_status("aapf-sim-camera", lambda: main(config))


if __name__ == "__main__":
    sys.exit(cli())
