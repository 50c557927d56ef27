"""The surface the robot stands on (aapf_service/floor.py): the bodies' heights are their
meshes' lowest points, the rows are their derivatives, the levers bound them, and the loop
keeps every commanded configuration above the floor's safety distance and refuses goals on
it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_loop import START, Bench

from aapf_service.config import ServiceConfig
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.floor import FloorModel
from aapf_service.protocol import GoalRequest

TOOL_DOWN = (np.pi, 0.0, 0.0)


@pytest.fixture(scope="module")
def judge() -> MeshJudge:
    return MeshJudge()


@pytest.fixture(scope="module")
def floor(dense_robot) -> FloorModel:
    return FloorModel(dense_robot, 0.0)


def random_configurations(robot, rng, count):
    return rng.uniform(robot.lower_limits, robot.upper_limits, (count, 6)) * 0.5


def test_the_floor_bodies_are_those_whose_height_can_change(floor):
    """The base and the shoulder (turning about the vertical axis) keep their height: no pair."""
    assert floor.bodies == ("upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3", "tool")
    assert np.all(floor.joints >= 2)


def test_heights_are_the_meshes_lowest_points(dense_robot, judge, floor, rng):
    """At seeded random configurations (bodies above and below the plane among them), each
    body's height is its mesh's lowest point (the pieces' hulls have the mesh's vertices: equal
    to round-off; the tool's sampled rims within their shortfall), and the batch agrees."""
    qs = random_configurations(dense_robot, rng, 60)
    below = 0
    placements = dense_robot.joint_placements_batch(qs)
    batch = floor.distances_batch(placements)
    for k, q in enumerate(qs):
        measured = floor.distances(placements[k])
        truth = judge.lowest_points(q)  # the URDF's meshes placed by Pinocchio
        for b, body in enumerate(floor.bodies):
            tolerance = 2e-4 if body == "tool" else 1e-9
            assert truth[body] - tolerance <= measured.distance[b] <= truth[body] + 1e-9, body
            # the lowest point is where it says, at that height
            assert measured.point[b][2] == pytest.approx(measured.distance[b], abs=tolerance)
        np.testing.assert_allclose(batch[k], measured.distance, atol=1e-12)
        below += int(np.any(measured.distance < 0.0))
    assert 5 < below < 55  # both sides of the plane were visited


def test_the_compiled_heights_are_their_numpy_twins(dense_robot, floor, rng):
    """The compiled pass (:func:`kernels.floor_lowest`) against the NumPy reference: the same
    heights to round-off, and the same lowest point wherever one vertex is lowest by more than
    round-off (at the zero configuration 17 of wrist 1's vertices lie within 1e-12 m of its
    lowest: either may be named, at the same height), at seeded random configurations."""
    qs = np.vstack((np.zeros((1, 6)), random_configurations(dense_robot, rng, 40)))
    placements = dense_robot.joint_placements_batch(qs)
    np.testing.assert_allclose(
        floor.distances_batch(placements), floor.distances_batch_reference(placements), atol=1e-12
    )
    unique = 0
    for k in range(len(qs)):
        compiled = floor.distances(placements[k])
        reference = floor.distances_reference(placements[k])
        np.testing.assert_allclose(compiled.distance, reference.distance, atol=1e-12)
        np.testing.assert_allclose(compiled.point[:, 2], reference.point[:, 2], atol=1e-12)
        heights = floor._heights(placements[k])
        for b, (start, count) in enumerate(zip(floor._starts, floor._counts, strict=True)):
            run = np.sort(heights[start : start + count])
            if run[1] - run[0] > 1e-9:
                np.testing.assert_allclose(compiled.point[b], reference.point[b], atol=1e-12)
                unique += 1
    assert unique > 100  # most lowest points were compared
    assert floor.distances_batch(placements[:0]).shape == (0, len(floor))
    # a subset of the bodies: their columns of the whole
    some = np.array([len(floor) - 1, 0, 3])
    np.testing.assert_array_equal(
        floor.distances_batch(placements, some), floor.distances_batch(placements)[:, some]
    )


def test_a_raised_floor_lowers_every_height_by_as_much(dense_robot, floor, rng):
    raised = FloorModel(dense_robot, 0.3)
    for q in random_configurations(dense_robot, rng, 10):
        placements = dense_robot.configuration(q).joint_placements
        np.testing.assert_allclose(
            raised.distances(placements).distance, floor.distances(placements).distance - 0.3
        )


def test_rows_are_the_derivatives_of_the_heights(dense_robot, floor, rng):
    """Finite differences of each body's height along every joint match its row, wherever the
    lowest point does not jump to another vertex within the step."""
    checked = 0
    step = 1e-7
    for q in random_configurations(dense_robot, rng, 40):
        config = dense_robot.configuration(q)
        heights = floor.distances(config.joint_placements)
        rows = floor.rows(heights, np.arange(len(floor)), config.joint_jacobian)
        for column in range(6):
            moved = q.copy()
            moved[column] += step
            after = dense_robot.configuration(moved)
            changed = floor.distances(after.joint_placements)
            same = np.linalg.norm(changed.point - heights.point, axis=1) < 1e-5
            difference = (changed.distance - heights.distance) / step
            np.testing.assert_allclose(rows[same, column], difference[same], atol=1e-5)
            checked += int(np.count_nonzero(same))
        # a joint after a body does not move it
        for b, joint in enumerate(floor.joints):
            assert np.all(rows[b, joint:] == 0.0)
    assert checked > 0.9 * 40 * 6 * len(floor)


def test_levers_bound_how_far_a_height_changes(dense_robot, floor, rng):
    for _ in range(200):
        q = random_configurations(dense_robot, rng, 1)[0]
        dq = rng.normal(0.0, 0.3, 6)
        a = floor.distances(dense_robot.configuration(q).joint_placements)
        b = floor.distances(dense_robot.configuration(q + dq).joint_placements)
        assert np.all(np.abs(b.distance - a.distance) <= floor.levers @ np.abs(dq) + 1e-12)


def test_the_start_pose_is_clear_of_the_floor(dense_robot):
    bench = Bench(dense_robot)
    bench.run(0.05)
    clearance = bench.loop.clearance.pairs.measure(
        dense_robot.configuration(np.array(START)), bench.loop.obstacles.arrays
    )
    assert clearance.min_floor > ServiceConfig().clearance.floor_safety_distance
    assert clearance.closest_floor == "upper_arm"  # its hub, 2.8 cm above the mounting face


def test_a_goal_on_the_floor_is_refused_and_one_above_it_accepted(dense_robot):
    bench = Bench(dense_robot)
    bench.run(0.05)
    bench.loop.on_goal(GoalRequest("on", (0.45, 0.2, 0.005), rpy=TOOL_DOWN), bench.t)
    assert bench.loop.goal is None
    assert "tool would be 0.005 m above the floor" in bench.loop.last_rejection
    bench.loop.on_goal(GoalRequest("above", (0.45, 0.2, 0.04), rpy=TOOL_DOWN), bench.t)
    assert bench.loop.goal is not None and bench.loop.goal.id == "above"
    # and without the floor the same pose is not refused for it
    off = ServiceConfig()
    off = replace(off, clearance=replace(off.clearance, floor=False))
    bench = Bench(dense_robot, off)
    bench.run(0.05)
    bench.loop.on_goal(GoalRequest("on", (0.45, 0.2, 0.005), rpy=TOOL_DOWN), bench.t)
    assert "floor" not in bench.loop.last_rejection


def lowest_commanded(robot, floor, bench) -> float:
    positions = np.array([c.position for c in bench.commands()])
    return float(np.min(floor.distances_batch(robot.joint_placements_batch(positions))))


def test_no_commanded_configuration_comes_nearer_the_floor_than_its_safety_distance(
    dense_robot, floor
):
    """A goal 3 cm above the mounting surface, tool down, in front of the robot: without the
    floor the field takes the elbow down through the surface (measured: the upper arm 11 cm
    under it); with it, every commanded configuration stays at or above the safety distance."""
    goal = GoalRequest("low", (0.45, 0.3, 0.03), rpy=TOOL_DOWN)
    results = {}
    for on in (False, True):
        config = ServiceConfig()
        config = replace(config, clearance=replace(config.clearance, floor=on))
        bench = Bench(dense_robot, config)
        bench.run(0.05)
        bench.loop.on_goal(goal, bench.t)
        assert bench.loop.goal is not None, bench.loop.last_rejection
        bench.run(10.0, until=lambda o: o.state in ("converged", "stalled"))
        results[on] = lowest_commanded(dense_robot, floor, bench)
    safety = ServiceConfig().clearance.floor_safety_distance
    assert results[False] < 0.0  # the test is about something
    assert results[True] >= safety - 1e-6


def test_the_scenario_judge_measures_the_floor_as_the_planner_does(dense_robot, judge, floor, rng):
    """The benchmark's judge (meshes placed by Pinocchio) and the planner's floor pairs (convex
    pieces) find the same lowest body at the same height; a configuration with a body under
    the plane is a contact for the judge."""
    under = 0
    for q in random_configurations(dense_robot, rng, 40):
        height, body = judge.floor_clearance(q)
        heights = floor.distances(dense_robot.configuration(q).joint_placements)
        k = int(np.argmin(heights.distance))
        assert height == pytest.approx(heights.distance[k], abs=2e-4)
        assert body == floor.bodies[k] or abs(np.sort(heights.distance)[1] - height) < 2e-4
        assert judge.floor_clearance(q, height=0.1)[0] == pytest.approx(height - 0.1)
        under += int(height <= 0.0)
    assert 3 < under < 37
