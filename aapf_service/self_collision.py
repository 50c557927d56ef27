"""Self-collision of bodies two or three joints apart, on convex pieces of their meshes.

Spheres serve bodies far apart in the chain (``RobotModel.self_pairs``). Bodies two or three
joints apart sit too close for the spheres' air (the forearm and wrist 2 meshes are 1.4 cm
apart at home, less than the spheres add around them), yet they can meet: over random
configurations the UR5's meshes of such pairs touch in 4-9 % of them (the forearm folded onto
the shoulder, the wrist onto the forearm). So their meshes are cut into convex pieces: each
mesh's triangles are clustered (k-means on their centroids) and every cluster is replaced by the
convex hull of its vertices (qhull, through coal). A body's pieces contain every triangle of
its mesh, so the distance between two pieces (GJK, ``coal.distance``) is a lower bound of the
distance between the meshes, and equal to it wherever the nearest points lie on the mesh.

Every piece also has a bounding sphere. Pairs of pieces whose bounding spheres are farther
apart than the distance of interest are not measured: their bounding distance is a lower bound
too. The tool is one or two cylinders (its body and its fingers' envelope).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service import convex_distance, kernels
from aapf_service.collision_model import (
    BODY_CHAIN,
    LINK_BODIES,
    SELF_COLLISION_CHAIN_DISTANCE,
    TOOL_BODY,
    ToolParams,
    chain_distance,
    load_collision_geometry,
)
from aapf_service.errors import ModelError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

PIECE_SIZE = 0.05
"""Largest extent of a mesh piece before the mesh is cut further [m] (sets the piece count)."""
NEAREST_CHAIN_DISTANCE = 2
"""Bodies this far apart in the chain or more, and closer than
``SELF_COLLISION_CHAIN_DISTANCE``, are checked here (bodies one apart share a joint)."""


@dataclass(frozen=True, eq=False)
class ConvexPiece:
    """A convex body rigidly attached to one joint.

    Attributes:
        body: Body of the chain it belongs to.
        joint: Pinocchio index of the joint that carries it (0: the fixed base).
        shape: Its coal geometry, in its own frame.
        placement: Its frame in the joint's frame (4x4 homogeneous).
        center: Its bounding sphere's centre in the joint's frame [m].
        radius: Its bounding sphere's radius [m].
    """

    body: str
    joint: int
    shape: coal.ShapeBase
    placement: FloatArray
    center: FloatArray
    radius: float


def _hull(points: FloatArray) -> coal.ConvexBase:
    vector = coal.StdVec_Vec3s()
    for point in points:
        vector.append(np.asarray(point, dtype=np.float64))
    return coal.Convex.convexHull(vector, False, "Qt")


def mesh_pieces(vertices: FloatArray, triangles: IntArray, piece_size: float) -> list[FloatArray]:
    """Vertex sets whose convex hulls together contain every triangle of a mesh.

    Triangles are clustered by their centroids (k-means, seeded, k from the mesh's extent);
    each triangle's three vertices go to its cluster's set, so its hull contains the triangle.
    """
    centroids = vertices[triangles].mean(axis=1)
    extent = float(np.max(centroids.max(axis=0) - centroids.min(axis=0)))
    count = max(1, min(len(triangles), math.ceil(extent / piece_size)))
    rng = np.random.default_rng(0)
    centres = centroids[rng.choice(len(centroids), count, replace=False)]
    owner = np.zeros(len(centroids), dtype=np.int64)
    for _ in range(30):
        owner = np.argmin(((centroids[:, None] - centres[None]) ** 2).sum(axis=2), axis=1)
        for k in range(count):
            members = centroids[owner == k]
            if len(members):
                centres[k] = members.mean(axis=0)
    sets = []
    for k in range(count):
        used = np.unique(triangles[owner == k].ravel())
        if len(used):
            sets.append(vertices[used])
    return sets


def _piece(
    body: str, joint: int, shape: coal.ShapeBase, placement: pin.SE3, local: FloatArray
) -> ConvexPiece:
    """A piece whose points, in its own frame, span ``local`` (for its bounding sphere)."""
    in_joint = local @ placement.rotation.T + placement.translation
    center = (in_joint.max(axis=0) + in_joint.min(axis=0)) / 2.0
    radius = float(np.max(np.linalg.norm(in_joint - center, axis=1)))
    return ConvexPiece(body, joint, shape, placement.homogeneous.copy(), center, radius)


@functools.lru_cache(maxsize=4)
def link_pieces(urdf_path: str, package_dir: str, piece_size: float) -> tuple[ConvexPiece, ...]:
    """Convex pieces of every link's collision geometry (built once per process)."""
    model = pin.buildModelFromUrdf(urdf_path)
    geometry = load_collision_geometry(model, Path(urdf_path), Path(package_dir))
    link_body = dict(LINK_BODIES)
    joint_body = {
        int(model.frames[model.getFrameId(link)].parentJoint): body for link, body in LINK_BODIES
    }
    pieces: list[ConvexPiece] = []
    for item in geometry.geometryObjects:
        frame = model.frames[item.parentFrame].name
        body = link_body.get(frame, joint_body.get(int(item.parentJoint), ""))
        if not body:
            raise ModelError(item.name, "collision geometry on no known body")
        shape = item.geometry
        if hasattr(shape, "vertices"):
            vertices = np.array(shape.vertices(), dtype=np.float64)
            triangles = np.array(
                [[shape.tri_indices(i)[k] for k in range(3)] for i in range(shape.num_tris)],
                dtype=np.int64,
            )
            for points in mesh_pieces(vertices, triangles, piece_size):
                pieces.append(
                    _piece(body, int(item.parentJoint), _hull(points), item.placement, points)
                )
        elif hasattr(shape, "halfSide"):
            half = np.array(shape.halfSide, dtype=np.float64)
            corners = np.array(np.meshgrid(*([-1.0, 1.0],) * 3)).reshape(3, -1).T * half
            pieces.append(_piece(body, int(item.parentJoint), shape, item.placement, corners))
        else:
            raise ModelError(type(shape).__name__, "unsupported collision geometry")
    return tuple(pieces)


def tool_pieces(model: pin.Model, tool: ToolParams) -> tuple[ConvexPiece, ...]:
    """The tool as cylinders on tool0's z axis: its body, and its fingers' envelope."""
    tool0 = model.frames[model.getFrameId("tool0")]
    body_end = tool.length - tool.finger_length
    parts = []
    if body_end > 1e-9:
        parts.append((0.0, body_end, tool.radius))
    if tool.finger_length > 1e-9:
        parts.append((body_end, tool.length, tool.finger_radius))
    pieces = []
    for z0, z1, radius in parts:
        placement = tool0.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, (z0 + z1) / 2.0]))
        half = (z1 - z0) / 2.0
        ends = np.array([[0.0, 0.0, -half], [0.0, 0.0, half]])
        rim = np.array([[radius, 0.0, 0.0], [-radius, 0.0, 0.0]])
        local = np.vstack((ends[:, None] + rim[None]).reshape(-1, 3))
        shape = coal.Cylinder(radius, z1 - z0)
        pieces.append(_piece(TOOL_BODY, int(tool0.parentJoint), shape, placement, local))
    return tuple(pieces)


@dataclass(frozen=True, eq=False)
class NearDistances:
    """Distances of the near body pairs at one configuration [m] (negative: overlap).

    Attributes:
        distance: Per body pair, a lower bound of its meshes' distance, shape (B,).
        measured: Whether ``distance`` was measured by GJK (else a bounding-sphere bound).
        point_a: Nearest point on the pair's first body, world frame, shape (B, 3) [m].
        point_b: Nearest point on the second body, shape (B, 3) [m].
        normal: Unit vector from the second body to the first, shape (B, 3): the direction
            that separates them, also when they overlap (there ``point_a - point_b`` points the
            other way: each nearest point lies inside the other body).
    """

    distance: FloatArray
    measured: npt.NDArray[np.bool_]
    point_a: FloatArray
    point_b: FloatArray
    normal: FloatArray


def _shape_tables(
    pieces: tuple[ConvexPiece, ...],
) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    """The pieces' shapes as :mod:`aapf_service.convex_distance` reads them: kind per piece,
    vertex ranges, vertices (their frames) [m], and (radius, half length) of the cylinders."""
    kinds = np.zeros(len(pieces), dtype=np.int64)
    starts = np.zeros(len(pieces) + 1, dtype=np.int64)
    cylinders = np.zeros((len(pieces), 2))
    chunks: list[FloatArray] = []
    for k, piece in enumerate(pieces):
        shape = piece.shape
        if isinstance(shape, coal.Cylinder):
            kinds[k] = convex_distance.KIND_CYLINDER
            cylinders[k] = shape.radius, shape.halfLength
            points = np.zeros((0, 3))
        elif isinstance(shape, coal.Box):
            half = np.array(shape.halfSide, dtype=np.float64)
            points = np.array(np.meshgrid(*([-1.0, 1.0],) * 3)).reshape(3, -1).T * half
        elif hasattr(shape, "points"):
            points = np.array(shape.points(), dtype=np.float64).reshape(-1, 3)
        else:
            raise ModelError(type(shape).__name__, "no support function for this piece's shape")
        if shape.getSweptSphereRadius() != 0.0:
            raise ModelError(type(shape).__name__, "swept-sphere pieces are not supported")
        chunks.append(points)
        starts[k + 1] = starts[k] + len(points)
    vertices = np.ascontiguousarray(np.vstack(chunks), dtype=np.float64).reshape(-1, 3)
    return kinds, starts, vertices, cylinders


@dataclass(frozen=True, eq=False)
class _Screen:
    """The close piece pairs of one bounding-sphere screen (:meth:`NearPairs._screen`), nearest
    first.

    Attributes:
        piece_pairs: Their indices among all piece pairs (each one's coal functor and cache).
        first, second: Their pieces.
        owner: Their body pairs.
        gaps: Their bounding spheres' gaps [m].
        bounds: Per body pair, the bound of its piece pairs not listed [m].
        pieces: The pieces the listed pairs need, with their world ``rotations`` (C, 3, 3) and
            ``translations`` (C, 3) [m].
    """

    piece_pairs: IntArray
    first: IntArray
    second: IntArray
    owner: IntArray
    gaps: FloatArray
    bounds: FloatArray
    pieces: IntArray
    rotations: FloatArray
    translations: FloatArray


class NearPairs:
    """The body pairs two or three joints apart, measured on convex pieces of their meshes.

    Attributes:
        body_pairs: ``(first, second)`` body names, the first nearer the base.
        joints: Pinocchio joint carrying each pair's ``(first, second)`` body, shape (B, 2).
        levers: Bound of how far the second body's points move relative to the first per
            radian of each joint, shape (B, 6) [m/rad]: a motion ``dq`` changes pair ``k``'s
            distance by at most ``levers[k] @ |dq|``.
    """

    def __init__(self, model: pin.Model, pieces: tuple[ConvexPiece, ...]) -> None:
        self.pieces = pieces
        bodies = [piece.body for piece in pieces]
        piece_pairs = [
            (i, j)
            for i in range(len(pieces))
            for j in range(i + 1, len(pieces))
            if NEAREST_CHAIN_DISTANCE
            <= chain_distance(bodies[i], bodies[j])
            < SELF_COLLISION_CHAIN_DISTANCE
        ]
        ordered = sorted(
            {tuple(sorted((bodies[i], bodies[j]), key=BODY_CHAIN.index)) for i, j in piece_pairs},
            key=lambda pair: (BODY_CHAIN.index(pair[0]), BODY_CHAIN.index(pair[1])),
        )
        self.body_pairs: tuple[tuple[str, str], ...] = tuple(ordered)  # type: ignore[arg-type]
        index = {pair: k for k, pair in enumerate(self.body_pairs)}
        first, second, owner = [], [], []
        for i, j in piece_pairs:
            if BODY_CHAIN.index(bodies[i]) > BODY_CHAIN.index(bodies[j]):
                i, j = j, i
            first.append(i)
            second.append(j)
            owner.append(index[(bodies[i], bodies[j])])
        self._first = np.array(first, dtype=np.int64)
        self._second = np.array(second, dtype=np.int64)
        self._owner = np.array(owner, dtype=np.int64)
        self._piece_joint = np.array([p.joint for p in pieces], dtype=np.int64)
        self._piece_center = np.array([p.center for p in pieces], dtype=np.float64).reshape(-1, 3)
        self._piece_radius = np.array([p.radius for p in pieces], dtype=np.float64)
        self._piece_placement = np.array([p.placement for p in pieces], dtype=np.float64)
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()
        self._transforms = [coal.Transform3s() for _ in pieces]
        """Each piece's placement in the world, rewritten by every :meth:`measure`."""
        self._all = np.arange(len(self._first))
        self._subsets: dict[tuple[int, ...], IntArray] = {}
        self._functors = [
            coal.ComputeDistance(pieces[i].shape, pieces[j].shape)
            for i, j in zip(self._first, self._second, strict=True)
        ]
        self._kinds, self._starts, self._vertices, self._cylinders = _shape_tables(pieces)
        """The pieces' shapes for the compiled GJK (:mod:`aapf_service.convex_distance`)."""
        self._simplices = np.zeros((len(self._first), 4, 6))
        self._simplex_sizes = np.zeros((len(self._first), 1), dtype=np.int64)
        """Each piece pair's last GJK simplex (its points on both pieces, in their frames, and
        how many), where its next GJK starts."""
        joint_of = {p.body: p.joint for p in pieces}
        self.joints = np.array(
            [(joint_of[a], joint_of[b]) for a, b in self.body_pairs], dtype=np.int64
        ).reshape(-1, 2)
        self.levers = self._levers(model, pieces)
        # Every body's bounding sphere in its joint's frame (for motion bounds).
        body_center: dict[str, FloatArray] = {}
        body_radius: dict[str, float] = {}
        for body in {p.body for p in pieces}:
            own = [p for p in pieces if p.body == body]
            lows = np.min([p.center - p.radius for p in own], axis=0)
            highs = np.max([p.center + p.radius for p in own], axis=0)
            centre = (lows + highs) / 2.0
            body_center[body] = centre
            body_radius[body] = max(
                float(np.linalg.norm(p.center - centre)) + p.radius for p in own
            )
        self._second_center = np.array(
            [body_center[b] for _, b in self.body_pairs], dtype=np.float64
        ).reshape(-1, 3)
        self._second_radius = np.array([body_radius[b] for _, b in self.body_pairs])

    def __len__(self) -> int:
        return len(self.body_pairs)

    def _levers(self, model: pin.Model, pieces: tuple[ConvexPiece, ...]) -> FloatArray:
        step = [float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(7)]
        reach: dict[str, float] = {}
        for piece in pieces:
            reach[piece.body] = max(
                reach.get(piece.body, 0.0), float(np.linalg.norm(piece.center)) + piece.radius
            )
        levers = np.zeros((len(self.body_pairs), model.nv))
        for k, ((_, second), (joint_a, joint_b)) in enumerate(
            zip(self.body_pairs, self.joints, strict=True)
        ):
            # In the first body's frame only the joints after it move the second body; a
            # point of it lies within the chain's lengths plus its reach of each joint's axis.
            for column in range(int(joint_a), int(joint_b)):
                levers[k, column] = sum(step[column + 2 : int(joint_b) + 1]) + reach[second]
        return levers

    def motion_bound(
        self, reference: FloatArray, joint_placements: FloatArray, pairs: IntArray
    ) -> FloatArray:
        """How far any point of each pair's second body moved relative to its first body,
        from the joints at ``reference`` (njoints, 4, 4) to each of ``joint_placements``
        (K, njoints, 4, 4), shape (K, P) [m]; a pair's distance changed by at most that.
        With A references (A, njoints, 4, 4): shape (A, K, P).

        With the second body's pose in the first's frame ``(R, t)`` and its bounding sphere
        ``(c, r)``: a point moves by at most ``|R c + t - (R0 c + t0)| + r |R - R0|``, and
        ``|R - R0| = 2 sin(theta / 2) = sqrt(3 - trace(R0^T R))`` for the rotation between.
        Compiled (:func:`aapf_service.kernels.motion_bounds`); :meth:`motion_bound_reference`
        is its NumPy twin.
        """
        single = reference.ndim == 3
        references = reference[None] if single else reference
        bound = kernels.motion_bounds(
            np.ascontiguousarray(references),
            np.ascontiguousarray(joint_placements),
            self.joints[pairs, 0],
            self.joints[pairs, 1],
            self._second_center[pairs],
            self._second_radius[pairs],
        )
        return np.asarray(bound[0] if single else bound)

    def coverage(
        self,
        references: FloatArray,
        known: FloatArray,
        joint_placements: FloatArray,
        pairs: IntArray,
        allowed: FloatArray,
    ) -> npt.NDArray[np.bool_]:
        """Whether the distances ``known`` (A, len(pairs)) [m] measured at ``references``
        (A, njoints, 4, 4) vouch that each of ``pairs`` keeps ``allowed`` (len(pairs),) [m] at
        each of ``joint_placements`` (K, njoints, 4, 4): shape (K, len(pairs)), true where some
        measurement minus its :meth:`motion_bound` is at least ``allowed``. Compiled
        (:func:`aapf_service.kernels.anchor_coverage`); :meth:`coverage_reference` is its
        NumPy twin."""
        return np.asarray(
            kernels.anchor_coverage(
                np.ascontiguousarray(references),
                np.ascontiguousarray(known, dtype=np.float64),
                np.ascontiguousarray(joint_placements),
                self.joints[pairs, 0],
                self.joints[pairs, 1],
                self._second_center[pairs],
                self._second_radius[pairs],
                np.ascontiguousarray(allowed, dtype=np.float64),
            )
        )

    def coverage_reference(
        self,
        references: FloatArray,
        known: FloatArray,
        joint_placements: FloatArray,
        pairs: IntArray,
        allowed: FloatArray,
    ) -> npt.NDArray[np.bool_]:
        """:meth:`coverage` in NumPy."""
        bound = self.motion_bound(references, joint_placements, pairs)
        return np.asarray(np.any(known[:, None, :] - bound >= allowed[None, None, :], axis=0))

    def motion_bound_reference(
        self, reference: FloatArray, joint_placements: FloatArray, pairs: IntArray
    ) -> FloatArray:
        """:meth:`motion_bound` in NumPy (the reference the tests compare with)."""
        single = reference.ndim == 3
        if len(pairs) == 0:
            shape = (
                joint_placements.shape[:1] if single else (len(reference), len(joint_placements))
            )
            return np.zeros((*shape, 0))
        first, second = self.joints[pairs, 0], self.joints[pairs, 1]
        centre, radius = self._second_center[pairs], self._second_radius[pairs]

        def relative(placements: FloatArray) -> tuple[FloatArray, FloatArray]:
            pose_a, pose_b = placements[..., first, :, :], placements[..., second, :, :]
            rotation_a, rotation_b = pose_a[..., :3, :3], pose_b[..., :3, :3]
            # (stacked 3x3 products: matmul is several times faster than einsum here)
            offset = (
                (rotation_b @ centre[..., None])[..., 0] + pose_b[..., :3, 3] - pose_a[..., :3, 3]
            )
            transposed_a = np.swapaxes(rotation_a, -1, -2)
            rotation = transposed_a @ rotation_b
            moved = (transposed_a @ offset[..., None])[..., 0]
            return rotation, moved

        rotation_0, centre_0 = relative(reference[None] if single else reference)
        rotation, moved = relative(joint_placements)
        # trace(R0^T R) = sum of the elementwise product, per pair: (P, A, 9) @ (P, 9, K)
        pairs_count = len(pairs)
        flat_0 = rotation_0.reshape(-1, pairs_count, 9).transpose(1, 0, 2)
        flat = rotation.reshape(-1, pairs_count, 9).transpose(1, 2, 0)
        trace = (flat_0 @ flat).transpose(1, 2, 0)
        turn = np.sqrt(np.maximum(3.0 - trace, 0.0))
        bound = np.linalg.norm(moved[None] - centre_0[:, None], axis=3) + radius * turn
        return np.asarray(bound[0] if single else bound, dtype=np.float64)

    def _subset(self, only: IntArray | None) -> IntArray:
        """The piece pairs of the body pairs ``only`` (all: ``None``)."""
        if only is None:
            return self._all
        key = tuple(int(k) for k in only)
        if key not in self._subsets:
            self._subsets[key] = np.flatnonzero(np.isin(self._owner, only))
        return self._subsets[key]

    def screen_reference(
        self, joint_placements: FloatArray, cutoff: float, only: IntArray | None = None
    ) -> tuple[FloatArray, IntArray, FloatArray, IntArray, FloatArray, FloatArray]:
        """:func:`aapf_service.kernels.piece_screen` in NumPy (the reference the tests compare
        with), on the piece pairs of the body pairs ``only``."""
        index = self._subset(only)
        first, second, owner = self._first[index], self._second[index], self._owner[index]
        rotations = joint_placements[self._piece_joint, :3, :3]
        translations = joint_placements[self._piece_joint, :3, 3]
        centres = (rotations @ self._piece_center[..., None])[..., 0] + translations
        gaps = (
            np.linalg.norm(centres[first] - centres[second], axis=1)
            - self._piece_radius[first]
            - self._piece_radius[second]
        )
        distance = np.full(len(self.body_pairs), math.inf)
        far = gaps >= cutoff
        np.minimum.at(distance, owner[far], gaps[far])
        close = np.flatnonzero(~far)
        close = close[np.argsort(gaps[close], kind="stable")]
        pieces = np.unique(np.concatenate((first[close], second[close])))
        placed = joint_placements[self._piece_joint[pieces]] @ self._piece_placement[pieces]
        return distance, close, gaps[close], pieces, placed[:, :3, :3], placed[:, :3, 3]

    def measure(
        self, joint_placements: FloatArray, cutoff: float, only: IntArray | None = None
    ) -> NearDistances:
        """The pairs' distances with the joints at ``joint_placements`` (njoints, 4, 4).

        Piece pairs whose bounding spheres are within ``cutoff`` [m] are measured by GJK; the
        others count with their bounding-sphere distance. ``only``: body pairs to measure
        (the others are ``inf``).

        The pieces apart are measured by the compiled GJK
        (:func:`aapf_service.convex_distance.pair_distances`, one pass over every close piece
        pair); a body pair with a piece pair that overlaps (a penetration depth) is measured
        again with coal, as :meth:`measure_reference` measures every pair.
        """
        screen = self._screen(joint_placements, cutoff, only)
        row_of = np.full(len(self.pieces), -1, dtype=np.int64)
        row_of[screen.pieces] = np.arange(len(screen.pieces))
        distance, measured, point_a, point_b, normal, needs_depth = convex_distance.pair_distances(
            screen.first,
            screen.second,
            screen.owner,
            screen.piece_pairs,
            screen.gaps,
            screen.bounds,
            row_of,
            screen.rotations,
            screen.translations,
            self._kinds,
            self._starts,
            self._vertices,
            self._cylinders,
            convex_distance.TOLERANCE,
            self._simplices,
            self._simplex_sizes,
        )
        if needs_depth.any():
            depth = self._measure_with_coal(screen, needs_depth[screen.owner])
            for field, value in (
                (distance, depth.distance),
                (measured, depth.measured),
                (point_a, depth.point_a),
                (point_b, depth.point_b),
                (normal, depth.normal),
            ):
                field[needs_depth] = value[needs_depth]
        return NearDistances(distance, measured, point_a, point_b, normal)

    def measure_reference(
        self, joint_placements: FloatArray, cutoff: float, only: IntArray | None = None
    ) -> NearDistances:
        """:meth:`measure` with coal's GJK and EPA on every close piece pair (the reference
        the tests compare with)."""
        return self._measure_with_coal(self._screen(joint_placements, cutoff, only))

    def _screen(
        self, joint_placements: FloatArray, cutoff: float, only: IntArray | None
    ) -> _Screen:
        """The bounding-sphere screen (:func:`kernels.piece_screen`) of the body pairs
        ``only`` (all: ``None``)."""
        index = self._subset(only)
        first, second, owner = self._first[index], self._second[index], self._owner[index]
        bounds, close, gaps, pieces, rotations, translations = kernels.piece_screen(
            joint_placements,
            self._piece_joint,
            self._piece_center,
            self._piece_radius,
            self._piece_placement,
            first,
            second,
            owner,
            cutoff,
            len(self.body_pairs),
        )
        return _Screen(
            index[close],
            first[close],
            second[close],
            owner[close],
            gaps,
            bounds,
            pieces,
            rotations,
            translations,
        )

    def _measure_with_coal(
        self, screen: _Screen, keep: npt.NDArray[np.bool_] | None = None
    ) -> NearDistances:
        """Branch and bound over the screen's close piece pairs (nearest bounding gap first)
        with coal, each through its reused functor (``keep``: only those piece pairs)."""
        picked = np.ones(len(screen.gaps), dtype=bool) if keep is None else keep
        count = len(self.body_pairs)
        measured = np.zeros(count, dtype=bool)
        point_a = np.zeros((count, 3))
        point_b = np.zeros((count, 3))
        normal = np.zeros((count, 3))
        for row, piece in enumerate(screen.pieces.tolist()):
            self._transforms[piece].setTransform(screen.rotations[row], screen.translations[row])
        # The loop works on Python lists: numpy scalars cost more than the GJK calls do.
        best = screen.bounds.tolist()
        nearest: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        result, request, transforms = self._result, self._request, self._transforms
        for i, j, pair, gap, functor in zip(
            screen.first[picked].tolist(),
            screen.second[picked].tolist(),
            screen.owner[picked].tolist(),
            screen.gaps[picked].tolist(),
            screen.piece_pairs[picked].tolist(),
            strict=True,
        ):
            if gap >= best[pair]:
                continue
            result.clear()
            d = self._functors[functor](transforms[i], transforms[j], request, result)
            if d < best[pair]:
                best[pair] = d
                # coal's normal points from the first shape to the second, overlapping or not
                nearest[pair] = (
                    result.getNearestPoint1(),
                    result.getNearestPoint2(),
                    np.array(result.normal),
                )
        distance = np.array(best)
        if nearest:
            rows = np.fromiter(nearest, dtype=np.int64, count=len(nearest))
            measured[rows] = True
            points = np.array(list(nearest.values()))
            point_a[rows], point_b[rows] = points[:, 0], points[:, 1]
            towards_second = points[:, 2]
            lengths = np.linalg.norm(towards_second, axis=1)
            normal[rows] = -towards_second / np.maximum(lengths, 1e-12)[:, None]
        return NearDistances(distance, measured, point_a, point_b, normal)

    def rows(self, near: NearDistances, pairs: IntArray, joint_jacobian: FloatArray) -> FloatArray:
        """Rate of change of the distance of ``pairs`` per joint velocity, shape (K, 6)
        [m/rad]: ``n^T (v_a - v_b)`` at the nearest points, with ``joint_jacobian`` the
        world-frame joint Jacobian (Pinocchio's ``data.J``: the velocity of the point at the
        world origin, then the angular velocity, per joint)."""
        linear, angular = joint_jacobian[:3], joint_jacobian[3:]
        columns = np.arange(joint_jacobian.shape[1])
        normal = near.normal[pairs]

        def moved(points: FloatArray, joints: IntArray) -> FloatArray:
            """n^T (v + w x p) per joint column, zero for the joints that do not move p."""
            # n . (w x p) = w . (p x n)
            lever = np.cross(points, normal)
            per_joint = normal @ linear + lever @ angular
            return np.where(columns[None] < joints[:, None], per_joint, 0.0)

        out = moved(near.point_a[pairs], self.joints[pairs, 0])
        out -= moved(near.point_b[pairs], self.joints[pairs, 1])
        return out


@functools.lru_cache(maxsize=8)
def near_pairs_for(
    urdf_path: str, package_dir: str, tool: ToolParams, piece_size: float = PIECE_SIZE
) -> NearPairs:
    """The near pairs of a URDF with a tool (built once per process and tool, about 1.5 s)."""
    model = pin.buildModelFromUrdf(urdf_path)
    pieces = link_pieces(urdf_path, package_dir, piece_size) + tool_pieces(model, tool)
    return NearPairs(model, pieces)
