"""The UR5 model: Jacobians against finite differences, batched kinematics, the layouts."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from aapf_service import JOINT_NAMES
from aapf_service.errors import ConfigError, ModelError
from aapf_service.kinematics import (
    PAPER_POINT_FRAMES,
    Configuration,
    ModelParams,
    RobotModel,
    pinocchio_kinematics,
)


def random_configurations(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    return [rng.uniform(-np.pi, np.pi, 6) for _ in range(count)]


def test_joint_order_and_limits(dense_robot):
    assert dense_robot.joint_names == JOINT_NAMES
    assert np.all(dense_robot.lower_limits < dense_robot.upper_limits)
    assert dense_robot.velocity_limits.shape == (6,)


@pytest.mark.parametrize("layout", ["collision", "paper"])
def test_point_jacobians_match_finite_differences(layout, rng, dense_robot, paper_robot):
    robot = dense_robot if layout == "collision" else paper_robot
    h = 1e-6
    for q in random_configurations(rng, 10):
        config = robot.configuration(q)
        numerical = np.zeros_like(config.point_jacobians)
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            plus = robot.configuration(q + step).point_positions
            minus = robot.configuration(q - step).point_positions
            numerical[:, :, i] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(config.point_jacobians, numerical, atol=1e-7)


def test_grasp_jacobian_matches_finite_differences(rng, dense_robot):
    h = 1e-6
    for q in random_configurations(rng, 10):
        config = dense_robot.configuration(q)
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            plus = dense_robot.configuration(q + step)
            minus = dense_robot.configuration(q - step)
            linear = (plus.grasp_position - minus.grasp_position) / (2 * h)
            angular = pin.log3(plus.grasp_rotation @ minus.grasp_rotation.T) / (2 * h)
            np.testing.assert_allclose(config.grasp_jacobian[:3, i], linear, atol=1e-7)
            np.testing.assert_allclose(config.grasp_jacobian[3:, i], angular, atol=1e-7)


@pytest.mark.parametrize("layout", ["collision", "paper"])
def test_the_compiled_kinematics_equal_pinocchios(layout, rng, dense_robot, paper_robot):
    """One compiled pass (placements, points and their Jacobians, ``data.J``, the grasp frame
    and its Jacobian) against Pinocchio's ``computeJointJacobians`` and ``getFrameJacobian``
    at seeded random configurations: equal to round-off, zeros where a joint does not move a
    point included."""
    robot = dense_robot if layout == "collision" else paper_robot
    for q in random_configurations(rng, 20):
        compiled = robot.kinematics(q)
        reference = pinocchio_kinematics(robot, q)
        for name, a, b in zip(
            ("placements", "positions", "point Jacobians", "data.J", "grasp", "grasp Jacobian"),
            compiled,
            reference,
            strict=True,
        ):
            np.testing.assert_allclose(a, b, atol=1e-12, err_msg=name)
        config = Configuration(robot, q)
        np.testing.assert_array_equal(config.point_jacobians, compiled[2])
        np.testing.assert_array_equal(config.grasp_rotation, compiled[4][:3, :3])
    # the points on the first links do not move with the wrist: those columns are zero
    assert np.any(compiled[2][:, :, 5] == 0.0) and np.any(compiled[2][:, :, 5] != 0.0)


def test_positions_equal_pinocchio_frame_placements(rng, dense_robot):
    """The per-joint shortcut for control point positions gives Pinocchio's own frame placements."""
    model = dense_robot.model
    data = model.createData()
    for q in random_configurations(rng, 5):
        pin.framesForwardKinematics(model, data, q)
        expected = np.array([data.oMf[p.frame_id].translation for p in dense_robot.control_points])
        np.testing.assert_allclose(
            dense_robot.configuration(q).point_positions, expected, atol=1e-12
        )


@pytest.mark.parametrize("offset", [0.0, 0.15, 0.3])
def test_grasp_point_is_tool0_plus_offset_along_z(offset, rng):
    robot = RobotModel(ModelParams(tcp_offset=offset))
    data = robot.model.createData()
    for q in random_configurations(rng, 3):
        pin.framesForwardKinematics(robot.model, data, q)
        tool0 = data.oMf[robot.model.getFrameId("tool0")]
        config = robot.configuration(q)
        np.testing.assert_allclose(
            config.grasp_position, tool0.translation + offset * tool0.rotation[:, 2], atol=1e-12
        )
        np.testing.assert_allclose(config.grasp_rotation, tool0.rotation, atol=1e-12)
        if offset == robot.params.tool_length:  # a tool sphere is centred on its tip
            grasp_point = config.point_positions[robot.grasp_point_index]
            np.testing.assert_allclose(grasp_point, config.grasp_position, atol=1e-12)


def test_batched_forward_kinematics_equals_pinocchio(rng, dense_robot):
    """The compiled chain, its NumPy twin and a configuration built without Jacobians (which
    uses the compiled chain) all give Pinocchio's own joint and frame placements, over turns
    beyond one revolution."""
    model = dense_robot.model
    data = model.createData()
    qs = rng.uniform(-2 * np.pi, 2 * np.pi, (40, 6))
    compiled = dense_robot.joint_placements_batch(qs)
    reference = dense_robot.joint_placements_reference(qs)
    points = dense_robot.point_positions_batch(qs)
    for k, q in enumerate(qs):
        pin.framesForwardKinematics(model, data, q)
        joints = np.array([data.oMi[j].homogeneous for j in range(model.njoints)])
        np.testing.assert_allclose(compiled[k], joints, atol=1e-12)
        np.testing.assert_allclose(reference[k], joints, atol=1e-12)
        frames = np.array([data.oMf[p.frame_id].translation for p in dense_robot.control_points])
        np.testing.assert_allclose(points[k], frames, atol=1e-12)
        plain = Configuration(dense_robot, q)
        np.testing.assert_allclose(plain.joint_placements, joints, atol=1e-12)
        np.testing.assert_allclose(plain.point_positions, frames, atol=1e-12)
        grasp = data.oMf[dense_robot.grasp_frame_id]
        np.testing.assert_allclose(plain.grasp_position, grasp.translation, atol=1e-12)
        np.testing.assert_allclose(plain.grasp_rotation, grasp.rotation, atol=1e-12)
    # one configuration, and a strided (non-contiguous) batch, take the same path
    np.testing.assert_allclose(dense_robot.joint_placements_batch(qs[0]), compiled[:1])
    np.testing.assert_allclose(dense_robot.joint_placements_batch(qs[::2]), compiled[::2])


def test_lever_bounds_bound_every_sphere_displacement(rng, dense_robot):
    """A joint motion dq moves sphere s by at most lever_bounds[s] @ |dq| (triangle inequality)."""
    robot = dense_robot
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 6)
        dq = rng.normal(0.0, 0.3, 6)
        before = robot.sphere_centers(robot.configuration(q).point_positions)
        after = robot.sphere_centers(robot.configuration(q + dq).point_positions)
        moved = np.linalg.norm(after - before, axis=1)
        assert np.all(moved <= robot.lever_bounds @ np.abs(dq) + 1e-12)
    # and the bound is not vacuous: the tool's spheres move with every joint
    assert np.all(robot.lever_bounds[robot.grasp_point_index] > 0.0)


def test_points_on_the_grasp_body_know_their_offset(rng, dense_robot):
    for q in random_configurations(rng, 3):
        config = dense_robot.configuration(q)
        for point, position in zip(dense_robot.control_points, config.point_positions, strict=True):
            if point.offset_in_grasp is None:
                continue
            expected = config.grasp_position + config.grasp_rotation @ np.array(
                point.offset_in_grasp
            )
            np.testing.assert_allclose(position, expected, atol=1e-12)
    tool = [p for p in dense_robot.control_points if p.body == "tool"]
    assert tool and all(p.offset_in_grasp is not None for p in tool)
    assert all(p.offset_in_grasp is None for p in dense_robot.control_points if p.body == "forearm")


def test_paper_layout_is_the_six_link_origins(paper_robot, rng):
    assert [p.name for p in paper_robot.control_points] == [
        f"paper_{f}" for f in PAPER_POINT_FRAMES
    ]
    data = paper_robot.model.createData()
    q = rng.uniform(-3, 3, 6)
    pin.framesForwardKinematics(paper_robot.model, data, q)
    positions = paper_robot.configuration(q).point_positions
    for name, position in zip(PAPER_POINT_FRAMES, positions, strict=True):
        np.testing.assert_allclose(
            position, data.oMf[paper_robot.model.getFrameId(name)].translation
        )


def test_bad_inputs_raise_clear_errors(dense_robot):
    with pytest.raises(ConfigError, match="q"):
        Configuration(dense_robot, [0.0, 1.0])
    with pytest.raises(ConfigError):
        dense_robot.configuration([0, 0, 0, np.nan, 0, 0])
    with pytest.raises(ConfigError, match="tcp_offset"):
        ModelParams(tcp_offset=-1)
    with pytest.raises(ModelError, match="not found"):
        RobotModel(ModelParams(urdf_path="/nonexistent/ur5.urdf"))


def test_the_sampled_reach_is_the_farthest_sampled_grasp_and_wrist_position(dense_robot):
    """The goal validator's reach comes from batched (compiled) kinematics; Pinocchio at each
    of the same samples gives the same radii."""
    from aapf_service.goals import WRIST_FRAME, sampled_reach

    reach = sampled_reach(dense_robot, samples=64, seed=3)
    qs = np.random.default_rng(3).uniform(
        dense_robot.lower_limits, dense_robot.upper_limits, (64, 6)
    )
    data = dense_robot.model.createData()
    wrist = dense_robot.model.getFrameId(WRIST_FRAME)
    grasp_radius = wrist_radius = 0.0
    for q in qs:
        pin.framesForwardKinematics(dense_robot.model, data, q)
        tip = data.oMf[dense_robot.grasp_frame_id].translation
        grasp_radius = max(grasp_radius, float(np.linalg.norm(tip - reach.centre)))
        wrist_position = data.oMf[wrist].translation
        wrist_radius = max(wrist_radius, float(np.linalg.norm(wrist_position - reach.centre)))
    assert reach.grasp_radius == pytest.approx(grasp_radius, abs=1e-12)
    assert reach.wrist_radius == pytest.approx(wrist_radius, abs=1e-12)
