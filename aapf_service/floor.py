"""The surface the robot stands on: a horizontal plane no moving body may come nearer than its
safety distance.

A depth camera crops its floor away (``perception.CloudParams.crop_min``), and a scene lists
obstacles, not the table under the robot: without this, nothing kept the tool out of the
surface the arm is mounted on. The floor is the plane ``z = height`` in the world (the base
frame). Its pairs are the bodies whose height can change, the upper arm to the tool (the
shoulder turns about the vertical axis only, so its height is fixed by the mounting), measured
on the convex pieces of their collision geometry (:mod:`aapf_service.self_collision`): a convex
piece's lowest point is one of its vertices, so each body's lowest vertex is its lowest point,
exactly, and the pieces contain the mesh. The tool's cylinders are sampled on their rims, and
the sampling's shortfall is subtracted from their height.

Like the near body pairs, each floor pair is constrained by a velocity damper in the clearance
layer (:mod:`aapf_service.clearance`) and checked along every stop by the shield
(:mod:`aapf_service.shield`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import ConvexHull

from aapf_service import kernels
from aapf_service.errors import ModelError
from aapf_service.kinematics import RobotModel
from aapf_service.self_collision import ConvexPiece

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

FIXED_HEIGHT_JOINTS = 1
"""Bodies carried by the first joints only (the shoulder pan, about the vertical axis) keep
their height whatever the configuration: no floor pair."""
RIM_POINTS = 32
"""Points sampled on each rim of a cylinder piece (the tool)."""


@dataclass(frozen=True, eq=False)
class FloorDistances:
    """Each body's height above the floor at one configuration [m] (negative: below it).

    Attributes:
        distance: Per body (:attr:`FloorModel.bodies`), shape (B,).
        point: The body's lowest point in the world, shape (B, 3) [m].
    """

    distance: FloatArray
    point: FloatArray


class FloorModel:
    """The floor pairs of a robot (module text).

    Attributes:
        bodies: The bodies checked, from the base outwards.
        joints: Pinocchio joint carrying each body, shape (B,).
        levers: Bound of how far any point of each body moves vertically per radian of each
            joint, shape (B, nv) [m/rad]: a motion ``dq`` changes a body's height by at most
            ``levers[b] @ |dq|``.
        height: The floor's height in the world [m].
    """

    def __init__(self, robot: RobotModel, height: float) -> None:
        if robot.near_pairs is None:
            raise ModelError("floor", "the floor needs the collision layout's convex mesh pieces")
        model = robot.model
        self.height = float(height)
        moving = [p for p in robot.near_pairs.pieces if p.joint > FIXED_HEIGHT_JOINTS]
        order: list[str] = []
        for piece in sorted(moving, key=lambda p: p.joint):
            if piece.body not in order:
                order.append(piece.body)
        self.bodies: tuple[str, ...] = tuple(order)
        self._points: list[FloatArray] = []
        """Each body's support points in its joint's frame, (V_b, 3) [m]: the vertices of the
        convex hull of its pieces' support points (a height is linear in the point, so the
        lowest of the hull's vertices is the lowest point of them all)."""
        self._shortfall: list[float] = []
        joints = []
        for body in self.bodies:
            own = [p for p in moving if p.body == body]
            placed, short = [], 0.0
            for piece in own:
                points, piece_short = _support_points(piece)
                placed.append(points @ piece.placement[:3, :3].T + piece.placement[:3, 3])
                short = max(short, piece_short)
            stacked = np.vstack(placed)
            self._points.append(np.ascontiguousarray(stacked[ConvexHull(stacked).vertices]))
            self._shortfall.append(short)
            joints.append(own[0].joint)
        self.joints = np.array(joints, dtype=np.int64)
        # All bodies' points in one array, for one vectorised height per tick.
        self._counts = np.array([len(points) for points in self._points], dtype=np.int64)
        self._starts = np.concatenate(([0], np.cumsum(self._counts)[:-1])).astype(np.int64)
        self._all_points = np.ascontiguousarray(np.vstack(self._points))
        self._point_joints = np.repeat(self.joints, self._counts)
        self._block = np.zeros((4 * len(self.bodies), len(self._all_points)))
        """Body ``k``'s points, homogeneous, in rows ``4k..4k+3`` and its own columns."""
        for k, (start, count) in enumerate(zip(self._starts, self._counts, strict=True)):
            self._block[4 * k : 4 * k + 3, start : start + count] = self._points[k].T
            self._block[4 * k + 3, start : start + count] = 1.0
        self._index = np.arange(len(self._all_points))
        self._offsets = np.repeat(np.array(self._shortfall) + self.height, self._counts)
        # The first joint turns the shoulder on the fixed base about the world's vertical
        # (checked: its axis in the world is its placement's column): it moves no point up or
        # down.
        first_axis = model.jointPlacements[1].rotation[:, int(robot.joint_axes[0])]
        vertical_first = abs(abs(float(first_axis[2])) - 1.0) < 1e-9
        step = [float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(7)]
        self.levers = np.zeros((len(self.bodies), model.nv))
        for k in range(len(self.bodies)):
            body_joint = int(self.joints[k])
            reach = float(np.max(np.linalg.norm(self._points[k], axis=1)))
            # A point of the body lies within the chain's lengths plus its reach of each
            # joint's axis before it (as NearPairs' levers).
            for column in range(1 if vertical_first else 0, body_joint):
                self.levers[k, column] = sum(step[column + 2 : body_joint + 1]) + reach

    def __len__(self) -> int:
        return len(self.bodies)

    def _heights(self, joint_placements: FloatArray) -> FloatArray:
        """Every support point's height above the floor, shape (..., V) [m] (the bodies' points
        one after another, :attr:`_starts`), the joints at ``joint_placements``
        (..., njoints, 4, 4): the bodies' joints' z rows times the block matrix of their
        points (one matrix product for all of them)."""
        rows = joint_placements[..., self.joints, 2, :]  # (..., B, 4): the z rows
        flat = rows.reshape(*rows.shape[:-2], 4 * len(self.bodies))
        return np.asarray(flat @ self._block - self._offsets, dtype=np.float64)

    def distances(self, joint_placements: FloatArray) -> FloorDistances:
        """Each body's height above the floor and its lowest point, with the joints at
        ``joint_placements`` (njoints, 4, 4) (one compiled pass: :func:`kernels.floor_lowest`;
        :meth:`distances_reference` is its NumPy twin)."""
        heights, lowest = self._lowest(joint_placements[None])
        placements = joint_placements[self.joints]
        point = placements[:, :3, :3] @ self._all_points[lowest[0]][:, :, None]
        return FloorDistances(heights[0], point[:, :, 0] + placements[:, :3, 3])

    def distances_batch(
        self, joint_placements: FloatArray, bodies: IntArray | None = None
    ) -> FloatArray:
        """Each body's height above the floor for a batch of configurations, shape (K, B) [m],
        the joints at ``joint_placements`` (K, njoints, 4, 4); ``bodies``: only those (their
        indices; shape (K, len(bodies)))."""
        return self._lowest(joint_placements, bodies)[0]

    def _lowest(
        self, joint_placements: FloatArray, bodies: IntArray | None = None
    ) -> tuple[FloatArray, IntArray]:
        if bodies is None:
            joints, starts, counts = self.joints, self._starts, self._counts
        else:
            joints, starts, counts = self.joints[bodies], self._starts[bodies], self._counts[bodies]
        return kernels.floor_lowest(
            np.ascontiguousarray(joint_placements, dtype=np.float64),
            np.ascontiguousarray(joints),
            np.ascontiguousarray(starts),
            np.ascontiguousarray(counts),
            self._all_points,
            self._offsets,
        )

    def distances_reference(self, joint_placements: FloatArray) -> FloorDistances:
        """:meth:`distances` in NumPy: every point's height by one matrix product."""
        heights = self._heights(joint_placements)
        distance = np.minimum.reduceat(heights, self._starts)
        # Each body's lowest point: the first point of its run at its minimum.
        at_minimum = heights == np.repeat(distance, self._counts)
        lowest = np.minimum.reduceat(
            np.where(at_minimum, self._index, len(self._index)), self._starts
        )
        placements = joint_placements[self.joints]
        point = placements[:, :3, :3] @ self._all_points[lowest][:, :, None]
        return FloorDistances(distance, point[:, :, 0] + placements[:, :3, 3])

    def distances_batch_reference(self, joint_placements: FloatArray) -> FloatArray:
        """:meth:`distances_batch` in NumPy."""
        return np.asarray(
            np.minimum.reduceat(self._heights(joint_placements), self._starts, axis=-1),
            dtype=np.float64,
        )

    def lowest_on_joint(self, joint: int, placement: FloatArray) -> tuple[float, str]:
        """The lowest height above the floor [m] of the bodies carried by ``joint`` when that
        joint's frame is at ``placement`` (4, 4) in the world, and that body (``(inf, "")``:
        none on it)."""
        best, name = math.inf, ""
        for k in np.flatnonzero(self.joints == joint):
            low = float(np.min(self._points[k] @ placement[2, :3])) + placement[2, 3]
            low -= self._shortfall[k] + self.height
            if low < best:
                best, name = low, self.bodies[int(k)]
        return best, name

    def rows(
        self, floor: FloorDistances, bodies: IntArray, joint_jacobian: FloatArray
    ) -> FloatArray:
        """Rate of change of the height of ``bodies``' lowest points per joint velocity, shape
        (K, 6) [m/rad], with ``joint_jacobian`` the world-frame joint Jacobian (Pinocchio's
        ``data.J``: the velocity of the point at the world origin, then the angular velocity,
        per joint): ``e_z^T (v + w x p)``, zero for the joints that do not move the body."""
        linear, angular = joint_jacobian[:3], joint_jacobian[3:]
        point = floor.point[bodies]
        # e_z . (w x p) = w_x p_y - w_y p_x
        rate = linear[2][None] + point[:, 1:2] * angular[0][None] - point[:, 0:1] * angular[1][None]
        columns = np.arange(joint_jacobian.shape[1])
        return np.where(columns[None] < self.joints[bodies][:, None], rate, 0.0)


def _support_points(piece: ConvexPiece) -> tuple[FloatArray, float]:
    """Points of a piece, in its own frame, whose lowest is the piece's lowest point whatever
    its pose, and by how much at most they fall short of it [m]."""
    shape = piece.shape
    if hasattr(shape, "points"):  # a convex hull: its vertices
        return np.asarray(shape.points(), dtype=np.float64).reshape(-1, 3), 0.0
    if hasattr(shape, "halfSide"):  # a box: its corners
        half = np.array(shape.halfSide, dtype=np.float64)
        return np.array(np.meshgrid(*([-1.0, 1.0],) * 3)).reshape(3, -1).T * half, 0.0
    if hasattr(shape, "halfLength") and hasattr(shape, "radius"):  # a cylinder on its z axis
        angles = np.linspace(0.0, 2.0 * math.pi, RIM_POINTS, endpoint=False)
        rim = np.column_stack(
            (shape.radius * np.cos(angles), shape.radius * np.sin(angles), np.zeros(RIM_POINTS))
        )
        ends = [rim + [0.0, 0.0, side * shape.halfLength] for side in (-1.0, 1.0)]
        # the rim between two samples dips at most r (1 - cos(pi / n)) below the lower one
        return np.vstack(ends), float(shape.radius * (1.0 - math.cos(math.pi / RIM_POINTS)))
    raise TypeError(f"no support points for a {type(shape).__name__}")
