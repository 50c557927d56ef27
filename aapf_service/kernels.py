"""Compiled kernels for the tick's batched geometry (numba), each the twin of a NumPy reference;
and one for the model's sphere fit at start-up.

The shield checks every candidate command's stop tick by tick: forward kinematics of the stop's
K sampled configurations, the control spheres placed there, the pair depths along it and the
near body pairs' motion bounds. In NumPy each of those is tens of small array operations whose
per-call cost, not their arithmetic, made up most of the tick (``docs/performance.md``). Here
each is one compiled loop. The NumPy forms stay where they were (``RobotModel``,
``NearPairs.motion_bound``, ``StopShield``) as the references the tests compare these against.

Each kernel is compiled for one declared signature when this module is imported, never inside
a tick (an argument of another dtype or dimension is a ``TypeError``, not a new compilation),
and cached on disk next to this module (``cache=True``): the first import on a machine compiles
for a few seconds, later ones load the cache (about 0.3 s here, plus numba's own import).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@njit(
    "f8[:, :, :, ::1](f8[:, ::1], i8[::1], f8[:, :, ::1], f8[:, ::1], i8[::1])",
    cache=True,
    nogil=True,
)
def chain_placements(
    qs: FloatArray,
    parents: IntArray,
    joint_rotations: FloatArray,
    joint_translations: FloatArray,
    axes: IntArray,
) -> FloatArray:
    """Every joint's placement in the world at K configurations of a chain of revolute joints,
    shape (K, njoints, 4, 4), homogeneous (what Pinocchio's ``data.oMi`` holds; joint 0 is the
    universe).

    ``qs`` (K, nq) [rad]; ``parents`` (njoints,); ``joint_rotations`` (njoints, 3, 3) and
    ``joint_translations`` (njoints, 3) [m]: each joint's placement in its parent's frame;
    ``axes`` (njoints - 1,): 0, 1, 2 for a revolute joint about x, y, z.
    """
    count, joints = qs.shape[0], parents.shape[0]
    out = np.zeros((count, joints, 4, 4))
    local = np.empty((3, 3))
    for k in range(count):
        for r in range(4):
            out[k, 0, r, r] = 1.0
        for i in range(1, joints):
            a = axes[i - 1]
            b, d = (a + 1) % 3, (a + 2) % 3
            c, s = math.cos(qs[k, i - 1]), math.sin(qs[k, i - 1])
            # the joint's placement times its rotation about its axis: columns b and d turn
            for r in range(3):
                local[r, a] = joint_rotations[i, r, a]
                local[r, b] = c * joint_rotations[i, r, b] + s * joint_rotations[i, r, d]
                local[r, d] = c * joint_rotations[i, r, d] - s * joint_rotations[i, r, b]
            p = parents[i]
            for r in range(3):
                translation = out[k, p, r, 3]
                for m in range(3):
                    translation += out[k, p, r, m] * joint_translations[i, m]
                    value = 0.0
                    for n in range(3):
                        value += out[k, p, r, n] * local[n, m]
                    out[k, i, r, m] = value
                out[k, i, r, 3] = translation
            out[k, i, 3, 3] = 1.0
    return out


@njit("f8[:, :, ::1](f8[:, :, :, :], i8[::1], f8[:, ::1])", cache=True, nogil=True)
def points_at(
    placements: FloatArray, point_joints: IntArray, point_local: FloatArray
) -> FloatArray:
    """Points fixed in joint frames, placed by ``placements`` (K, njoints, 4, 4): shape (K, N, 3)
    [m], point ``n`` at ``point_local[n]`` in joint ``point_joints[n]``'s frame."""
    count, points = placements.shape[0], point_joints.shape[0]
    out = np.empty((count, points, 3))
    for k in range(count):
        for n in range(points):
            j = point_joints[n]
            for r in range(3):
                value = placements[k, j, r, 3]
                for m in range(3):
                    value += placements[k, j, r, m] * point_local[n, m]
                out[k, n, r] = value
    return out


@njit("f8[:, ::1](f8[:, :], f8[:], f8[:, :], f8[:])", cache=True, nogil=True)
def surface_distances(
    points: FloatArray, point_radii: FloatArray, centers: FloatArray, radii: FloatArray
) -> FloatArray:
    """Surface distances of every (point, obstacle) pair, shape (N, M) [m]: centre distance
    minus both radii, for ``points`` (N, 3) of ``point_radii`` and ``centers`` (M, 3) of
    ``radii``."""
    count, obstacles = points.shape[0], centers.shape[0]
    out = np.empty((count, obstacles))
    for n in range(count):
        x, y, z, own = points[n, 0], points[n, 1], points[n, 2], point_radii[n]
        for m in range(obstacles):
            dx, dy, dz = x - centers[m, 0], y - centers[m, 1], z - centers[m, 2]
            out[n, m] = math.sqrt(dx * dx + dy * dy + dz * dz) - own - radii[m]
    return out


@njit(
    "Tuple((f8[:, ::1], f8, f8, i8, i8))(f8[:, :], f8[:], f8[:, :], f8[:], f8[:], f8[:], "
    "b1[:], b1[:], f8[:, :], f8, f8, f8)",
    cache=True,
    nogil=True,
)
def repulsion(
    points: FloatArray,
    point_radii: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    influences: FloatArray,
    gains: FloatArray,
    point_adaptive: npt.NDArray[np.bool_],
    obstacle_adaptive: npt.NDArray[np.bool_],
    point_goals: FloatArray,
    exponent: float,
    length_scale: float,
    min_distance: float,
) -> tuple[FloatArray, float, float, int, int]:
    """The repulsive field on every control sphere from every obstacle, in one pass over the
    pairs: ``(forces (N, 3) [N], total potential [J], clearance [m], n, m)``, with ``(n, m)``
    the closest (sphere, obstacle) pair (the first of a tie, row by row) and ``clearance`` its
    surface distance.

    A pair inside its obstacle's influence contributes classic APF
    (:func:`aapf_service.fields.classic_repulsion`), or AAPF
    (:func:`aapf_service.fields.adaptive_repulsion`) where both ``point_adaptive[n]`` and
    ``obstacle_adaptive[m]`` hold, toward ``point_goals[n]``; a sphere centred on an obstacle's
    centre is pushed along +z. :meth:`aapf_service.field_terms.FieldTerms.repulsion_reference`
    is the NumPy form."""
    count, obstacles = points.shape[0], centers.shape[0]
    forces = np.zeros((count, 3))
    potential, clearance, closest_n, closest_m = 0.0, np.inf, -1, -1
    for n in range(count):
        x, y, z, own = points[n, 0], points[n, 1], points[n, 2], point_radii[n]
        adaptive_point = point_adaptive[n]
        goal_distance, gx, gy, gz = 0.0, 0.0, 0.0, 0.0
        if adaptive_point:
            gx, gy, gz = point_goals[n, 0] - x, point_goals[n, 1] - y, point_goals[n, 2] - z
            goal_distance = math.sqrt(gx * gx + gy * gy + gz * gz)
            if goal_distance > 1e-12:
                gx, gy, gz = gx / goal_distance, gy / goal_distance, gz / goal_distance
            else:
                gx, gy, gz = 0.0, 0.0, 0.0
        for m in range(obstacles):
            dx, dy, dz = x - centers[m, 0], y - centers[m, 1], z - centers[m, 2]
            norm = math.sqrt(dx * dx + dy * dy + dz * dz)
            distance = norm - own - radii[m]
            if distance < clearance:
                clearance, closest_n, closest_m = distance, n, m
            influence = influences[m]
            if distance > influence:
                continue
            if norm > 1e-12:
                ux, uy, uz = dx / norm, dy / norm, dz / norm
            else:
                ux, uy, uz = 0.0, 0.0, 1.0
            rho = max(distance, min_distance)
            excess = 1.0 / rho - 1.0 / influence
            gain = gains[m]
            if adaptive_point and obstacle_adaptive[m]:
                scaled = goal_distance / length_scale
                power = scaled**exponent
                weight = power / (1.0 + power)
                if exponent == 1.0:
                    below = 1.0
                elif scaled > 0.0:
                    below = scaled ** (exponent - 1.0)
                else:
                    below = 0.0
                slope = exponent * below / (length_scale * (1.0 + power) ** 2)
                potential += 0.5 * gain * excess * excess * weight
                away = gain * excess / (rho * rho) * weight
                toward = 0.5 * gain * excess * excess * slope
                forces[n, 0] += away * ux + toward * gx
                forces[n, 1] += away * uy + toward * gy
                forces[n, 2] += away * uz + toward * gz
            else:
                potential += 0.5 * gain * excess * excess
                magnitude = gain * excess / (rho * rho)
                forces[n, 0] += magnitude * ux
                forces[n, 1] += magnitude * uy
                forces[n, 2] += magnitude * uz
    return forces, potential, clearance, closest_n, closest_m


@njit("Tuple((i8[::1], f8[::1]))(f8[:, ::1], f8[:, ::1])", cache=True, nogil=True)
def nearest_centers(points: FloatArray, centers: FloatArray) -> tuple[IntArray, FloatArray]:
    """Each of ``points`` (N, 3) with the nearest of ``centers`` (K, 3) and its distance [m]:
    ``(owner (N,), distance (N,))``, the first centre on a tie (NumPy's ``argmin``). The sphere
    fit's assignment step (:func:`aapf_service.collision_model.fit_spheres`), run once per model
    at start-up: in NumPy the (N, K, 3) offsets made it most of a planner's start."""
    count, candidates = points.shape[0], centers.shape[0]
    owner = np.zeros(count, dtype=np.int64)
    distance = np.empty(count)
    for n in range(count):
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        best, at = np.inf, 0
        for k in range(candidates):
            dx, dy, dz = x - centers[k, 0], y - centers[k, 1], z - centers[k, 2]
            squared = dx * dx + dy * dy + dz * dz
            if squared < best:
                best, at = squared, k
        owner[n] = at
        distance[n] = math.sqrt(best)
    return owner, distance


@njit("f8[::1](f8[:, :], f8[:], f8[:, :], f8[:])", cache=True, nogil=True)
def nearest_gaps(
    centers: FloatArray, radii: FloatArray, points: FloatArray, point_radii: FloatArray
) -> FloatArray:
    """Each obstacle's smallest surface distance to any of the spheres, shape (M,) [m]: the
    column minima of :func:`surface_distances`, without the matrix (obstacles ``centers``
    (M, 3) of ``radii``, spheres ``points`` (N, 3) of ``point_radii``)."""
    obstacles, count = centers.shape[0], points.shape[0]
    out = np.empty(obstacles)
    for m in range(obstacles):
        x, y, z = centers[m, 0], centers[m, 1], centers[m, 2]
        best = np.inf
        for n in range(count):
            dx, dy, dz = x - points[n, 0], y - points[n, 1], z - points[n, 2]
            gap = math.sqrt(dx * dx + dy * dy + dz * dz) - point_radii[n]
            if gap < best:
                best = gap
        out[m] = best - radii[m]
    return out


@njit("i8[::1](f8[:, :], f8[:], f8[::1], f8, f8[:, :], f8[:, :], f8[:])", cache=True, nogil=True)
def within_reach_indices(
    centers: FloatArray,
    radii: FloatArray,
    reach_each: FloatArray,
    reach: float,
    velocities: FloatArray,
    points: FloatArray,
    point_radii: FloatArray,
) -> IntArray:
    """Indices, in order, of the obstacles whose surface is within ``reach + reach_each[m]``
    [m] of any sphere's (the test ``nearest_gaps(...) <= reach + reach_each`` without computing
    every gap), and of every obstacle with a velocity (M, 3) [m/s] other than zero. An
    obstacle outside the spheres' bounding box grown by its reach and radius is out at once
    (most of a camera's cloud); the others compare squared centre distances and stop at the
    first sphere in reach."""
    obstacles, count = centers.shape[0], points.shape[0]
    out = np.empty(obstacles, dtype=np.int64)
    kept = 0
    low = np.full(3, np.inf)
    high = np.full(3, -np.inf)
    for n in range(count):
        for d in range(3):
            low[d] = min(low[d], points[n, d] - point_radii[n])
            high[d] = max(high[d], points[n, d] + point_radii[n])
    for m in range(obstacles):
        if velocities[m, 0] != 0.0 or velocities[m, 1] != 0.0 or velocities[m, 2] != 0.0:
            out[kept] = m
            kept += 1
            continue
        grow = reach + reach_each[m] + radii[m]
        x, y, z = centers[m, 0], centers[m, 1], centers[m, 2]
        if (
            x < low[0] - grow
            or x > high[0] + grow
            or y < low[1] - grow
            or y > high[1] + grow
            or z < low[2] - grow
            or z > high[2] + grow
        ):
            continue
        for n in range(count):
            limit = grow + point_radii[n]
            if limit < 0.0:
                continue
            dx, dy, dz = x - points[n, 0], y - points[n, 1], z - points[n, 2]
            if dx * dx + dy * dy + dz * dz <= limit * limit:
                out[kept] = m
                kept += 1
                break
    return out[:kept]


JERK_PROFILE_COLUMNS = 48
"""One joint's row of a Ruckig profile for :func:`jerk_profile_positions`: its seven phases'
durations [s] (columns 0-6); the position, velocity and acceleration at each phase's start and
at the end (7-14, 15-22, 23-30); each phase's jerk (31-37); the brake pre-trajectory's duration
(38; 0: none), its first phase's duration (39) and its two phases' start positions, velocities,
accelerations and jerks (40-41, 42-43, 44-45, 46-47)."""


@njit("f8[:, ::1](f8[::1], f8[:, ::1], f8)", cache=True, nogil=True)
def jerk_profile_positions(times: FloatArray, rows: FloatArray, duration: float) -> FloatArray:
    """Each joint's position [rad] at ``times`` (K,) [s] of a one-section Ruckig trajectory
    given as one row a joint (``rows`` (D, :data:`JERK_PROFILE_COLUMNS`)), computed as
    ``Trajectory.at_time`` computes it (the same operations in the same order, so the same
    numbers): shape (K, D). From the trajectory's end (``duration`` [s]) on, the state is
    integrated at constant acceleration."""
    count, joints = times.shape[0], rows.shape[0]
    out = np.empty((count, joints))
    ends = np.empty(7)
    for d in range(joints):
        total = 0.0
        for i in range(7):
            total += rows[d, i]
            ends[i] = total
        brake, brake_first = rows[d, 38], rows[d, 39]
        for k in range(count):
            t = times[k]
            if t >= duration:
                t -= brake + ends[6]
                p0, v0, a0 = rows[d, 14], rows[d, 22], rows[d, 30]
                out[k, d] = p0 + t * (v0 + t * (a0 / 2))  # jerk 0
                continue
            if brake > 0.0 and t < brake:
                i = 0 if t < brake_first else 1
                if i > 0:
                    t -= brake_first
                p0, v0, a0, j0 = rows[d, 40 + i], rows[d, 42 + i], rows[d, 44 + i], rows[d, 46 + i]
            else:
                if brake > 0.0:
                    t -= brake
                j0 = 0.0
                if t >= ends[6]:
                    t -= ends[6]
                    i = 7
                else:
                    i = 0
                    while ends[i] <= t:  # the first phase ending after t (upper_bound)
                        i += 1
                    if i > 0:
                        t -= ends[i - 1]
                    j0 = rows[d, 31 + i]
                p0, v0, a0 = rows[d, 7 + i], rows[d, 15 + i], rows[d, 23 + i]
            out[k, d] = p0 + t * (v0 + t * (a0 / 2 + t * j0 / 6))
    return out


@njit("f8[::1](f8[:, :, :], f8[:, :])", cache=True, nogil=True)
def largest_displacements(positions: FloatArray, start: FloatArray) -> FloatArray:
    """Each point's largest distance from ``start`` (N, 3) over ``positions`` (K, N, 3) [m]."""
    count, points = positions.shape[0], positions.shape[1]
    out = np.zeros(points)
    for k in range(count):
        for n in range(points):
            dx = positions[k, n, 0] - start[n, 0]
            dy = positions[k, n, 1] - start[n, 1]
            dz = positions[k, n, 2] - start[n, 2]
            distance = math.sqrt(dx * dx + dy * dy + dz * dz)
            if distance > out[n]:
                out[n] = distance
    return out


@njit("f8[::1](f8[:, ::1], f8[::1])", cache=True, nogil=True)
def excursions(samples: FloatArray, origin: FloatArray) -> FloatArray:
    """Each joint's largest distance from ``origin`` (6,) over ``samples`` (K, 6) [rad]."""
    count, joints = samples.shape
    out = np.zeros(joints)
    for k in range(count):
        for j in range(joints):
            distance = abs(samples[k, j] - origin[j])
            if distance > out[j]:
                out[j] = distance
    return out


@njit(
    "Tuple((i8[::1], i8[::1]))(f8[::1], f8[:, ::1], f8[::1], i8[::1], i8[::1])",
    cache=True,
    nogil=True,
)
def doubtful_pairs(
    reach: FloatArray,
    obstacle_slack: FloatArray,
    self_slack: FloatArray,
    first: IntArray,
    second: IntArray,
) -> tuple[IntArray, IntArray]:
    """The pairs whose margin a motion could close: obstacle pairs ``(n, m)`` with
    ``obstacle_slack[n, m] < reach[n]``, as flat indices ``n * M + m`` in increasing order,
    and self pairs ``q`` with ``self_slack[q] < reach[first[q]] + reach[second[q]]`` [m]
    (``reach``: how far each sphere can move, control spheres first)."""
    rows, columns = obstacle_slack.shape
    count = 0
    for n in range(rows):
        for m in range(columns):
            if obstacle_slack[n, m] - reach[n] < 0.0:
                count += 1
    obstacle = np.empty(count, dtype=np.int64)
    count = 0
    for n in range(rows):
        for m in range(columns):
            if obstacle_slack[n, m] - reach[n] < 0.0:
                obstacle[count] = n * columns + m
                count += 1
    pairs = self_slack.shape[0]
    count = 0
    for q in range(pairs):
        if self_slack[q] - reach[first[q]] - reach[second[q]] < 0.0:
            count += 1
    own = np.empty(count, dtype=np.int64)
    count = 0
    for q in range(pairs):
        if self_slack[q] - reach[first[q]] - reach[second[q]] < 0.0:
            own[count] = q
            count += 1
    return obstacle, own


@njit(
    "f8(f8[:, :, :], i8[::1], f8[:, :, :], i8[::1], f8[::1], f8[::1], f8[::1])",
    cache=True,
    nogil=True,
)
def deepest_incursion(
    positions: FloatArray,
    first: IntArray,
    second_centres: FloatArray,
    second: IntArray,
    first_radii: FloatArray,
    second_radii: FloatArray,
    allowed: FloatArray,
) -> float:
    """Deepest incursion of sphere pairs over K ticks [m]: ``max_k,q allowed[q] - gap_kq``.

    Pair ``q`` is sphere ``first[q]`` of ``positions`` (K, N, 3) and sphere ``second[q]`` of
    ``second_centres``: (K, S, 3) when the second spheres move too, (1, S, 3) when they stand
    still (obstacles). ``gap`` is the centre distance minus both radii; ``allowed[q]`` the
    smallest gap that keeps the pair clear. ``-inf`` for no pairs.
    """
    count, pairs = positions.shape[0], first.shape[0]
    moving = second_centres.shape[0] > 1
    worst = -np.inf
    for k in range(count):
        row = k if moving else 0
        for q in range(pairs):
            i, j = first[q], second[q]
            dx = positions[k, i, 0] - second_centres[row, j, 0]
            dy = positions[k, i, 1] - second_centres[row, j, 1]
            dz = positions[k, i, 2] - second_centres[row, j, 2]
            gap = math.sqrt(dx * dx + dy * dy + dz * dz) - first_radii[q] - second_radii[q]
            depth = allowed[q] - gap
            if depth > worst:
                worst = depth
    return worst


@njit(
    "Tuple((f8[:, :, :, ::1], f8[:, :, ::1]))(f8[:, :, :, :], i8[::1], i8[::1], f8[:, ::1])",
    cache=True,
    nogil=True,
)
def _relative_poses(
    placements: FloatArray, first: IntArray, second: IntArray, centre: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """For each configuration (K, njoints, 4, 4) and pair: the second joint's rotation in the
    first's frame (K, P, 3, 3), and the second body's bounding-sphere centre there (K, P, 3)."""
    count, pairs = placements.shape[0], first.shape[0]
    rotation = np.empty((count, pairs, 3, 3))
    moved = np.empty((count, pairs, 3))
    offset = np.empty(3)
    for k in range(count):
        for q in range(pairs):
            a, b = first[q], second[q]
            for r in range(3):
                value = placements[k, b, r, 3] - placements[k, a, r, 3]
                for m in range(3):
                    value += placements[k, b, r, m] * centre[q, m]
                offset[r] = value
            for r in range(3):
                value = 0.0
                for m in range(3):
                    value += placements[k, a, m, r] * offset[m]
                    entry = 0.0
                    for n in range(3):
                        entry += placements[k, a, n, r] * placements[k, b, n, m]
                    rotation[k, q, r, m] = entry
                moved[k, q, r] = value
    return rotation, moved


@njit(cache=True, nogil=True)
def _pair_motion(
    rotation_0: FloatArray,
    moved_0: FloatArray,
    rotation: FloatArray,
    moved: FloatArray,
    radius: FloatArray,
    a: int,
    k: int,
    q: int,
) -> float:
    """Pair ``q``'s bound from reference ``a`` to configuration ``k`` (:func:`motion_bounds`),
    from their relative poses (:func:`_relative_poses`) [m]."""
    trace = 0.0
    for r in range(3):
        for m in range(3):
            trace += rotation_0[a, q, r, m] * rotation[k, q, r, m]
    dx = moved[k, q, 0] - moved_0[a, q, 0]
    dy = moved[k, q, 1] - moved_0[a, q, 1]
    dz = moved[k, q, 2] - moved_0[a, q, 2]
    turn = math.sqrt(max(3.0 - trace, 0.0))
    return math.sqrt(dx * dx + dy * dy + dz * dz) + radius[q] * turn


@njit(
    "f8[:, :, ::1](f8[:, :, :, :], f8[:, :, :, :], i8[::1], i8[::1], f8[:, ::1], f8[::1])",
    cache=True,
    nogil=True,
)
def motion_bounds(
    references: FloatArray,
    placements: FloatArray,
    first: IntArray,
    second: IntArray,
    centre: FloatArray,
    radius: FloatArray,
) -> FloatArray:
    """How far each pair's second body moved relative to its first from each of ``references``
    (A, njoints, 4, 4) to each of ``placements`` (K, njoints, 4, 4), shape (A, K, P) [m]:
    ``|m - m0| + r sqrt(3 - trace(R0^T R))`` (``NearPairs.motion_bound`` says why), for pairs
    of joints ``first``/``second`` (P,) and the second body's bounding sphere ``centre`` (P, 3)
    in its joint's frame, ``radius`` (P,)."""
    rotation_0, moved_0 = _relative_poses(references, first, second, centre)
    rotation, moved = _relative_poses(placements, first, second, centre)
    anchors, count, pairs = references.shape[0], placements.shape[0], first.shape[0]
    out = np.empty((anchors, count, pairs))
    for a in range(anchors):
        for k in range(count):
            for q in range(pairs):
                out[a, k, q] = _pair_motion(rotation_0, moved_0, rotation, moved, radius, a, k, q)
    return out


@njit(
    "b1[:, ::1](f8[:, :, :, ::1], f8[:, ::1], f8[:, :, :, ::1], i8[::1], i8[::1], f8[:, ::1], "
    "f8[::1], f8[::1])",
    cache=True,
    nogil=True,
)
def anchor_coverage(
    references: FloatArray,
    known: FloatArray,
    placements: FloatArray,
    first: IntArray,
    second: IntArray,
    centre: FloatArray,
    radius: FloatArray,
    allowed: FloatArray,
) -> npt.NDArray[np.bool_]:
    """Whether some anchor vouches for each pair at each configuration, shape (K, P): pair
    ``q`` measured ``known[a, q]`` [m] with the joints at ``references[a]`` keeps ``allowed[q]``
    at ``placements[k]`` if ``known[a, q]`` minus the pair's :func:`motion_bounds` from there
    is at least ``allowed[q]``. The same as ``any(known[:, None] - motion_bounds(...) >=
    allowed, axis=0)``, stopping at the first anchor that vouches (and skipping those whose
    measurement is already below ``allowed``)."""
    rotation_0, moved_0 = _relative_poses(references, first, second, centre)
    rotation, moved = _relative_poses(placements, first, second, centre)
    anchors, count, pairs = references.shape[0], placements.shape[0], first.shape[0]
    out = np.zeros((count, pairs), dtype=np.bool_)
    for k in range(count):
        for q in range(pairs):
            for back in range(anchors):
                a = anchors - 1 - back
                if known[a, q] - allowed[q] < 0.0:
                    continue  # this anchor cannot vouch however little the arm moved
                bound = _pair_motion(rotation_0, moved_0, rotation, moved, radius, a, k, q)
                if known[a, q] - bound >= allowed[q]:
                    out[k, q] = True
                    break
    return out


@njit(
    "Tuple((f8[::1], i8[::1], f8[::1], i8[::1], f8[:, :, ::1], f8[:, ::1]))(f8[:, :, :], "
    "i8[::1], f8[:, ::1], f8[::1], f8[:, :, ::1], i8[::1], i8[::1], i8[::1], f8, i8)",
    cache=True,
    nogil=True,
)
def piece_screen(
    joint_placements: FloatArray,
    piece_joints: IntArray,
    piece_centers: FloatArray,
    piece_radii: FloatArray,
    piece_placements: FloatArray,
    first: IntArray,
    second: IntArray,
    owner: IntArray,
    cutoff: float,
    body_pairs: int,
) -> tuple[FloatArray, IntArray, FloatArray, IntArray, FloatArray, FloatArray]:
    """The bounding-sphere screen of the near body pairs' piece pairs, with the joints at
    ``joint_placements`` (njoints, 4, 4).

    Piece pair ``i`` joins pieces ``first[i]`` and ``second[i]`` of body pair ``owner[i]``;
    pieces sit on joints ``piece_joints`` with bounding spheres ``piece_centers`` (joint frame)
    and ``piece_radii`` [m], and frames ``piece_placements`` (P, 4, 4) in their joints' frames.
    Returns: per body pair the smallest bounding gap of its piece pairs at least ``cutoff``
    apart (``inf`` if none), shape (body_pairs,); the piece pairs closer than that, nearest
    first (stable order), and their gaps; the pieces those need, ascending, with their world
    rotations (C, 3, 3) and translations (C, 3).
    """
    pieces = piece_joints.shape[0]
    centres = np.empty((pieces, 3))
    for p in range(pieces):
        j = piece_joints[p]
        for r in range(3):
            value = joint_placements[j, r, 3]
            for m in range(3):
                value += joint_placements[j, r, m] * piece_centers[p, m]
            centres[p, r] = value
    count = first.shape[0]
    distance = np.full(body_pairs, np.inf)
    gaps = np.empty(count)
    close_mask = np.zeros(count, dtype=np.bool_)
    for i in range(count):
        a, b = first[i], second[i]
        dx = centres[a, 0] - centres[b, 0]
        dy = centres[a, 1] - centres[b, 1]
        dz = centres[a, 2] - centres[b, 2]
        gap = math.sqrt(dx * dx + dy * dy + dz * dz) - piece_radii[a] - piece_radii[b]
        gaps[i] = gap
        if gap >= cutoff:
            if gap < distance[owner[i]]:
                distance[owner[i]] = gap
        else:
            close_mask[i] = True
    close = np.flatnonzero(close_mask)
    close_gaps = gaps[close]
    order = np.argsort(close_gaps, kind="mergesort")
    close = close[order]
    close_gaps = close_gaps[order]
    needed = np.zeros(pieces, dtype=np.bool_)
    for k in range(close.shape[0]):
        needed[first[close[k]]] = True
        needed[second[close[k]]] = True
    used = np.flatnonzero(needed)
    rotations = np.empty((used.shape[0], 3, 3))
    translations = np.empty((used.shape[0], 3))
    for row in range(used.shape[0]):
        piece = used[row]
        j = piece_joints[piece]
        for r in range(3):
            translation = joint_placements[j, r, 3]
            for m in range(3):
                translation += joint_placements[j, r, m] * piece_placements[piece, m, 3]
                value = 0.0
                for n in range(3):
                    value += joint_placements[j, r, n] * piece_placements[piece, n, m]
                rotations[row, r, m] = value
            translations[row, r] = translation
    return distance, close, close_gaps, used, rotations, translations


@njit(
    "Tuple((f8[:, ::1], i8[:, ::1]))(f8[:, :, :, ::1], i8[::1], i8[::1], i8[::1], f8[:, ::1], "
    "f8[::1])",
    cache=True,
    nogil=True,
)
def floor_lowest(
    joint_placements: FloatArray,
    body_joints: IntArray,
    starts: IntArray,
    counts: IntArray,
    points: FloatArray,
    offsets: FloatArray,
) -> tuple[FloatArray, IntArray]:
    """Each body's height above the floor and the index of its lowest support point, at K
    configurations: shapes (K, B) [m] and (K, B) (the first point at the minimum, as NumPy's
    ``reduceat`` then ``where`` find it: :meth:`FloorModel.distances_reference`).

    ``joint_placements`` (K, njoints, 4, 4); ``body_joints`` (B,): each body's joint;
    ``starts``, ``counts`` (B,): its run in ``points`` (V, 3), the support points in the
    joint's frame [m]; ``offsets`` (V,): what each point's height is lowered by (the floor's
    height and the sampling's shortfall) [m].
    """
    configurations, bodies = joint_placements.shape[0], body_joints.shape[0]
    heights = np.empty((configurations, bodies))
    lowest = np.empty((configurations, bodies), dtype=np.int64)
    for k in range(configurations):
        for b in range(bodies):
            j = body_joints[b]
            rx = joint_placements[k, j, 2, 0]
            ry = joint_placements[k, j, 2, 1]
            rz = joint_placements[k, j, 2, 2]
            tz = joint_placements[k, j, 2, 3]
            best, at = np.inf, starts[b]
            for v in range(starts[b], starts[b] + counts[b]):
                h = rx * points[v, 0] + ry * points[v, 1] + rz * points[v, 2] + tz - offsets[v]
                if h < best:
                    best, at = h, v
            heights[k, b] = best
            lowest[k, b] = at
    return heights, lowest


@njit(cache=True, nogil=True)
def _point_velocities(
    joint_jacobian: FloatArray, x: float, y: float, z: float, columns: int, out: FloatArray
) -> None:
    """The linear velocity of the point ``(x, y, z)`` [m] per joint, ``v + w x p`` with ``v``
    and ``w`` the columns of ``joint_jacobian`` (6, nv), into rows 0-2 of ``out`` for the first
    ``columns`` joints (those that carry the point)."""
    for c in range(columns):
        wx, wy, wz = joint_jacobian[3, c], joint_jacobian[4, c], joint_jacobian[5, c]
        out[0, c] = joint_jacobian[0, c] + wy * z - wz * y
        out[1, c] = joint_jacobian[1, c] + wz * x - wx * z
        out[2, c] = joint_jacobian[2, c] + wx * y - wy * x


@njit(
    "Tuple((f8[:, :, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1]))("
    "f8[::1], i8[::1], f8[:, :, ::1], f8[:, ::1], i8[::1], i8[::1], f8[:, ::1], i8, f8[:, ::1])",
    cache=True,
    nogil=True,
)
def chain_kinematics(
    q: FloatArray,
    parents: IntArray,
    joint_rotations: FloatArray,
    joint_translations: FloatArray,
    axes: IntArray,
    point_joints: IntArray,
    point_local: FloatArray,
    grasp_joint: int,
    grasp_in_joint: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Forward kinematics and Jacobians of a serial chain of revolute joints at one
    configuration ``q`` [rad], in one pass: what ``Configuration`` takes from Pinocchio
    (``computeJointJacobians``, ``getFrameJacobian``) and from NumPy, its reference.

    Returns the joint placements (njoints, 4, 4); the points' positions (N, 3) [m] and linear
    Jacobians (N, 3, nv) [m/rad] (point ``n`` at ``point_local[n]`` in joint
    ``point_joints[n]``'s frame); the joint Jacobian (6, nv) as Pinocchio's ``data.J`` (world
    frame: per joint, the velocity of the point at the world origin, then the angular velocity);
    the grasp frame's placement (4, 4) (``grasp_in_joint`` in joint ``grasp_joint``'s frame)
    and its Jacobian (6, nv), ``LOCAL_WORLD_ALIGNED`` (its origin's velocity, then the angular
    velocity). Column ``c`` is joint ``c + 1``, which moves what joint ``j >= c + 1`` carries.
    """
    placements = chain_placements(
        q.reshape(1, -1), parents, joint_rotations, joint_translations, axes
    )[0]
    nv = q.shape[0]
    joint_jacobian = np.zeros((6, nv))
    for c in range(nv):
        i = c + 1
        a = axes[c]
        wx, wy, wz = placements[i, 0, a], placements[i, 1, a], placements[i, 2, a]
        px, py, pz = placements[i, 0, 3], placements[i, 1, 3], placements[i, 2, 3]
        # the world origin moves at w x (0 - p) = p x w
        joint_jacobian[0, c] = py * wz - pz * wy
        joint_jacobian[1, c] = pz * wx - px * wz
        joint_jacobian[2, c] = px * wy - py * wx
        joint_jacobian[3, c] = wx
        joint_jacobian[4, c] = wy
        joint_jacobian[5, c] = wz
    points = point_joints.shape[0]
    positions = np.empty((points, 3))
    point_jacobians = np.zeros((points, 3, nv))
    for n in range(points):
        j = point_joints[n]
        for r in range(3):
            value = placements[j, r, 3]
            for m in range(3):
                value += placements[j, r, m] * point_local[n, m]
            positions[n, r] = value
        _point_velocities(
            joint_jacobian,
            positions[n, 0],
            positions[n, 1],
            positions[n, 2],
            min(j, nv),
            point_jacobians[n],
        )
    grasp = np.zeros((4, 4))
    for r in range(4):
        for m in range(4):
            value = 0.0
            for n in range(4):
                value += placements[grasp_joint, r, n] * grasp_in_joint[n, m]
            grasp[r, m] = value
    grasp_jacobian = np.zeros((6, nv))
    carried = min(grasp_joint, nv)
    _point_velocities(
        joint_jacobian, grasp[0, 3], grasp[1, 3], grasp[2, 3], carried, grasp_jacobian
    )
    grasp_jacobian[3:, :carried] = joint_jacobian[3:, :carried]
    return placements, positions, point_jacobians, joint_jacobian, grasp, grasp_jacobian


@njit("f8[::1](f8[:, :], f8[:, :], i8[::1], i8[::1], f8[::1])", cache=True, nogil=True)
def pair_gaps(
    first_centres: FloatArray,
    second_centres: FloatArray,
    first: IntArray,
    second: IntArray,
    radii: FloatArray,
) -> FloatArray:
    """Surface distances of sphere pairs, shape (P,) [m]: ``|c_a - c_b| - r_a - r_b`` for
    ``a = first[k]`` among ``first_centres`` (..., 3) and ``b = second[k]`` among
    ``second_centres``; ``radii`` of the first set's spheres then the second's, indexed alike
    (the self pairs: both sets are the arm's spheres then the base's)."""
    count = first.shape[0]
    out = np.empty(count)
    for k in range(count):
        a, b = first[k], second[k]
        dx = first_centres[a, 0] - second_centres[b, 0]
        dy = first_centres[a, 1] - second_centres[b, 1]
        dz = first_centres[a, 2] - second_centres[b, 2]
        out[k] = math.sqrt(dx * dx + dy * dy + dz * dz) - radii[a] - radii[b]
    return out


@njit(cache=True, nogil=True)
def _allowed_speed(
    distance: float,
    safety: float,
    influence: float,
    approach_speed: float,
    margin: float,
    max_separation: float,
) -> float:
    """A damper's allowed approach speed at ``distance`` [m/s] (``ArmClearance._allowed``)."""
    rest = safety + margin
    return max(approach_speed * (distance - rest) / (influence - rest), -max_separation)


@njit(
    "Tuple((f8[:, ::1], f8[::1]))(f8[:, ::1], f8[:, :, ::1], f8[::1], f8[:, ::1], f8[:, ::1], "
    "f8[:, ::1], f8[:, ::1], i8[::1], i8[::1], f8[::1], f8[::1])",
    cache=True,
    nogil=True,
)
def sphere_damper_rows(
    positions: FloatArray,
    jacobians: FloatArray,
    arm_velocity: FloatArray,
    obstacle_distances: FloatArray,
    obstacle_centers: FloatArray,
    obstacle_velocities: FloatArray,
    sphere_centers: FloatArray,
    first: IntArray,
    second: IntArray,
    self_distances: FloatArray,
    params: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """The velocity dampers ``A v <= b`` of the sphere pairs inside their influence (obstacle
    pairs in row-major order of ``obstacle_distances`` (N, M), then the self pairs
    ``first``/``second`` over ``sphere_centers`` (the control spheres, then the base's) with
    ``self_distances`` (P,)): the rows :meth:`ArmClearance.sphere_rows_reference` builds in
    NumPy, in the same order. ``positions`` (N, 3) and ``jacobians`` (N, 3, nv) of the control
    spheres; ``arm_velocity`` (nv,) [rad/s]. ``params``: influence, safety, self influence,
    self safety distances [m], prediction horizon and arm prediction horizon [s], approach
    speed [m/s], damper margin [m], max separation speed [m/s].
    """
    influence, safety, self_influence, self_safety = params[0], params[1], params[2], params[3]
    horizon_obstacle, horizon_arm = params[4], params[5]
    approach_speed, margin, max_separation = params[6], params[7], params[8]
    spheres, joints = jacobians.shape[0], jacobians.shape[2]
    obstacles = obstacle_centers.shape[0]
    pairs = first.shape[0]
    speeds = np.zeros(sphere_centers.shape[0])  # the base spheres do not move
    for n in range(spheres):
        sx = sy = sz = 0.0
        for j in range(joints):
            sx += jacobians[n, 0, j] * arm_velocity[j]
            sy += jacobians[n, 1, j] * arm_velocity[j]
            sz += jacobians[n, 2, j] * arm_velocity[j]
        speeds[n] = math.sqrt(sx * sx + sy * sy + sz * sz)
    obstacle_speed = np.empty(obstacles)
    for m in range(obstacles):
        vx, vy, vz = obstacle_velocities[m, 0], obstacle_velocities[m, 1], obstacle_velocities[m, 2]
        obstacle_speed[m] = math.sqrt(vx * vx + vy * vy + vz * vz)
    count = 0
    for n in range(spheres):
        for m in range(obstacles):
            reach = influence + obstacle_speed[m] * horizon_obstacle + horizon_arm * speeds[n]
            if obstacle_distances[n, m] < reach:
                count += 1
    for k in range(pairs):
        if self_distances[k] < self_influence + horizon_arm * (
            speeds[first[k]] + speeds[second[k]]
        ):
            count += 1
    rows = np.empty((count, joints))
    bounds = np.empty(count)
    normal = np.empty(3)
    r = 0
    for n in range(spheres):
        for m in range(obstacles):
            distance = obstacle_distances[n, m]
            reach = influence + obstacle_speed[m] * horizon_obstacle + horizon_arm * speeds[n]
            if not distance < reach:
                continue
            length = 0.0
            for d in range(3):
                normal[d] = positions[n, d] - obstacle_centers[m, d]
                length += normal[d] * normal[d]
            length = max(math.sqrt(length), 1e-12)
            toward = 0.0
            for d in range(3):
                normal[d] /= length
                toward += normal[d] * obstacle_velocities[m, d]
            closing = 0.0
            for j in range(joints):
                value = -(
                    normal[0] * jacobians[n, 0, j]
                    + normal[1] * jacobians[n, 1, j]
                    + normal[2] * jacobians[n, 2, j]
                )
                rows[r, j] = value
                closing += value * arm_velocity[j]
            predicted = (
                distance - max(toward, 0.0) * horizon_obstacle - max(closing, 0.0) * horizon_arm
            )
            bounds[r] = (
                _allowed_speed(predicted, safety, influence, approach_speed, margin, max_separation)
                - toward
            )
            r += 1
    for k in range(pairs):
        a, b = first[k], second[k]
        if not self_distances[k] < self_influence + horizon_arm * (speeds[a] + speeds[b]):
            continue
        length = 0.0
        for d in range(3):
            normal[d] = sphere_centers[a, d] - sphere_centers[b, d]
            length += normal[d] * normal[d]
        length = max(math.sqrt(length), 1e-12)
        for d in range(3):
            normal[d] /= length
        closing = 0.0
        for j in range(joints):
            value = 0.0
            for d in range(3):
                ja = jacobians[a, d, j] if a < spheres else 0.0
                jb = jacobians[b, d, j] if b < spheres else 0.0
                value -= normal[d] * (ja - jb)
            rows[r, j] = value
            closing += value * arm_velocity[j]
        predicted = self_distances[k] - max(closing, 0.0) * horizon_arm
        bounds[r] = _allowed_speed(
            predicted, self_safety, self_influence, approach_speed, margin, max_separation
        )
        r += 1
    return rows, bounds
