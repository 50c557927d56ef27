"""Distances between convex pieces by GJK, compiled: the near body pairs' hot path.

The near body pairs (``self_collision.NearPairs``) are measured on convex pieces of the arm's
meshes, some thirty piece pairs a measurement and one or two measurements a tick. Through coal's
Python bindings the loop took 46 us for some twenty GJK calls at one printer configuration
(about 2 us a call with the binding and the loop around it; ``docs/performance.md``, session
25). Here the whole loop is one
compiled pass: the Gilbert-Johnson-Keerthi distance between two convex sets given by their
support functions, with the closest point of each simplex found by enumerating its faces (at
most 15 for a tetrahedron; each face's affine projection of the origin kept when it lies inside
the face, the nearest of those is the simplex's closest point).

GJK answers the distance of pieces apart. Pieces that overlap or touch (the origin inside the
Minkowski difference) need a penetration depth, which GJK alone does not give: such pairs, and
any that do not converge, are flagged for the caller to measure with coal (EPA), which stays the
reference the tests compare with.

A piece is either a vertex set (the convex hull of its points: mesh pieces, boxes by their
corners) or a cylinder about its frame's z axis (the tool), each placed in the world by a
rotation and a translation.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

KIND_POINTS = 0
"""A piece given by its vertices (the convex hull of them)."""
KIND_CYLINDER = 1
"""A cylinder about its frame's z axis, centred on its origin: (radius, half length) [m]."""

SEPARATED = 0
"""GJK converged on two pieces apart."""
NEEDS_DEPTH = 1
"""The pieces overlap or touch, or GJK did not converge: measure them another way."""

TOLERANCE = 1e-9
"""GJK stops once the distance is known to within this [m] (its upper and lower bounds)."""
MAX_ITERATIONS = 128


@njit(cache=True, nogil=True)
def _support(
    piece: int,
    kinds: IntArray,
    starts: IntArray,
    vertices: FloatArray,
    cylinders: FloatArray,
    rotation: FloatArray,
    translation: FloatArray,
    dx: float,
    dy: float,
    dz: float,
    out: FloatArray,
) -> None:
    """The piece's farthest point in world direction ``(dx, dy, dz)``, into ``out`` [m]."""
    # the direction in the piece's frame: R^T d
    lx = rotation[0, 0] * dx + rotation[1, 0] * dy + rotation[2, 0] * dz
    ly = rotation[0, 1] * dx + rotation[1, 1] * dy + rotation[2, 1] * dz
    lz = rotation[0, 2] * dx + rotation[1, 2] * dy + rotation[2, 2] * dz
    if kinds[piece] == KIND_CYLINDER:
        radius, half = cylinders[piece, 0], cylinders[piece, 1]
        across = math.sqrt(lx * lx + ly * ly)
        if across > 1e-15:
            sx, sy = radius * lx / across, radius * ly / across
        else:
            sx, sy = 0.0, 0.0
        sz = half if lz >= 0.0 else -half
    else:
        best = -np.inf
        sx = sy = sz = 0.0
        for v in range(starts[piece], starts[piece + 1]):
            value = vertices[v, 0] * lx + vertices[v, 1] * ly + vertices[v, 2] * lz
            if value > best:
                best = value
                sx, sy, sz = vertices[v, 0], vertices[v, 1], vertices[v, 2]
    for r in range(3):
        out[r] = rotation[r, 0] * sx + rotation[r, 1] * sy + rotation[r, 2] * sz + translation[r]


@njit(cache=True, nogil=True)
def _closest_on_simplex(
    points: FloatArray,
    count: int,
    newest_first: bool,
    weights: FloatArray,
    work: FloatArray,
    index: IntArray,
) -> int:
    """The point of the convex hull of ``points[:count]`` (at most 4) nearest the origin, as
    barycentric ``weights`` over those points (zero outside the face it lies on); returns the
    bit mask of that face.

    Every face's affine projection of the origin that lies inside the face (all barycentric
    weights >= 0) is a point of the hull; the hull's nearest point lies inside some face and is
    that face's projection, so the nearest of the valid projections is it. Smaller faces are
    tried first and kept on ties, so the simplex stays as small as it can. With
    ``newest_first``: the newest point (the last) is in the nearest face whenever GJK made
    progress, so the faces with it are tried first and the others only if none of those is
    valid (round-off). ``work`` (10, 3) and
    ``index`` (4,): scratch space (a tick allocates nothing per GJK step).
    """
    best_norm = np.inf
    best_mask = 0
    edges = work[0:3]
    gram = work[3:6]
    rhs = work[6]
    mu = work[7]
    newest = 1 << (count - 1)
    for attempt in range(2):
        if attempt == 1 and best_mask != 0:
            break
        for size in range(1, count + 1):
            for mask in range(1, 1 << count):
                if attempt == 0 and newest_first and not mask & newest:
                    continue
                k = 0
                for i in range(count):
                    if mask & (1 << i):
                        index[k] = i
                        k += 1
                if k != size:
                    continue
                p0 = index[0]
                m = size - 1
                for e in range(m):
                    for r in range(3):
                        edges[e, r] = points[index[e + 1], r] - points[p0, r]
                for e in range(m):
                    value = 0.0
                    for r in range(3):
                        value -= edges[e, r] * points[p0, r]
                    rhs[e] = value
                    for f in range(m):
                        g = 0.0
                        for r in range(3):
                            g += edges[e, r] * edges[f, r]
                        gram[e, f] = g
                if m == 0:
                    pass
                elif m == 1:
                    if gram[0, 0] <= 1e-30:
                        continue
                    mu[0] = rhs[0] / gram[0, 0]
                elif m == 2:
                    det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
                    if det <= 1e-14 * gram[0, 0] * gram[1, 1]:
                        continue
                    mu[0] = (rhs[0] * gram[1, 1] - gram[0, 1] * rhs[1]) / det
                    mu[1] = (gram[0, 0] * rhs[1] - gram[1, 0] * rhs[0]) / det
                else:
                    c00 = gram[1, 1] * gram[2, 2] - gram[1, 2] * gram[2, 1]
                    c01 = gram[1, 2] * gram[2, 0] - gram[1, 0] * gram[2, 2]
                    c02 = gram[1, 0] * gram[2, 1] - gram[1, 1] * gram[2, 0]
                    det = gram[0, 0] * c00 + gram[0, 1] * c01 + gram[0, 2] * c02
                    if det <= 1e-14 * gram[0, 0] * gram[1, 1] * gram[2, 2]:
                        continue
                    c10 = gram[0, 2] * gram[2, 1] - gram[0, 1] * gram[2, 2]
                    c11 = gram[0, 0] * gram[2, 2] - gram[0, 2] * gram[2, 0]
                    c12 = gram[0, 1] * gram[2, 0] - gram[0, 0] * gram[2, 1]
                    c20 = gram[0, 1] * gram[1, 2] - gram[0, 2] * gram[1, 1]
                    c21 = gram[0, 2] * gram[1, 0] - gram[0, 0] * gram[1, 2]
                    c22 = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
                    # the inverse of a symmetric matrix is its cofactors' transpose over det
                    mu[0] = (c00 * rhs[0] + c10 * rhs[1] + c20 * rhs[2]) / det
                    mu[1] = (c01 * rhs[0] + c11 * rhs[1] + c21 * rhs[2]) / det
                    mu[2] = (c02 * rhs[0] + c12 * rhs[1] + c22 * rhs[2]) / det
                first = 1.0
                inside = True
                for e in range(m):
                    if mu[e] < 0.0:
                        inside = False
                    first -= mu[e]
                if not inside or first < 0.0:
                    continue
                norm = 0.0
                for r in range(3):
                    value = points[p0, r]
                    for e in range(m):
                        value += mu[e] * edges[e, r]
                    norm += value * value
                if norm < best_norm:
                    best_norm = norm
                    best_mask = mask
                    for i in range(4):
                        weights[i] = 0.0
                    weights[p0] = first
                    for e in range(m):
                        weights[index[e + 1]] = mu[e]
    return best_mask


@njit(cache=True, nogil=True)
def _gjk(
    a: int,
    b: int,
    kinds: IntArray,
    starts: IntArray,
    vertices: FloatArray,
    cylinders: FloatArray,
    rotation_a: FloatArray,
    translation_a: FloatArray,
    rotation_b: FloatArray,
    translation_b: FloatArray,
    tolerance: float,
    cache: FloatArray,
    cached: IntArray,
    point_a: FloatArray,
    point_b: FloatArray,
    work: FloatArray,
    weights: FloatArray,
    index: IntArray,
) -> tuple[int, float]:
    """Distance between pieces ``a`` and ``b`` placed in the world, and their nearest points
    (into ``point_a``, ``point_b``); status ``SEPARATED`` or ``NEEDS_DEPTH``.

    ``cache`` (4, 6) and ``cached[0]``: the last answer's simplex, as its points on ``a`` and
    ``b`` in their own frames (rewritten here; count 0: none). Placed where the pieces are now
    they are points of the pieces' difference still, so GJK starts from a simplex next to the
    answer (the arm moved little since). Started from nothing it took 3 to 12 steps (5 on
    average) on the pairs of one printer configuration; the warm start's own step count was
    not measured, its effect was: 28 us a measurement against 46 us started from nothing
    (``docs/performance.md``, session 25).
    ``work`` (37, 3), ``weights`` (4,) and ``index`` (4,): scratch space."""
    simplex = work[0:4]
    on_a = work[4:8]
    on_b = work[8:12]
    candidate = work[12:16]
    candidate_a = work[16:20]
    candidate_b = work[20:24]
    sa = work[24]
    sb = work[25]
    v = work[26]
    scratch = work[27:37]
    count = 0
    if cached[0] > 0:
        for i in range(cached[0]):
            for r in range(3):
                pa = translation_a[r]
                pb = translation_b[r]
                for m in range(3):
                    pa += rotation_a[r, m] * cache[i, m]
                    pb += rotation_b[r, m] * cache[i, 3 + m]
                candidate_a[i, r], candidate_b[i, r] = pa, pb
                candidate[i, r] = pa - pb
        mask = _closest_on_simplex(candidate, cached[0], False, weights, scratch, index)
        for i in range(cached[0]):
            if mask & (1 << i):
                weights[count] = weights[i]
                for r in range(3):
                    simplex[count, r] = candidate[i, r]
                    on_a[count, r], on_b[count, r] = candidate_a[i, r], candidate_b[i, r]
                count += 1
        for r in range(3):
            value = 0.0
            for i in range(count):
                value += weights[i] * simplex[i, r]
            v[r] = value
    if count == 0 or count == 4:
        # no usable simplex: start from the points of each piece facing the other's origin
        dx = translation_b[0] - translation_a[0]
        dy = translation_b[1] - translation_a[1]
        dz = translation_b[2] - translation_a[2]
        if dx * dx + dy * dy + dz * dz < 1e-24:
            dx = 1.0
        _support(a, kinds, starts, vertices, cylinders, rotation_a, translation_a, dx, dy, dz, sa)
        _support(
            b, kinds, starts, vertices, cylinders, rotation_b, translation_b, -dx, -dy, -dz, sb
        )
        for r in range(3):
            on_a[0, r], on_b[0, r] = sa[r], sb[r]
            simplex[0, r] = sa[r] - sb[r]
            v[r] = simplex[0, r]
        count = 1
        weights[0] = 1.0
    status = NEEDS_DEPTH
    lower = 0.0
    for _ in range(MAX_ITERATIONS):
        vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        if vv < 1e-24:
            break  # the origin is in the difference: overlapping or touching
        _support(
            a,
            kinds,
            starts,
            vertices,
            cylinders,
            rotation_a,
            translation_a,
            -v[0],
            -v[1],
            -v[2],
            sa,
        )
        _support(
            b, kinds, starts, vertices, cylinders, rotation_b, translation_b, v[0], v[1], v[2], sb
        )
        w0, w1, w2 = sa[0] - sb[0], sa[1] - sb[1], sa[2] - sb[2]
        # |v| bounds the distance from above, v.w / |v| from below
        vw = v[0] * w0 + v[1] * w1 + v[2] * w2
        lower = vw / math.sqrt(vv)
        if vv - vw <= tolerance * math.sqrt(vv):
            status = SEPARATED
            break
        repeated = False
        for i in range(count):
            dw = (simplex[i, 0] - w0) ** 2 + (simplex[i, 1] - w1) ** 2 + (simplex[i, 2] - w2) ** 2
            if dw < 1e-28:
                repeated = True
        if repeated:
            status = SEPARATED  # no new support point: v is the distance to round-off
            break
        for i in range(count):
            for r in range(3):
                candidate[i, r] = simplex[i, r]
                candidate_a[i, r], candidate_b[i, r] = on_a[i, r], on_b[i, r]
        candidate[count, 0], candidate[count, 1], candidate[count, 2] = w0, w1, w2
        for r in range(3):
            candidate_a[count, r], candidate_b[count, r] = sa[r], sb[r]
        mask = _closest_on_simplex(candidate, count + 1, True, weights, scratch, index)
        if mask == 0:
            break  # degenerate beyond repair: let the caller measure it
        kept = 0
        for i in range(count + 1):
            if mask & (1 << i):
                weights[kept] = weights[i]
                for r in range(3):
                    simplex[kept, r] = candidate[i, r]
                    on_a[kept, r], on_b[kept, r] = candidate_a[i, r], candidate_b[i, r]
                kept += 1
        count = kept
        for r in range(3):
            value = 0.0
            for i in range(count):
                value += weights[i] * simplex[i, r]
            v[r] = value
        if count == 4:
            break  # a tetrahedron around the origin
    for r in range(3):
        pa = 0.0
        pb = 0.0
        for i in range(count):
            pa += weights[i] * on_a[i, r]
            pb += weights[i] * on_b[i, r]
        point_a[r], point_b[r] = pa, pb
    cached[0] = count if status == SEPARATED else 0
    if status == SEPARATED:
        for i in range(count):
            for m in range(3):
                la = 0.0
                lb = 0.0
                for r in range(3):
                    la += rotation_a[r, m] * (on_a[i, r] - translation_a[r])
                    lb += rotation_b[r, m] * (on_b[i, r] - translation_b[r])
                cache[i, m], cache[i, 3 + m] = la, lb
    # The answer is the lower bound, v.w / |v| with w a support point the pieces really have:
    # it holds for any v, so the distance is never read too large, whatever the simplex was
    # started from (within the tolerance of |v| when all is well).
    if status == SEPARATED and not lower > 0.0:
        status = NEEDS_DEPTH
    return status, lower


@njit(
    "Tuple((f8[::1], b1[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], b1[::1]))(i8[::1], i8[::1], "
    "i8[::1], i8[::1], f8[::1], f8[::1], i8[::1], f8[:, :, ::1], f8[:, ::1], i8[::1], i8[::1], "
    "f8[:, ::1], f8[:, ::1], f8, f8[:, :, ::1], i8[:, ::1])",
    cache=True,
    nogil=True,
)
def pair_distances(
    first: IntArray,
    second: IntArray,
    owner: IntArray,
    pair_ids: IntArray,
    gaps: FloatArray,
    bounds: FloatArray,
    row_of: IntArray,
    rotations: FloatArray,
    translations: FloatArray,
    kinds: IntArray,
    starts: IntArray,
    vertices: FloatArray,
    cylinders: FloatArray,
    tolerance: float,
    caches: FloatArray,
    cached: IntArray,
) -> tuple[FloatArray, BoolArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """The smallest distance per body pair over its piece pairs, by GJK, branch and bound.

    Piece pair ``k`` joins pieces ``first[k]`` and ``second[k]`` of body pair ``owner[k]``, their
    bounding spheres ``gaps[k]`` apart (nearest first, so farther pairs are skipped once a
    measured distance is below their gap); ``bounds``: per body pair, the bound of its piece
    pairs not listed. Piece ``p`` is placed by ``rotations[row_of[p]]`` and
    ``translations[row_of[p]]``; its shape is ``kinds[p]`` with vertices
    ``vertices[starts[p]:starts[p + 1]]`` or cylinder ``cylinders[p]``, in its frame.
    ``caches[pair_ids[k]]`` (4, 6) and ``cached[pair_ids[k]]`` (1,): the piece pair's last
    simplex, where its GJK starts (see :func:`_gjk`), rewritten here.

    Returns, per body pair: the distance [m], whether GJK measured it, the nearest points on
    the first and second bodies [m], the unit normal from the second to the first, and whether
    a piece pair of it overlaps (or did not converge): those need another measurement.
    """
    pairs = bounds.shape[0]
    distance = bounds.copy()
    measured = np.zeros(pairs, dtype=np.bool_)
    point_a = np.zeros((pairs, 3))
    point_b = np.zeros((pairs, 3))
    normal = np.zeros((pairs, 3))
    needs_depth = np.zeros(pairs, dtype=np.bool_)
    pa = np.empty(3)
    pb = np.empty(3)
    work = np.empty((37, 3))
    weights = np.empty(4)
    index = np.empty(4, dtype=np.int64)
    for k in range(first.shape[0]):
        pair = owner[k]
        if needs_depth[pair] or gaps[k] >= distance[pair]:
            continue
        i, j = first[k], second[k]
        ri, rj = row_of[i], row_of[j]
        status, d = _gjk(
            i,
            j,
            kinds,
            starts,
            vertices,
            cylinders,
            rotations[ri],
            translations[ri],
            rotations[rj],
            translations[rj],
            tolerance,
            caches[pair_ids[k]],
            cached[pair_ids[k]],
            pa,
            pb,
            work,
            weights,
            index,
        )
        if status != SEPARATED:
            needs_depth[pair] = True
            continue
        if d < distance[pair]:
            distance[pair] = d
            measured[pair] = True
            gap = math.sqrt((pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2)
            for r in range(3):
                point_a[pair, r], point_b[pair, r] = pa[r], pb[r]
                normal[pair, r] = (pa[r] - pb[r]) / max(gap, 1e-12)
    return distance, measured, point_a, point_b, normal, needs_depth
