"""The escape from a local minimum: the recorded path, its follower, the phases, and a goal the
fields alone stall on (the side window), reached in process without a clearance violation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aapf_service.config import ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.errors import ConfigError
from aapf_service.escape import (
    UNHELD_STUCK_FACTOR,
    Escape,
    EscapeParams,
    PathFollower,
    PathRecorder,
)
from aapf_service.loop import PlannerLoop, TickInputs
from aapf_service.protocol import JointState, ObstacleSet, Sphere
from aapf_service.scene import load_scene

PARAMS = EscapeParams()
RETRACE_FIRST = EscapeParams(plan_from_stall=False)
PERIOD = 0.008


def random_walk(rng: np.random.Generator, steps: int, size: float = 0.01) -> np.ndarray:
    return np.cumsum(rng.normal(0.0, size, (steps, 6)), axis=0)


def recorded(params: EscapeParams, rng: np.random.Generator, steps: int):
    """An escape that recorded a random walk of ``steps`` points, and the walk."""
    escape = Escape(params)
    walk = random_walk(rng, steps)
    for q in walk:
        escape.record(q)
    return escape, walk


def follow(follower: PathFollower, start: np.ndarray, ticks: int) -> list[np.ndarray]:
    """Integrate the follower's velocity like an arm that tracks it exactly."""
    q, positions = start.copy(), [start.copy()]
    for _ in range(ticks):
        q = q + follower.velocity(q) * PERIOD
        positions.append(q.copy())
        if follower.done(q):
            break
    return positions


def test_the_recorder_keeps_a_point_every_step_and_thins_out_keeping_both_ends(rng):
    recorder = PathRecorder(EscapeParams(max_recorded=64))
    walk = random_walk(rng, 4000)
    for q in walk:
        recorder.add(q)
    assert 2 <= len(recorder) <= 64
    path = recorder.backwards(walk[-1] + 0.5)
    assert path is not None
    np.testing.assert_allclose(path[-1], walk[0])  # back to where it began
    np.testing.assert_allclose(path[0], walk[-1] + 0.5)
    # unthinned, points are at least one record step apart
    dense = PathRecorder(PARAMS)
    for q in walk[:500]:
        dense.add(q)
    kept = dense.backwards(walk[499] + 1.0)
    assert kept is not None
    gaps = np.max(np.abs(np.diff(kept[1:], axis=0)), axis=1)
    assert np.all(gaps >= PARAMS.record_step - 1e-12)
    assert PathRecorder(PARAMS).backwards(walk[0]) is None  # nothing recorded


@pytest.mark.parametrize("seed", range(5))
def test_the_follower_goes_along_the_path_to_its_end_within_its_speed(seed):
    rng = np.random.default_rng(seed)
    path = np.cumsum(rng.normal(0.0, 0.08, (30, 6)), axis=0)
    follower = PathFollower(path, PARAMS)
    positions = np.array(follow(follower, path[0], 5000))
    assert follower.done(positions[-1])
    speeds = np.max(np.abs(np.diff(positions, axis=0)), axis=1) / PERIOD
    assert np.max(speeds) <= PARAMS.path_speed + 1e-9
    assert speeds[-1] < 0.1 * PARAMS.path_speed  # slowing down into the end
    # never far from the path: every position is within the lookahead of a path point
    dense = follower.path
    nearest = [np.min(np.max(np.abs(dense - q[None]), axis=1)) for q in positions]
    assert max(nearest) <= PARAMS.lookahead + 1e-9


@pytest.mark.parametrize("held", [True, False])
def test_a_follower_that_does_not_move_is_stuck_sooner_when_the_clearance_layer_holds_it(held):
    """Held by the clearance layer, a path is given up after ``stuck_time``; with nothing
    holding the arm (the shield stopped it, say), after ``UNHELD_STUCK_FACTOR`` times that."""
    follower = PathFollower(np.array([np.zeros(6), np.ones(6)]), PARAMS)
    still = np.zeros(6)
    times = np.arange(0.0, 2.0 * UNHELD_STUCK_FACTOR * PARAMS.stuck_time, PERIOD)
    stuck = [follower.stuck(still, t, held) for t in times]
    first = times[stuck.index(True)]
    expected = PARAMS.stuck_time * (1.0 if held else UNHELD_STUCK_FACTOR)
    assert expected * 0.9 <= first <= expected * 1.1
    moving = PathFollower(np.array([np.zeros(6), np.ones(6)]), PARAMS)
    assert not any(moving.stuck(np.full(6, 0.5 * t), t, held) for t in times if t < 1.9)


def test_a_follower_turning_onto_its_path_with_momentum_is_not_stuck():
    """The arm enters the path with wrist 3 still turning at 1 rad/s away from it and
    decelerates at 2 rad/s^2 (the smoother's limit), so the follower spends its first second
    and more bringing that joint back before the other joints get far along the path; nothing
    holds the arm, so it is not stuck, and it goes on to the path's end."""
    start, end = np.zeros(6), np.array([2.0, -1.5, 1.0, 0.5, -0.5, -0.3])
    follower = PathFollower(np.array([start, end]), PARAMS)
    q, v, t = start.copy(), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), 0.0
    while not follower.done(q) and t < 30.0:
        assert not follower.stuck(q, t, held=False), t
        wanted = follower.velocity(q)
        v = v + np.clip(wanted - v, -2.0 * PERIOD, 2.0 * PERIOD)  # acceleration-limited
        q, t = q + v * PERIOD, t + PERIOD
    assert follower.done(q)
    # the first second was mostly that turn: as held, the path would have been given up
    replay = PathFollower(np.array([start, end]), PARAMS)
    q, v, t, stuck = start.copy(), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), 0.0, False
    while t < 2.0 * PARAMS.stuck_time and not stuck:
        stuck = replay.stuck(q, t, held=True)
        wanted = replay.velocity(q)
        v = v + np.clip(wanted - v, -2.0 * PERIOD, 2.0 * PERIOD)
        q, t = q + v * PERIOD, t + PERIOD
    assert stuck


def test_escape_phases_retrace_then_joint_path_then_the_fields(rng):
    escape, walk = recorded(PARAMS, rng, 300)
    approach = walk[0] + 0.3
    assert escape.begin("a stall", walk[-1], approach)
    assert escape.phase == "retrace" and escape.following
    assert not escape.begin("again", walk[-1], approach)  # one escape per goal
    q, t, phases = walk[-1].copy(), 0.0, []
    while escape.following and t < 60.0:
        velocity = escape.velocity(q, t)
        if velocity is None:
            break
        q, t = q + velocity * PERIOD, t + PERIOD
        phases.append(escape.phase)
    assert escape.phase == "reapproach"
    assert phases.index("joint_path") > 0 and "retrace" in phases
    assert np.max(np.abs(q - approach)) <= PARAMS.arrival_tolerance + 1e-9
    escape.reset()
    assert escape.phase == "" and len(escape.recorder) == 0


@pytest.mark.parametrize("approach", ["", "reapproach"])
def test_a_stall_near_the_goal_takes_the_final_path_and_is_held_at_its_end(approach):
    escape = Escape(PARAMS)
    goal_configuration = np.full(6, 0.3)
    escape.phase = approach
    far = goal_configuration + PARAMS.final_reach * 1.5
    assert not escape.within_final_reach(far, goal_configuration)
    assert not escape.begin_final(far, goal_configuration)
    near = goal_configuration + 0.2
    assert escape.begin_final(near, goal_configuration)
    assert escape.phase == "final_path" and escape.following
    q, t = near.copy(), 0.0
    while t < 20.0:  # never "done": it holds the arm at the goal configuration
        velocity = escape.velocity(q, t)
        assert velocity is not None
        q, t = q + velocity * PERIOD, t + PERIOD
    assert escape.phase == "final_path"
    assert np.max(np.abs(q - goal_configuration)) < 1e-9
    assert not escape.within_final_reach(q, goal_configuration)  # once per goal


@pytest.mark.parametrize(("approach", "after"), [("", ""), ("reapproach", "settle")])
def test_a_final_path_held_back_returns_to_the_fields(approach, after):
    """Held back on the first approach, the fields resume (and a stall may still start the
    escape); held back on the second, the fields settle."""
    escape = Escape(PARAMS)
    goal_configuration = np.full(6, 0.3)
    escape.phase = approach
    held = goal_configuration + 0.2
    assert escape.begin_final(held, goal_configuration)
    t, velocity = 0.0, escape.velocity(held, 0.0)
    while velocity is not None and t < 5.0:
        t += PERIOD
        velocity = escape.velocity(held, t)
    assert velocity is None and PARAMS.stuck_time * 0.9 <= t <= PARAMS.stuck_time * 1.1
    assert escape.phase == after and not escape.following


def test_a_short_path_slowing_into_its_end_is_not_stuck():
    """A quarter of the lookahead long: the follower covers most of what is left in a stuck
    time, less than a quarter of the lookahead; that is progress, not a hold."""
    params = EscapeParams(arrival_tolerance=0.001)
    start = np.zeros(6)
    end = np.full(6, 0.25 * params.lookahead)
    follower = PathFollower(np.array([start, end]), params)
    q, t = start.copy(), 0.0
    while not follower.done(q) and t < 10.0:
        assert not follower.stuck(q, t), t
        q, t = q + follower.velocity(q) * PERIOD, t + PERIOD
    assert follower.done(q) and t > params.stuck_time  # the stuck check did run


def test_escape_parameters_are_checked():
    with pytest.raises(ConfigError, match=r"escape\.path_speed"):
        EscapeParams(path_speed=0.0)
    with pytest.raises(ConfigError, match=r"escape\.max_recorded"):
        EscapeParams(max_recorded=1)
    with pytest.raises(ConfigError, match=r"escape\.gain_boosts"):
        EscapeParams(gain_boosts=-1)
    with pytest.raises(ConfigError, match=r"escape\.gain_boost_factor"):
        EscapeParams(gain_boost_factor=1.0)


def test_the_side_window_stalls_the_fields_and_the_escape_reaches_it_clear(dense_robot):
    """The fields alone stall 20 cm short of the side window (the wrist folds the wrong way
    from the singular start); the escape waits at the stall for the planned path (and retraces
    first if there is none), takes the joint path to the pre-grasp's configuration and
    converges, every commanded position clear of the wall and of itself."""
    config = ServiceConfig()
    scene = load_scene("side_window")
    loop = PlannerLoop(config, dense_robot)
    spheres = tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in scene.obstacles
    )
    loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
    q, t = np.array(scene.scene.start), 0.0
    phases, commanded, output = [], [], None
    for k in range(round(60.0 / PERIOD)):
        seq = k + 1
        inputs = TickInputs(JointState(t, seq, tuple(q), (0.0,) * 6))
        if k == 5:
            inputs = TickInputs(inputs.joint_state, goals=(goal_of("side_window", dense_robot),))
        output = loop.tick(inputs, t)
        if output.command is not None:
            q = np.array(output.command.position)
            commanded.append(q)
        phases.append(output.status.escape)
        t += PERIOD
        if output.state in ("converged", "stalled", "fault"):
            break
    assert output is not None and output.state == "converged", output.message
    assert {"await_path", "joint_path", "reapproach"} <= set(phases)
    assert phases.index("await_path") < phases.index("joint_path")
    arm, p = loop.clearance.pairs, config.clearance
    obstacles = loop.obstacles.arrays
    for position in commanded[::4]:
        measured = arm.measure(dense_robot.configuration(position), obstacles)
        assert measured.min_obstacle >= p.safety_distance - 1e-5
        assert measured.min_self >= p.self_safety_distance - 1e-5
        # GJK between the convex pieces converges to some 1e-5 m: what the shield measured
        # and what this check measures again can differ by that much.
        assert measured.min_near >= p.near_safety_distance - 5e-5


def test_a_stall_boosts_the_attraction_as_often_as_allowed_each_with_a_new_window(dense_robot):
    """The side window's stall with the gain boosts as the only escape (two allowed): each
    stall doubles the attraction's gains (grasp point and orientation, from the configured
    ones) and the approach goes on, the next stall called at least a stall window later; after
    the last boost a stall ends the goal, or the goal is reached. Every commanded position
    stays clear whatever the gains."""
    base = ServiceConfig()
    config = replace(base, escape=replace(base.escape, enabled=False, gain_boosts=2))
    scene = load_scene("side_window")
    loop = PlannerLoop(config, dense_robot)
    spheres = tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in scene.obstacles
    )
    loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
    q, t = np.array(scene.scene.start), 0.0
    boosts: list[tuple[float, float, float]] = []
    commanded, output = [], None
    for k in range(round(60.0 / PERIOD)):
        inputs = TickInputs(JointState(t, k + 1, tuple(q), (0.0,) * 6))
        if k == 5:
            inputs = TickInputs(inputs.joint_state, goals=(goal_of("side_window", dense_robot),))
        output = loop.tick(inputs, t)
        if output.command is not None:
            q = np.array(output.command.position)
            commanded.append(q)
        if "gains times" in output.status.message and (
            not boosts or boosts[-1][0] != loop.planner.fields.attractive_gain
        ):
            fields = loop.planner.fields
            boosts.append((fields.attractive_gain, fields.orientation_gain, t))
        t += PERIOD
        if output.state in ("converged", "stalled", "fault"):
            break
    assert output is not None and output.state in ("converged", "stalled"), output.message
    f = base.fields
    assert [b[:2] for b in boosts] == [
        (2 * f.attractive_gain, 2 * f.orientation_gain),
        (4 * f.attractive_gain, 4 * f.orientation_gain),
    ], output.message
    window = 0.95 * config.loop.stall_window  # (the loop's own tolerance on its window)
    assert boosts[1][2] - boosts[0][2] >= window
    if output.state == "stalled":
        assert t - boosts[1][2] >= window
    arm, p = loop.clearance.pairs, config.clearance
    for position in commanded[::4]:
        measured = arm.measure(dense_robot.configuration(position), loop.obstacles.arrays)
        assert measured.min_obstacle >= p.safety_distance - 1e-5


def test_a_joint_path_to_the_goal_configuration_is_followed_by_the_goal_not_the_pregrasp():
    """gnron-001 at the issue's 1 mm / 0.01 rad: the first approach stalls 21 cm short, the
    escape's joint path leads to the goal configuration itself (no pre-grasp configuration on
    the goal's branch), and the second approach must attract the grasp point to the goal: it
    used to start in the pre-grasp phase again and pulled the arm from 9 mm off the goal back
    towards the pre-grasp, to a stall at a kinematic limit 16.7 cm away."""
    from aapf_service.kinematics import RobotModel
    from aapf_service.scenarios.families import ScenarioBuilder
    from aapf_service.scenarios.runner import PlannerDriver, Tolerance, method_config, run

    robot = RobotModel()
    scenario = ScenarioBuilder(robot).build("gnron", 1)
    phases: set[tuple[str, str]] = set()

    class Recording(PlannerDriver):
        def start(self, scenario, obstacles):  # type: ignore[no-untyped-def]
            super().start(scenario, obstacles)
            tick = self.loop.tick

            def recorded(inputs, now):  # type: ignore[no-untyped-def]
                output = tick(inputs, now)
                if self.loop.planner is not None:
                    phases.add((output.status.escape, self.loop.planner.phase))
                return output

            self.loop.tick = recorded  # type: ignore[method-assign]

    driver = Recording(method_config("project"), robot)
    result = run(scenario, "project", driver, robot, 0.008, Tolerance(1e-3, 0.01))
    reapproach = {phase for escape, phase in phases if escape == "reapproach"}
    assert reapproach == {"grasp"}, phases
    assert result.success, result.reason
    assert result.position_error_m <= 1e-3 and result.orientation_error_rad <= 0.01


def _segment_clear_by_measuring(loop, start, end, first) -> bool:
    """The final path's segment check as it was written first: a full measurement at every
    point (the reference for the batched check)."""
    from aapf_service.loop import SEGMENT_CHECK_STEP

    pairs, obstacles, p = loop.clearance.pairs, loop.obstacles.arrays, loop.clearance.params
    count = max(1, int(np.ceil(float(np.max(np.abs(end - start))) / SEGMENT_CHECK_STEP)))
    at = first
    for fraction in np.linspace(0.0, 1.0, count + 1)[1:]:
        config = loop.robot.configuration(start + fraction * (end - start))
        at = pairs.measure(config, obstacles)
        if (
            at.min_obstacle < min(p.safety_distance, first.min_obstacle)
            or at.min_self < min(p.self_safety_distance, first.min_self)
            or at.min_near < min(p.near_safety_distance, first.min_near)
            or at.min_floor < min(p.floor_safety_distance, first.min_floor)
        ):
            return False
    return pairs.clear(at)


def test_the_final_paths_segment_check_decides_as_measuring_every_point(dense_robot):
    """The batched check of the final path's joint segment (the shield's path check, with each
    kind's allowance) says what measuring every point says, on the printer from seeded starts
    around the goal configuration: clear and blocked segments, and starts already inside a
    safety distance (a ball at the tool), whose segment may not get any closer."""
    loop = PlannerLoop(ServiceConfig(), dense_robot)
    scene = load_scene("printer")
    spheres = tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in scene.obstacles
    )
    loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
    start_q = np.array(scene.scene.start)
    loop.tick(TickInputs(JointState(0.0, 1, tuple(start_q), (0.0,) * 6)), 0.0)
    loop.on_goal(goal_of("printer", dense_robot), 0.0)
    goal = loop.goal.goal.configuration
    assert goal is not None
    rng = np.random.default_rng(7)
    pairs, p = loop.clearance.pairs, loop.clearance.params
    outcomes, inside = [], 0
    for k in range(24):
        start = goal + rng.uniform(-0.35, 0.35, 6)
        if k % 4 == 3:  # a ball 2 mm inside the safety distance of the tool at the start
            tool = dense_robot.configuration(start).point_positions[-1]
            radius = dense_robot.radii[-1]
            ball = Sphere(
                "ball",
                tuple(tool + [0.0, 0.0, radius + 0.03 + p.safety_distance - 0.002]),
                0.03,
                0.05,
            )
            loop.on_obstacles("ball", ObstacleSet(0.0, 1e9, (ball,)), 0.0)
        else:
            loop.on_obstacles("ball", ObstacleSet(0.0, 1e9, ()), 0.0)
        first = pairs.measure(dense_robot.configuration(start), loop.obstacles.arrays)
        inside += first.min_obstacle < p.safety_distance
        expected = _segment_clear_by_measuring(loop, start, goal, first)
        assert loop._segment_clear(start, goal, first) == expected, k
        outcomes.append(expected)
    assert any(outcomes) and not all(outcomes)
    assert inside >= 4


def run_escape(escape: Escape, q: np.ndarray, offer=None, offer_at: float = 0.0):
    """Tick the escape from ``q`` until the second approach; ``offer``: the path to give it at
    ``offer_at`` [s] (or ``None`` and a note). Returns the positions and phases per tick."""
    t, positions, phases, offered = 0.0, [q.copy()], [], offer is None
    while escape.following and t < 60.0:
        if escape.path_wanted:
            escape.path_asked()
        if not offered and t >= offer_at:
            escape.offer_path(*offer)
            offered = True
        velocity = escape.velocity(q, t)
        if velocity is None:
            break
        q, t = q + velocity * PERIOD, t + PERIOD
        positions.append(q.copy())
        phases.append(escape.phase)
    return np.array(positions), phases


def test_the_joint_path_follows_the_planned_path_after_holding_for_it(rng):
    """Planning from the retrace's end: the arm retraces, holds at the retrace's end until the
    path comes (2 s later here), then follows its waypoints to the approach configuration."""
    escape, walk = recorded(RETRACE_FIRST, rng, 200)
    approach = walk[0] + 0.4
    assert escape.begin("a stall", walk[-1], approach, planning=True)
    assert escape.path_wanted and escape.phase == "retrace"
    np.testing.assert_array_equal(escape.path_start, walk[0])
    escape.path_asked()
    assert escape.awaiting_path and not escape.path_wanted
    detour = walk[0] + np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])  # a waypoint off the segment
    planned = np.array([walk[0], detour, approach])
    positions, phases = run_escape(escape, walk[-1].copy(), (planned, ""), offer_at=2.0)
    assert escape.phase == "reapproach" and not escape.awaiting_path
    assert "retrace" in phases and "await_path" in phases and "joint_path" in phases
    assert phases.index("await_path") < phases.index("joint_path")
    held = positions[1:][np.array(phases) == "await_path"]
    assert np.ptp(held, axis=0).max() < 1e-12  # held still while it waited
    assert escape.path_note == "the planned path (3 waypoints)"
    # it went by the waypoint (cutting its corner by less than the lookahead), not straight
    assert np.min(np.max(np.abs(positions - detour), axis=1)) < PARAMS.lookahead
    assert np.max(np.abs(positions[-1] - approach)) <= PARAMS.arrival_tolerance + 1e-9


@pytest.mark.parametrize("answer", ["none found", "never"])
def test_without_a_planned_path_the_joint_path_is_the_straight_segment(rng, answer):
    """No path found, or none within ``path_wait``: straight to the approach configuration,
    and the note says why."""
    params = EscapeParams(path_wait=1.0, plan_from_stall=False)
    escape, walk = recorded(params, rng, 100)
    approach = walk[0] + 0.3
    assert escape.begin("a stall", walk[-1], approach, planning=True)
    offer = (None, "no path found in 20000 checks") if answer == "none found" else None
    positions, phases = run_escape(escape, walk[-1].copy(), offer, offer_at=0.5)
    assert escape.phase == "reapproach"
    waited = phases.count("await_path") * PERIOD
    if answer == "none found":
        assert escape.path_note == "the straight segment (no path found in 20000 checks)"
        assert waited < 0.1
    else:
        assert escape.path_note == "the straight segment (no planned path within 1 s)"
        assert 1.0 - 2 * PERIOD <= waited <= 1.0 + 2 * PERIOD
    assert np.max(np.abs(positions[-1] - approach)) <= params.arrival_tolerance + 1e-9


def offer_when_asked(escape: Escape, answers: list, q: np.ndarray, t_limit: float = 60.0):
    """Tick the escape from ``q``, answering each path it asks for with the next of
    ``answers`` (path, note), or what a callable answer makes of the start asked, one tick
    later; returns the positions, phases and starts asked."""
    t, positions, phases, asked, pending = 0.0, [q.copy()], [], [], False
    while escape.following and t < t_limit:
        if pending:
            answer = answers.pop(0)
            escape.offer_path(*(answer(asked[-1]) if callable(answer) else answer))
            pending = False
        if escape.path_wanted:
            asked.append(escape.path_start.copy())
            escape.path_asked()
            pending = True
        velocity = escape.velocity(q, t)
        if velocity is None:
            break
        q, t = q + velocity * PERIOD, t + PERIOD
        positions.append(q.copy())
        phases.append(escape.phase)
    return np.array(positions), phases, asked


@pytest.mark.parametrize("second", ["found", "none found"])
def test_a_retrace_ending_away_from_the_planned_paths_start_asks_again_from_there(rng, second):
    """The planned path starts elsewhere than the retrace ended (in a cell, the clearance
    layer held the retrace back, or moved the arm while it waited): the arm holds there and a
    path is asked for from there; it is followed if found, else the straight segment, and the
    note says why."""
    escape, walk = recorded(RETRACE_FIRST, rng, 100)
    approach = walk[0] + 0.3
    assert escape.begin("a stall", walk[-1], approach, planning=True)
    elsewhere = np.array([walk[0] + 0.5, approach])
    detour = walk[0] + np.array([0.0, 0.4, 0.0, 0.0, 0.0, 0.0])

    def from_there(start: np.ndarray) -> tuple:
        if second == "found":
            return np.array([start, detour, approach]), ""
        return None, "no path found in 20000 checks"

    positions, phases, asked = offer_when_asked(
        escape, [(elsewhere, ""), from_there], walk[-1].copy()
    )
    assert len(asked) == 2
    np.testing.assert_array_equal(asked[0], walk[0])
    retrace_end = positions[1:][np.array(phases) == "await_path"]
    assert len(retrace_end) >= 2 and np.ptp(retrace_end, axis=0).max() < 1e-12  # held
    np.testing.assert_array_equal(asked[1], retrace_end[0])
    assert escape.phase == "reapproach"
    assert np.max(np.abs(positions[-1] - approach)) <= RETRACE_FIRST.arrival_tolerance + 1e-9
    went_by_detour = np.min(np.max(np.abs(positions - detour), axis=1)) < RETRACE_FIRST.lookahead
    if second == "found":
        assert escape.path_note == (
            "the planned path (3 waypoints, planned again from the retrace's end)"
        )
        assert went_by_detour
    else:
        assert escape.path_note == "the straight segment (no path found in 20000 checks)"
        assert not went_by_detour


def test_planning_from_the_stall_skips_the_retrace_when_a_path_is_found(rng):
    escape, walk = recorded(PARAMS, rng, 200)
    stall, approach = walk[-1].copy(), walk[0] + 0.4
    assert escape.begin("a stall", stall, approach, planning=True)
    assert escape.phase == "await_path" and escape.path_wanted
    via = stall + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    positions, phases, asked = offer_when_asked(
        escape, [(np.array([stall, via, approach]), "")], stall
    )
    assert len(asked) == 1
    np.testing.assert_array_equal(asked[0], stall)
    assert "retrace" not in phases and escape.phase == "reapproach"
    assert escape.path_note == "the planned path (3 waypoints)"
    assert np.max(np.abs(positions[-1] - approach)) <= PARAMS.arrival_tolerance + 1e-9


def test_no_path_from_the_stall_retraces_and_asks_again_from_the_retraces_end(rng):
    escape, walk = recorded(PARAMS, rng, 200)
    stall, approach = walk[-1].copy(), walk[0] + 0.4
    assert escape.begin("a stall", stall, approach, planning=True)
    answers = [(None, "no path found in 20000 checks"), (np.array([walk[0], approach]), "")]
    positions, phases, asked = offer_when_asked(escape, answers, stall)
    assert len(asked) == 2 and not answers
    np.testing.assert_array_equal(asked[0], stall)
    np.testing.assert_array_equal(asked[1], walk[0])
    # asked again as the retrace began (planned while it retraces): no wait at its end
    order = [p for k, p in enumerate(phases) if k == 0 or phases[k - 1] != p]
    assert order[:3] == ["await_path", "retrace", "joint_path"], order
    assert escape.path_note == "the planned path (2 waypoints)"
    assert np.max(np.abs(positions[-1] - approach)) <= PARAMS.arrival_tolerance + 1e-9
