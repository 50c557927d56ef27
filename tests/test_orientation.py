"""Orientation errors from the SO(3) logarithm.

Zero at the goal, the right magnitude, no jump at ±pi.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from aapf_service.errors import GoalError
from aapf_service.orientation import (
    angle_between,
    orientation_error,
    quaternion_from_rotation,
    rotation_from_quaternion,
    rotation_from_rpy,
)

angle = st.floats(-np.pi, np.pi, allow_nan=False)


@given(roll=angle, pitch=angle, yaw=angle)
def test_error_is_zero_at_goal(roll, pitch, yaw):
    rotation = rotation_from_rpy([roll, pitch, yaw])
    np.testing.assert_allclose(orientation_error(rotation, rotation), np.zeros(3), atol=1e-9)


@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    theta=st.floats(0.0, np.pi - 1e-3),
    roll=angle,
    pitch=angle,
    yaw=angle,
)
def test_error_of_a_known_rotation(axis, theta, roll, pitch, yaw):
    """goal = exp(theta * axis) @ current: the error is exactly theta * axis."""
    unit = np.array(axis) / np.linalg.norm(axis)
    current = rotation_from_rpy([roll, pitch, yaw])
    goal = pin.exp3(theta * unit) @ current
    error = orientation_error(current, goal)
    np.testing.assert_allclose(error, theta * unit, atol=1e-7)
    assert angle_between(current, goal) == pytest.approx(theta, abs=1e-7)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_no_jump_when_euler_angles_wrap(index):
    """Angles of pi - eps and -pi + eps are 2 eps apart, though their difference is ~2 pi."""
    eps = 1e-3
    base = [0.3, 0.2, -0.4]
    if index == 1:  # pitch wraps through ±pi/2 in ZYX; use a small crossing there instead
        a, b = list(base), list(base)
        a[1], b[1] = np.pi / 2 - eps, np.pi / 2 + eps
    else:
        a, b = list(base), list(base)
        a[index], b[index] = np.pi - eps, -np.pi + eps
    error = orientation_error(rotation_from_rpy(a), rotation_from_rpy(b))
    assert np.linalg.norm(error) == pytest.approx(2 * eps, rel=1e-3)


@given(roll=angle, pitch=st.floats(-1.5, 1.5), yaw=angle)
def test_quaternion_and_rpy_agree(roll, pitch, yaw):
    rotation = rotation_from_rpy([roll, pitch, yaw])
    xyzw = quaternion_from_rotation(rotation)
    np.testing.assert_allclose(rotation_from_quaternion(xyzw), rotation, atol=1e-9)
    np.testing.assert_allclose(rotation_from_quaternion(-xyzw), rotation, atol=1e-9)
    np.testing.assert_allclose(rotation_from_quaternion(3.0 * xyzw), rotation, atol=1e-9)


def test_rpy_convention_is_fixed_axes_xyz():
    np.testing.assert_allclose(
        rotation_from_rpy([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        rotation_from_rpy([np.pi / 2, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12
    )


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [1, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1]])
def test_bad_quaternions_are_rejected(bad):
    with pytest.raises(GoalError):
        rotation_from_quaternion(bad)


@pytest.mark.parametrize("bad", [[0, 0], [0, np.nan, 0], [0, 0, 0, 0]])
def test_bad_rpy_are_rejected(bad):
    with pytest.raises(GoalError):
        rotation_from_rpy(bad)
