"""The compiled GJK against coal's, on the arm's own convex pieces (seeded): distances, nearest
points on the pieces, overlaps handed back, and the warm start from the last simplex."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from aapf_service import convex_distance


def coal_distance(near, i: int, j: int, placement_i, placement_j) -> float:
    pieces = near.pieces
    return float(
        coal.distance(
            pieces[i].shape,
            coal.Transform3s(placement_i[:3, :3], placement_i[:3, 3]),
            pieces[j].shape,
            coal.Transform3s(placement_j[:3, :3], placement_j[:3, 3]),
            coal.DistanceRequest(),
            coal.DistanceResult(),
        )
    )


def point_to_piece(near, piece: int, placement, point) -> float:
    """Distance of a point to a piece [m] (a tiny sphere through coal): zero on or inside it."""
    return float(
        coal.distance(
            near.pieces[piece].shape,
            coal.Transform3s(placement[:3, :3], placement[:3, 3]),
            coal.Sphere(1e-9),
            coal.Transform3s(np.eye(3), np.asarray(point, dtype=np.float64)),
            coal.DistanceRequest(),
            coal.DistanceResult(),
        )
    )


@pytest.fixture(scope="module")
def near(dense_robot):
    return dense_robot.near_pairs


def random_placements(rng, count: int, spread: float):
    out = np.empty((count, 4, 4))
    for k in range(count):
        out[k] = pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-spread, spread, 3)).homogeneous
    return out


def run_pairs(near, rng, pairs: int, spread: float):
    """Random piece pairs (the tool's cylinder among them) at random placements: the compiled
    pass, with each pair's pieces placed by rows 2k and 2k + 1."""
    pieces = len(near.pieces)
    cylinder = int(np.flatnonzero(near._kinds == convex_distance.KIND_CYLINDER)[0])
    first = rng.integers(0, pieces, pairs)
    second = rng.integers(0, pieces, pairs)
    second[: pairs // 4] = cylinder
    placements = random_placements(rng, 2 * pairs, spread)
    caches, cached = np.zeros((pairs, 4, 6)), np.zeros((pairs, 1), dtype=np.int64)
    return first, second, placements, caches, cached


def compiled(near, first, second, placements, caches, cached):
    """The kernel on one piece pair at a time, piece ``first[k]`` placed by row 2k and
    ``second[k]`` by row 2k + 1 (a piece paired with itself is skipped)."""
    distances = []
    for k in range(len(first)):
        row_of = np.full(len(near.pieces), -1, dtype=np.int64)
        i, j = int(first[k]), int(second[k])
        rotations = placements[2 * k : 2 * k + 2, :3, :3].copy()
        translations = placements[2 * k : 2 * k + 2, :3, 3].copy()
        if i == j:
            continue
        row_of[i], row_of[j] = 0, 1
        out = convex_distance.pair_distances(
            np.array([i]),
            np.array([j]),
            np.array([0]),
            np.array([k]),
            np.array([-np.inf]),
            np.array([np.inf]),
            row_of,
            rotations,
            translations,
            near._kinds,
            near._starts,
            near._vertices,
            near._cylinders,
            convex_distance.TOLERANCE,
            caches,
            cached,
        )
        distances.append((k, out[0][0], bool(out[5][0]), out[2][0], out[3][0], out[4][0]))
    return distances


def test_gjk_distances_and_nearest_points_are_coals_and_overlaps_are_handed_back(near):
    rng = np.random.default_rng(21)
    first, second, placements, caches, cached = run_pairs(near, rng, 400, 0.08)
    cylinder = near._kinds == convex_distance.KIND_CYLINDER
    separated = overlapping = cylinders = 0
    for k, d, needs_depth, pa, pb, normal in compiled(
        near, first, second, placements, caches, cached
    ):
        i, j = int(first[k]), int(second[k])
        a, b = placements[2 * k], placements[2 * k + 1]
        exact = coal_distance(near, i, j, a, b)
        if needs_depth:
            overlapping += 1
            assert exact <= 1e-6, (i, j, exact)  # only overlapping (or touching) pairs
            continue
        separated += 1
        cylinders += int(cylinder[j])
        assert d == pytest.approx(exact, abs=2e-6)
        assert np.linalg.norm(pa - pb) == pytest.approx(d, abs=1e-9)
        assert point_to_piece(near, i, a, pa) <= 1e-6  # the points lie on their pieces
        assert point_to_piece(near, j, b, pb) <= 1e-6
        np.testing.assert_allclose(normal, (pa - pb) / d, atol=1e-9)
    # both branches reached, the cylinder among the separated pairs
    assert separated > 100 and overlapping > 30 and cylinders > 30, (
        separated,
        overlapping,
        cylinders,
    )


def test_a_warm_start_from_the_last_simplex_gives_the_same_distances(near):
    """Each pair measured, then moved a little (as between two ticks) and measured again
    from its cached simplex: the same answer as from nothing, and the cache was used."""
    rng = np.random.default_rng(22)
    first, second, placements, caches, cached = run_pairs(near, rng, 200, 0.15)
    compiled(near, first, second, placements, caches, cached)
    assert np.count_nonzero(cached) > 50
    nudged = placements.copy()
    for k in range(len(nudged)):
        nudged[k] = (
            pin.SE3(nudged[k]) * pin.SE3(pin.exp3(rng.normal(0, 0.01, 3)), rng.normal(0, 0.003, 3))
        ).homogeneous
    warm = compiled(near, first, second, nudged, caches, cached)
    cold = compiled(near, first, second, nudged, np.zeros_like(caches), np.zeros_like(cached))
    compared = 0
    for (k, d, needs_depth, *_), (_, d_cold, cold_depth, *_) in zip(warm, cold, strict=True):
        assert needs_depth == cold_depth
        if not needs_depth:
            i, j = int(first[k]), int(second[k])
            exact = coal_distance(near, i, j, nudged[2 * k], nudged[2 * k + 1])
            assert d == pytest.approx(d_cold, abs=2e-9)
            assert d == pytest.approx(exact, abs=2e-6)
            compared += 1
    assert compared > 50


def test_measure_equals_its_coal_reference_also_where_pieces_overlap(dense_robot, near):
    """``NearPairs.measure`` (compiled GJK, coal for the overlapping body pairs) against
    ``measure_reference`` (coal everywhere) over seeded random configurations, many of them
    folding the arm into itself."""
    rng = np.random.default_rng(23)
    overlaps = apart = 0
    for q in rng.uniform(-np.pi, np.pi, (120, 6)):
        placements = dense_robot.configuration(q).joint_placements
        for cutoff in (0.012, 0.05):
            fast = near.measure(placements, cutoff)
            reference = near.measure_reference(placements, cutoff)
            np.testing.assert_allclose(fast.distance, reference.distance, atol=2e-6)
            np.testing.assert_array_equal(fast.measured, reference.measured)
            overlaps += int(np.sum(reference.distance < 0.0))
            clear = reference.measured & (reference.distance > 1e-3)
            apart += int(np.sum(clear))
            # the separating directions agree where the nearest points are unique enough
            gap = fast.point_a[clear] - fast.point_b[clear]
            np.testing.assert_allclose(np.linalg.norm(gap, axis=1), fast.distance[clear], atol=1e-9)
    assert overlaps > 20 and apart > 100, (overlaps, apart)


def test_a_wrong_warm_start_never_reads_a_distance_too_large(near):
    """The answer is GJK's lower bound (a real support point along the final direction), so
    even a cached simplex that is not the pieces' (points 5 cm off them, as a bug or a stale
    cache could leave) gives a distance at most the true one: never optimistic."""
    rng = np.random.default_rng(24)
    first, second, placements, caches, cached = run_pairs(near, rng, 200, 0.15)
    caches[:] = rng.normal(0.0, 0.05, caches.shape)
    cached[:] = rng.integers(1, 4, cached.shape)
    checked = 0
    for k, d, needs_depth, *_ in compiled(near, first, second, placements, caches, cached):
        if needs_depth:
            continue
        exact = coal_distance(near, int(first[k]), int(second[k]), *placements[2 * k : 2 * k + 2])
        assert d <= exact + 2e-6
        checked += 1
    assert checked > 50
