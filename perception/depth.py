"""Depth images and point clouds as points in the world frame [m]."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from aapf_service.orientation import rotation_from_quaternion
from aapf_service.protocol import DepthImage, PointCloud, SensorPose

FloatArray = npt.NDArray[np.float64]


def sensor_in_world(pose: SensorPose) -> tuple[FloatArray, FloatArray]:
    """The sensor frame's rotation (3, 3) and origin (3,) [m] in the world."""
    rotation = rotation_from_quaternion(pose.quaternion)
    return rotation, np.asarray(pose.position, dtype=np.float64)


def points_in_camera(image: DepthImage, max_range: float = np.inf, stride: int = 1) -> FloatArray:
    """The image's returns as points in its optical frame, shape (N, 3) [m].

    Pixels with no return (NaN) and beyond ``max_range`` [m] of depth are left out; ``stride``
    takes every ``stride``-th row and column (a cheaper, sparser cloud).
    """
    depth = np.asarray(image.depth, dtype=np.float64)[::stride, ::stride]
    rows, columns = np.indices(depth.shape)
    z = depth.ravel()
    valid = np.isfinite(z) & (z > 0.0) & (z <= max_range)
    z = z[valid]
    u = columns.ravel()[valid] * stride
    v = rows.ravel()[valid] * stride
    x = (u - image.cx) * z / image.fx
    y = (v - image.cy) * z / image.fy
    return np.column_stack((x, y, z))


def depth_points_in_world(
    image: DepthImage, max_range: float = np.inf, stride: int = 1
) -> FloatArray:
    """The image's returns as points in the world frame, shape (N, 3) [m]."""
    rotation, origin = sensor_in_world(image.pose)
    points = points_in_camera(image, max_range, stride)
    return np.asarray(points @ rotation.T + origin, dtype=np.float64)


def cloud_points_in_world(cloud: PointCloud) -> FloatArray:
    """A point cloud's points in the world frame, shape (N, 3) [m]."""
    rotation, origin = sensor_in_world(cloud.pose)
    points = np.asarray(cloud.points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(points @ rotation.T + origin, dtype=np.float64)
