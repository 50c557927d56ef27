"""The planner: tau is minus the gradient of the total potential.

And the step rules keep their promises.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from aapf_service.approach import Approach
from aapf_service.errors import ConfigError
from aapf_service.field_terms import joint_limit_repulsion
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.method import PROJECT_METHOD, FieldParams, Goal, MethodParams, StepParams
from aapf_service.obstacles import Obstacle, ObstacleArrays
from aapf_service.planner import FieldPlanner
from aapf_service.scene import paper_printer_scene
from aapf_service.step_rule import StepRule

SCENE = paper_printer_scene()
PROJECT = PROJECT_METHOD


def make_planner(robot, method=PROJECT, obstacles=SCENE.obstacles, fields=None, step=None):
    fields = fields if fields is not None else FieldParams()
    planner = FieldPlanner(robot, fields, method, step if step is not None else StepParams())
    planner.set_obstacles(ObstacleArrays.pack(obstacles, fields.repulsive_gain))
    rotation = robot.configuration(SCENE.start).grasp_rotation
    planner.set_goal(Goal(np.array(SCENE.goal_position), rotation))
    return planner


def goal_configuration(robot) -> np.ndarray:
    """The start's IK branch at the paper's goal pose."""
    rotation = robot.configuration(SCENE.start).grasp_rotation
    solution = solve_grasp_pose(robot, np.array(SCENE.goal_position), rotation, SCENE.start)
    assert solution.reached(1e-10, 1e-10)
    assert np.all(np.abs(solution.q) < np.pi)
    return solution.q


def near_obstacles(rng, robot, planner, count):
    """Random configurations between the start and the goal pose, some inside influence zones."""
    start, goal = np.array(SCENE.start), goal_configuration(robot)
    found = []
    while len(found) < count:
        q = start + rng.uniform(0.3, 1) * (goal - start) + rng.normal(0, 0.05, 6)
        found.append(q)
    return found


def potential_gradient(planner, q, h):
    """The total potential's gradient at ``q`` by central differences of step ``h`` [rad]."""
    gradient = np.zeros(len(q))
    for i in range(len(q)):
        step = np.zeros(len(q))
        step[i] = h
        gradient[i] = (planner.potential(q + step) - planner.potential(q - step)) / (2 * h)
    return gradient


@pytest.mark.parametrize(
    "method",
    [
        PROJECT,
        replace(PROJECT, adaptive=False),
        replace(PROJECT, adaptive_on_tool=False),
        replace(PROJECT, pregrasp_distance=0.0),
    ],
    ids=["aapf-tool", "classic", "aapf-grasp", "no-pregrasp"],
)
def test_torque_is_minus_gradient_of_total_potential(method, dense_robot, rng):
    planner = make_planner(dense_robot, method)
    h = 1e-6
    checked_inside = 0
    for q in near_obstacles(rng, dense_robot, planner, 12):
        evaluation = planner.evaluate(dense_robot.configuration(q))
        if evaluation.min_clearance < 0.005:
            continue  # below the distance floor the force is clamped on purpose
        checked_inside += evaluation.repulsive_potential > 0
        np.testing.assert_allclose(
            evaluation.torque, -potential_gradient(planner, q, h), rtol=1e-4, atol=1e-6
        )
    assert checked_inside >= 3, "the sample must exercise the repulsive fields"


@pytest.mark.parametrize("whole_arm", [False, True], ids=["grasp-goal", "whole-arm"])
def test_the_line_searchs_potential_is_the_evaluations_to_the_bit(whole_arm, dense_robot, rng):
    """``potential(q)`` (no forces, no Jacobians) is the very sum ``evaluate`` gives, near the
    obstacles, with the goal's orientation and (whole arm) its configuration in the sum: the
    monotone step compares the two."""
    planner = make_planner(dense_robot, PROJECT)
    if whole_arm:
        planner.set_goal_configuration(goal_configuration(dense_robot))
    terms = []
    for q in near_obstacles(rng, dense_robot, planner, 12):
        evaluation = planner.evaluate(dense_robot.configuration(q))
        assert planner.potential(q) == evaluation.potential
        terms.append((evaluation.repulsive_potential, evaluation.orientation_potential))
    assert any(r > 0.0 for r, _ in terms) and all(o > 0.0 for _, o in terms)


@pytest.mark.parametrize(
    ("method", "whole_arm"),
    [(PROJECT, False), (PROJECT, True), (replace(PROJECT, adaptive=False), False)],
    ids=["aapf-tool", "aapf-whole-arm", "classic"],
)
def test_the_compiled_repulsion_equals_its_numpy_twin(method, whole_arm, dense_robot, rng):
    """One compiled pass over the pairs gives the NumPy form's forces, potential and closest
    pair, on samples that reach classic pairs, adaptive pairs and the distance floor."""
    planner = make_planner(dense_robot, method)
    if whole_arm:
        planner.set_goal_configuration(goal_configuration(dense_robot))
    terms = planner.terms
    reached = {"inside": 0, "adaptive": 0, "floor": 0}
    for q in near_obstacles(rng, dense_robot, planner, 40):
        config = dense_robot.configuration(q)
        forces, potential, clearance, closest = terms._repulsion(config)
        expected = terms.repulsion_reference(config)
        np.testing.assert_allclose(forces, expected[0], rtol=1e-12, atol=1e-9)
        assert potential == pytest.approx(expected[1], rel=1e-12, abs=1e-15)
        assert clearance == pytest.approx(expected[2], abs=1e-12)
        assert closest == expected[3]
        matrix = config.obstacle_distances(terms.obstacles)
        inside = matrix <= terms.obstacles.influences[None, :]
        reached["inside"] += int(np.any(inside))
        adaptive = terms._point_adaptive[:, None] & terms._obstacle_adaptive[None, :]
        reached["adaptive"] += int(np.any(inside & adaptive))
        reached["floor"] += int(np.any(matrix < planner.fields.min_distance))
    assert reached["inside"] >= 10
    if method.adaptive:
        assert reached["adaptive"] >= 3
    assert reached["floor"] >= 1, "no sample reached the distance floor"


def test_orientation_torque_is_minus_gradient_of_orientation_potential(dense_robot, rng):
    planner = make_planner(dense_robot, replace(PROJECT, pregrasp_distance=0.0), obstacles=())
    h = 1e-6
    for q in [rng.uniform(-np.pi, np.pi, 6) for _ in range(10)]:
        evaluation = planner.evaluate(dense_robot.configuration(q))
        gradient = np.zeros(6)
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            plus = planner.evaluate(dense_robot.configuration(q + step))
            minus = planner.evaluate(dense_robot.configuration(q - step))
            gradient[i] = (plus.orientation_potential - minus.orientation_potential) / (2 * h)
        np.testing.assert_allclose(evaluation.orientation_torque, -gradient, rtol=1e-5, atol=1e-7)


def test_goal_inside_influence_is_an_equilibrium_only_for_aapf(paper_robot):
    """GNRON: at the goal the AAPF repulsion on the grasp point vanishes, classic APF's does not."""
    q_goal = goal_configuration(paper_robot)
    tray_only = [o for o in SCENE.obstacles if o.id == "tray"]
    adaptive = make_planner(paper_robot, MethodParams(adaptive=True), obstacles=tray_only)
    classic = make_planner(paper_robot, MethodParams(adaptive=False), obstacles=tray_only)
    grasp = paper_robot.grasp_point_index
    a = adaptive.evaluate(paper_robot.configuration(q_goal))
    c = classic.evaluate(paper_robot.configuration(q_goal))
    assert a.position_error < 1e-9
    assert np.linalg.norm(a.repulsive_forces[grasp]) < 1e-9
    assert np.linalg.norm(a.torque) < 1e-6
    assert np.linalg.norm(c.repulsive_forces[grasp]) > 0.1
    assert np.linalg.norm(c.torque) > 1e-2


def test_monotone_rule_never_increases_the_potential(dense_robot, rng):
    planner = make_planner(
        dense_robot, step=StepParams(linear_velocity_gain=2.0, max_joint_velocity=3.0)
    )
    for q in near_obstacles(rng, dense_robot, planner, 40):
        result = planner.step(q)
        assert planner.potential(result.q_next) <= result.evaluation.potential + 1e-12
        if result.step_fraction == 0.0:
            np.testing.assert_array_equal(result.q_next, q)


@pytest.mark.parametrize("rule", ["gradient", "monotone"])
@pytest.mark.parametrize("mapping", ["transpose", "dls"])
def test_steps_respect_speed_cap_and_joint_limits(rule, mapping, dense_robot, rng):
    step = StepParams(max_joint_velocity=0.5, joint_mobility=50.0, joint_limit_margin=0.05)
    planner = make_planner(
        dense_robot, replace(PROJECT, step_rule=rule, attraction_mapping=mapping), step=step
    )
    limit_high = dense_robot.upper_limits - 0.05
    for q in near_obstacles(rng, dense_robot, planner, 10):
        result = planner.step(q)
        assert np.max(np.abs(result.velocity)) <= 0.5 + 1e-9
        assert np.all(result.q_next <= limit_high + 1e-12)
    # Pushed toward the elbow's limit, the target stays inside the margin.
    q = np.array(SCENE.start)
    q[2] = dense_robot.upper_limits[2] - 0.051
    planner.set_goal(Goal(np.array([0.3, 0.3, 0.3]), None, False))
    for _ in range(20):
        q = planner.step(q).q_next
        assert np.all(q <= limit_high + 1e-12) and np.all(
            q >= dense_robot.lower_limits + 0.05 - 1e-12
        )


def test_dls_direction_descends_the_potential(dense_robot, rng):
    planner = make_planner(dense_robot)
    for q in near_obstacles(rng, dense_robot, planner, 20):
        config = dense_robot.configuration(q)
        evaluation = planner.evaluate(config)
        direction = planner.rule.direction(config, evaluation.torque, planner.goal)
        # d U / d t = grad U . v = -tau . v < 0
        assert float(evaluation.torque @ direction) > 0.0


def test_dls_moves_grasp_point_straight_toward_target(dense_robot):
    """Far from obstacles and singularities, the grasp point moves along its error."""
    planner = make_planner(dense_robot, replace(PROJECT, pregrasp_distance=0.0), obstacles=())
    q = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.2])
    config = dense_robot.configuration(q)
    planner.set_goal(Goal(config.grasp_position + [0.05, -0.02, 0.03], config.grasp_rotation))
    evaluation = planner.evaluate(config)
    velocity = config.grasp_jacobian @ planner.rule.direction(
        config, evaluation.torque, planner.goal
    )
    error = planner.goal.position - config.grasp_position
    cosine = velocity[:3] @ error / (np.linalg.norm(velocity[:3]) * np.linalg.norm(error))
    assert cosine > 0.99
    assert np.linalg.norm(velocity[3:]) < 0.05 * np.linalg.norm(velocity[:3])
    # ... at the speed the gains ask for: c_v zeta d in the conic region.
    expected = planner.step_params.linear_velocity_gain * 500.0 * 0.01
    assert np.linalg.norm(velocity[:3]) == pytest.approx(expected, rel=0.05)


def test_pregrasp_is_behind_the_goal_on_the_tool_axis_and_is_left_once_reached(dense_robot):
    planner = make_planner(dense_robot)
    rotation = planner.goal.rotation
    np.testing.assert_allclose(
        planner.pregrasp_position(), planner.goal.position - 0.2 * rotation[:, 2]
    )
    assert planner.phase == "pregrasp"
    np.testing.assert_allclose(planner.target_position(), planner.pregrasp_position())
    q = np.array(SCENE.start)
    phases = []
    for _ in range(1500):
        result = planner.step(q)
        phases.append(result.phase)
        q = result.q_next
    assert phases[0] == "pregrasp" and phases[-1] == "grasp"
    switch = phases.index("grasp")
    assert "pregrasp" not in phases[switch:]


def test_converged_at_goal_in_free_space(dense_robot):
    planner = make_planner(dense_robot, replace(PROJECT, pregrasp_distance=0.0), obstacles=())
    q_goal = goal_configuration(dense_robot)
    result = planner.step(q_goal)
    assert result.converged
    assert np.max(np.abs(result.velocity)) < 1e-6


def test_no_obstacles_means_no_repulsion(dense_robot):
    planner = make_planner(dense_robot, obstacles=())
    evaluation = planner.evaluate(dense_robot.configuration(SCENE.start))
    assert evaluation.repulsive_potential == 0.0 and math.isinf(evaluation.min_clearance)
    assert evaluation.closest is None


def test_clearance_reports_the_closest_pair(dense_robot):
    obstacle = Obstacle("ball", (0.0, 0.136, 0.3), influence=0.1, radius=0.02)
    planner = make_planner(dense_robot, obstacles=[obstacle])
    evaluation = planner.evaluate(dense_robot.configuration(SCENE.start))
    assert evaluation.closest[1] == "ball" and evaluation.closest[0].startswith("upper_arm")
    assert evaluation.min_clearance == pytest.approx(-0.08, abs=0.03)  # inside the upper arm


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (lambda: FieldParams(attractive_gain=-1.0), "fields.attractive_gain"),
        (lambda: FieldParams(adaptive_exponent=0.0), "fields.adaptive_exponent"),
        (lambda: FieldParams(adaptive_exponent=0.5), "fields.adaptive_exponent"),
        (lambda: StepParams(period=0.0), "step.period"),
        (lambda: StepParams(max_backtracks=-1), "step.max_backtracks"),
        (lambda: StepParams(dls_damping=0.0), "step.dls_damping"),
        (lambda: MethodParams(step_rule="sometimes"), "method.step_rule"),
        (lambda: Goal(np.array([0.0, np.nan, 0.0])), "goal.position"),
        (lambda: Goal(np.zeros(3), np.ones((3, 3))), "goal.rotation"),
        (lambda: Obstacle("x", (0.0, 0.0, 0.0), influence=-0.1), "obstacle x.influence"),
        (lambda: Obstacle("x", (0.0, 0.0, 0.0), influence=0.1, radius=-1.0), "obstacle x.radius"),
    ],
)
def test_invalid_parameters_name_what_was_wrong(factory, name):
    with pytest.raises(ConfigError) as error:
        factory()
    assert error.value.name == name
    assert name in str(error.value)


def test_the_approach_alone_switches_to_the_goal_only_within_both_tolerances():
    approach = Approach(PROJECT)
    rotation = np.eye(3)
    approach.set_goal(Goal(np.array([0.4, 0.1, 0.3]), rotation))
    pregrasp = approach.pregrasp_position()
    assert approach.phase == "pregrasp" and pregrasp is not None
    np.testing.assert_allclose(pregrasp, [0.4, 0.1, 0.3 - PROJECT.pregrasp_distance])
    np.testing.assert_allclose(approach.target_position(), pregrasp)
    near = pregrasp + [PROJECT.pregrasp_position_tolerance * 0.5, 0.0, 0.0]
    assert not approach.update(near, PROJECT.pregrasp_orientation_tolerance * 2)  # turned
    assert not approach.update(pregrasp + [0.1, 0.0, 0.0], 0.0)  # too far
    assert approach.update(near, PROJECT.pregrasp_orientation_tolerance * 0.5)
    assert approach.phase == "grasp"
    np.testing.assert_allclose(approach.target_position(), [0.4, 0.1, 0.3])
    approach.set_goal(Goal(np.array([0.4, 0.1, 0.3])))  # no orientation: no pre-grasp
    assert approach.phase == "grasp" and approach.pregrasp_position() is None


def test_the_step_rule_alone_stays_put_where_no_step_descends(dense_robot):
    """A stationary point of the potential: the monotone rule takes no step (fraction 0);
    where only a short step descends, it takes a fraction of the proposal."""
    planner = make_planner(dense_robot, PROJECT)
    config = dense_robot.configuration(np.array(SCENE.start))
    evaluation = planner.evaluate(config)
    goal = planner.goal
    assert goal is not None
    rule = StepRule(dense_robot, planner.step_params, PROJECT)

    def rising(q):
        return evaluation.potential + 1.0 + float(np.sum((q - config.q) ** 2))

    q_next, fraction = rule.take(config, evaluation, goal, rising)
    assert fraction == 0.0 and np.array_equal(q_next, config.q)
    full = rule.proposals(config, evaluation, goal)[0] * planner.step_params.period
    reach = 0.3 * float(np.max(np.abs(full)))

    def short_only(q):
        moved = float(np.max(np.abs(q - config.q)))
        return evaluation.potential - 1.0 if moved <= reach else evaluation.potential + 1.0

    q_next, fraction = rule.take(config, evaluation, goal, short_only)
    assert 0.0 < fraction <= 0.25
    assert float(np.max(np.abs(q_next - config.q))) <= reach


def limit_samples(rng, robot, count):
    """Configurations with two joints inside the joint-limit repulsion's influence: the elbow
    near one of its limits (+-pi) and another joint near one of its own (+-2 pi)."""
    samples = []
    lower, upper = robot.lower_limits, robot.upper_limits
    for _ in range(count):
        q = np.array(SCENE.start) + rng.normal(0.0, 0.2, 6)
        for joint in (2, int(rng.choice([0, 3, 4, 5]))):
            gap = rng.uniform(0.03, 0.28)
            q[joint] = lower[joint] + gap if rng.random() < 0.5 else upper[joint] - gap
        samples.append(q)
    return samples


def test_joint_limit_repulsion_is_minus_the_gradient_and_pushes_away_from_the_limits(
    dense_robot, rng
):
    fields = FieldParams(joint_limit_gain=0.005, joint_limit_distance=0.3)
    planner = make_planner(dense_robot, fields=fields)
    plain = make_planner(dense_robot)
    lower, upper = dense_robot.lower_limits, dense_robot.upper_limits
    h = 1e-6
    for q in limit_samples(rng, dense_robot, 10):
        evaluation = planner.evaluate(dense_robot.configuration(q))
        without = plain.evaluate(dense_robot.configuration(q))
        limit_torque = evaluation.repulsive_torque - without.repulsive_torque
        near_lower = q - lower < 0.3
        near_upper = upper - q < 0.3
        assert np.all(limit_torque[near_lower] > 0.0) and np.all(limit_torque[near_upper] < 0.0)
        assert np.all(limit_torque[~(near_lower | near_upper)] == 0.0)
        assert evaluation.repulsive_potential > without.repulsive_potential
        assert planner.potential(q) == evaluation.potential  # the line search's, to the bit
        np.testing.assert_allclose(
            evaluation.torque, -potential_gradient(planner, q, h), rtol=1e-4, atol=1e-6
        )


def test_joint_limit_repulsion_vanishes_continuously_at_its_influence():
    lower, upper = np.full(6, -1.0), np.full(6, 1.0)
    for gap in (0.3 + 1e-9, 0.31, 1.0):
        potential, torque = joint_limit_repulsion(
            np.full(6, 1.0 - gap), lower, upper, 0.01, 0.3, 1e-3
        )
        assert potential == 0.0 and not np.any(torque)
    potential, torque = joint_limit_repulsion(
        np.full(6, 1.0 - 0.3 + 1e-6), lower, upper, 0.01, 0.3, 1e-3
    )
    assert 0.0 < potential < 1e-10 and np.all(np.abs(torque) < 1e-5)


def test_singularity_damping_slows_the_arm_only_near_a_singularity_and_still_descends(
    dense_robot, rng
):
    """The upright start is a singular pose (the grasp Jacobian loses rank): a torque along
    the direction the grasp frame cannot move in (the weighted Jacobian's last right singular
    vector) moves the arm 1 / (sigma^2 + lambda^2) per N m; the variable damping makes that
    far smaller there. Where the smallest singular value is above the threshold nothing
    changes, and the direction always descends the potential."""
    damped_params = StepParams(singularity_threshold=0.2, singularity_damping=0.5)
    damped = make_planner(dense_robot, step=damped_params)
    plain = make_planner(dense_robot)
    upright = dense_robot.configuration(np.array(SCENE.start))
    assert damped.rule.singularity_damping(upright.grasp_jacobian, True) > 0.2
    weights = np.sqrt(
        np.repeat(
            [1 / StepParams().linear_velocity_gain, 1 / StepParams().angular_velocity_gain], 3
        )
    )
    _, sigmas, vt = np.linalg.svd(weights[:, None] * upright.grasp_jacobian)
    assert sigmas[-1] < 0.05
    torque = vt[-1]  # 1 N m along the singular direction
    slow = damped.rule.direction(upright, torque, damped.goal)
    fast = plain.rule.direction(upright, torque, plain.goal)
    assert np.linalg.norm(fast) > 50.0  # 1 / (sigma^2 + 0.1^2)
    assert np.linalg.norm(slow) < 0.1 * np.linalg.norm(fast)
    evaluation = plain.evaluate(upright)
    assert (
        float(evaluation.torque @ damped.rule.direction(upright, evaluation.torque, damped.goal))
        > 0.0
    )
    regular = 0
    for q in near_obstacles(rng, dense_robot, plain, 20):
        config = dense_robot.configuration(q)
        evaluation = plain.evaluate(config)
        direction = damped.rule.direction(config, evaluation.torque, damped.goal)
        assert float(evaluation.torque @ direction) > 0.0
        if damped.rule.singularity_damping(config.grasp_jacobian, True) == 0.0:
            regular += 1
            np.testing.assert_array_equal(
                direction, plain.rule.direction(config, evaluation.torque, plain.goal)
            )
    assert regular >= 5
