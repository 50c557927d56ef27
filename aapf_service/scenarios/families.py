"""Scenario families: seeded planning problems the printer tuning never saw.

Every scenario is generated from ``(family, seed)`` alone, so a run can be repeated and a
failure looked at again. Each holds the scene twice: as *bodies* (boxes and spheres, what the
independent mesh judge checks contacts against) and as the obstacle *spheres* the planners are
given (boards covered by a grid of spheres, as a perception process would publish them).

Reachable and collision-free by construction, on both collision models: a scenario is kept only
if damped least-squares inverse kinematics from one of several seeds reaches the goal pose
within the joint limits where the URDF's collision meshes with the tool keep
:data:`GOAL_CLEARANCE` from every body and do not touch themselves, and the planner's own
collision model (control spheres against the obstacle spheres, self pairs) keeps every safety
distance with :data:`MODEL_MARGIN` to spare; and if the start is as clear
(:data:`START_CLEARANCE` on the meshes, :data:`MODEL_START_MARGIN` beyond the safety distance in
the model). Otherwise the generator draws again from the same random stream (at most
:data:`ATTEMPTS` times). Checking the meshes alone would keep goals that the planner's spheres,
which are larger than the meshes, rightly refuse (a first run did: 2 of its first 14 scenarios).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from aapf_service.clearance import ArmClearance, ClearanceParams
from aapf_service.errors import ConfigError
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.kinematics import RobotModel
from aapf_service.orientation import (
    quaternion_from_rotation,
    rotation_from_quaternion,
    rotation_from_rpy,
)
from aapf_service.perception import pack_set
from aapf_service.protocol import GoalRequest, ObstacleSet, Sphere
from aapf_service.scene import Body, load_scene

FloatArray = npt.NDArray[np.float64]
HOME = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
"""The shipped scenes' start [rad] (the arm upright)."""
GOAL_CLEARANCE = 0.02
"""The goal configuration's meshes keep this far from every body [m]."""
START_CLEARANCE = 0.03
"""The start's meshes keep this far from every body [m]."""
MODEL_MARGIN = 0.005
"""At the goal configuration the planner's model keeps this much beyond its safety distances [m]."""
MODEL_START_MARGIN = 0.02
"""At the start the planner's model keeps this much beyond its safety distance [m]."""
ATTEMPTS = 200
"""Draws per scenario before the generator gives up (a family that cannot be built is a bug)."""
IK_SEEDS = 8
BOARD_SPACING = 0.025
"""Grid spacing of the spheres covering a board [m]: with 2 cm spheres on the mid-plane of a
board 2 cm thick, every point of its surface is inside a sphere (sqrt(s^2/2 + 0.01^2) <= r)."""
BOARD_RADIUS = 0.02
BOARD_INFLUENCE = 0.03
BOARD_GAIN = 1e-5
TOOL_DOWN = (math.pi, 0.0, 0.0)
"""rpy of a tool pointing down (tool z along -z)."""


@dataclass(frozen=True)
class MovingSphere:
    """A sphere that crosses the workspace at constant velocity (both a body and an obstacle).

    Attributes:
        start: Centre at t = 0 (the goal's acceptance) [m].
        velocity: [m/s].
        radius: [m].
        influence: [m].
    """

    start: tuple[float, float, float]
    velocity: tuple[float, float, float]
    radius: float
    influence: float = 0.1

    def center(self, t: float) -> tuple[float, float, float]:
        """Where it is ``t`` [s] after the start."""
        x, y, z = (s + v * t for s, v in zip(self.start, self.velocity, strict=True))
        return (x, y, z)

    def sphere(self, name: str, t: float) -> Sphere:
        """It as an obstacle sphere at ``t`` [s], with its velocity."""
        return Sphere(name, self.center(t), self.radius, self.influence, None, False, self.velocity)

    def body(self, name: str, t: float) -> Body:
        """It as a body of the scene at ``t`` [s] (for the mesh judge)."""
        return ball(name, self.center(t), self.radius)


def moving_spheres(moving: tuple[MovingSphere, ...], t: float) -> tuple[Sphere, ...]:
    """The moving spheres as obstacles at ``t`` [s], named ``moving_k``."""
    return tuple(m.sphere(f"moving_{k}", t) for k, m in enumerate(moving))


def moving_bodies(moving: tuple[MovingSphere, ...], t: float) -> tuple[Body, ...]:
    """The moving spheres as bodies at ``t`` [s], named ``moving_k``."""
    return tuple(m.body(f"moving_{k}", t) for k, m in enumerate(moving))


@dataclass(frozen=True)
class Scenario:
    """One planning problem.

    Attributes:
        family: The family's name.
        seed: The seed it was drawn from.
        start: Start joint positions [rad].
        goal: The goal pose (with its orientation).
        goal_configuration: A configuration at the goal pose with every clearance [rad]: the
            proof that the goal is reachable (planners are not given it).
        bodies: What the mesh judge checks contacts against.
        spheres: The obstacles the planners see.
        moving: Spheres crossing the workspace (bodies and obstacles at once).
        description: In words.
    """

    family: str
    seed: int
    start: tuple[float, ...]
    goal: GoalRequest
    goal_configuration: tuple[float, ...]
    bodies: tuple[Body, ...]
    spheres: tuple[Sphere, ...]
    moving: tuple[MovingSphere, ...] = field(default=())
    description: str = ""

    @property
    def name(self) -> str:
        return f"{self.family}-{self.seed:03d}"


@dataclass(frozen=True)
class Draft:
    """A scenario before the reachability check."""

    goal_position: tuple[float, float, float]
    goal_rotation: FloatArray
    bodies: tuple[Body, ...]
    spheres: tuple[Sphere, ...]
    start: tuple[float, ...] = HOME
    moving: tuple[MovingSphere, ...] = ()
    description: str = ""


def _tuple3(v: npt.ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def board(name: str, center: npt.ArrayLike, half_extents: npt.ArrayLike) -> Body:
    """A box body; its smallest extent is the board's thickness."""
    return Body(name, "box", _tuple3(center), _tuple3(half_extents))


def board_spheres(body: Body) -> tuple[Sphere, ...]:
    """Spheres on the mid-plane of a thin board, covering it (:data:`BOARD_SPACING`)."""
    half = np.array(body.half_extents)
    normal = int(np.argmin(half))
    if half[normal] > 0.0101:
        raise ConfigError(f"board {body.name}", body.half_extents, "a board at most 2 cm thick")
    u, v = (axis for axis in range(3) if axis != normal)
    spheres: list[Sphere] = []
    for a in _grid_line(half[u]):
        for b in _grid_line(half[v]):
            offset = np.zeros(3)
            offset[u], offset[v] = a, b
            spheres.append(
                Sphere(
                    f"{body.name}_{len(spheres)}",
                    _tuple3(np.array(body.center) + offset),
                    BOARD_RADIUS,
                    BOARD_INFLUENCE,
                    BOARD_GAIN,
                )
            )
    return tuple(spheres)


def _grid_line(half: float) -> FloatArray:
    """Points from -half to +half at most :data:`BOARD_SPACING` apart, both ends included."""
    count = max(1, math.ceil(2.0 * half / BOARD_SPACING)) + 1
    return np.linspace(-half, half, count)


def ball(name: str, center: npt.ArrayLike, radius: float) -> Body:
    return Body(name, "sphere", _tuple3(center), radius=radius)


def ball_sphere(body: Body, influence: float = 0.05, adaptive: bool = False) -> Sphere:
    return Sphere(body.name, body.center, body.radius, influence, None, adaptive)


def _turned(rotation: FloatArray, rng: np.random.Generator, largest: float) -> FloatArray:
    """``rotation`` turned about a random world axis by up to ``largest`` [rad]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-largest, largest)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
    return np.asarray(turn @ rotation)


def _shipped(
    name: str, robot: RobotModel
) -> tuple[tuple[Body, ...], tuple[Sphere, ...], FloatArray, FloatArray]:
    """A shipped scene's bodies, spheres, goal position and goal rotation."""
    scene = load_scene(name)
    spheres = tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in scene.obstacles
    )
    goal = np.array(scene.scene.goal_position)
    if scene.scene.goal_quaternion is not None:
        rotation = rotation_from_quaternion(scene.scene.goal_quaternion)
    else:
        rotation = robot.configuration(scene.scene.start).grasp_rotation
    return scene.bodies, spheres, goal, rotation


# -- the families ------------------------------------------------------------------------------
def printer_moved(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """The paper's printer with its goal moved up to 5 cm (higher, lower, sideways, deeper) and
    the tool turned by up to 0.4 rad about a random axis."""
    bodies, spheres, goal, rotation = _shipped("printer", robot)
    offset = rng.uniform([-0.03, -0.05, -0.05], [0.03, 0.05, 0.05])
    return Draft(
        _tuple3(goal + offset),
        _turned(rotation, rng, 0.4),
        bodies,
        spheres,
        description=f"printer goal moved {np.round(offset, 3).tolist()} m",
    )


PRINTER_PANEL = ("panel_left", "panel_right", "panel_bottom", "panel_top")
"""The printer's front panel around its window (``scenes/printer.toml``): 1 cm thick at
x = -0.76 m, from y = -0.3 to 0.3 m and z = 0.15 to 0.75 m."""


def printer_window(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """The paper's printer with its window resized (half as wide as 12 to 22 cm against 18.5,
    its sill 2.5 cm lower to 3 cm higher, its lintel 4 cm lower or higher): the panel rebuilt
    around it and covered by spheres, the paper's twelve points on the new frame, the goal
    within 2 cm of the nominal one, the tool turned by up to 0.2 rad."""
    bodies, spheres, goal, rotation = _shipped("printer", robot)
    half_width = rng.uniform(0.12, 0.22)
    sill = 0.345 + rng.uniform(-0.025, 0.03)
    lintel = 0.55 + rng.uniform(-0.04, 0.04)
    x, thickness, edge, floor, top = -0.76, 0.005, 0.3, 0.15, 0.75
    side = (edge - half_width) / 2.0
    panel = (
        board("panel_left", (x, -(edge + half_width) / 2.0, 0.45), (thickness, side, 0.3)),
        board("panel_right", (x, (edge + half_width) / 2.0, 0.45), (thickness, side, 0.3)),
        board(
            "panel_bottom",
            (x, 0.0, (floor + sill) / 2.0),
            (thickness, half_width, (sill - floor) / 2.0),
        ),
        board(
            "panel_top",
            (x, 0.0, (lintel + top) / 2.0),
            (thickness, half_width, (top - lintel) / 2.0),
        ),
    )
    point = next(s for s in spheres if s.id == "front_0")
    frame = [(y, lintel) for y in (0.0, 0.5, -0.5, 1.0, -1.0)]
    frame += [(1.0, (sill + lintel) / 2.0), (-1.0, (sill + lintel) / 2.0)]
    frame += [(y, sill) for y in (0.0, 0.5, -0.5, 1.0, -1.0)]
    points = tuple(
        replace(point, id=f"front_{k}", center=(x, y * half_width, z))
        for k, (y, z) in enumerate(frame)
    )
    tray = tuple(s for s in spheres if s.id == "tray")
    offset = rng.uniform([-0.01, -0.02, -0.02], [0.01, 0.02, 0.02])
    return Draft(
        _tuple3(goal + offset),
        _turned(rotation, rng, 0.2),
        tuple(b for b in bodies if b.name not in PRINTER_PANEL) + panel,
        tray + points + _cover(panel),
        description=(
            f"printer window {200 * half_width:.0f} cm wide, from {100 * sill:.1f} to "
            f"{100 * lintel:.1f} cm up; goal moved {np.round(offset, 3).tolist()} m"
        ),
    )


def side_window(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """The window in a wall at the robot's side, the goal anywhere within 6 cm of its centre
    line beyond the wall, the tool sideways through it, turned by up to 0.3 rad."""
    bodies, spheres, goal, rotation = _shipped("side_window", robot)
    offset = rng.uniform([-0.06, -0.04, -0.06], [0.06, 0.02, 0.06])
    return Draft(_tuple3(goal + offset), _turned(rotation, rng, 0.3), bodies, spheres)


def shelf_slot(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """The narrow shelf slot, the goal at a random depth and side in the slot, the tool turned
    by up to 0.15 rad (the slot leaves little room)."""
    bodies, spheres, goal, rotation = _shipped("shelf_slot", robot)
    offset = rng.uniform([-0.06, -0.15, -0.01], [0.04, 0.15, 0.01])
    return Draft(_tuple3(goal + offset), _turned(rotation, rng, 0.15), bodies, spheres)


def open_box(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """A box open at the top on a table in front of the robot; the goal inside it, the tool
    pointing down (yawed at random, tilted by up to 0.2 rad)."""
    x, y = rng.uniform(0.35, 0.55), rng.uniform(-0.3, 0.3)
    half, height, table = rng.uniform(0.12, 0.17), rng.uniform(0.12, 0.2), rng.uniform(0.0, 0.15)
    wall = 0.01
    bodies = [
        board("table", (x, y, table - wall), (half + 0.05, half + 0.05, wall)),
        board("box_wall_x-", (x - half, y, table + height / 2), (wall, half, height / 2)),
        board("box_wall_x+", (x + half, y, table + height / 2), (wall, half, height / 2)),
        board("box_wall_y-", (x, y - half, table + height / 2), (half, wall, height / 2)),
        board("box_wall_y+", (x, y + half, table + height / 2), (half, wall, height / 2)),
    ]
    goal = (
        x + rng.uniform(-0.03, 0.03),
        y + rng.uniform(-0.03, 0.03),
        table + rng.uniform(0.06, 0.09) + 0.15,  # the grasp point is at the tool's tip
    )
    rotation = _turned(rotation_from_rpy((math.pi, 0.0, rng.uniform(-math.pi, math.pi))), rng, 0.2)
    return Draft(goal, rotation, tuple(bodies), _cover(bodies), description="open box")


def table_spheres(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """A table in front of the robot with 5 to 15 balls on and above it; the goal above the
    table among them, the tool pointing down (tilted by up to 0.3 rad)."""
    table = rng.uniform(0.0, 0.15)
    bodies: list[Body] = [board("table", (0.55, 0.0, table - 0.01), (0.3, 0.45, 0.01))]
    for k in range(int(rng.integers(5, 16))):
        r = rng.uniform(0.03, 0.06)
        center = (rng.uniform(0.3, 0.85), rng.uniform(-0.4, 0.4), table + rng.uniform(r, 0.4))
        bodies.append(ball(f"ball_{k}", center, r))
    goal = (rng.uniform(0.35, 0.7), rng.uniform(-0.35, 0.35), table + rng.uniform(0.2, 0.35))
    rotation = _turned(rotation_from_rpy(TOOL_DOWN), rng, 0.3)
    return Draft(goal, rotation, tuple(bodies), _cover(bodies))


def clutter(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """50 to 200 balls of 2 to 5 cm scattered around the robot (none within 10 cm of the
    upright start's links); a goal among them, the tool turned at random."""
    bodies: list[Body] = []
    count = int(rng.integers(50, 201))
    while len(bodies) < count:
        radius = rng.uniform(0.02, 0.05)
        reach = rng.uniform(0.3, 0.85)
        azimuth, height = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 0.9)
        center = (reach * math.cos(azimuth), reach * math.sin(azimuth), height)
        bodies.append(ball(f"ball_{len(bodies)}", center, radius))
    reach, azimuth = rng.uniform(0.4, 0.7), rng.uniform(-math.pi, math.pi)
    goal = (reach * math.cos(azimuth), reach * math.sin(azimuth), rng.uniform(0.15, 0.6))
    # The tool points away from the base axis, turned by up to 0.5 rad.
    outward = rotation_from_rpy((0.0, math.pi / 2, azimuth))
    return Draft(goal, _turned(outward, rng, 0.5), tuple(bodies), _cover(bodies))


def low_fold(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """Goals low and close to the base over a table (the robot's own mounting surface): the
    arm must fold without touching the table or itself; the tool pointing down."""
    bodies = [board("table", (0.5, 0.0, -0.01), (0.32, 0.6, 0.01))]
    reach, azimuth = rng.uniform(0.25, 0.4), rng.uniform(-1.2, 1.2)
    goal = (reach * math.cos(azimuth), reach * math.sin(azimuth), rng.uniform(0.2, 0.27))
    rotation = _turned(rotation_from_rpy((math.pi, 0.0, rng.uniform(-math.pi, math.pi))), rng, 0.2)
    return Draft(goal, rotation, tuple(bodies), _cover(bodies))


def gnron(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """GNRON: the goal 1 to 5 cm from the surface of a ball whose influence (0.15 m, AAPF)
    contains it, the tool pointing away from the ball or sideways."""
    reach, azimuth = rng.uniform(0.4, 0.7), rng.uniform(-math.pi, math.pi)
    goal = np.array((reach * math.cos(azimuth), reach * math.sin(azimuth), rng.uniform(0.2, 0.6)))
    radius = rng.uniform(0.04, 0.08)
    direction = rng.normal(size=3)
    direction[2] = abs(direction[2]) * -1.0  # the ball below or beside the goal
    direction /= np.linalg.norm(direction)
    center = goal + direction * (radius + rng.uniform(0.01, 0.05) + 0.0)
    body = ball("ball", center, radius)
    outward = rotation_from_rpy((0.0, math.pi / 2, azimuth))
    return Draft(
        _tuple3(goal),
        _turned(outward, rng, 0.4),
        (body,),
        (ball_sphere(body, influence=0.15, adaptive=True),),
    )


def reach_around(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """The reach-around local minimum (RLMP, which the paper names after Byrne et al.): a ball
    (8 to 14 cm) or a board in the way, on the straight line from the start's grasp point to the
    goal; the arm has to go around it."""
    start = np.array(robot.configuration(HOME).grasp_position)
    reach, azimuth = rng.uniform(0.45, 0.7), rng.uniform(-2.5, 2.5)
    goal = np.array((reach * math.cos(azimuth), reach * math.sin(azimuth), rng.uniform(0.1, 0.4)))
    between = start + rng.uniform(0.45, 0.65) * (goal - start)
    if rng.uniform() < 0.5:
        body = ball("ball", between, rng.uniform(0.08, 0.14))
        bodies: tuple[Body, ...] = (body,)
        spheres: tuple[Sphere, ...] = (ball_sphere(body, influence=0.1),)
    else:
        horizontal = np.array((goal - start)[:2])
        horizontal /= np.linalg.norm(horizontal)
        half = (0.01 + 0.0, 0.16, 0.12)
        # A board facing the way from the start to the goal.
        yaw = math.atan2(horizontal[1], horizontal[0])
        along_x = abs(math.cos(yaw)) >= abs(math.sin(yaw))
        extents = half if along_x else (half[1], half[0], half[2])
        bodies = (board("board", between, extents),)
        spheres = _cover(bodies)
    outward = rotation_from_rpy((0.0, math.pi / 2, azimuth))
    return Draft(_tuple3(goal), _turned(outward, rng, 0.4), bodies, spheres)


def moving_ball(rng: np.random.Generator, robot: RobotModel) -> Draft:
    """A free-space goal in front of the robot and a ball of 5 to 8 cm crossing the grasp
    point's straight path at 0.2 to 0.6 m/s, timed to pass its middle 1 to 3 s after the start."""
    start = np.array(robot.configuration(HOME).grasp_position)
    reach, azimuth = rng.uniform(0.45, 0.7), rng.uniform(-1.2, 1.2)
    goal = np.array((reach * math.cos(azimuth), reach * math.sin(azimuth), rng.uniform(0.2, 0.5)))
    middle = 0.5 * (start + goal)
    speed, when = rng.uniform(0.2, 0.6), rng.uniform(1.0, 3.0)
    across = np.cross(goal - start, (0.0, 0.0, 1.0))
    across /= np.linalg.norm(across)
    velocity = -across * speed
    moving = MovingSphere(
        _tuple3(middle + across * speed * when), _tuple3(velocity), rng.uniform(0.05, 0.08)
    )
    outward = rotation_from_rpy((0.0, math.pi / 2, azimuth))
    return Draft(_tuple3(goal), _turned(outward, rng, 0.3), (), (), moving=(moving,))


def _cover(bodies: list[Body] | tuple[Body, ...]) -> tuple[Sphere, ...]:
    spheres: list[Sphere] = []
    for body in bodies:
        spheres.extend(board_spheres(body) if body.shape == "box" else (ball_sphere(body),))
    return tuple(spheres)


FAMILIES: dict[str, Callable[[np.random.Generator, RobotModel], Draft]] = {
    "printer_moved": printer_moved,
    "side_window": side_window,
    "shelf_slot": shelf_slot,
    "open_box": open_box,
    "table_spheres": table_spheres,
    "clutter": clutter,
    "low_fold": low_fold,
    "gnron": gnron,
    "reach_around": reach_around,
    "moving_ball": moving_ball,
    # appended: a family's seeds depend on its place in this list
    "printer_window": printer_window,
}


class ScenarioBuilder:
    """Draws scenarios and keeps the ones that are reachable and collision-free."""

    def __init__(self, robot: RobotModel | None = None) -> None:
        self.robot = robot if robot is not None else RobotModel()
        self.arm = ArmClearance(self.robot, ClearanceParams())

    def build(self, family: str, seed: int) -> Scenario:
        """The scenario ``(family, seed)``; raises :class:`ConfigError` for an unknown family."""
        if family not in FAMILIES:
            raise ConfigError("scenario family", family, ", ".join(FAMILIES))
        rng = np.random.default_rng([list(FAMILIES).index(family), seed])
        for _ in range(ATTEMPTS):
            draft = FAMILIES[family](rng, self.robot)
            goal_q = self._goal_configuration(draft, rng)
            if goal_q is not None:
                x, y, z, w = (float(v) for v in quaternion_from_rotation(draft.goal_rotation))
                goal = GoalRequest(f"{family}-{seed:03d}", draft.goal_position, (x, y, z, w))
                return Scenario(
                    family,
                    seed,
                    tuple(draft.start),
                    goal,
                    tuple(float(v) for v in goal_q),
                    draft.bodies,
                    draft.spheres,
                    draft.moving,
                    draft.description or (FAMILIES[family].__doc__ or "").split("\n")[0],
                )
        raise ConfigError(f"scenario {family}-{seed}", ATTEMPTS, "a reachable draw")

    def _goal_configuration(self, draft: Draft, rng: np.random.Generator) -> FloatArray | None:
        """A collision-free configuration at the draft's goal pose, or ``None`` (also when its
        start is not clear)."""
        judge = MeshJudge(draft.bodies + moving_bodies(draft.moving, 0.0))
        start = judge.distances(draft.start)
        if start.scene < START_CLEARANCE or start.self <= 0.0:
            return None
        arm, safety = self.arm, self.arm.params.safety_distance
        obstacles = pack_set(
            "scene",
            ObstacleSet(0.0, math.inf, draft.spheres + moving_spheres(draft.moving, 0.0)),
            1e-4,
        )
        at_start = arm.measure(self.robot.configuration(draft.start), obstacles)
        if at_start.min_obstacle < safety + MODEL_START_MARGIN or not arm.clear(at_start):
            return None
        pose = arm.goal_pose_clearance(
            np.array(draft.goal_position), draft.goal_rotation, obstacles
        )
        if pose[0] < safety + MODEL_MARGIN:
            return None
        seeds = [np.array(draft.start)] + [
            np.array(draft.start) + rng.normal(0.0, 0.8, 6) for _ in range(IK_SEEDS - 1)
        ]
        for seed in seeds:
            solution = solve_grasp_pose(
                self.robot, np.array(draft.goal_position), draft.goal_rotation, seed
            )
            if not solution.reached(1e-6, 1e-6):
                continue
            at_goal = judge.distances(solution.q)
            if at_goal.scene < GOAL_CLEARANCE or at_goal.self <= 0.005:
                continue
            model = arm.measure(self.robot.configuration(solution.q), obstacles)
            p = arm.params
            if (
                model.min_obstacle >= p.safety_distance + MODEL_MARGIN
                and model.min_self >= p.self_safety_distance
                and model.min_near >= p.near_safety_distance
                and model.min_floor >= p.floor_safety_distance
            ):
                return solution.q
        return None


def generate(
    families: tuple[str, ...], per_family: int, first_seed: int = 0, robot: RobotModel | None = None
) -> Iterator[Scenario]:
    """``per_family`` scenarios of each family, seeds ``first_seed ...``."""
    builder = ScenarioBuilder(robot)
    for family in families:
        for seed in range(first_seed, first_seed + per_family):
            yield builder.build(family, seed)
