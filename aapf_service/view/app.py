"""The live view as one object: the feed, the 3-D scene and the panel, refreshed at a rate.

:class:`CellView` is what ``aapf-view`` runs and what the tests drive: ``refresh(now)`` polls
the wire once and redraws. It is a client of the wire contract like any other; the only thing
it sends is a goal request or a cancel on ``{ns}/goal``, when the user asks for one.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import viser
import zenoh

from aapf_service.client import PlannerClient
from aapf_service.config import ServiceConfig, load_config
from aapf_service.errors import ConfigError
from aapf_service.kinematics import RobotModel
from aapf_service.processes import Stoppable
from aapf_service.protocol import GoalRequest, Keys
from aapf_service.rate import Rate
from aapf_service.session import ZenohOptions, client_options
from aapf_service.view.arm_meshes import MESH_KINDS, MeshKind
from aapf_service.view.feed import CellFeed, CellSnapshot
from aapf_service.view.panel import ViewPanel
from aapf_service.view.scene3d import CellScene

log = logging.getLogger("aapf_service.view")

SCENES = ("printer", "shelf_slot", "side_window")
"""The shipped scenes whose goals the panel offers."""


@dataclass(frozen=True)
class ViewConfig:
    """``aapf-view``.

    Attributes:
        zenoh: How to reach the cell.
        host: Address the web page is served on (loopback by default: the page can send
            goals, so serving it to a network is a choice, ``--host 0.0.0.0``).
        port: TCP port of the web page.
        rate: Redraws a second [Hz].
        planner_config: The planner's TOML file, for its model (the tool) and safety
            distance (``""``: the defaults).
        meshes: The arm's meshes: ``"collision"`` (light: a browser without a GPU renders in
            software) or ``"visual"``.
    """

    zenoh: ZenohOptions
    host: str = "127.0.0.1"
    port: int = 8080
    rate: float = 20.0
    planner_config: str = ""
    meshes: MeshKind = "collision"

    def __post_init__(self) -> None:
        if self.meshes not in MESH_KINDS:
            raise ConfigError("meshes", self.meshes, f"one of {', '.join(MESH_KINDS)}")
        if not (0 < self.port < 65536):
            raise ConfigError("port", self.port, "a TCP port in 1..65535")
        if not (math.isfinite(self.rate) and 0.5 <= self.rate <= 60.0):
            raise ConfigError("rate", self.rate, "in [0.5, 60] Hz")

    @property
    def address(self) -> str:
        return f"http://{self.host}:{self.port}"


def scene_goals(robot: RobotModel) -> dict[str, GoalRequest]:
    """The shipped scenes' goals, by scene name."""
    from aapf_service.demo import goal_of  # the demo's own goal of a scene

    return {name: goal_of(name, robot) for name in SCENES}


class CellView:
    """Feed, scene and panel of one namespace, served by ``server``."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        server: viser.ViserServer,
        planner: ServiceConfig,
        meshes: MeshKind = "collision",
    ) -> None:
        self.robot = RobotModel(planner.model)
        self.feed = CellFeed(session, keys, planner.fields.repulsive_gain)
        self.scene = CellScene(server, self.robot, planner.clearance.safety_distance, meshes)
        self.client = PlannerClient(session, keys)
        self.panel = ViewPanel(
            server, self.client.send_goal, lambda: self.client.cancel("*"), scene_goals(self.robot)
        )
        self.panel.show_spheres.on_update(
            lambda _: setattr(self.scene, "show_control_spheres", self.panel.show_spheres.value)
        )
        self.snapshot = CellSnapshot()

    def refresh(self, now: float | None = None) -> CellSnapshot:
        """Poll the wire once and redraw; the snapshot drawn."""
        now = time.monotonic() if now is None else now
        snapshot = self.feed.poll()
        self.scene.draw(snapshot, now)
        config = self.scene.configuration
        grasp = (config.grasp_position, config.grasp_rotation) if config is not None else None
        self.panel.update(snapshot, grasp)
        self.snapshot = snapshot
        return snapshot

    def close(self) -> None:
        self.feed.close()


def main(config: ViewConfig, stop: Stoppable) -> int:
    """Serve the view until ``stop`` is set."""
    planner = load_config(Path(config.planner_config)) if config.planner_config else ServiceConfig()
    server = viser.ViserServer(host=config.host, port=config.port, label="aapf", verbose=False)
    try:
        with client_options(config.zenoh).open() as session:
            view = CellView(session, config.zenoh.keys, server, planner, config.meshes)
            print(f"view: {config.address}", flush=True)
            log.info("serving the view of namespace %s on %s", config.zenoh.ns, config.address)
            rate = Rate(1.0 / config.rate)
            try:
                while not stop.is_set():
                    try:
                        view.refresh()
                    except Exception:  # a bad frame must not end the view: log, go on
                        log.exception("redrawing the view failed")
                    rate.sleep()
            finally:
                view.close()
    finally:
        server.stop()
    return 0
