"""The UR arm's closed-form inverse kinematics (aapf_service/analytic_ik.py) against the
model's forward kinematics: every solution puts the grasp frame at the pose, the configuration a
pose was made from is among them, generic poses have all eight, and what damped least squares
finds from any seed is one of them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from aapf_service.analytic_ik import UR5, AnalyticIk
from aapf_service.errors import ModelError
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.kinematics import ModelParams, RobotModel
from aapf_service.orientation import angle_between


@pytest.fixture(scope="module")
def ik(dense_robot) -> AnalyticIk:
    return AnalyticIk(dense_robot)


def pose(robot, q):
    config = robot.configuration(np.asarray(q, dtype=np.float64))
    return config.grasp_position.copy(), config.grasp_rotation.copy()


def wrapped_distance(a, b) -> float:
    """The largest joint difference between ``a`` and ``b`` modulo full turns [rad]."""
    return float(np.abs((np.asarray(a) - np.asarray(b) + math.pi) % (2 * math.pi) - math.pi).max())


def test_every_solution_reaches_the_pose_and_the_configuration_it_came_from_is_one(ik, rng):
    """200 random configurations in [-pi, pi)^6: the pose each gives has solutions, each of
    which puts the grasp frame there within a micrometre and a microradian, and one of which is
    the configuration itself (modulo full turns). Away from the singularities (wrist 2 near 0
    or pi, the elbow stretched) there are at least two, all different, and most poses have all
    eight (where the other shoulder's or wrist's arm cannot reach, fewer: 76 % had eight, 18 %
    four in 300 samples)."""
    robot = ik.robot
    eight = generic = 0
    for q in rng.uniform(-math.pi, math.pi, (200, 6)):
        position, rotation = pose(robot, q)
        solutions = ik.solutions(position, rotation)
        assert 1 <= len(solutions) <= 8
        for s in solutions:
            reached_position, reached_rotation = pose(robot, s)
            assert np.linalg.norm(reached_position - position) < 1e-6
            assert angle_between(reached_rotation, rotation) < 1e-6
            assert np.all(s >= -math.pi) and np.all(s < math.pi)
        assert min(wrapped_distance(s, q) for s in solutions) < 1e-6
        singular = abs(math.sin(q[4])) < 0.05 or abs(math.sin(q[2])) < 0.05
        if not singular:
            generic += 1
            eight += len(solutions) == 8
            pairs = [(a, b) for i, a in enumerate(solutions) for b in solutions[i + 1 :]]
            assert all(wrapped_distance(a, b) > 1e-6 for a, b in pairs)
            assert len(solutions) >= 2
    assert generic > 150
    assert eight >= 0.6 * generic, (eight, generic)


def test_at_a_wrist_singularity_one_solution_of_the_continuum_is_given(ik, rng):
    """Wrist 2 at 0: wrist 1 and wrist 3 turn about one axis, and a solution still reaches
    the pose."""
    q = rng.uniform(-math.pi, math.pi, 6)
    q[4] = 0.0
    position, rotation = pose(ik.robot, q)
    solutions = ik.solutions(position, rotation)
    assert len(solutions) >= 1
    for s in solutions:
        reached_position, reached_rotation = pose(ik.robot, s)
        assert np.linalg.norm(reached_position - position) < 1e-6
        assert angle_between(reached_rotation, rotation) < 1e-6


def test_a_pose_out_of_reach_has_no_solution(ik):
    rotation = np.eye(3)
    assert ik.solutions(np.array([2.0, 0.0, 0.3]), rotation).shape == (0, 6)
    assert ik.solutions(np.array([0.0, 0.0, 1.5]), rotation).shape == (0, 6)


def test_what_damped_least_squares_finds_is_one_of_the_solutions(ik, rng):
    """From random seeds toward the poses of random configurations: wherever DLS reaches the
    pose, its answer is one of the closed form's (modulo full turns). The closed form also
    reaches the poses where DLS stalls from its seed (counted: it happens)."""
    robot = ik.robot
    reached = stalled = 0
    for _ in range(30):
        q = rng.uniform(-math.pi, math.pi, 6)
        seed = q + rng.normal(0.0, 0.8, 6)
        position, rotation = pose(robot, q)
        dls = solve_grasp_pose(robot, position, rotation, seed)
        solutions = ik.solutions(position, rotation)
        assert len(solutions) >= 1
        if dls.position_error < 1e-6 and dls.orientation_error < 1e-6:
            reached += 1
            # (DLS stops within 1e-6 of the pose: near a wrist singularity that is joints
            # some 1e-6 / sin(wrist 2) apart)
            assert min(wrapped_distance(s, dls.q) for s in solutions) < 1e-3
        else:
            stalled += 1
    assert reached >= 15, (reached, stalled)


def test_the_nearest_turns_stay_in_the_limits_and_come_nearest_first(ik, rng):
    """Each solution moved onto the turn of each joint nearest the seed, inside the joint
    limits, sorted by distance; the pose is the same."""
    robot = ik.robot
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        seed = rng.uniform(-2 * math.pi, 2 * math.pi, 6)
        position, rotation = pose(robot, q)
        near = ik.nearest_turns(ik.solutions(position, rotation), seed)
        assert len(near) >= 1
        distances = [float(np.linalg.norm(s - seed)) for s in near]
        assert distances == sorted(distances)
        for s in near:
            assert np.all(s >= robot.lower_limits) and np.all(s <= robot.upper_limits)
            for j, difference in enumerate(s - seed):
                if abs(difference) > math.pi + 1e-9:  # the nearer turn is outside the limits
                    nearer = s[j] - math.copysign(2 * math.pi, difference)
                    assert not robot.lower_limits[j] <= nearer <= robot.upper_limits[j]
            reached_position, reached_rotation = pose(robot, s)
            assert np.linalg.norm(reached_position - position) < 1e-6
            assert angle_between(reached_rotation, rotation) < 1e-6


def test_another_tool_offset_is_read_off_the_model():
    """The grasp frame's place on the flange comes from the model (here a 5 cm tool point)."""
    robot = RobotModel(ModelParams(layout="paper", tcp_offset=0.05))
    ik = AnalyticIk(robot)
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.5, 0.2])
    position, rotation = pose(robot, q)
    assert min(wrapped_distance(s, q) for s in ik.solutions(position, rotation)) < 1e-6


def test_a_model_that_is_not_the_chain_is_a_model_error(dense_robot):
    """The UR10's lengths against the UR5's model: the check at construction says so."""
    ur10 = replace(UR5, a2=-0.612, a3=-0.5723, d1=0.1273, d4=0.163941, d5=0.1157, d6=0.0922)
    with pytest.raises(ModelError, match="does not follow the UR chain"):
        AnalyticIk(dense_robot, ur10)


def test_each_of_a_poses_solutions_is_on_a_branch_of_its_own_and_a_small_move_keeps_it(ik, rng):
    """Away from the singularities (wrist 2 near 0 or pi, the elbow stretched, the wrist's
    centre near joint 1's axis) the (up to eight) solutions of one pose are on as many
    branches, each on its own; a configuration moved by a few hundredths of a radian stays on
    its branch, and its pose's solutions include exactly one on that branch, the nearest."""
    robot = ik.robot
    checked = 0
    for q in rng.uniform(-math.pi, math.pi, (200, 6)):
        flange = ik.chain.flange(q)
        wrist = flange[:3, 3] - ik.chain.d6 * flange[:3, 2]
        front = wrist[0] * math.cos(q[0]) + wrist[1] * math.sin(q[0])
        if abs(math.sin(q[4])) < 0.1 or abs(math.sin(q[2])) < 0.1 or abs(front) < 0.05:
            continue  # wrist, elbow or shoulder near a singularity: branches meet there
        checked += 1
        solutions = ik.solutions(*pose(robot, q))
        for i, a in enumerate(solutions):
            assert ik.same_branch(a, a)
            assert not any(ik.same_branch(a, b) for b in solutions[i + 1 :])
        moved = q + rng.uniform(-0.03, 0.03, 6)
        assert ik.same_branch(moved, q)
        on_branch = [s for s in ik.solutions(*pose(robot, moved)) if ik.same_branch(s, q)]
        assert len(on_branch) == 1 and wrapped_distance(on_branch[0], moved) < 1e-6
    assert checked > 100
