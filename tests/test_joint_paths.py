"""The escape's sampling planner (``aapf_service.joint_paths``): paths around what the straight
joint motion would hit, every point of them clear, and clear answers where there is none."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from test_loop import START

from aapf_service.clearance import ArmClearance
from aapf_service.config import ServiceConfig
from aapf_service.errors import ConfigError
from aapf_service.joint_paths import JointPathPlanner, PathParams, PathRequest
from aapf_service.obstacles import ObstacleArrays
from aapf_service.perception import pack_set
from aapf_service.protocol import ObstacleSet, Sphere

TURN = np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0])
"""The base turned 1.2 rad: the tool sweeps an arc some 0.5 m long."""


@pytest.fixture()
def planner(dense_robot):
    pairs = ArmClearance(dense_robot, ServiceConfig().clearance)
    return JointPathPlanner(dense_robot, pairs, PathParams())


def ball_on_the_way(robot, start, end, radius=0.06) -> ObstacleArrays:
    """A ball where the tool is halfway along the straight joint motion from ``start`` to
    ``end``."""
    middle = robot.configuration(0.5 * (start + end)).grasp_position
    ball = ObstacleSet(0.0, 60.0, (Sphere("ball", tuple(middle), radius, 0.05),))
    return pack_set("test", ball, ServiceConfig().fields.repulsive_gain)


def dense_points(path: np.ndarray, step: float = 0.005) -> np.ndarray:
    """The path's points at most ``step`` apart on every joint [rad]."""
    points = [path[0]]
    for a, b in itertools.pairwise(path):
        count = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
        points += [a + (b - a) * (k / count) for k in range(1, count + 1)]
    return np.array(points)


def test_a_path_goes_around_what_the_straight_motion_hits_and_every_point_is_clear(
    dense_robot, planner
):
    start = np.array(START)
    end = start + TURN
    obstacles = ball_on_the_way(dense_robot, start, end)
    pairs = planner.pairs
    straight = dense_points(np.array([start, end]))
    hit = [
        not pairs.clear(pairs.measure(dense_robot.configuration(q), obstacles)) for q in straight
    ]
    assert (
        any(hit) and not hit[0] and not hit[-1]
    )  # the straight motion hits it, the ends are clear
    result = planner.plan(PathRequest(7, start, end, obstacles))
    assert result.ticket == 7 and result.note == "" and result.path is not None
    path = result.path
    assert len(path) > 2 and result.checks > 0 and result.seconds > 0.0
    np.testing.assert_array_equal(path[0], start)
    np.testing.assert_array_equal(path[-1], end)
    for q in dense_points(path):
        assert np.all(q >= planner.lower) and np.all(q <= planner.upper)
        assert pairs.clear(pairs.measure(dense_robot.configuration(q), obstacles)), q


def test_the_straight_segment_is_the_path_where_it_is_clear(dense_robot, planner):
    start = np.array(START)
    result = planner.plan(PathRequest(1, start, start + TURN, ObstacleArrays.pack((), 1.0)))
    assert result.path is not None and len(result.path) == 2
    assert result.checks < 100  # checked along the segment, no search


def test_ends_that_collide_or_a_spent_budget_are_said(dense_robot, planner):
    start = np.array(START)
    end = start + TURN
    at_end = dense_robot.configuration(end).grasp_position
    on_end = pack_set(
        "test",
        ObstacleSet(0.0, 60.0, (Sphere("ball", tuple(at_end), 0.05, 0.05),)),
        ServiceConfig().fields.repulsive_gain,
    )
    result = planner.plan(PathRequest(1, start, end, on_end))
    assert result.path is None and result.note == "the path's end does not keep its clearances"
    result = planner.plan(PathRequest(1, end, start, on_end))
    assert result.path is None and result.note == "the path's start does not keep its clearances"
    tight = JointPathPlanner(dense_robot, planner.pairs, PathParams(max_checks=40))
    result = tight.plan(PathRequest(2, start, end, ball_on_the_way(dense_robot, start, end)))
    assert result.path is None and result.note.startswith("no path found in ")
    assert 40 <= result.checks < 60


def test_the_planners_parameters_are_checked():
    for name, value in (
        ("max_seconds", 0.0),
        ("step", -0.1),
        ("resolution", float("nan")),
        ("margin", 0.5),
        ("max_checks", 5),
        ("seed", 0),
    ):
        with pytest.raises(ConfigError) as error:
            replace(PathParams(), **{name: value})
        assert f"paths.{name}" in str(error.value)


def test_the_floor_counts_in_a_configurations_clearance_as_the_obstacles_do(dense_robot, planner):
    """A configuration with the arm low over the floor and no obstacle near: its clearance is
    its height over the floor's safety distance (a path of such points would skim the floor,
    the fields following it held there); with a ball on it, none (-inf)."""
    pairs, p = planner.pairs, planner.pairs.params
    rng = np.random.default_rng(3)
    nothing = ObstacleArrays.pack((), 1.0)
    low = None
    while low is None:
        q = np.array(START) + rng.uniform(-1.5, 1.5, 6)
        measured = pairs.measure(dense_robot.configuration(q), nothing)
        if pairs.clear(measured) and measured.min_floor - p.floor_safety_distance < 0.01:
            low = q
    floor_slack = measured.min_floor - p.floor_safety_distance
    assert planner.clearance(low, nothing) == pytest.approx(floor_slack)
    assert planner.clearance(low, nothing) < PathParams().margin  # inside the path's margin
    on_it = ball_on_the_way(dense_robot, low, low, radius=0.03)  # at the grasp point
    assert not pairs.clear(pairs.measure(dense_robot.configuration(low), on_it))
    assert planner.clearance(low, on_it) == -np.inf
