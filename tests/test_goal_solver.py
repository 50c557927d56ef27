"""The whole-arm goal configuration solved off the tick (aapf_service/goal_solver.py): the
worker process finds what the inline solve finds, the loop goes on while it solves, and a
failed, superseded or lost solve changes nothing it should not.

Every worker process a test starts is closed by the ``worker`` fixture, also on failure."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_loop import FREE_GOAL, START, Bench

from aapf_service.clearance import ArmClearance
from aapf_service.config import ServiceConfig
from aapf_service.goal_solver import (
    ConfigurationSearch,
    GoalSolveRequest,
    GoalSolveResult,
    InlineGoalSolver,
    ProcessGoalSolver,
    solve_goal_configuration,
)
from aapf_service.joint_paths import PathRequest
from aapf_service.kinematics import ModelParams
from aapf_service.loop import SOLVING_NOTE
from aapf_service.obstacles import ObstacleArrays
from aapf_service.perception import pack_set
from aapf_service.protocol import GoalCancel, GoalRequest, ObstacleSet, Sphere

WAIT = 30.0
"""Longest wall time a test waits for the worker [s] (it starts in 2-3 s; a solve takes 0.1 s)."""


@pytest.fixture()
def worker():
    solver = ProcessGoalSolver(ModelParams(layout="collision"), ServiceConfig().clearance)
    try:
        yield solver
    finally:
        solver.close()
    assert not solver._process.is_alive()


def goal_pose(robot):
    """FREE_GOAL's position and rotation, as the loop accepts it."""
    accepted = Bench(robot).loop.validator.accept(FREE_GOAL)
    return accepted.goal.position, accepted.goal.rotation


def blocked_request(robot, ticket=1):
    """FREE_GOAL from START with a ball on the unobstructed solution's upper arm: that solution
    collides, so the answer is another seed's."""
    position, rotation = goal_pose(robot)
    pairs = ArmClearance(robot, ServiceConfig().clearance)
    nothing = ObstacleArrays.pack((), 1.0)
    free = solve_goal_configuration(
        robot, pairs, GoalSolveRequest(0, position, rotation, np.array(START), nothing)
    )
    assert free.configuration is not None
    names = [p.name for p in robot.control_points]
    upper_arm = robot.configuration(free.configuration).point_positions[
        names.index("upper_arm_12")  # the elbow's end: 24 cm from the other IK branch's arm
    ]
    ball = ObstacleSet(0.0, 60.0, (Sphere("ball", tuple(upper_arm), 0.03, 0.05),))
    obstacles = pack_set("test", ball, ServiceConfig().fields.repulsive_gain)
    return GoalSolveRequest(ticket, position, rotation, np.array(START), obstacles), free


def wait_for(solver) -> GoalSolveResult:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        result = solver.poll()
        if result is not None:
            return result
        time.sleep(0.01)
    raise AssertionError("the goal solver gave no result")


def test_the_worker_finds_what_the_inline_solve_finds(dense_robot, worker):
    """Same request, same answer (to the bit): the worker's own model computes what the loop's
    would; the ball makes the answer differ from the unobstructed one."""
    request, free = blocked_request(dense_robot)
    # 10 cm back along the tool (from this branch, 20 cm is one of the poses the damped least
    # squares stops 1.5 cm short of)
    request = replace(request, pregrasp=request.position - 0.1 * request.rotation[:, 2])
    inline = InlineGoalSolver(dense_robot, ArmClearance(dense_robot, ServiceConfig().clearance))
    inline.submit(request)
    expected = inline.poll()
    assert expected is not None and expected.configuration is not None
    assert expected.pregrasp_configuration is not None
    assert not np.allclose(expected.configuration, free.configuration, atol=1e-3)
    worker.submit(request)
    assert worker.busy
    result = wait_for(worker)
    assert result.ticket == 1 and result.note == ""
    np.testing.assert_array_equal(result.configuration, expected.configuration)
    np.testing.assert_array_equal(result.pregrasp_configuration, expected.pregrasp_configuration)
    assert worker.poll() is None and not worker.busy  # taken once


def test_the_worker_plans_escape_paths_beside_goal_configurations(dense_robot, worker):
    """A path request and a goal request sent together: both are answered, the goal's first;
    the path goes around the ball on the straight motion and every point of it is clear."""
    from test_joint_paths import TURN, ball_on_the_way, dense_points

    start = np.array(START)
    obstacles = ball_on_the_way(dense_robot, start, start + TURN)
    worker.submit_path(PathRequest(4, start, start + TURN, obstacles))
    request, _ = blocked_request(dense_robot, ticket=5)
    worker.submit(request)
    deadline = time.monotonic() + WAIT
    answers: list = []
    while len(answers) < 2 and time.monotonic() < deadline:
        for answer in (worker.poll(), worker.poll_path()):
            if answer is not None:
                answers.append(answer)
        time.sleep(0.01)
    assert [type(a).__name__ for a in answers] == ["GoalSolveResult", "PathResult"], answers
    solved, planned = answers
    assert solved.ticket == 5 and solved.configuration is not None
    assert planned.ticket == 4 and planned.note == "" and planned.path is not None
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    assert len(planned.path) > 2
    for q in dense_points(planned.path):
        assert pairs.clear(pairs.measure(dense_robot.configuration(q), obstacles))
    assert worker.poll() is None and worker.poll_path() is None and not worker.busy


def test_only_the_newest_of_requests_sent_together_counts(dense_robot, worker):
    """Requests sent while the worker is busy (here: while it starts): the older ones are
    skipped, the newest one is answered, and the worker is idle after it."""
    requests = [blocked_request(dense_robot, ticket)[0] for ticket in (1, 2, 3)]
    for request in requests:
        worker.submit(request)
    assert wait_for(worker).ticket == 3
    assert not worker.busy
    time.sleep(0.5)
    assert worker.poll() is None  # 1 and 2 were never solved


def test_a_solve_that_raises_is_a_result_that_says_so_and_the_worker_goes_on(dense_robot, worker):
    request, _ = blocked_request(dense_robot, ticket=1)
    broken = GoalSolveRequest(1, request.position, np.eye(2), request.seed, request.obstacles)
    worker.submit(broken)
    result = wait_for(worker)
    assert result.configuration is None and result.note.startswith("the IK failed: ValueError")
    worker.submit(GoalSolveRequest(2, *(getattr(request, k) for k in KEYS)))
    assert wait_for(worker).configuration is not None


KEYS = ("position", "rotation", "seed", "obstacles")


def test_a_worker_that_died_is_said_and_started_again(dense_robot, worker):
    """The worker killed while a request waits: the answer says so (the goal goes on without a
    configuration); the next request starts a new worker, which answers."""
    request, _ = blocked_request(dense_robot, ticket=1)
    worker.submit(request)
    os.kill(worker._process.pid, signal.SIGKILL)
    worker._process.join(timeout=10.0)
    result = wait_for(worker)
    assert result.configuration is None and "process ended" in result.note
    worker.submit(GoalSolveRequest(2, *(getattr(request, k) for k in KEYS)))
    result = wait_for(worker)
    assert result.ticket == 2 and result.configuration is not None


def test_the_loop_ticks_on_while_the_worker_solves_and_takes_its_answer(dense_robot, worker):
    """With the worker, the goal is accepted at once and the approach starts on the grasp
    point's field; the configuration arrives on a later tick, the same one the inline solve gives
    at acceptance, and the goal converges."""
    inline = Bench(dense_robot)
    inline.run(0.1)
    inline.loop.on_goal(FREE_GOAL, inline.t)
    expected = inline.loop.goal.goal.configuration
    assert expected is not None

    # The service starts its worker with itself, long before a goal: here it has started once
    # it answered (idle-scheduled beside a loaded test run its start takes seconds of wall
    # time, in which the bench's arm would reach the goal on the grasp point's field alone).
    worker.submit(blocked_request(dense_robot, ticket=0)[0])  # the loop's tickets start at 1
    assert wait_for(worker).ticket == 0
    bench = Bench(dense_robot, goal_solver=worker)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    assert bench.loop.goal.goal.configuration is None
    assert bench.loop.message == f"goal free accepted: {SOLVING_NOTE}"
    ticks = 0
    deadline = time.monotonic() + WAIT
    while bench.loop.goal.goal.configuration is None and time.monotonic() < deadline:
        bench.run(bench.period)
        ticks += 1
        time.sleep(0.02)  # the bench's clock runs slower than the wall's: the worker is nice
    np.testing.assert_array_equal(bench.loop.goal.goal.configuration, expected)
    assert ticks >= 1 and bench.loop.state == "moving"
    assert bench.loop.message == "goal free accepted: whole-arm configuration solved"
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged", output.message


class LateFailure:
    """A solver whose answer comes ``after`` polls late and says the solve failed."""

    def __init__(self, after: int) -> None:
        self.after, self.polls, self.ticket = after, 0, None

    def submit(self, request):
        self.ticket, self.polls = request.ticket, 0

    def poll(self):
        self.polls += 1
        if self.ticket is None or self.polls <= self.after:
            return None
        ticket, self.ticket = self.ticket, None
        return GoalSolveResult(ticket, None, "the IK failed: LinAlgError: Singular matrix", 0.1)

    def close(self):
        pass


def test_a_failed_solve_is_said_and_the_approach_goes_on(dense_robot):
    """A solve that fails after some ticks: whole-arm AAPF is off for the goal, with why, the
    state stays ``moving`` (no fault), and the arm goes on moving toward the goal."""
    bench = Bench(dense_robot, goal_solver=LateFailure(after=10))
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(5 * bench.period)
    assert bench.loop.message.endswith(SOLVING_NOTE)
    bench.run(10 * bench.period)
    assert bench.loop.state == "moving"
    assert bench.loop.message == (
        "goal free accepted: whole-arm AAPF off: the IK failed: LinAlgError: Singular matrix"
    )
    assert bench.loop.goal.goal.configuration is None
    before = bench.loop.last_evaluation.position_error
    bench.run(1.0)
    assert bench.loop.last_evaluation.position_error < before - 0.05


def test_a_cancelled_goal_takes_no_late_configuration(dense_robot):
    """A goal cancelled while its configuration is solved, and a new goal: the late answer is
    not applied to the new goal."""
    late = LateFailure(after=3)
    late.poll = lambda: (  # a late *success*, the one that must not land on the next goal
        GoalSolveResult(late.ticket, np.array(START), "", 0.1) if late.ticket else None
    )
    bench = Bench(dense_robot, goal_solver=late)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    ticket = late.ticket
    late.ticket = None  # nothing yet
    bench.loop.on_goal(GoalCancel("free"), bench.t)
    bench.loop.on_goal(GoalRequest("plain", (0.4, 0.2, 0.3)), bench.t)  # no orientation: no solve
    late.ticket = ticket  # now the cancelled goal's answer comes
    bench.run(0.2)
    assert bench.loop.goal.id == "plain" and bench.loop.goal.goal.configuration is None


class Late:
    """A solver whose answer, ``configuration``, comes ``after`` polls late; it records the
    requests."""

    def __init__(self, after: int, configuration) -> None:
        self.after, self.configuration = after, configuration
        self.requests: list[GoalSolveRequest] = []
        self.polls = 0

    def submit(self, request):
        self.requests.append(request)
        self.polls = 0

    def poll(self):
        self.polls += 1
        if not self.requests or self.polls != self.after + 1:
            return None
        return GoalSolveResult(self.requests[-1].ticket, self.configuration, "", 0.1)

    def close(self):
        pass


def test_an_answer_to_obstacles_that_changed_meanwhile_is_checked_against_the_new_ones(
    dense_robot,
):
    """The obstacles change while the goal configuration is solved, and the answer collides
    with the new ones: the loop finds it out and asks again (without that, nothing would ask
    until the obstacles changed once more)."""
    request, free = blocked_request(dense_robot)
    late = Late(after=5, configuration=free.configuration)
    bench = Bench(dense_robot, goal_solver=late)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    assert len(late.requests) == 1
    bench.run(2 * bench.period)  # the solve under way; then a ball lands on its answer
    ball = ObstacleSet(
        bench.t, 60.0, (Sphere("ball", tuple(request.obstacles.centers[0]), 0.03, 0.05),)
    )
    bench.loop.on_obstacles("camera", ball, bench.t)
    bench.run(10 * bench.period)
    np.testing.assert_array_equal(bench.loop.goal.goal.configuration, free.configuration)
    bench.run(1.5)
    assert len(late.requests) == 2, "the colliding answer was never checked again"
    assert len(late.requests[1].obstacles) == 1  # asked among the new obstacles


def test_a_goal_configuration_is_asked_again_only_when_an_obstacle_comes_onto_it(dense_robot):
    """A camera's sets change every tick far from the goal configuration (a thousand spheres
    behind the robot): the taken answer stays, nothing is asked again. Then one sphere of that
    camera lands on the answer's upper arm: it collides, and the loop asks again, among the new
    obstacles (the check is on the obstacles near the goal configuration, with every other one
    provably beyond the safety distance)."""
    request, free = blocked_request(dense_robot)
    late = Late(after=1, configuration=free.configuration)
    bench = Bench(dense_robot, goal_solver=late)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(5 * bench.period)
    np.testing.assert_array_equal(bench.loop.goal.goal.configuration, free.configuration)
    rng = np.random.default_rng(4)
    far = rng.uniform((-1.2, -1.2, 0.0), (-0.9, -0.9, 0.8), (1000, 3))  # behind the base
    for frame in range(20):
        spheres = tuple(
            Sphere(f"p{k}", tuple(c + 0.001 * frame), 0.02, 0.05) for k, c in enumerate(far)
        )
        bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, spheres), bench.t)
        bench.run(bench.period)
    assert len(late.requests) == 1, "asked again for obstacles nowhere near the goal"
    on_arm = tuple(request.obstacles.centers[0])
    landed = (*spheres[:-1], Sphere("p999", on_arm, 0.03, 0.05))
    bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, landed), bench.t)
    bench.run(1.5)
    assert len(late.requests) == 2, "a sphere on the goal configuration went unnoticed"
    assert len(late.requests[1].obstacles) == 1000


def test_the_worker_yields_the_cores_to_the_loop(dense_robot, worker):
    """The worker runs in the idle scheduling class and nicer than the service from its first
    instant (its start, seconds of imports and the model's load, and its solves must not take
    time from the loop, a 500 Hz bridge or the perception beside it): already while it is
    still importing, on every thread it has, and after a solve."""
    from aapf_service.goal_solver import WORKER_NICENESS

    expected = min(19, os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICENESS)
    assert os.sched_getscheduler(0) != os.SCHED_IDLE  # the service itself is not
    pid = worker._process.pid
    # straight after the constructor: the spawned interpreter has not got far (its imports
    # take a second or more)
    threads = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    assert threads
    for thread in threads:
        assert os.getpriority(os.PRIO_PROCESS, thread) == expected
        assert os.sched_getscheduler(thread) == os.SCHED_IDLE
    worker.submit(blocked_request(dense_robot)[0])
    wait_for(worker)  # it has started and solved
    threads = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    assert len(threads) >= 2  # its reader thread too
    for thread in threads:
        assert os.getpriority(os.PRIO_PROCESS, thread) == expected
        assert os.sched_getscheduler(thread) == os.SCHED_IDLE


def test_the_pregrasp_configuration_is_solved_with_the_goals_and_checked_when_used(dense_robot):
    """With the goal's configuration the solver returns the pre-grasp pose's, seeded by it (the
    escape's joint path goes there; it was solved inside the stall's tick, 13 ms): at the
    pre-grasp pose to 1e-6, clear, and the loop's goal carries it. A ball on its wrist: the
    solver returns none (the goal's is still found), and the loop, whose answer predates the
    ball, falls back to the goal configuration when it checks it among the obstacles now."""
    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    goal = bench.loop.goal.goal
    assert goal.configuration is not None and goal.pregrasp_configuration is not None
    pregrasp = bench.loop.planner.pregrasp_position()
    np.testing.assert_allclose(pregrasp, goal.position - 0.2 * goal.rotation[:, 2])
    at = dense_robot.configuration(goal.pregrasp_configuration)
    np.testing.assert_allclose(at.grasp_position, pregrasp, atol=1e-6)
    np.testing.assert_allclose(at.grasp_rotation, goal.rotation, atol=1e-6)
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    nothing = ObstacleArrays.pack((), 1.0)
    assert pairs.clear(pairs.measure(at, nothing))
    assert bench.loop._pregrasp_configuration(goal) is goal.pregrasp_configuration

    names = [p.name for p in dense_robot.control_points]
    wrist = at.point_positions[names.index("wrist_2_0")]
    ball = ObstacleSet(0.0, 60.0, (Sphere("ball", tuple(wrist), 0.03, 0.05),))
    obstacles = pack_set("test", ball, ServiceConfig().fields.repulsive_gain)
    at_goal = dense_robot.configuration(goal.configuration)
    assert pairs.clear(pairs.measure(at_goal, obstacles))  # 20 cm below it
    assert not pairs.clear(pairs.measure(at, obstacles))
    request = GoalSolveRequest(
        1, goal.position, goal.rotation, np.array(START), obstacles, pregrasp
    )
    result = solve_goal_configuration(dense_robot, pairs, request)
    assert result.configuration is not None and result.pregrasp_configuration is None
    unasked = solve_goal_configuration(
        dense_robot,
        pairs,
        GoalSolveRequest(2, goal.position, goal.rotation, np.array(START), nothing),
    )
    assert unasked.configuration is not None and unasked.pregrasp_configuration is None

    bench.loop.on_obstacles("camera", ball, bench.t)
    assert bench.loop._pregrasp_configuration(goal) is goal.configuration


def test_the_seeds_other_ik_branches_reach_the_same_pose_elsewhere(dense_robot):
    """``branch_seeds``: damped least squares from them reaches the seed's own pose at other
    configurations (other IK branches: not the seed's again), at least one for every seed tried
    and most of the seven for most (a branch may not reach a pose the seed's reaches: from one
    of these three, six of the seven stop 1.3-1.5 cm short, whatever the iterations)."""
    from aapf_service.goal_solver import branch_seeds
    from aapf_service.inverse_kinematics import solve_grasp_pose

    rng = np.random.default_rng(11)
    found = []
    for _ in range(3):
        q = np.array([rng.uniform(-2, 2), -1.2, 1.4, -1.8, -1.5, rng.uniform(-2, 2)])
        q += rng.normal(0.0, 0.1, 6)
        pose = dense_robot.configuration(q)
        seeds = branch_seeds(q)
        assert len(seeds) == 7 and all(np.all(np.abs(s) <= np.pi) for s in seeds)
        wrapped = (q + np.pi) % (2 * np.pi) - np.pi
        others = set()
        for seed in seeds:
            solution = solve_grasp_pose(dense_robot, pose.grasp_position, pose.grasp_rotation, seed)
            if solution.reached(1e-6, 1e-6):
                at = (solution.q + np.pi) % (2 * np.pi) - np.pi
                if np.max(np.abs(at - wrapped)) > 0.1:
                    others.add(tuple(np.round(at, 2)))
        assert others
        found.append(len(others))
    assert sum(found) >= 12, found


def reach_around_request(robot):
    """The reach-around scene whose every solution near the start collides with the board."""
    from aapf_service.orientation import rotation_from_quaternion
    from aapf_service.scenarios.families import ScenarioBuilder

    scenario = ScenarioBuilder(robot).build("reach_around", 2)
    obstacles = pack_set(
        "scene", ObstacleSet(0.0, 1e9, scenario.spheres), ServiceConfig().fields.repulsive_gain
    )
    position = np.array(scenario.goal.position)
    rotation = rotation_from_quaternion(scenario.goal.quaternion)
    return GoalSolveRequest(1, position, rotation, np.array(scenario.start), obstacles)


def test_by_seeds_a_goal_whose_near_solutions_all_collide_gets_one_from_another_branch(
    dense_robot, monkeypatch
):
    """Damped least squares only (a model that is not the UR chain): the first round's five
    solutions near the start all collide with the board; the second round's branches find a
    clear configuration at the goal pose, and the result says nothing is missing."""
    import aapf_service.goal_solver as goal_solver

    request = reach_around_request(dense_robot)
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    search = ConfigurationSearch(dense_robot, pairs, exact=False)
    with monkeypatch.context() as first_round_only:
        first_round_only.setattr(goal_solver, "branch_seeds", lambda seed: [])
        first_round_only.setattr(goal_solver, "WIDE_SEEDS", 0)
        narrow = search.solve(request)
    assert narrow.configuration is None and narrow.note == "of 5 IK solutions 5 collide"
    result = search.solve(request)
    assert result.configuration is not None and result.note == ""
    at = dense_robot.configuration(result.configuration)
    np.testing.assert_allclose(at.grasp_position, request.position, atol=1e-6)
    assert pairs.clear(pairs.measure(at, request.obstacles))


def test_the_exact_search_answers_the_clear_branch_that_sweeps_the_arm_least(dense_robot):
    """On the UR arm the closed form's branches are judged by how far the straight joint motion
    from the seed can move the arm (``sweep``), least first: the answer is at the goal pose,
    clear, and no other clear branch sweeps less; on the reach-around scene (every near
    solution collides) and the blocked free goal alike, and never more than what damped least
    squares from seeds finds."""
    from aapf_service.analytic_ik import AnalyticIk

    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    exact = ConfigurationSearch(dense_robot, pairs)
    seeded = ConfigurationSearch(dense_robot, pairs, exact=False)
    assert exact.exact is not None
    ik = AnalyticIk(dense_robot)
    for request in (reach_around_request(dense_robot), blocked_request(dense_robot)[0]):
        result = exact.solve(request)
        assert result.configuration is not None and result.note == ""
        at = dense_robot.configuration(result.configuration)
        np.testing.assert_allclose(at.grasp_position, request.position, atol=1e-6)
        np.testing.assert_allclose(at.grasp_rotation, request.rotation, atol=1e-6)
        assert pairs.clear(pairs.measure(at, request.obstacles))
        branches = ik.nearest_turns(ik.solutions(request.position, request.rotation), request.seed)
        assert len(branches) >= 4
        sweep = exact.sweep(result.configuration, request.seed)
        for q in branches:
            if exact.sweep(q, request.seed) < sweep - 1e-9:  # one that sweeps less collides
                near = dense_robot.configuration(q)
                assert not pairs.clear(pairs.measure(near, request.obstacles))
        by_seeds = seeded.solve(request)
        assert by_seeds.configuration is not None
        assert sweep <= exact.sweep(by_seeds.configuration, request.seed) + 1e-9


def test_the_sweep_bounds_how_far_the_straight_motion_moves_every_sphere(dense_robot, rng):
    """``sweep`` is an upper bound of every control sphere's displacement along the straight
    joint motion (sampled finely), and a radian of the shoulder sweeps more than one of the
    last wrist joint."""
    search = ConfigurationSearch(dense_robot, ArmClearance(dense_robot, ServiceConfig().clearance))
    for _ in range(20):
        seed = rng.uniform(-np.pi, np.pi, 6)
        q = seed + rng.uniform(-1.5, 1.5, 6)
        start = dense_robot.configuration(seed).point_positions
        moved = 0.0
        for s in np.linspace(0.0, 1.0, 41):
            at = dense_robot.configuration(seed + s * (q - seed))
            moved = max(moved, float(np.max(np.linalg.norm(at.point_positions - start, axis=1))))
        assert moved <= search.sweep(q, seed) + 1e-9
    seed, turn = np.zeros(6), np.zeros(6)
    turn[0] = 1.0
    wrist = np.zeros(6)
    wrist[5] = 1.0
    assert search.sweep(turn, seed) > 3.0 * search.sweep(wrist, seed)


def test_a_goal_every_exact_branch_of_which_collides_is_refused_with_that_reason(dense_robot):
    """A ball where the tool is at the goal: every configuration at the pose collides, the
    answer says how many the closed form had."""
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    position, rotation = goal_pose(dense_robot)
    ball = ObstacleSet(0.0, 60.0, (Sphere("ball", tuple(position), 0.03, 0.05),))
    obstacles = pack_set("test", ball, ServiceConfig().fields.repulsive_gain)
    request = GoalSolveRequest(1, position, rotation, np.array(START), obstacles)
    result = ConfigurationSearch(dense_robot, pairs).solve(request)
    assert result.configuration is None
    count = int(result.note.split()[1])
    assert count >= 4 and result.note == f"of {count} exact IK solutions {count} collide"


def test_a_model_off_the_ur_chain_is_searched_by_seeds(dense_robot, monkeypatch):
    """Where the closed form refuses the model, the search still answers, by damped least
    squares, what the seeds find."""
    import aapf_service.goal_solver as goal_solver
    from aapf_service.errors import ModelError

    def refused(robot):
        raise ModelError("test.urdf", "not the UR chain")

    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    request, _ = blocked_request(dense_robot)
    expected = ConfigurationSearch(dense_robot, pairs, exact=False).solve(request)
    monkeypatch.setattr(goal_solver, "AnalyticIk", refused)
    search = ConfigurationSearch(dense_robot, pairs)
    assert search.exact is None
    result = search.solve(request)
    assert result.configuration is not None
    np.testing.assert_array_equal(result.configuration, expected.configuration)


class Held:
    """A solver that answers only once :meth:`release` gave it the configuration to answer."""

    def __init__(self) -> None:
        self.ticket: int | None = None
        self.answer: GoalSolveResult | None = None

    def submit(self, request):
        self.ticket = request.ticket

    def release(self, configuration) -> None:
        assert self.ticket is not None
        self.answer = GoalSolveResult(self.ticket, configuration, "", 0.2)

    def poll(self):
        answer, self.answer = self.answer, None
        return answer

    def close(self):
        pass


def test_the_arm_at_the_goal_waits_for_its_first_whole_arm_configuration(dense_robot, monkeypatch):
    """An arm that reaches the goal's tolerance on the grasp point's field before the goal's
    first whole-arm solve has answered (a solver starved of cores) is not ``converged`` yet: it
    says it waits, and converges on the configuration once it comes (``converged`` is where
    the arm stays). A solve that never answers holds it only ``CONFIGURATION_WAIT``."""
    from aapf_service import loop
    from aapf_service.loop import WAITING_FOR_CONFIGURATION

    assert loop.CONFIGURATION_WAIT >= 2.0  # the first solve beside a loaded service takes 2-3 s
    monkeypatch.setattr(loop, "CONFIGURATION_WAIT", 1.5)  # shorter here: the same rule
    CONFIGURATION_WAIT = loop.CONFIGURATION_WAIT
    held = Held()
    bench = Bench(dense_robot, goal_solver=held)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(20.0, until=lambda o: o.message == WAITING_FOR_CONFIGURATION)
    assert output.message == WAITING_FOR_CONFIGURATION and output.state == "moving"
    goal = bench.loop.goal.goal
    assert bench.loop.last_evaluation.position_error <= goal.position_tolerance
    bench.run(0.5 * CONFIGURATION_WAIT)
    assert "converged" not in bench.states()
    # the answer, as the solver gives it from where the arm waits
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    request = GoalSolveRequest(
        1, goal.position, goal.rotation, bench.q.copy(), ObstacleArrays.pack((), 1.0)
    )
    expected = solve_goal_configuration(dense_robot, pairs, request).configuration
    assert expected is not None
    held.release(expected)
    released = bench.t
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged", output.message
    assert bench.t - released < 1.0
    np.testing.assert_array_equal(bench.loop.goal.goal.configuration, expected)
    bench.run(1.0)
    assert bench.loop.state == "converged"
    assert np.abs(bench.q - expected).max() < 2e-3  # it stays on the whole-arm configuration

    never = Bench(dense_robot, goal_solver=Held())
    never.run(0.1)
    never.loop.on_goal(FREE_GOAL, never.t)
    never.run(20.0, until=lambda o: o.message == WAITING_FOR_CONFIGURATION)
    waiting_from = never.t
    output = never.run(2.0 * CONFIGURATION_WAIT, until=lambda o: o.state == "converged")
    assert output.state == "converged", output.message
    assert CONFIGURATION_WAIT - 0.1 <= never.t - waiting_from <= CONFIGURATION_WAIT + 0.1


def test_an_arm_held_by_an_obstacle_waits_for_its_first_whole_arm_configuration(
    dense_robot, monkeypatch
):
    """Held against a block on the grasp point's field while the goal's first whole-arm solve
    is still under way (a solver starved of cores), the arm is not called ``stalled``: it holds
    and says what it waits for, up to ``STALL_WAIT_FOR_CONFIGURATION``. The answer, when it
    comes, starts the stall window again; a solve that never answers ends in ``stalled``."""
    from aapf_service import loop
    from aapf_service.config import LoopParams
    from aapf_service.loop import HELD_FOR_CONFIGURATION
    from aapf_service.protocol import ObstacleSet, Sphere

    assert loop.STALL_WAIT_FOR_CONFIGURATION >= 15.0  # longer than the starvation seen
    monkeypatch.setattr(loop, "STALL_WAIT_FOR_CONFIGURATION", 4.0)  # shorter here: the same rule
    wait = loop.STALL_WAIT_FOR_CONFIGURATION
    config = ServiceConfig(loop=LoopParams(stall_window=1.5))
    # A big sphere just above the pre-grasp point: on the grasp point's field the arm stalls
    # against it (tests/test_loop.py's stall, whole-arm AAPF on).
    block = Sphere("block", (0.4, 0.2, 0.68), 0.08, 0.15, gain=2e-3)

    def held_bench(solver):
        bench = Bench(dense_robot, config, goal_solver=solver)
        bench.run(0.1)
        bench.loop.on_obstacles("camera", ObstacleSet(0.0, 600.0, (block,)), bench.t)
        bench.loop.on_goal(FREE_GOAL, bench.t)
        output = bench.run(20.0, until=lambda o: HELD_FOR_CONFIGURATION in o.message)
        assert HELD_FOR_CONFIGURATION in output.message, output.message
        assert output.state == "moving" and "balanced by repulsion" in output.message
        return bench

    never = held_bench(Held())
    held_from = never.t
    output = never.run(3.0 * wait, until=lambda o: o.state == "stalled")
    assert output.state == "stalled", output.message
    assert wait - 0.1 <= never.t - held_from <= wait + 0.1
    assert np.max(np.abs(never.commands(since=held_from + 1.0)[-1].velocity)) < 1e-9  # it held

    held = Held()
    bench = held_bench(held)
    bench.run(0.5 * wait)
    assert "stalled" not in bench.states()
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    goal = bench.loop.goal.goal
    # the goal's configuration as solved without the block (which lies above the pre-grasp
    # point, clear of the arm at the goal)
    request = GoalSolveRequest(
        1, goal.position, goal.rotation, bench.q.copy(), ObstacleArrays.pack((), 1.0)
    )
    answer = solve_goal_configuration(dense_robot, pairs, request).configuration
    assert answer is not None
    held.release(answer)
    released = bench.t
    output = bench.run(0.5 * wait)  # past the old hold's end: a new stall window, not a stall
    assert "stalled" not in bench.states(), output.message
    assert bench.loop.goal.goal.configuration is not None
    assert HELD_FOR_CONFIGURATION not in output.message, output.message
    # it moved on from where it was held
    at_release = next(o.command.position for t, o in bench.outputs if t >= released)
    assert np.max(np.abs(bench.q - np.array(at_release))) > 0.01


def test_the_pregrasp_configuration_is_on_the_goal_configurations_branch_or_there_is_none(
    dense_robot, rng
):
    """The approach from the pre-grasp to the goal is a short motion, which only the goal's
    own IK branch allows. For random goal configurations and pre-grasps 5 to 25 cm back along
    the tool, the pre-grasp configuration is on the goal's branch, reaches the pre-grasp pose,
    and is the solution nearest the goal; where that branch cannot reach the pre-grasp pose
    there is none, though other branches can (found on a generated scene, open_box-007: the
    tool down into a box, 20 cm back up; the least-sweep branch taken before had three wrist
    joints half a turn off the goal's)."""
    search = ConfigurationSearch(dense_robot, ArmClearance(dense_robot, ServiceConfig().clearance))
    ik = search.exact
    assert ik is not None
    empty = ObstacleArrays.pack((), 1e-4)
    solved = 0
    for _ in range(60):
        goal = np.array(START) + rng.uniform(-0.8, 0.8, 6)
        at = dense_robot.configuration(goal)
        pregrasp = at.grasp_position - rng.uniform(0.05, 0.25) * at.grasp_rotation[:, 2]
        request = GoalSolveRequest(
            1, at.grasp_position, at.grasp_rotation, goal, empty, pregrasp=pregrasp
        )
        q = search._pregrasp(request, goal)
        branch = [
            s
            for s in ik.nearest_turns(ik.solutions(pregrasp, at.grasp_rotation), goal)
            if ik.same_branch(s, goal)
        ]
        if q is None:
            assert not branch or not search._clear(branch[0], empty)
            continue
        solved += 1
        assert ik.same_branch(q, goal)
        reached = dense_robot.configuration(q)
        np.testing.assert_allclose(reached.grasp_position, pregrasp, atol=1e-6)
        assert float(np.max(np.abs(q - goal))) == min(
            float(np.max(np.abs(s - goal))) for s in branch
        )
    assert solved >= 20
    # open_box-007's goal configuration, the pre-grasp 20 cm back: other branches only
    goal = np.array([-0.073, -1.12, 0.747, -4.375, 1.575, -0.277])
    at = dense_robot.configuration(goal)
    pregrasp = at.grasp_position - 0.2 * at.grasp_rotation[:, 2]
    others = ik.solutions(pregrasp, at.grasp_rotation)
    assert len(others) > 0 and not any(ik.same_branch(s, goal) for s in others)
    request = GoalSolveRequest(
        1, at.grasp_position, at.grasp_rotation, goal, empty, pregrasp=pregrasp
    )
    assert search._pregrasp(request, goal) is None
