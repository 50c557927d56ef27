"""Scenes: obstacles for the planner, bodies for the sim, a start pose and a grasp goal.

Scene files are TOML (``aapf_service/scenes/*.toml``, format in ``docs/scenes.md``); all
coordinates are in ``base_link`` [m]. The paper's printer scene is ``scenes/printer.toml``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.obstacles import Obstacle
from aapf_service.orientation import quaternion_from_rotation, rotation_from_rpy

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PanelWindow:
    """A wall in the plane ``x = plane_x`` with a rectangular opening.

    The wall is physical: any part of the arm that crosses the plane outside the opening went
    through the wall. The wall is treated as unbounded in y and z.

    Attributes:
        plane_x: The wall's plane [m].
        y_min, y_max, z_min, z_max: The opening [m].
    """

    plane_x: float
    y_min: float
    y_max: float
    z_min: float
    z_max: float

    def contains(self, y: float, z: float, margin: float = 0.0) -> bool:
        """Whether ``(y, z)`` lies in the opening shrunk by ``margin`` [m] on every side."""
        return (
            self.y_min + margin <= y <= self.y_max - margin
            and self.z_min + margin <= z <= self.z_max - margin
        )


@dataclass(frozen=True)
class Scene:
    """A planning problem.

    Attributes:
        name: Short name.
        obstacles: Spheres for the planner.
        start: Start joint positions [rad], in the project's joint order.
        goal_position: Grasp point goal [m].
        goal_quaternion: Goal orientation ``[x, y, z, w]``, or ``None`` to use the grasp frame's
            orientation at ``start``.
        panel: A wall the arm must only cross through its opening, or ``None``.
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    start: tuple[float, ...]
    goal_position: tuple[float, float, float]
    goal_quaternion: tuple[float, float, float, float] | None
    panel: PanelWindow | None


@dataclass(frozen=True)
class Body:
    """A collision body of a simulated scene (PyBullet), in the world frame.

    Attributes:
        name: Name, reported with contacts.
        shape: ``"box"`` or ``"sphere"``.
        center: Centre [m].
        half_extents: Box half extents [m] (boxes).
        radius: Sphere radius [m] (spheres).
    """

    name: str
    shape: str
    center: tuple[float, float, float]
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0


@dataclass(frozen=True)
class SceneCamera:
    """A depth camera of a scene: its name, where it stands and what it looks at [m]."""

    name: str
    position: tuple[float, float, float]
    target: tuple[float, float, float]


OVERVIEW_CAMERA = SceneCamera("front", (1.6, -0.9, 1.3), (0.3, 0.1, 0.35))
"""The camera a scene without ``[[cameras]]`` has: in front of the robot and to its right,
1.3 m up, looking at the workspace (the sim camera's default)."""


@dataclass(frozen=True)
class SceneFile:
    """A scene file: the planner's spheres, the sim's bodies, a start and a goal.

    Attributes:
        scene: Start, goal, the explicitly listed spheres and the panel (see :class:`Scene`).
        grid_spheres: Spheres generated from ``[[sphere_grids]]`` (e.g. covering a panel).
        bodies: Collision bodies for the sim.
        description: In words.
        cameras: The depth cameras looking at this cell (``[[cameras]]``); none listed: one
            camera ``front`` where the sim camera stands by default.
    """

    scene: Scene
    grid_spheres: tuple[Obstacle, ...]
    bodies: tuple[Body, ...]
    description: str
    cameras: tuple[SceneCamera, ...] = ()

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """Every sphere the planner should see."""
        return self.scene.obstacles + self.grid_spheres


SCENES_DIR = Path(__file__).parent / "scenes"


def scene_path(name_or_path: str) -> Path:
    """A shipped scene by name (``printer``), or a path to a scene file."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    return SCENES_DIR / f"{name_or_path}.toml"


def _vector(data: dict[str, Any], key: str, length: int, where: str) -> tuple[float, ...]:
    value = data.get(key)
    if not isinstance(value, list) or len(value) != length:
        raise ConfigError(f"{where}.{key}", value, f"a list of {length} numbers")
    try:
        numbers = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}", value, f"a list of {length} numbers") from None
    if not all(math.isfinite(v) for v in numbers):
        raise ConfigError(f"{where}.{key}", value, "finite numbers")
    return numbers


def _grid(data: dict[str, Any], where: str) -> list[Obstacle]:
    """Spheres on a plane normal to x, y or z: the plane's axis has a number (``x = -0.76``),
    the other two have ranges (``y = [a, b]``, ``z = [c, d]``), optionally ``exclude_<axis>``
    ranges for an opening."""
    planes = [axis for axis in "xyz" if isinstance(data.get(axis), int | float)]
    if len(planes) != 1:
        raise ConfigError(f"{where}", data, "one of x, y, z as a number (the plane)")
    normal = planes[0]
    u_axis, v_axis = (axis for axis in "xyz" if axis != normal)
    offset = float(data[normal])
    u_range = _vector(data, u_axis, 2, where)
    v_range = _vector(data, v_axis, 2, where)
    spacing = float(data["spacing"])
    if not spacing > 0.0:
        raise ConfigError(f"{where}.spacing", spacing, "> 0 m")
    exclude_u = (
        _vector(data, f"exclude_{u_axis}", 2, where) if f"exclude_{u_axis}" in data else None
    )
    exclude_v = (
        _vector(data, f"exclude_{v_axis}", 2, where) if f"exclude_{v_axis}" in data else None
    )
    us = np.arange(u_range[0], u_range[1] + 1e-9, spacing)
    vs = np.arange(v_range[0], v_range[1] + 1e-9, spacing)
    index = {axis: k for k, axis in enumerate("xyz")}
    spheres: list[Obstacle] = []
    for u in us:
        for v in vs:
            inside = (
                exclude_u is not None
                and exclude_v is not None
                and exclude_u[0] < u < exclude_u[1]
                and exclude_v[0] < v < exclude_v[1]
            )
            if inside:
                continue
            center = [0.0, 0.0, 0.0]
            center[index[normal]] = offset
            center[index[u_axis]] = float(u)
            center[index[v_axis]] = float(v)
            spheres.append(
                Obstacle(
                    f"{data['id']}_{len(spheres)}",
                    (center[0], center[1], center[2]),
                    influence=float(data["influence"]),
                    radius=float(data.get("radius", 0.0)),
                    gain=float(data["gain"]) if "gain" in data else None,
                    adaptive=bool(data.get("adaptive", False)),
                )
            )
    return spheres


def load_scene(name_or_path: str) -> SceneFile:
    """Load a scene file (format: ``docs/scenes.md``); raises :class:`ConfigError`."""
    path = scene_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        known = ", ".join(sorted(p.stem for p in SCENES_DIR.glob("*.toml")))
        raise ConfigError("scene", name_or_path, f"a scene file or one of: {known}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError("scene", str(path), f"valid TOML ({error})") from None
    try:
        start = _vector(data, "start", 6, "scene")
        goal = data.get("goal", {})
        quaternion = None
        if "quaternion" in goal:
            quaternion = _vector(goal, "quaternion", 4, "goal")
        elif "rpy" in goal:
            rpy = _vector(goal, "rpy", 3, "goal")
            quaternion = tuple(quaternion_from_rotation(rotation_from_rpy(rpy)))
        spheres = tuple(
            Obstacle(
                str(s["id"]),
                _vector(s, "center", 3, f"spheres.{s.get('id')}"),  # type: ignore[arg-type]
                influence=float(s["influence"]),
                radius=float(s.get("radius", 0.0)),
                gain=float(s["gain"]) if "gain" in s else None,
                adaptive=bool(s.get("adaptive", False)),
            )
            for s in data.get("spheres", [])
        )
        grid = tuple(
            sphere
            for index, g in enumerate(data.get("sphere_grids", []))
            for sphere in _grid(g, f"sphere_grids[{index}]")
        )
        bodies = []
        for index, b in enumerate(data.get("bodies", [])):
            where = f"bodies[{index}]"
            shape = b.get("shape")
            if shape == "box":
                half = _vector(b, "half_extents", 3, where)
                bodies.append(Body(str(b["name"]), "box", _vector(b, "center", 3, where), half))  # type: ignore[arg-type]
            elif shape == "sphere":
                center = _vector(b, "center", 3, where)
                bodies.append(Body(str(b["name"]), "sphere", center, radius=float(b["radius"])))  # type: ignore[arg-type]
            else:
                raise ConfigError(f"{where}.shape", shape, '"box" or "sphere"')
        cameras = tuple(
            SceneCamera(
                str(c["name"]),
                _vector(c, "position", 3, f"cameras[{index}]"),  # type: ignore[arg-type]
                _vector(c, "target", 3, f"cameras[{index}]"),  # type: ignore[arg-type]
            )
            for index, c in enumerate(data.get("cameras", []))
        )
        names = [c.name for c in cameras]
        if len(set(names)) != len(names) or not all(n and "/" not in n for n in names):
            raise ConfigError("cameras.name", names, "distinct names without '/'")
        panel = (
            PanelWindow(**{k: float(v) for k, v in data["panel"].items()})
            if "panel" in data
            else None
        )
    except KeyError as error:
        raise ConfigError(f"scene {path.name}", str(error), "the field to be present") from None
    except TypeError as error:
        raise ConfigError(f"scene {path.name}", str(error), "fields as documented") from None
    scene = Scene(
        name=str(data.get("name", path.stem)),
        obstacles=spheres,
        start=start,
        goal_position=_vector(goal, "position", 3, "goal"),  # type: ignore[arg-type]
        goal_quaternion=quaternion,  # type: ignore[arg-type]
        panel=panel,
    )
    description = str(data.get("description", ""))
    return SceneFile(scene, grid, tuple(bodies), description, cameras)


def paper_printer_scene() -> Scene:
    """The paper's printer scene (``scenes/printer.toml``) with the paper's spheres only.

    Point obstacles (radius 0), as in the paper: the tray at (-0.9, 0, 0.375) with influence
    0.15 m, AAPF; twelve points of the front window at x = -0.76 with influence 0.09 m, classic
    APF. Start ``[0, -1.5707, 0, -1.5707, 1.5707, 0]``; goal (-0.9, 0, 0.45), inside the tray's
    influence (the GNRON case), with the grasp frame's orientation at the start.
    """
    return load_scene("printer").scene
