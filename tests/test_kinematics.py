"""The UR5 model: Pinocchio's Jacobians against finite differences, the control point layout."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from aapf_service import JOINT_NAMES
from aapf_service.errors import ConfigError, ModelError
from aapf_service.kinematics import (
    PAPER_POINT_FRAMES,
    UR5_SEGMENTS,
    Configuration,
    ModelParams,
    RobotModel,
)


def random_configurations(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    return [rng.uniform(-np.pi, np.pi, 6) for _ in range(count)]


def test_joint_order_and_limits(dense_robot):
    assert dense_robot.joint_names == JOINT_NAMES
    assert np.all(dense_robot.lower_limits < dense_robot.upper_limits)
    assert dense_robot.velocity_limits.shape == (6,)


@pytest.mark.parametrize("layout", ["dense", "paper"])
def test_point_jacobians_match_finite_differences(layout, rng, dense_robot, paper_robot):
    robot = dense_robot if layout == "dense" else paper_robot
    h = 1e-6
    for q in random_configurations(rng, 10):
        config = robot.configuration(q)
        numerical = np.zeros_like(config.point_jacobians)
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            plus = robot.configuration(q + step, jacobians=False).point_positions
            minus = robot.configuration(q - step, jacobians=False).point_positions
            numerical[:, :, i] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(config.point_jacobians, numerical, atol=1e-7)


def test_grasp_jacobian_matches_finite_differences(rng, dense_robot):
    h = 1e-6
    for q in random_configurations(rng, 10):
        config = dense_robot.configuration(q)
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            plus = dense_robot.configuration(q + step, jacobians=False)
            minus = dense_robot.configuration(q - step, jacobians=False)
            linear = (plus.grasp_position - minus.grasp_position) / (2 * h)
            angular = pin.log3(plus.grasp_rotation @ minus.grasp_rotation.T) / (2 * h)
            np.testing.assert_allclose(config.grasp_jacobian[:3, i], linear, atol=1e-7)
            np.testing.assert_allclose(config.grasp_jacobian[3:, i], angular, atol=1e-7)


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
        grasp_point = config.point_positions[robot.grasp_point_index]
        np.testing.assert_allclose(grasp_point, config.grasp_position, atol=1e-12)


def _segment_corners(robot: RobotModel, q: np.ndarray) -> dict[str, list[np.ndarray]]:
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    corners = {}
    for segment in UR5_SEGMENTS:
        corners[segment.name] = [
            data.oMf[robot.model.getFrameId(frame)].act(np.array(offset))
            for frame, offset in segment.polyline
        ]
    return corners


def _distance_to_polyline(point: np.ndarray, corners: list[np.ndarray]) -> float:
    best = np.inf
    for a, b in itertools.pairwise(corners):
        t = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(point - (a + t * (b - a)))))
    return best


def test_dense_points_stay_on_their_link_at_any_configuration(rng, dense_robot):
    """Each segment is rigid in its first frame's body: its spheres stay on the link."""
    for q in random_configurations(rng, 10):
        corners = _segment_corners(dense_robot, q)
        positions = dense_robot.configuration(q, jacobians=False).point_positions
        for point, position in zip(dense_robot.control_points, positions, strict=True):
            assert _distance_to_polyline(position, corners[point.segment]) < 1e-9, point.name


def test_dense_points_cover_every_segment(dense_robot):
    """Neighbouring spheres are at most one radius apart, and every corner is a sphere centre."""
    q = np.zeros(6)
    positions = dense_robot.configuration(q, jacobians=False).point_positions
    points = dense_robot.control_points
    for a in range(len(points) - 1):
        gap = np.linalg.norm(positions[a + 1] - positions[a])
        assert gap <= max(points[a].radius, points[a + 1].radius) + 1e-9
    corners = _segment_corners(dense_robot, q)
    for name, segment_corners in corners.items():
        for corner in segment_corners:
            assert np.min(np.linalg.norm(positions - corner, axis=1)) < 1e-9, name


def test_points_on_the_grasp_body_know_their_offset(rng, dense_robot):
    for q in random_configurations(rng, 3):
        config = dense_robot.configuration(q, jacobians=False)
        for point, position in zip(dense_robot.control_points, config.point_positions, strict=True):
            if point.offset_in_grasp is None:
                continue
            expected = config.grasp_position + config.grasp_rotation @ np.array(
                point.offset_in_grasp
            )
            np.testing.assert_allclose(position, expected, atol=1e-12)
    tool = [p for p in dense_robot.control_points if p.segment == "tool"]
    assert tool and all(p.offset_in_grasp is not None for p in tool)
    assert all(
        p.offset_in_grasp is None for p in dense_robot.control_points if p.segment == "forearm"
    )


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
