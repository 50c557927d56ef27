"""Orientations: parsing goal orientations and the SO(3) orientation error.

The orientation error is always the SO(3) logarithm of the relative rotation (``pin.log3``),
never a difference of Euler angles, so it has no jump where roll, pitch or yaw wrap at ±pi.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service.errors import GoalError

FloatArray = npt.NDArray[np.float64]


def rotation_from_quaternion(xyzw: Sequence[float]) -> FloatArray:
    """Rotation matrix of a quaternion given as ``[x, y, z, w]`` (normalised here).

    Raises:
        GoalError: if it does not have four finite components or its norm is (nearly) zero.
    """
    values = np.asarray(xyzw, dtype=np.float64).reshape(-1)
    if values.shape != (4,) or not np.all(np.isfinite(values)):
        raise GoalError(f"quaternion must be 4 finite numbers [x, y, z, w], got {list(xyzw)}")
    norm = float(np.linalg.norm(values))
    if norm < 1e-6:
        raise GoalError(f"quaternion has zero norm: {list(xyzw)}")
    x, y, z, w = values / norm
    return np.asarray(pin.Quaternion(w, x, y, z).toRotationMatrix(), dtype=np.float64)


def rotation_from_rpy(rpy: Sequence[float]) -> FloatArray:
    """Rotation of roll, pitch, yaw [rad] about fixed x, y, z: ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Raises:
        GoalError: if it does not have three finite components.
    """
    values = np.asarray(rpy, dtype=np.float64).reshape(-1)
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise GoalError(f"rpy must be 3 finite angles [rad], got {list(rpy)}")
    return np.asarray(pin.rpy.rpyToMatrix(*values), dtype=np.float64)


def quaternion_from_rotation(rotation: FloatArray) -> FloatArray:
    """Quaternion ``[x, y, z, w]`` with ``w >= 0`` of a rotation matrix."""
    quaternion = pin.Quaternion(rotation)
    xyzw = np.array([quaternion.x, quaternion.y, quaternion.z, quaternion.w])
    return -xyzw if xyzw[3] < 0 else xyzw


def orientation_error(rotation: FloatArray, goal_rotation: FloatArray) -> FloatArray:
    """Rotation vector [rad], in the world frame, that turns ``rotation`` into ``goal_rotation``.

    ``goal_rotation = exp(e) @ rotation`` with ``e = log3(goal_rotation @ rotation.T)``; its norm
    is the geodesic angle between the two orientations, in [0, pi].
    """
    return np.asarray(pin.log3(goal_rotation @ rotation.T), dtype=np.float64)


def angle_between(rotation: FloatArray, goal_rotation: FloatArray) -> float:
    """Geodesic angle between two orientations [rad], in [0, pi]."""
    cosine = (float(np.trace(goal_rotation @ rotation.T)) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, cosine)))
