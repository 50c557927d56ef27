"""The cell in 3-D (viser): the arm at its measured joint state, the obstacles, the goal, the
control spheres coloured by clearance and the grasp point's trail.

:class:`CellScene` draws a :class:`~aapf_service.view.feed.CellSnapshot`; it only reads. The
obstacle spheres are one batched mesh per source (one draw call for thousands), fading as their
ttl runs out; a source's set is sent to the browser again only when it changed. The control
spheres' colours go from red at the safety distance to green at ``CLEARANCE_GREEN`` from the
nearest live obstacle, computed with the planner's own kinematics and distances.
"""

from __future__ import annotations

import colorsys
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import trimesh
import viser

from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import (
    quaternion_from_rotation,
    rotation_from_quaternion,
    rotation_from_rpy,
)
from aapf_service.protocol import GoalRequest
from aapf_service.view.arm_meshes import ArmMesh, MeshKind, arm_meshes
from aapf_service.view.feed import CellSnapshot

FloatArray = npt.NDArray[np.float64]
ARM_COLOUR = (170, 180, 195)
TOOL_COLOUR = (80, 90, 110)
CLEARANCE_GREEN = 0.10
"""Clearance at and beyond which a control sphere is drawn green [m]."""
TRAIL_POINTS = 600
"""Grasp-point positions kept for the trail."""
TRAIL_STEP = 0.003
"""The trail takes a new point when the grasp point moved this far [m]."""
CAMERA_POSITION = (0.35, -1.35, 0.85)
"""Where a new browser's camera starts, in the world [m]."""
CAMERA_LOOK_AT = (-0.45, 0.0, 0.35)
SOURCE_HUES = (0.58, 0.08, 0.78, 0.33, 0.95, 0.15)


def wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """viser's (w, x, y, z) quaternion of a rotation matrix."""
    x, y, z, w = (float(v) for v in quaternion_from_rotation(rotation))
    return (w, x, y, z)


def goal_rotation(goal: GoalRequest) -> FloatArray | None:
    """The goal's orientation as a rotation matrix (``None``: position only)."""
    if goal.quaternion is not None:
        return rotation_from_quaternion(goal.quaternion)
    if goal.rpy is not None:
        return rotation_from_rpy(goal.rpy)
    return None


def clearance_colours(clearance: FloatArray, safety_distance: float) -> npt.NDArray[np.uint8]:
    """RGB per clearance [m]: red at or below ``safety_distance``, green from
    :data:`CLEARANCE_GREEN`, yellow between."""
    span = max(CLEARANCE_GREEN - safety_distance, 1e-6)
    share = np.clip((clearance - safety_distance) / span, 0.0, 1.0)
    hue = share * (1.0 / 3.0)  # 0 red -> 1/3 green
    rgb = [colorsys.hsv_to_rgb(float(h), 0.85, 0.95) for h in hue]
    return (np.array(rgb).reshape(-1, 3) * 255).astype(np.uint8)


def fade(remaining: float) -> float:
    """How much of a set is drawn, from the share of its ttl left: 1 over the first half (a
    source that refreshes its set in time never fades), then down to 0 in steps of a tenth."""
    if remaining >= 0.5:
        return 1.0
    return round(2.0 * remaining, 1)


def source_colour(index: int) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb(SOURCE_HUES[index % len(SOURCE_HUES)], 0.55, 0.9)
    return (int(255 * r), int(255 * g), int(255 * b))


@dataclass
class _SourceDrawing:
    handle: viser.BatchedMeshHandle
    arrays: ObstacleArrays
    count: int
    remaining: float = -1.0


class CellScene:
    """Draws snapshots of the cell into a viser server's scene."""

    def __init__(
        self,
        server: viser.ViserServer,
        robot: RobotModel,
        safety_distance: float,
        meshes: MeshKind = "collision",
    ):
        self.server = server
        self.robot = robot
        self.safety_distance = safety_distance
        scene = server.scene
        scene.set_up_direction("+z")
        # looking at the arm's workspace from its front right, the base at the left
        server.initial_camera.position = CAMERA_POSITION
        server.initial_camera.look_at = CAMERA_LOOK_AT
        scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1, position=(0.0, 0.0, 0.0))
        self._meshes: tuple[ArmMesh, ...] = arm_meshes(robot, meshes)
        self._mesh_handles = [
            scene.add_mesh_simple(
                f"/arm/{mesh.name}",
                mesh.vertices.astype(np.float32),
                mesh.faces.astype(np.uint32),
                color=TOOL_COLOUR if mesh.name == "tool" else ARM_COLOUR,
                cast_shadow=False,
                receive_shadow=False,
                visible=False,
            )
            for mesh in self._meshes
        ]
        # 80 triangles a sphere: thousands of them stay cheap in a browser without a GPU
        sphere = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
        self._sphere_vertices = np.asarray(sphere.vertices, dtype=np.float32)
        self._sphere_faces = np.asarray(sphere.faces, dtype=np.uint32)
        n = len(robot.radii)
        self._control = scene.add_batched_meshes_simple(
            "/arm/control_spheres",
            self._sphere_vertices,
            self._sphere_faces,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            batched_positions=np.zeros((n, 3)),
            batched_scales=np.asarray(robot.radii, dtype=np.float32),
            batched_colors=np.full((n, 3), 128, dtype=np.uint8),
            opacity=0.2,
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        self._goal = scene.add_frame(
            "/goal", axes_length=0.08, axes_radius=0.004, origin_radius=0.008, visible=False
        )
        self._target = scene.add_icosphere(
            "/target", radius=0.008, color=(240, 200, 40), visible=False
        )
        self._trail: deque[FloatArray] = deque(maxlen=TRAIL_POINTS)
        self._sources: dict[str, _SourceDrawing] = {}
        self._show_control_spheres = True
        self._spheres_toggled = False
        self._drawn_position: tuple[float, ...] | None = None
        self._drawn_goal: tuple[object, object, object] | None = None
        self.configuration: Configuration | None = None

    # -- drawing ----------------------------------------------------------------------------
    def draw(self, snapshot: CellSnapshot, now: float) -> None:
        """Bring the scene to ``snapshot`` at ``now`` [s, the feed's clock]. Only what changed
        is sent to the browser: an arm at rest and unchanged obstacles cost nothing."""
        live, obstacles_changed = self._draw_obstacles(snapshot, now)
        state = snapshot.joint_state
        moved = state is not None and (
            self._drawn_position is None or state.position != self._drawn_position
        )
        if state is not None and (moved or obstacles_changed or self._spheres_toggled):
            config = self.robot.configuration(state.position)
            self.configuration = config
            self._draw_arm(config, live)
            self._draw_trail(config.grasp_position)
            self._drawn_position = state.position
            self._spheres_toggled = False
        self._draw_goal(snapshot)

    @property
    def show_control_spheres(self) -> bool:
        return self._show_control_spheres

    @show_control_spheres.setter
    def show_control_spheres(self, value: bool) -> None:
        self._show_control_spheres = value
        self._spheres_toggled = True

    def _draw_arm(self, config: Configuration, obstacles: ObstacleArrays | None) -> None:
        for mesh, handle in zip(self._meshes, self._mesh_handles, strict=True):
            placement = mesh.placement(config)
            handle.position = placement[:3, 3].copy()
            handle.wxyz = wxyz(placement[:3, :3])
            handle.visible = True
        control = self._control
        control.visible = self.show_control_spheres
        if not self.show_control_spheres:
            return
        control.batched_positions = config.point_positions.astype(np.float32)
        if obstacles is not None and len(obstacles):
            clearance = config.obstacle_distances(obstacles).min(axis=1)
        else:
            clearance = np.full(len(self.robot.radii), np.inf)
        control.batched_colors = clearance_colours(clearance, self.safety_distance)

    def _draw_obstacles(
        self, snapshot: CellSnapshot, now: float
    ) -> tuple[ObstacleArrays | None, bool]:
        """Each source's spheres, fading with their ttl (in steps of a tenth); the live ones,
        packed together, and whether any drawing changed."""
        live = []
        changed = False
        for index, (source, entry) in enumerate(sorted(snapshot.obstacles.items())):
            arrays = entry.arrays
            drawing = self._sources.get(source)
            # (a set published again unchanged is the same arrays: nothing to send)
            if drawing is None or drawing.arrays is not arrays:
                changed = True
                if drawing is not None and drawing.count != len(arrays):
                    drawing.handle.remove()
                    drawing = None
                if drawing is None:
                    handle = self.server.scene.add_batched_meshes_simple(
                        f"/obstacles/{source}",
                        self._sphere_vertices,
                        self._sphere_faces,
                        batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(arrays), 1)),
                        batched_positions=arrays.centers.astype(np.float32),
                        batched_scales=np.maximum(arrays.radii, 1e-4).astype(np.float32),
                        batched_colors=source_colour(index),
                        lod="off",
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                    drawing = _SourceDrawing(handle, arrays, len(arrays))
                    self._sources[source] = drawing
                else:
                    drawing.handle.batched_positions = arrays.centers.astype(np.float32)
                    drawing.handle.batched_scales = np.maximum(arrays.radii, 1e-4).astype(
                        np.float32
                    )
                    drawing.arrays = arrays
            remaining = fade(entry.remaining(now))
            if remaining != drawing.remaining:
                changed = True
                drawing.remaining = remaining
                drawing.handle.visible = remaining > 0.0 and len(arrays) > 0
                # opaque while fresh: a material that turns transparent and back is compiled
                # again each time, and a browser rendering in software then draws nothing
                drawing.handle.opacity = None if remaining >= 1.0 else 0.25 + 0.75 * remaining
            if remaining > 0.0 and len(arrays):
                live.append(arrays)
        for source in set(self._sources) - set(snapshot.obstacles):
            self._sources.pop(source).handle.remove()
            changed = True
        return (ObstacleArrays.concatenate(live) if live else None), changed

    def _draw_trail(self, grasp: FloatArray) -> None:
        if self._trail and float(np.linalg.norm(grasp - self._trail[-1])) < TRAIL_STEP:
            return
        self._trail.append(grasp.copy())
        if len(self._trail) < 2:
            return
        points = np.array(self._trail)
        segments = np.stack((points[:-1], points[1:]), axis=1).astype(np.float32)
        self.server.scene.add_line_segments(
            "/trail", segments, colors=(240, 200, 40), thickness=0.003
        )

    def _draw_goal(self, snapshot: CellSnapshot) -> None:
        status = snapshot.status or {}
        drawn = (snapshot.goal, status.get("target"), status.get("phase"))
        if drawn == self._drawn_goal:
            return
        self._drawn_goal = drawn
        goal = snapshot.goal
        self._goal.visible = goal is not None
        if goal is not None:
            self._goal.position = goal.position
            rotation = goal_rotation(goal)
            self._goal.wxyz = wxyz(rotation) if rotation is not None else (1.0, 0.0, 0.0, 0.0)
            self._goal.show_axes = rotation is not None
        target = (snapshot.status or {}).get("target")
        phase = (snapshot.status or {}).get("phase", "")
        self._target.visible = target is not None and phase == "pregrasp"
        if target is not None:
            self._target.position = np.array(target, dtype=np.float64)

    @property
    def sources_drawn(self) -> dict[str, int]:
        """Spheres drawn per source (for tests and the panel)."""
        return {source: drawing.count for source, drawing in self._sources.items()}

    @property
    def trail(self) -> FloatArray:
        """The grasp point's trail, shape (K, 3) [m]."""
        return np.array(self._trail).reshape(-1, 3)
