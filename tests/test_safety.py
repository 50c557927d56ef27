"""The clearance guarantee: whatever the gains, the goal or the scene, no commanded position
brings a control sphere closer than the safety distance to an obstacle or to a distant body of
the arm; an arm with an obstacle on it moves out; a failing tick stops the arm smoothly.

Every scene is random but seeded; the tests check that the obstacles really came close (the
dampers bound), so that none of them passes by never being tested.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_loop import START, Bench

from aapf_service.config import ServiceConfig
from aapf_service.errors import PlannerError
from aapf_service.joint_paths import PathParams
from aapf_service.loop import PlannerLoop
from aapf_service.method import FieldParams
from aapf_service.protocol import GoalRequest, ObstacleSet, Sphere
from aapf_service.smoothing import SmoothedState, StopPlanner, state_at

TOOL_DOWN = (np.pi, 0.0, 0.0)


def insides(arm, robot, q: np.ndarray, obstacles) -> dict[str, float]:
    """How far each kind of pair is inside its safety distance at ``q`` [m] (negative: clear):
    obstacles, the arm's sphere pairs, the near body pairs, the floor. Exact where it matters:
    the near pairs are measured on their meshes where their bounding spheres are within their
    safety distance, and elsewhere count with that bound (a lower bound, itself outside)."""
    p = arm.params
    config = robot.configuration(q)
    obstacle = config.obstacle_distances(obstacles)
    inside = {
        "obstacle": p.safety_distance - (float(obstacle.min()) if obstacle.size else np.inf),
        "self": p.self_safety_distance - float(arm.self_distances(config.point_positions).min()),
    }
    near = arm.near_distances(config.joint_placements, cutoff=p.near_safety_distance)
    if near is not None:
        inside["near"] = p.near_safety_distance - float(near.distance.min())
    if arm.floor is not None:
        heights = arm.floor.distances(config.joint_placements).distance
        inside["floor"] = p.floor_safety_distance - float(heights.min())
    return inside


def commanded_clearance(bench: Bench) -> dict[str, float]:
    """The deepest each kind of pair went inside its safety distance over every commanded
    position [m] (negative: it stayed that far outside)."""
    arm, robot = bench.loop.clearance.pairs, bench.loop.robot
    obstacles = bench.loop.obstacles.arrays
    deepest = dict.fromkeys(insides(arm, robot, bench.q, obstacles), -np.inf)
    for command in bench.commands():
        for kind, inside in insides(arm, robot, command.position, obstacles).items():
            deepest[kind] = max(deepest[kind], inside)
    return deepest


def spheres_on_the_way(
    rng: np.random.Generator, goal: np.ndarray, count: int, loop: PlannerLoop
) -> tuple[Sphere, ...]:
    """Spheres scattered around the straight line from the arm's start to the goal, clear of
    the arm at the start (5 cm) and of the tool at the goal pose (3 cm)."""
    from aapf_service.obstacles import Obstacle, ObstacleArrays
    from aapf_service.orientation import rotation_from_rpy

    robot = loop.robot
    arm = loop.clearance.pairs
    at_start = robot.configuration(np.array(START))
    start = at_start.grasp_position
    rotation = rotation_from_rpy(TOOL_DOWN)
    spheres: list[Sphere] = []
    while len(spheres) < count:
        along = start + rng.uniform(0.2, 0.8) * (goal - start)
        center = along + rng.normal(0.0, 0.12, 3)
        sphere = Sphere(f"s{len(spheres)}", tuple(center), rng.uniform(0.02, 0.06), 0.08)
        one = ObstacleArrays.pack((Obstacle(sphere.id, sphere.center, 0.08, sphere.radius),), 1e-4)
        clear_start = arm.measure(at_start, one).min_obstacle > 0.05
        clear_goal = arm.goal_pose_clearance(goal, rotation, one)[0] > 0.03
        if clear_start and clear_goal:
            spheres.append(sphere)
    return tuple(spheres)


@pytest.mark.parametrize("seed", range(6))
def test_no_commanded_position_comes_closer_than_the_safety_distance_whatever_the_gains(
    seed, dense_robot
):
    rng = np.random.default_rng(seed)
    # Absurd attraction, tiny repulsion: the fields alone would drive straight through. The
    # dampers do not predict the arm's own motion here, so that the shield has to brake it
    # (with the prediction they mostly brake it themselves, and the shield's stops would go
    # untested: the next test).
    fields = FieldParams(attractive_gain=float(rng.uniform(5e3, 5e4)), repulsive_gain=1e-7)
    base = ServiceConfig()
    clearance = replace(base.clearance, arm_prediction_horizon=0.0)
    # (the escape's path searches, inline here, held to a tenth of their budget: an escape's
    # planned motion is checked like any other, and a search that finds nothing costs seconds)
    config = ServiceConfig(fields=fields, clearance=clearance, paths=PathParams(max_checks=2000))
    bench = approach_among_spheres(dense_robot, config, rng, 8.0)
    bound = [o.clearance.binding for _, o in bench.outputs if o.clearance is not None]
    assert max(bound) > 0, "no damper ever bound: the scene never tested the layer"
    assert_stops_keep_the_clearance(bench)


def approach_among_spheres(
    robot, config: ServiceConfig, rng: np.random.Generator, seconds: float
) -> Bench:
    """``seconds`` of an approach to a random goal with 12 spheres on the way (drawn from
    ``rng``), until it ends; no fault, and every commanded position keeps the safety
    distances."""
    bench = Bench(robot, config)
    bench.run(0.1)
    goal = np.array([rng.uniform(0.3, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.4)])
    spheres = spheres_on_the_way(rng, goal, 12, bench.loop)
    bench.loop.on_obstacles("random", ObstacleSet(0.0, 1e9, spheres), bench.t)
    bench.loop.on_goal(GoalRequest("g", tuple(goal), rpy=TOOL_DOWN), bench.t)
    bench.run(seconds, until=lambda o: o.state in ("converged", "stalled", "fault"))
    assert bench.loop.state != "fault", bench.loop.message
    deepest = commanded_clearance(bench)
    assert max(deepest.values()) <= 1e-5, deepest
    return bench


def test_predicting_the_arms_motion_the_dampers_brake_it_before_the_shield_has_to(dense_robot):
    """Without the prediction a sphere enters a damper's influence at the joint speed cap,
    faster than the arm can brake in the band left to the safety distance, and the shield
    brakes it at full deceleration (stop and go); with it the dampers slow the arm first."""
    interventions = {}
    for horizon in (0.0, 0.4):
        count = 0
        for seed in (0, 3):
            base = ServiceConfig()
            clearance = replace(base.clearance, arm_prediction_horizon=horizon)
            config = replace(base, clearance=clearance)
            bench = approach_among_spheres(dense_robot, config, np.random.default_rng(seed), 4.0)
            count += bench.loop.shield.interventions
        interventions[horizon] = count
    assert interventions[0.0] >= 50, f"the scenes never made the shield brake: {interventions}"
    assert interventions[0.4] <= interventions[0.0] / 10, interventions


def matching(A: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``A`` equal to ``row``."""
    return np.flatnonzero(np.all(np.isclose(A, row[None], atol=1e-9), axis=1))


@pytest.mark.parametrize("seed", range(3))
def test_a_sphere_closing_on_an_obstacle_is_damped_by_its_predicted_distance(seed, dense_robot):
    """An obstacle just beyond the influence distance, ahead of a control sphere that moves at
    the commanded velocity: at rest it has no damper; moving, it has one whose row is the
    pair's approach speed (finite differences along the velocity) and whose bound is the
    damper's at the distance predicted ``arm_prediction_horizon`` ahead."""
    from aapf_service.clearance import ArmClearance, ClearanceParams
    from aapf_service.obstacles import Obstacle, ObstacleArrays

    rng = np.random.default_rng(seed)
    params = ClearanceParams()
    arm = ArmClearance(dense_robot, params)
    checked = 0
    while checked < 5:
        q = rng.uniform(dense_robot.lower_limits, dense_robot.upper_limits)
        velocity = rng.uniform(-1.0, 1.0, 6)
        config = dense_robot.configuration(q)
        k = int(rng.integers(len(dense_robot.radii)))
        sphere_velocity = config.point_jacobians[k] @ velocity
        speed = float(np.linalg.norm(sphere_velocity))
        if speed < 0.05:
            continue
        ahead = sphere_velocity / speed
        gap = params.influence_distance + 0.5 * params.arm_prediction_horizon * speed
        radius = 0.03
        centre = config.point_positions[k] + ahead * (dense_robot.radii[k] + radius + gap)
        obstacles = ObstacleArrays.pack((Obstacle("o", tuple(centre), 0.08, radius),), 1e-4)
        distance = arm.distances(config, obstacles, near=False).obstacles[k, 0]
        assert distance == pytest.approx(gap)
        normal = -ahead
        row = -normal @ config.point_jacobians[k]
        step = 1e-6
        moved = dense_robot.configuration(q + step * velocity)
        later = arm.distances(moved, obstacles, near=False).obstacles[k, 0]
        assert row @ velocity == pytest.approx((distance - later) / step, rel=1e-4, abs=1e-6)
        predicted = distance - params.arm_prediction_horizon * row @ velocity
        rest = params.safety_distance + params.damper_margin
        expected = max(
            params.approach_speed * (predicted - rest) / (params.influence_distance - rest),
            -params.max_separation_speed,
        )

        A_rest, _, _ = arm.damper_rows(config, obstacles)
        assert matching(A_rest, row).size == 0, "a pair beyond the influence was damped at rest"
        A, b, _ = arm.damper_rows(config, obstacles, velocity)
        rows = matching(A, row)
        assert rows.size == 1
        assert b[rows[0]] == pytest.approx(expected)
        assert b[rows[0]] < params.approach_speed
        checked += 1


def assert_stops_keep_the_clearance(bench: Bench) -> None:
    """Every command carries its stop (the robot side's, should nothing follow): the stop
    passes through the command, and along it every clearance holds, on the shield's ticks."""
    loop = bench.loop
    arm, robot = loop.clearance.pairs, loop.robot
    planner = StopPlanner(loop.config.limits)
    obstacles = loop.obstacles.arrays
    intervened = 0
    sent = [o.command for _, o in bench.outputs if o.command is not None]
    for k, command in enumerate(sent):
        stop = command.stop
        assert stop is not None
        origin = SmoothedState(
            np.array(stop.position), np.array(stop.velocity), np.array(stop.acceleration)
        )
        trajectory = planner.plan(origin)
        at = state_at(trajectory, stop.elapsed)
        assert np.allclose(at.position, command.position, atol=1e-9)
        assert np.allclose(at.velocity, command.velocity, atol=1e-9)
        intervened += stop.elapsed > 0.0
        if k % 10 and stop.elapsed == 0.0:
            continue  # a sample of the stops (all of those after an intervention)
        times = np.arange(stop.elapsed, trajectory.duration + 0.008, 0.008)
        for t in times:
            q = state_at(trajectory, float(t)).position
            inside = insides(arm, robot, q, obstacles)
            assert max(inside.values()) <= 1e-5, (k, float(t), inside)
    assert intervened > 0, "the shield never intervened: the stops' origins went untested"


@pytest.mark.parametrize("seed", range(4))
def test_the_dampers_bring_a_pair_to_rest_a_margin_outside_the_safety_distance(seed, dense_robot):
    """Pushed straight at an obstacle, the layer lets a pair approach down to the safety
    distance plus ``damper_margin`` and no further: a little outside it still approaches,
    at that distance it is at rest, at the safety distance it must separate (so the shield's
    limit, the safety distance, is never where the layer holds the arm)."""
    from aapf_service.clearance import ClearanceLayer
    from aapf_service.obstacles import Obstacle, ObstacleArrays
    from aapf_service.smoothing import MotionLimits

    rng = np.random.default_rng(seed)
    # One pair inside its influence: a short influence distance, no self pairs, and a
    # direction in which no other sphere of the arm comes within it.
    p = replace(ServiceConfig().clearance, influence_distance=0.02, self_collision=False)
    layer = ClearanceLayer(dense_robot, p, MotionLimits())
    q = np.array(START) + rng.normal(0.0, 0.3, 6)
    config = dense_robot.configuration(q)
    k = int(rng.integers(len(dense_robot.control_points)))
    centre = config.point_positions[k]
    jacobian = config.point_jacobians[k]
    radius, margin = 0.03, p.damper_margin
    gaps = (p.safety_distance + margin + 1e-3, p.safety_distance + margin, p.safety_distance)

    def obstacle_at(direction: np.ndarray, gap: float) -> ObstacleArrays:
        obstacle_centre = centre + direction * (dense_robot.radii[k] + gap + radius)
        return ObstacleArrays.pack(
            (Obstacle("o", tuple(obstacle_centre), p.influence_distance, radius),), 1e-4
        )

    while True:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        distances = layer.pairs.distances(config, obstacle_at(direction, gaps[-1])).obstacles
        others = np.delete(distances[:, 0], k)
        if np.min(others) > p.influence_distance:
            break
    toward = np.linalg.pinv(jacobian) @ (0.2 * direction)  # this sphere at 0.2 m/s along it
    approach = []
    for gap in gaps:
        one = obstacle_at(direction, gap)
        distance = layer.pairs.distances(config, one).obstacles[k, 0]
        assert distance == pytest.approx(gap, abs=1e-9)
        velocity = layer.filter(config, toward, one).velocity
        approach.append(float(direction @ (jacobian @ velocity)))
    outside, at_rest, at_safety = approach
    assert outside > 1e-3
    assert abs(at_rest) < 1e-6
    assert at_safety < -1e-3


def test_an_arm_with_an_obstacle_on_it_moves_out(dense_robot):
    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(GoalRequest("g", (0.4, 0.2, 0.3), rpy=TOOL_DOWN), bench.t)
    bench.run(0.5)
    # A sphere appears on the forearm.
    config = dense_robot.configuration(bench.q)
    forearm = next(k for k, p in enumerate(dense_robot.control_points) if p.body == "forearm")
    center = config.point_positions[forearm] + np.array([0.0, 0.0, 0.03])
    bench.loop.on_obstacles(
        "new", ObstacleSet(bench.t, 1e9, (Sphere("on", tuple(center), 0.03, 0.08),)), bench.t
    )
    arm = bench.loop.clearance.pairs
    before = arm.measure(config, bench.loop.obstacles.arrays).min_obstacle
    assert before < 0.0
    bench.run(3.0)
    after = arm.measure(
        dense_robot.configuration(bench.q), bench.loop.obstacles.arrays
    ).min_obstacle
    assert after > before + 0.02, (before, after)


def drive_a_ball_at_the_arm(bench: Bench, seed: int) -> float:
    """A 5 cm ball at 0.5 m/s aimed at a control sphere of the upright arm, starting 0.6 m
    away, from a seeded direction in which the arm can move away: within 60 degrees of the
    horizontal (the stretched arm cannot move up fast, so a ball from below reaches it: see
    docs/safety.md). Returns the smallest clearance over every commanded position."""
    robot = bench.loop.robot
    rng = np.random.default_rng(seed)
    config = robot.configuration(bench.q)
    body = ("forearm", "wrist_1", "wrist_2", "wrist_3", "tool")[seed % 5]
    rows = [k for k, p in enumerate(robot.control_points) if p.body == body]
    target = config.point_positions[rng.choice(rows)]
    direction = rng.normal(size=3)
    while abs(direction[2]) > 0.5 * np.linalg.norm(direction):
        direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    velocity = -0.5 * direction
    start = target + 0.6 * direction
    arm = bench.loop.clearance.pairs
    worst = np.inf
    for k in range(round(2.4 / bench.period)):
        ball = Sphere("ball", tuple(start + velocity * k * bench.period), 0.05, 0.1)
        ball = replace(ball, velocity=tuple(velocity))
        bench.loop.on_obstacles("ball", ObstacleSet(bench.t, 1.0, (ball,)), bench.t)
        bench.run(bench.period)
        at = robot.configuration(bench.q)
        worst = min(worst, arm.measure(at, bench.loop.obstacles.arrays).min_obstacle)
    return worst


@pytest.mark.parametrize("seed", range(10))
def test_a_ball_driven_at_the_arm_at_half_a_metre_per_second_is_not_touched_while_it_can_move_away(
    seed, dense_robot
):
    bench = Bench(dense_robot)
    bench.run(0.1)
    worst = drive_a_ball_at_the_arm(bench, seed)
    assert worst > 0.0, f"touched by {-worst:.3f} m"
    moved = float(np.abs(bench.q - np.array(START)).max())
    assert moved > 0.05, "the arm never had to move: the ball proves nothing"


def test_a_failing_tick_is_a_fault_with_a_smooth_stop_and_the_service_goes_on(dense_robot):
    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(GoalRequest("g", (0.4, 0.2, 0.3), rpy=TOOL_DOWN), bench.t)
    bench.run(1.0)
    moving = np.abs(bench.commands()[-1].velocity).max()
    assert moving > 0.1

    def broken(*args, **kwargs):
        raise PlannerError("solver", "injected failure")

    bench.loop.clearance.filter = broken  # type: ignore[method-assign]
    output = bench.run(2.0)
    assert output.state == "fault"
    assert any("injected failure" in o.message for _, o in bench.outputs)
    assert bench.loop.goal is None
    stopping = bench.commands(since=1.1)
    assert stopping and np.abs(stopping[-1].velocity).max() < 1e-9
    # jerk-limited on the way down
    accelerations = np.array([s.acceleration for s in stopping])
    assert np.abs(accelerations).max() <= 2.0 + 1e-6


def test_a_loop_can_be_built_for_the_paper_layout(paper_robot):
    """The paper's six points have no self pairs; the layer still runs on obstacles."""
    loop = PlannerLoop(ServiceConfig(), paper_robot)
    assert len(loop.clearance.pairs.self_pairs) == 0
