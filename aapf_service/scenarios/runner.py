"""One scenario, one method: drive it in process at the planner's tick rate and judge the run.

The robot is exactly where it was commanded one tick later (as in ``aapf_service.bench``). Every
method gets the same start, goal, obstacles (moving ones updated every tick), control rate and
joint speed cap. A run ends when the method says it is done (the project's planner: converged,
stalled, fault), when NEO has made no progress for :data:`NO_PROGRESS_TIME`, or at
:data:`TIME_LIMIT`; it is judged on the commanded configurations with the mesh judge
(:class:`~aapf_service.experiments.meshes.MeshJudge`: the URDF's collision meshes and the tool
against the scene's bodies and the arm itself), every :data:`JUDGE_EVERY` ticks and at the end.

Success (the issue's definition): the final grasp point within the run's :class:`Tolerance` of
the goal (by default 1 cm and 0.05 rad, the planner's own defaults; the issue's target is 1 mm
and 0.01 rad), before the time limit, with no contact. The goal carries the same tolerance to
the method, so the project's planner converges at it.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import time
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from aapf_service.config import ServiceConfig
from aapf_service.errors import ConfigError
from aapf_service.escape import EscapeParams
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.kinematics import RobotModel
from aapf_service.loop import PlannerLoop, TickInputs
from aapf_service.method import MethodParams
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import orientation_error, rotation_from_quaternion
from aapf_service.perception import pack_set
from aapf_service.protocol import JointState, ObstacleSet, PlannerState, Sphere
from aapf_service.scenarios.families import Scenario, moving_bodies, moving_spheres

FloatArray = npt.NDArray[np.float64]
TIME_LIMIT = 40.0
"""Longest run [s] of robot time."""


@dataclass(frozen=True)
class Tolerance:
    """How close to the goal a run must end.

    Attributes:
        position: Grasp point [m].
        orientation: Grasp frame's rotation angle [rad].
    """

    position: float = 0.01
    orientation: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.position) and 0.0 < self.position <= 0.1):
            raise ConfigError("tolerance.position", self.position, "(0, 0.1] m")
        if not (math.isfinite(self.orientation) and 0.0 < self.orientation <= 1.0):
            raise ConfigError("tolerance.orientation", self.orientation, "(0, 1] rad")

    def met(self, position_error: float, orientation_error: float) -> bool:
        """Whether errors [m], [rad] are within it."""
        return position_error <= self.position and orientation_error <= self.orientation


JUDGE_EVERY = 5
NO_PROGRESS_TIME = 2.0
"""NEO is stuck when its grasp point moved less than :data:`NO_PROGRESS_DISTANCE` in this long
[s] away from the goal (it has no stall detection of its own)."""
NO_PROGRESS_DISTANCE = 0.002
MOVING_SOURCE = "moving"
Task = tuple[str, int, str]
"""(family, seed, method)"""
DONE_STATES = (PlannerState.CONVERGED, PlannerState.STALLED, PlannerState.FAULT)

JOINT_LIMIT_GAIN = 0.005
"""``fields.joint_limit_gain`` of the ``project_joint_limits`` method [N m rad]: a joint 0.1 rad
from its limit feels 3.3 N m, comparable to the torque of the grasp point's full 5 N attraction."""
SINGULARITY_THRESHOLD = 0.2
"""``step.singularity_threshold`` of the ``project_singularity_damping`` method."""
GAIN_BOOSTS = 3
"""``escape.gain_boosts`` of the ``project_gain_boosts`` and ``gain_boosts`` methods (the
attraction at most 8 times its gains, ``escape.gain_boost_factor`` 2)."""

METHODS: dict[str, str] = {
    "project": "the project's method: whole-arm AAPF, orientation control, pre-grasp, clearance "
    "layer and stop shield, local-minimum escape",
    "project_no_escape": "the project's method without the local-minimum escape",
    "project_joint_limits": "the project's method with the joint-limit repulsion "
    f"(fields.joint_limit_gain {JOINT_LIMIT_GAIN} N m rad within 0.3 rad of a limit)",
    "project_singularity_damping": "the project's method with the variable DLS damping near "
    f"singularities (step.singularity_threshold {SINGULARITY_THRESHOLD}, damping 0.5)",
    "project_gain_boosts": "the project's method, a stall first boosting the attraction's gains "
    f"(escape.gain_boosts {GAIN_BOOSTS}), then the path escape",
    "gain_boosts": "the project's method with the gain boosts as its only escape (no path escape)",
    "aapf_orientation": "the paper's AAPF with orientation control (grasp point only, J^T F, "
    "marked obstacles adaptive), on the project's clearance layer and shield",
    "apf": "classic APF with orientation control, on the project's clearance layer and shield",
    "neo": "NEO (roboticstoolbox-python's example formulation), no safety layers of the project",
}


def method_config(method: str, base: ServiceConfig | None = None) -> ServiceConfig:
    """The planner configuration of a project method."""
    base = base if base is not None else ServiceConfig()
    if method == "project":
        return base
    if method == "project_no_escape":
        return replace(base, escape=replace(base.escape, enabled=False))
    if method == "project_joint_limits":
        return replace(base, fields=replace(base.fields, joint_limit_gain=JOINT_LIMIT_GAIN))
    if method == "project_singularity_damping":
        return replace(base, step=replace(base.step, singularity_threshold=SINGULARITY_THRESHOLD))
    if method == "project_gain_boosts":
        return replace(base, escape=replace(base.escape, gain_boosts=GAIN_BOOSTS))
    if method == "gain_boosts":
        return replace(base, escape=replace(base.escape, enabled=False, gain_boosts=GAIN_BOOSTS))
    if method == "aapf_orientation":
        return replace(base, method=MethodParams(), escape=EscapeParams(enabled=False))
    if method == "apf":
        return replace(
            base, method=MethodParams(adaptive=False), escape=EscapeParams(enabled=False)
        )
    raise ConfigError("method", method, ", ".join(METHODS))


class Driver(Protocol):
    """A method under test, ticked by the runner."""

    def start(self, scenario: Scenario, obstacles: tuple[Sphere, ...]) -> None: ...

    def tick(
        self, q: FloatArray, t: float, obstacles: tuple[Sphere, ...]
    ) -> tuple[FloatArray, str]:
        """The next commanded position and ``""`` (going on) or why it ended."""
        ...


class PlannerDriver:
    """The project's planner loop (``PlannerLoop``), fed the commanded state back."""

    def __init__(self, config: ServiceConfig, robot: RobotModel) -> None:
        self.config, self.robot = config, robot
        self.loop = PlannerLoop(config, robot)
        self.seq = 0
        self.message = ""

    def _state(self, q: FloatArray, t: float) -> TickInputs:
        self.seq += 1
        return TickInputs(JointState(t, self.seq, tuple(float(v) for v in q), (0.0,) * 6))

    def start(self, scenario: Scenario, obstacles: tuple[Sphere, ...]) -> None:
        self.loop = PlannerLoop(self.config, self.robot)
        self.loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, scenario.spheres), 0.0)
        if obstacles:
            self.loop.on_obstacles(MOVING_SOURCE, ObstacleSet(0.0, 1e9, obstacles), 0.0)
        q = np.array(scenario.start)
        period = self.config.loop.period
        for k in (3, 2, 1):  # seed the loop with the start state, one period apart
            self.loop.tick(self._state(q, -k * period), -k * period)
        self.loop.on_goal(scenario.goal, 0.0)

    def tick(
        self, q: FloatArray, t: float, obstacles: tuple[Sphere, ...]
    ) -> tuple[FloatArray, str]:
        if obstacles:
            self.loop.on_obstacles(MOVING_SOURCE, ObstacleSet(t, 1e9, obstacles), t)
        output = self.loop.tick(self._state(q, t), t)
        self.message = output.message
        command = np.array(output.command.position) if output.command is not None else q
        if output.state in DONE_STATES:
            return command, f"{output.state}: {output.message}"
        if output.state == PlannerState.IDLE:
            return command, f"not moving: {output.message}"
        return command, ""


class NeoDriver:
    """NEO's joint velocities integrated over one period."""

    def __init__(self, robot: RobotModel, period: float) -> None:
        from aapf_service.scenarios.neo import NeoController

        self.robot, self.period = robot, period
        self.neo = NeoController(robot)
        self._gain = ServiceConfig().fields.repulsive_gain
        self._static = ObstacleArrays.pack([], self._gain)
        self._static_spheres: tuple[Sphere, ...] = ()
        self.goal_position, self.goal_rotation = np.zeros(3), np.eye(3)
        self.tolerance = Tolerance()
        self._history: list[tuple[float, FloatArray]] = []

    def start(self, scenario: Scenario, obstacles: tuple[Sphere, ...]) -> None:
        self.goal_position = np.array(scenario.goal.position)
        assert scenario.goal.quaternion is not None
        self.goal_rotation = rotation_from_quaternion(scenario.goal.quaternion)
        default = Tolerance()
        self.tolerance = Tolerance(
            scenario.goal.position_tolerance or default.position,
            scenario.goal.orientation_tolerance or default.orientation,
        )
        self._static_spheres = scenario.spheres
        self._static = _as_arrays(scenario.spheres, self._gain)
        self._history = []
        self.neo.failed_solves = 0

    def tick(
        self, q: FloatArray, t: float, obstacles: tuple[Sphere, ...]
    ) -> tuple[FloatArray, str]:
        arrays = (
            _as_arrays(self._static_spheres + obstacles, self._gain) if obstacles else self._static
        )
        qd = self.neo.step(q, self.goal_position, self.goal_rotation, arrays)
        command = self.robot.clip_to_limits(q + qd * self.period)
        config = self.robot.configuration(command)
        position = config.grasp_position
        angle = float(np.linalg.norm(orientation_error(config.grasp_rotation, self.goal_rotation)))
        if self.tolerance.met(float(np.linalg.norm(self.goal_position - position)), angle):
            return command, "at the goal"  # NEO has no converged state of its own
        self._history.append((t, position))
        while self._history and self._history[0][0] < t - NO_PROGRESS_TIME:
            _, old = self._history.pop(0)
            if float(np.linalg.norm(position - old)) < NO_PROGRESS_DISTANCE and not obstacles:
                return command, (
                    f"no progress for {NO_PROGRESS_TIME:.0f} s "
                    f"({self.neo.failed_solves} ticks without a QP solution)"
                )
        return command, ""


def _as_arrays(spheres: tuple[Sphere, ...], gain: float) -> ObstacleArrays:
    """``spheres`` packed for the fields as one perception source, ``scene``."""
    return pack_set("scene", ObstacleSet(0.0, math.inf, spheres), gain)


@dataclass(frozen=True)
class RunResult:
    """The judged outcome of one run (the report's row)."""

    scenario: str
    family: str
    method: str
    success: bool
    contact: bool
    reached: bool
    reason: str
    time_to_goal_s: float
    duration_s: float
    position_error_m: float
    orientation_error_rad: float
    path_ratio: float
    min_scene_clearance_m: float
    min_self_clearance_m: float
    contact_pair: str
    peak_jerk_rad_s3: float
    peak_jerk_time_s: float
    wall_time_s: float
    position_tolerance_m: float = Tolerance().position
    orientation_tolerance_rad: float = Tolerance().orientation
    min_floor_clearance_m: float = math.inf
    """The arm's lowest point above the surface it stands on (``z = 0``), judged on the meshes
    like the scene (the mounting fixes the base and the turning shoulder); at or below it is a
    contact (rows written before session 19 have no such judgement: inf)."""

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def run(
    scenario: Scenario,
    method: str,
    driver: Driver,
    robot: RobotModel,
    period: float,
    tolerance: Tolerance | None = None,
) -> RunResult:
    """Drive ``scenario`` with ``driver`` and judge it against ``tolerance`` (the default
    :class:`Tolerance` if ``None``), which the goal then carries to the driver."""
    started = time.perf_counter()
    tolerance = tolerance if tolerance is not None else Tolerance()
    goal = replace(
        scenario.goal,
        position_tolerance=tolerance.position,
        orientation_tolerance=tolerance.orientation,
    )
    scenario = replace(scenario, goal=goal)
    assert scenario.goal.quaternion is not None
    goal_position = np.array(scenario.goal.position)
    goal_rotation = rotation_from_quaternion(scenario.goal.quaternion)
    q = np.array(scenario.start, dtype=np.float64)
    driver.start(scenario, moving_spheres(scenario.moving, 0.0))
    commanded, times, grasp = [q], [0.0], [robot.configuration(q).grasp_position]
    reason, reached_at = "", math.nan
    t = 0.0
    while t < TIME_LIMIT:
        command, ended = driver.tick(q, t, moving_spheres(scenario.moving, t))
        t += period
        q = np.asarray(command, dtype=np.float64)
        config = robot.configuration(q)
        commanded.append(q)
        times.append(t)
        grasp.append(config.grasp_position)
        if math.isnan(reached_at):
            error = float(np.linalg.norm(goal_position - config.grasp_position))
            angle = float(np.linalg.norm(orientation_error(config.grasp_rotation, goal_rotation)))
            if tolerance.met(error, angle):
                reached_at = t
        if ended:
            reason = ended
            break
    else:
        reason = f"time limit ({TIME_LIMIT:.0f} s)"
    final = robot.configuration(q)
    position_error = float(np.linalg.norm(goal_position - final.grasp_position))
    orientation = float(np.linalg.norm(orientation_error(final.grasp_rotation, goal_rotation)))
    judge = MeshJudge(scenario.bodies + moving_bodies(scenario.moving, 0.0))
    scene_min, self_min, floor_min, pair = math.inf, math.inf, math.inf, ""
    judged = list(range(0, len(commanded), JUDGE_EVERY)) + [len(commanded) - 1]
    for index in judged:
        for k, m in enumerate(scenario.moving):
            judge.move_body(f"moving_{k}", m.center(times[index]))
        distances = judge.distances(commanded[index])
        if distances.scene < scene_min:
            scene_min = distances.scene
            if scene_min <= 0.0:
                pair = " with ".join(distances.scene_pair)
        if distances.self < self_min:
            self_min = distances.self
            if self_min <= 0.0 and not pair:
                pair = " with ".join(distances.self_pair)
        height, body = judge.floor_clearance(commanded[index])
        if height < floor_min:
            floor_min = height
            if floor_min <= 0.0 and not pair:
                pair = f"{body} with the floor"
    contact = scene_min <= 0.0 or self_min <= 0.0 or floor_min <= 0.0
    reached = tolerance.met(position_error, orientation)
    path = np.array(grasp)
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    straight = float(np.linalg.norm(goal_position - path[0]))
    positions = np.array(commanded)
    jerk, jerk_time = 0.0, math.nan
    if len(positions) > 3:
        third = np.max(np.abs(np.diff(positions, n=3, axis=0)), axis=1) / period**3
        peak = int(np.argmax(third))
        jerk, jerk_time = float(third[peak]), times[peak + 2]
    if contact:
        reason = f"contact: {pair}; {reason}"
    elif not reached:
        reason = f"{position_error * 100:.1f} cm / {orientation:.2f} rad from the goal; {reason}"
    return RunResult(
        scenario=scenario.name,
        family=scenario.family,
        method=method,
        success=reached and not contact,
        contact=contact,
        reached=reached,
        reason=reason,
        time_to_goal_s=reached_at,
        duration_s=t,
        position_error_m=position_error,
        orientation_error_rad=orientation,
        path_ratio=length / straight if straight > 0 else math.nan,
        min_scene_clearance_m=scene_min,
        min_self_clearance_m=self_min,
        contact_pair=pair,
        peak_jerk_rad_s3=jerk,
        peak_jerk_time_s=jerk_time,
        wall_time_s=time.perf_counter() - started,
        position_tolerance_m=tolerance.position,
        orientation_tolerance_rad=tolerance.orientation,
        min_floor_clearance_m=floor_min,
    )


class MethodRunner:
    """Builds each method's driver once and runs scenarios with it, judged against
    ``tolerance``."""

    def __init__(
        self,
        robot: RobotModel,
        config: ServiceConfig | None = None,
        tolerance: Tolerance | None = None,
    ) -> None:
        self.robot = robot
        self.config = config if config is not None else ServiceConfig()
        self.tolerance = tolerance if tolerance is not None else Tolerance()
        self._drivers: dict[str, Driver] = {}

    def driver(self, method: str) -> Driver:
        if method not in self._drivers:
            if method == "neo":
                self._drivers[method] = NeoDriver(self.robot, self.config.loop.period)
            else:
                self._drivers[method] = PlannerDriver(
                    method_config(method, self.config), self.robot
                )
        return self._drivers[method]

    def run(self, scenario: Scenario, method: str) -> RunResult:
        return run(
            scenario,
            method,
            self.driver(method),
            self.robot,
            self.config.loop.period,
            self.tolerance,
        )


def serve_one(
    task: Task, results: multiprocessing.Queue[Any], tolerance: Tolerance | None = None
) -> None:
    """A worker process for one run, judged against ``tolerance``: its result goes on
    ``results``; a run that raises is a result with its error. One process a run, so that a
    run does not depend on the runs before it: OMPL's random numbers are process-wide, seeded
    once (:mod:`aapf_service.joint_paths`), and with workers that ran several scenes the same
    scene's escape paths depended on which worker took it after what (session 23: clutter-001
    converged in one batch and stopped 9.4 or 20.2 cm short in others, on the same code)."""
    import warnings

    from aapf_service.scenarios.families import ScenarioBuilder

    warnings.simplefilter("ignore")
    logging.disable(logging.WARNING)
    try:
        robot = RobotModel()
        builder, runner = ScenarioBuilder(robot), MethodRunner(robot, tolerance=tolerance)
        family, seed, method = task
        results.put(runner.run(builder.build(family, seed), method).as_dict())
    except Exception as error:
        results.put(error_row(task, f"{type(error).__name__}: {error}"))


def error_row(task: Task, error: str) -> dict[str, Any]:
    """The result of a run that did not finish: its scenario, method and why."""
    family, seed, method = task
    return {"scenario": f"{family}-{seed:03d}", "family": family, "method": method, "error": error}
