"""The scenario benchmark's pieces: generated scenes, the NEO baseline, the judge of a run."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aapf_service.clearance import ArmClearance, ClearanceParams
from aapf_service.errors import ConfigError
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.floor import FloorModel
from aapf_service.kinematics import RobotModel
from aapf_service.obstacles import Obstacle, ObstacleArrays
from aapf_service.orientation import orientation_error, rotation_from_quaternion
from aapf_service.perception import pack_set
from aapf_service.protocol import ObstacleSet
from aapf_service.scenarios import families
from aapf_service.scenarios.export import export, goal_viewpoint, scene_toml
from aapf_service.scenarios.families import FAMILIES, Scenario, ScenarioBuilder, board_spheres
from aapf_service.scenarios.neo import NeoController, NeoParams
from aapf_service.scenarios.report import markdown, summarise
from aapf_service.scenarios.runner import Tolerance, run
from aapf_service.scene import OVERVIEW_CAMERA, Body, load_scene


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def builder(robot: RobotModel) -> ScenarioBuilder:
    return ScenarioBuilder(robot)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_family_builds_a_reachable_collision_free_goal(
    family: str, builder: ScenarioBuilder, robot: RobotModel
) -> None:
    scenario = builder.build(family, 0)
    assert scenario.goal.quaternion is not None
    at_goal = robot.configuration(scenario.goal_configuration)
    assert np.linalg.norm(at_goal.grasp_position - np.array(scenario.goal.position)) < 1e-5
    goal_rotation = rotation_from_quaternion(scenario.goal.quaternion)
    assert np.linalg.norm(orientation_error(at_goal.grasp_rotation, goal_rotation)) < 1e-5
    q = np.array(scenario.goal_configuration)
    assert np.all(q >= robot.lower_limits) and np.all(q <= robot.upper_limits)
    judge = MeshJudge(scenario.bodies + tuple(families.moving_bodies(scenario.moving, 0.0)))
    assert judge.distances(q).scene >= families.GOAL_CLEARANCE
    assert judge.distances(q).self > 0.0
    assert judge.distances(scenario.start).scene >= families.START_CLEARANCE
    # ... and on the planner's own collision model.
    arm = ArmClearance(robot, ClearanceParams())
    obstacles = pack_set("scene", ObstacleSet(0.0, math.inf, scenario.spheres), 1e-4)
    assert arm.clear(arm.measure(robot.configuration(q), obstacles))
    assert arm.clear(arm.measure(robot.configuration(scenario.start), obstacles))
    # Every body the judge checks is also given to the planners as spheres (or moves).
    assert scenario.spheres or scenario.moving


def _draft(scenario: Scenario) -> families.Draft:
    return families.Draft(
        scenario.goal.position, np.eye(3), scenario.bodies, scenario.spheres, moving=scenario.moving
    )


def test_a_scenario_is_a_function_of_its_family_and_seed(builder: ScenarioBuilder) -> None:
    first, again, other = (builder.build("table_spheres", s) for s in (4, 4, 5))
    assert first == again
    assert first.goal.position != other.goal.position
    with pytest.raises(ConfigError, match="scenario family"):
        builder.build("no_such_family", 0)


def test_a_board_is_covered_by_its_spheres() -> None:
    body = Body("board", "box", (0.4, -0.1, 0.3), (0.17, 0.01, 0.12))
    spheres = board_spheres(body)
    centres = np.array([s.center for s in spheres])
    radius = spheres[0].radius
    rng = np.random.default_rng(3)
    half = np.array(body.half_extents)
    for _ in range(2000):
        point = np.array(body.center) + rng.uniform(-half, half)
        point[1] = body.center[1] + rng.choice((-1.0, 1.0)) * half[1]  # on a face
        assert float(np.min(np.linalg.norm(centres - point, axis=1))) <= radius + 1e-9
    with pytest.raises(ConfigError, match="2 cm thick"):
        board_spheres(Body("block", "box", (0, 0, 0), (0.1, 0.1, 0.1)))


def test_the_judge_moves_a_body(robot: RobotModel) -> None:
    judge = MeshJudge((Body("ball", "sphere", (0.5, 0.0, 0.5), radius=0.05),))
    q = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
    near = judge.distances(q).scene
    judge.move_body("ball", (2.0, 0.0, 0.5))
    assert judge.distances(q).scene == pytest.approx(near + 1.5, abs=0.05)
    with pytest.raises(ConfigError):
        judge.move_body("wall", (0.0, 0.0, 0.0))


class StraightLine:
    """A stand-in method: straight to a joint target at 2.5 rad/s, done when there."""

    def __init__(self, target: tuple[float, ...]) -> None:
        self.target = np.array(target)

    def start(self, scenario: Scenario, obstacles: tuple[object, ...]) -> None:
        pass

    def tick(
        self, q: np.ndarray, t: float, obstacles: tuple[object, ...]
    ) -> tuple[np.ndarray, str]:
        step = np.clip(self.target - q, -0.02, 0.02)
        return q + step, ("there" if np.max(np.abs(self.target - q - step)) < 1e-12 else "")


def test_a_run_to_the_goal_configuration_succeeds_and_a_run_through_a_body_is_a_contact(
    builder: ScenarioBuilder, robot: RobotModel
) -> None:
    scenario = builder.build("gnron", 0)
    # Without the scene's bodies the straight joint-space line cannot touch anything but the
    # arm itself, which it does not on this line: a success, judged as one.
    clear = replace(scenario, bodies=(), spheres=())
    good = run(clear, "line", StraightLine(scenario.goal_configuration), robot, 0.008)
    assert good.position_error_m < 1e-9 and good.reached
    assert good.success and not good.contact, good.reason
    assert good.min_self_clearance_m > 0.0 and math.isinf(good.min_scene_clearance_m)
    assert good.peak_jerk_rad_s3 > 0.0 and good.time_to_goal_s <= good.duration_s
    # Through the ball: a scenario whose only body sits on the goal configuration's tool.
    at_goal = robot.configuration(scenario.goal_configuration)
    blocked = Scenario(
        "probe",
        0,
        scenario.start,
        scenario.goal,
        scenario.goal_configuration,
        (Body("on_tool", "sphere", tuple(at_goal.grasp_position), radius=0.03),),
        (),
    )
    bad = run(blocked, "line", StraightLine(scenario.goal_configuration), robot, 0.008)
    assert bad.contact and not bad.success and bad.reason.startswith("contact:")
    assert bad.min_scene_clearance_m <= 0.0
    # Down through the surface the robot stands on (no scene body at all): a contact too.
    under = np.array(scenario.start)
    under[1:3] += (1.4, 1.2)  # the arm leans forward and folds down, through the table
    assert MeshJudge().floor_clearance(under)[0] < 0.0
    floored = run(clear, "line", StraightLine(tuple(under)), robot, 0.008)
    assert floored.contact and floored.contact_pair.endswith("with the floor"), floored.reason
    assert floored.min_floor_clearance_m <= 0.0 < good.min_floor_clearance_m
    for row in (good, bad, floored):  # rows are written as JSON lines
        assert json.loads(json.dumps(row.as_dict()))["contact"] == row.contact


class StopsShort(StraightLine):
    """Straight to a joint target, then done 3 mm (of the grasp point) short of it."""

    def __init__(self, robot: RobotModel, scenario: Scenario) -> None:
        goal = np.array(scenario.goal_configuration)
        start = np.array(scenario.start)
        grasp = robot.configuration(goal).grasp_position
        # the last bit of the straight joint line, scaled to 3 mm of grasp-point motion
        near = goal + (start - goal) * 1e-3
        moved = np.linalg.norm(robot.configuration(near).grasp_position - grasp)
        super().__init__(tuple(goal + (start - goal) * 1e-3 * 0.003 / moved))


def test_the_tolerance_decides_reached_and_travels_with_the_goal(
    builder: ScenarioBuilder, robot: RobotModel
) -> None:
    """A run that ends 3 mm short has reached the goal at the planner's default tolerance
    (1 cm), not at the issue's target (1 mm); the goal a method is given carries the run's
    tolerance."""
    scenario = replace(builder.build("gnron", 0), bodies=(), spheres=())
    loose = run(scenario, "short", StopsShort(robot, scenario), robot, 0.008)
    tight = run(scenario, "short", StopsShort(robot, scenario), robot, 0.008, Tolerance(1e-3, 0.01))
    assert 0.0025 < loose.position_error_m < 0.0035
    assert loose.reached and loose.success
    assert not tight.reached and not tight.success and tight.reason.startswith("0.3 cm")
    assert (tight.position_tolerance_m, tight.orientation_tolerance_rad) == (1e-3, 0.01)

    class Recorder(StraightLine):
        def start(self, scenario: Scenario, obstacles: tuple[object, ...]) -> None:
            self.goal = scenario.goal

    recorder = Recorder(scenario.goal_configuration)
    run(scenario, "line", recorder, robot, 0.008, Tolerance(2e-3, 0.02))
    assert (recorder.goal.position_tolerance, recorder.goal.orientation_tolerance) == (2e-3, 0.02)
    with pytest.raises(ConfigError, match=r"tolerance\.position"):
        Tolerance(0.0, 0.01)


def test_the_summary_counts_successes_contacts_and_causes() -> None:
    def row(family: str, method: str, success: bool, contact: bool, reason: str) -> dict:
        return {
            "scenario": f"{family}-000",
            "family": family,
            "method": method,
            "success": success,
            "contact": contact,
            "reason": reason,
            "time_to_goal_s": 2.0 if success else math.nan,
            "path_ratio": 1.5,
            "min_scene_clearance_m": -0.01 if contact else 0.02,
            "peak_jerk_rad_s3": 15.0,
            "min_self_clearance_m": 0.01,
            "position_error_m": 0.004 if success else 0.03,
            "position_tolerance_m": 0.01,
            "orientation_tolerance_rad": 0.05,
        }

    rows = [
        row("gnron", "project", True, False, "converged: "),
        row("gnron", "neo", False, True, "contact: tool with ball; at the goal"),
        row("clutter", "project", False, False, "3.0 cm / 0.10 rad from the goal; stalled: x"),
        row("clutter", "neo", True, False, "at the goal"),
    ]
    summary = summarise(rows)
    assert summary["overall"]["project"]["success"] == 1
    assert summary["overall"]["neo"]["contacts"] == 1
    assert summary["by_family"]["clutter"]["project"]["failures"] == {
        "short of the goal: stalled": 1
    }
    assert summary["by_family"]["gnron"]["neo"]["failures"] == {"contact": 1}
    assert summary["overall"]["neo"]["min_scene_clearance_m"] == -0.01
    assert summary["overall"]["project"]["median_final_error_m"] == 0.004  # successes only
    table = markdown(summary)
    assert table.startswith("Success: within 10 mm and 0.05 rad of the goal")
    assert "| 4.0 |" in table


@pytest.fixture(scope="module")
def neo(robot: RobotModel) -> NeoController:
    return NeoController(robot)


def test_neo_sees_the_same_robot(neo: NeoController, robot: RobotModel) -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.uniform(robot.lower_limits, robot.upper_limits)
        pose = neo.grasp_pose(q)
        config = robot.configuration(q)
        assert np.allclose(pose[:3, 3], config.grasp_position, atol=1e-9)
        assert np.allclose(pose[:3, :3], config.grasp_rotation, atol=1e-9)


def test_neo_moves_towards_the_goal_and_keeps_its_collision_dampers(
    neo: NeoController, robot: RobotModel
) -> None:
    q = np.array((0.3, -1.2, 1.4, -1.7, -1.5, 0.2))
    start = robot.configuration(q)
    goal_position = start.grasp_position + np.array((0.1, -0.05, -0.1))
    # A ball of 5 cm beside the arm, 2 to 3 cm from the nearest control sphere.
    positions, radii = start.point_positions, robot.radii
    sphere = int(np.argmax(positions[:, 2]))
    for offset in np.arange(0.0, 0.5, 0.002):
        centre = positions[sphere] + np.array((0.0, offset, 0.0))
        gaps = np.linalg.norm(positions - centre, axis=1) - radii - 0.05
        if gaps.min() >= 0.02:
            break
    assert 0.02 <= gaps.min() < 0.03
    obstacles = ObstacleArrays.pack([Obstacle("ball", tuple(centre), 0.1, 0.05)], 1e-4)
    rows, bounds = neo.collision_dampers(q, obstacles)
    assert len(rows) >= 1 and np.all(bounds > 0.0)
    qd = neo.step(q, goal_position, start.grasp_rotation, obstacles)
    assert np.all(rows @ qd <= bounds + 1e-6)  # every damper holds
    assert np.max(np.abs(qd)) <= neo.params.max_joint_velocity + 1e-9
    error = np.linalg.norm(goal_position - start.grasp_position)
    for _ in range(100):
        q = q + neo.step(q, goal_position, start.grasp_rotation, obstacles) * 0.008
    after = robot.configuration(q)
    assert np.linalg.norm(goal_position - after.grasp_position) < 0.8 * error
    assert neo.failed_solves == 0


@pytest.mark.parametrize("floor", [True, False])
def test_neo_keeps_the_floor_as_the_project_does(robot: RobotModel, floor: bool) -> None:
    """A goal 10 cm below the surface the robot stands on: with its floor dampers NEO brings
    the arm down to the safety distance and no further (every moving link's lowest point on
    its meshes, as the project's planner and the judge measure it); without them the arm
    goes through (so the dampers are what holds)."""
    neo = NeoController(robot, NeoParams(floor=floor))
    heights = FloorModel(robot, 0.0)
    q = np.array((0.3, -1.2, 1.4, -1.7, -1.5, 0.2))
    start = robot.configuration(q)
    goal_position = np.array((start.grasp_position[0], start.grasp_position[1], -0.1))
    lowest = math.inf
    for _ in range(600):
        q = (
            q
            + neo.step(q, goal_position, start.grasp_rotation, ObstacleArrays.pack((), 1e-4))
            * 0.008
        )
        config = robot.configuration(q)
        lowest = min(lowest, float(heights.distances(config.joint_placements).distance.min()))
    if floor:
        assert neo.params.safety_distance - 1e-3 <= lowest < neo.params.safety_distance + 0.01
        assert neo.failed_solves == 0
    else:
        assert lowest < 0.0


def test_a_static_scenario_exports_as_a_scene_file_that_loads_back(
    builder: ScenarioBuilder, tmp_path: Path
) -> None:
    scenario = builder.build("open_box", 2)
    (path,) = export([scenario, builder.build("moving_ball", 0)], tmp_path)  # moving: skipped
    scene = load_scene(str(path))
    assert scene.scene.start == scenario.start
    assert scene.scene.goal_position == scenario.goal.position
    assert scene.scene.goal_quaternion == scenario.goal.quaternion
    assert scene.bodies == scenario.bodies
    loaded = {o.id: o for o in scene.obstacles}
    assert len(loaded) == len(scenario.spheres)
    for sphere in scenario.spheres:
        o = loaded[sphere.id]
        assert (o.center, o.radius, o.influence, o.gain, o.adaptive) == (
            sphere.center,
            sphere.radius,
            sphere.influence,
            sphere.gain,
            sphere.adaptive,
        )
    with pytest.raises(ConfigError, match="static"):
        scene_toml(builder.build("moving_ball", 0))
    # two cameras: the overview, and one behind the tool's way in looking at the goal
    assert [c.name for c in scene.cameras] == ["front", "goal"]
    assert scene.cameras[0] == OVERVIEW_CAMERA
    goal_camera = scene.cameras[1]
    assert goal_camera.target == scenario.goal.position
    assert goal_camera.position[2] > scenario.goal.position[2] + 0.5


@pytest.mark.parametrize("family", ["shelf_slot", "side_window", "printer_moved", "open_box"])
def test_the_goal_camera_stands_behind_the_tools_way_in_and_away_from_the_base(builder, family):
    """Approached sideways, the camera is behind the tool (against its z axis, horizontally),
    and in every case 0.6 m above the goal, looking at it."""
    scenario = builder.build(family, 0)
    assert scenario.goal.quaternion is not None
    eye, target = goal_viewpoint(scenario.goal.position, scenario.goal.quaternion)
    approach = rotation_from_quaternion(scenario.goal.quaternion)[:, 2]
    offset = np.subtract(eye, target)
    level = np.array([approach[0], approach[1], 0.0])
    if np.linalg.norm(level) >= 0.3:
        assert np.dot(offset, level) < -0.5 * np.linalg.norm(level)
    assert np.isclose(offset[2], 0.6)


def test_scene_cameras_need_distinct_names(tmp_path: Path) -> None:
    text = "start = [0, 0, 0, 0, 0, 0]\n[goal]\nposition = [0.4, 0, 0.4]\n"
    camera = "[[cameras]]\nname = 'a'\nposition = [1, 0, 1]\ntarget = [0, 0, 0]\n"
    path = tmp_path / "two.toml"
    path.write_text(text + camera + camera)
    with pytest.raises(ConfigError, match="cameras"):
        load_scene(str(path))
    path.write_text(text + camera)
    (only,) = load_scene(str(path)).cameras
    assert only.position == (1.0, 0.0, 1.0) and only.target == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_resized_printer_window_is_framed_by_the_rebuilt_panel(seed, builder):
    """The four boards tile the 60 x 60 cm panel but for the window; the paper's twelve points
    lie on the new frame; no sphere the planner sees reaches into the window further than its
    radius from the frame (so the opening it sees is the body's, less the spheres' radius)."""
    scenario = builder.build("printer_window", seed)
    panel = {b.name: b for b in scenario.bodies if b.name in families.PRINTER_PANEL}
    assert set(panel) == set(families.PRINTER_PANEL)
    left, top, bottom = panel["panel_left"], panel["panel_top"], panel["panel_bottom"]
    half_width = -(left.center[1] + left.half_extents[1])  # the left board's inner edge
    sill = bottom.center[2] + bottom.half_extents[2]
    lintel = top.center[2] - top.half_extents[2]
    area = sum(4 * b.half_extents[1] * b.half_extents[2] for b in panel.values())
    assert area == pytest.approx(0.36 - 2 * half_width * (lintel - sill))
    assert 0.12 <= half_width <= 0.22 and sill < lintel
    points = [s for s in scenario.spheres if s.id.startswith("front_")]
    assert len(points) == 12
    for s in points:
        y, z = abs(s.center[1]), s.center[2]
        on_sides = math.isclose(y, half_width) and sill <= z <= lintel
        on_sill_or_lintel = (math.isclose(z, sill) or math.isclose(z, lintel)) and y <= half_width
        assert on_sides or on_sill_or_lintel, s
    for s in scenario.spheres:
        if s.id.startswith("panel_"):
            inside_y = half_width - abs(s.center[1])
            inside_z = min(s.center[2] - sill, lintel - s.center[2])
            assert min(inside_y, inside_z) <= 1e-9, s  # its centre on a board, not in the window


def test_the_apf_baseline_runs_classic_apf_and_the_papers_method_aapf(builder, robot):
    """The ``apf`` baseline runs classic APF: its configuration says so, and its goals, which
    carry no ``method``, leave it to the configuration (goals said ``aapf`` by default, which
    overrode it: the two baselines ran the same method, identical on all 33 scenes of a first
    run). On a GNRON goal, with the adaptive ball inside its influence, their repulsion
    differs."""
    from aapf_service.scenarios.runner import MethodRunner

    runner = MethodRunner(robot)
    scenario = builder.build("gnron", 0)
    forces = {}
    for method, adaptive in (("apf", False), ("aapf_orientation", True)):
        driver = runner.driver(method)
        driver.start(scenario, ())
        driver.tick(np.array(scenario.start), 0.0, ())  # the planner takes the obstacles
        loop = driver.loop  # type: ignore[attr-defined]
        assert loop.goal is not None and loop.goal.method.adaptive is adaptive
        assert loop.planner is not None
        at_goal = robot.configuration(np.array(scenario.goal_configuration))
        forces[method] = loop.planner.evaluate(at_goal).repulsive_forces
    assert not np.allclose(forces["apf"], forces["aapf_orientation"])


def test_the_end_to_end_table_says_each_run_and_its_offline_twin():
    from aapf_service.scenarios.end_to_end import markdown

    done = {
        "reached": True,
        "time_to_goal": 4.2,
        "final_position_error": 0.0061,
        "final_orientation_error": 0.012,
        "contact_steps": 0,
        "min_distance_sim": 0.031,
        "overruns": 3,
        "success": True,
    }
    rows = [
        {"scenario": "clutter-000", "obstacles": "stand-in", **done},
        {
            "scenario": "clutter-000",
            "obstacles": "camera",
            **done,
            "contact_steps": 4,
            "success": False,
        },
        {"scenario": "gnron-001", "obstacles": "stand-in", "error": "no summary (exit 1)"},
    ]
    offline = [
        {"scenario": "clutter-000", "method": "project", "success": False},
        {"scenario": "clutter-000", "method": "aapf_orientation", "success": True},
        {"scenario": "clutter-000", "method": "neo", "success": True},
    ]
    table = markdown(rows, offline)
    lines = table.splitlines()
    assert "| clutter-000 | stand-in | yes | 4.2 | 0.0061, 0.012 | 0 | 0.031 | 3 | fail |" in lines
    assert "| clutter-000 | camera | yes | 4.2 | 0.0061, 0.012 | 4 |" in table
    assert "| gnron-001 | stand-in | error: no summary (exit 1) |" in lines
    assert "stand-in: 1 of 2 reached without contact" in lines
    assert "camera: 0 of 1 reached without contact" in lines


def test_each_run_is_a_process_of_its_own_and_a_run_that_raises_is_an_error_row() -> None:
    """``run_all`` yields one row a task, as they finish, ``jobs`` processes at a time; a run
    that raises (an unknown family here) is a row with its error, never a lost task."""
    from aapf_service.scenarios.__main__ import run_all

    todo = [("no_such_family", 0, "project"), ("no_such_family", 1, "apf")]
    rows = list(run_all(todo, 2, Tolerance()))
    assert sorted((r["scenario"], r["method"]) for r in rows) == [
        ("no_such_family-000", "project"),
        ("no_such_family-001", "apf"),
    ]
    assert all("no_such_family" in r["error"] for r in rows), rows
