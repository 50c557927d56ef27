"""Bodies two or three joints apart, on convex pieces of their meshes: the distances bound the
meshes' from below, the rows are their derivatives, and the clearance layer with the shield
keeps a fold of the arm onto itself outside the safety distance."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from test_loop import START, Bench

from aapf_service.collision_model import BODY_CHAIN
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.obstacles import ObstacleArrays


@pytest.fixture(scope="module")
def judge() -> MeshJudge:
    return MeshJudge()


def mesh_pair_distances(judge: MeshJudge, q: np.ndarray) -> dict[tuple[str, str], float]:
    """Smallest mesh distance of every pair of bodies (coal, on the URDF's meshes)."""
    pin.computeDistances(judge.model, judge.data, judge.geometry, judge.geometry_data, q)
    out: dict[tuple[str, str], float] = {}
    for k, pair in enumerate(judge.geometry.collisionPairs):
        a, b = judge.body_of[pair.first], judge.body_of[pair.second]
        if a not in BODY_CHAIN or b not in BODY_CHAIN:
            continue
        key = tuple(sorted((a, b), key=BODY_CHAIN.index))
        distance = float(judge.geometry_data.distanceResults[k].min_distance)
        out[key] = min(out.get(key, np.inf), distance)  # type: ignore[index]
    return out


def test_near_pairs_are_the_bodies_two_and_three_apart(dense_robot):
    near = dense_robot.near_pairs
    assert near is not None
    for a, b in near.body_pairs:
        assert 2 <= abs(BODY_CHAIN.index(a) - BODY_CHAIN.index(b)) <= 3
    assert ("forearm", "wrist_2") in near.body_pairs
    assert ("shoulder", "forearm") in near.body_pairs
    assert len(near.body_pairs) == 11


def test_piece_distances_bound_the_mesh_distances_from_below(dense_robot, judge):
    """Seeded random configurations, many of them in self-contact: every near pair's distance
    is at most its meshes' and, where the meshes are apart, close to it."""
    near = dense_robot.near_pairs
    rng = np.random.default_rng(7)
    gaps, contacts = [], 0
    for q in rng.uniform(-np.pi, np.pi, (150, 6)):
        config = dense_robot.configuration(q)
        measured = near.measure(config.joint_placements, cutoff=0.05)
        meshes = mesh_pair_distances(judge, q)
        for k, pair in enumerate(near.body_pairs):
            mesh = meshes[pair]
            assert measured.distance[k] <= mesh + 1e-5, (pair, q)
            if mesh <= 0.0:
                contacts += 1
                assert measured.distance[k] <= 0.0
            elif measured.measured[k]:
                gaps.append(mesh - measured.distance[k])
    assert contacts >= 20  # the contact branch is reached
    assert np.median(gaps) < 1e-3
    assert np.percentile(gaps, 90) < 0.01


@pytest.mark.parametrize("overlapping", [False, True])
def test_rows_are_the_derivatives_of_the_distances(dense_robot, overlapping):
    """Finite differences of the measured distance along random joint velocities, for pairs
    apart and for pairs whose convex pieces overlap (an arm pushed into itself: the rows must
    still point the way out, where the nearest points' difference points the other way)."""
    near = dense_robot.near_pairs
    rng = np.random.default_rng(3)
    checked = 0
    for q in rng.uniform(-np.pi, np.pi, (150 if overlapping else 60, 6)):
        config = dense_robot.configuration(q)
        measured = near.measure(config.joint_placements, cutoff=0.05)
        if overlapping:
            inside = (measured.distance < -0.002) & (measured.distance > -0.02)
        else:
            inside = (measured.distance > 0.003) & (measured.distance < 0.05)
        pairs = np.flatnonzero(measured.measured & inside)
        if not pairs.size:
            continue
        rows = near.rows(measured, pairs, config.joint_jacobian)
        direction = rng.normal(size=6)
        h = 1e-6
        ahead = dense_robot.configuration(q + h * direction)
        behind = dense_robot.configuration(q - h * direction)
        d_ahead = near.measure(ahead.joint_placements, cutoff=0.05).distance[pairs]
        d_behind = near.measure(behind.joint_placements, cutoff=0.05).distance[pairs]
        numeric = (d_ahead - d_behind) / (2 * h)
        np.testing.assert_allclose(rows @ direction, numeric, atol=2e-3, rtol=2e-2)
        checked += len(pairs)
    assert checked >= 10


def test_levers_bound_how_fast_a_pair_distance_changes(dense_robot):
    near = dense_robot.near_pairs
    rng = np.random.default_rng(5)
    for q in rng.uniform(-np.pi, np.pi, (40, 6)):
        dq = rng.normal(0.0, 0.05, 6)
        before = dense_robot.configuration(q)
        after = dense_robot.configuration(q + dq)
        d0 = near.measure(before.joint_placements, cutoff=np.inf).distance
        d1 = near.measure(after.joint_placements, cutoff=np.inf).distance
        assert np.all(np.abs(d1 - d0) <= near.levers @ np.abs(dq) + 1e-6)


def test_folding_the_elbow_onto_the_shoulder_stops_outside_the_safety_distance(dense_robot, judge):
    """The elbow driven at 1 rad/s toward the shoulder: 2.9 rad on, the meshes would touch.
    Through the layer and the shield, every commanded position keeps the safety distance on
    the meshes, and the fold stops there."""
    bench = Bench(dense_robot)
    bench.run(0.05)  # the loop seeds its state from the robot
    loop = bench.loop
    fold = np.zeros(6)
    fold[2] = 1.0
    free = np.array(START) + fold * 2.9
    assert mesh_pair_distances(judge, free)[("shoulder", "forearm")] <= 0.0
    empty = ObstacleArrays.pack((), 1e-4)
    commanded = []
    for _ in range(round(4.0 / bench.period)):
        config = dense_robot.configuration(loop.smoother.state().position)
        result = loop.clearance.filter(config, fold, empty)
        commanded.append(loop._track(result.velocity, result).position)
    safety = loop.clearance.params.near_safety_distance
    worst = min(mesh_pair_distances(judge, q)[("shoulder", "forearm")] for q in commanded[::5])
    assert worst >= safety - 1e-4
    assert commanded[-1][2] - START[2] > 2.0  # it did fold most of the way
    assert worst < 0.03  # and came close: the constraint was reached


def test_measured_distances_and_nearest_points_are_those_of_every_piece_pair_by_gjk(dense_robot):
    """``measure`` (bounding-sphere screen, branch and bound, reused coal objects) gives, for
    every pair within the cutoff, the smallest GJK distance over its piece pairs computed
    afresh, with nearest points that far apart along the normal; pairs beyond the cutoff get
    a lower bound; ``only`` leaves the other pairs at infinity."""
    import coal

    near = dense_robot.near_pairs
    pieces = near.pieces
    owner = {}
    for k, (i, j) in enumerate(zip(near._first.tolist(), near._second.tolist(), strict=True)):
        owner.setdefault(int(near._owner[k]), []).append((i, j))
    rng = np.random.default_rng(13)
    cutoff = 0.05
    checked = lower_bounded = 0
    for q in rng.uniform(-np.pi, np.pi, (25, 6)):
        placements = dense_robot.joint_placements_batch(q)[0]
        result = near.measure(placements, cutoff)
        for pair, piece_pairs in owner.items():
            exact = np.inf
            for i, j in piece_pairs:
                a = placements[pieces[i].joint] @ pieces[i].placement
                b = placements[pieces[j].joint] @ pieces[j].placement
                fresh = coal.DistanceResult()
                exact = min(
                    exact,
                    coal.distance(
                        pieces[i].shape,
                        coal.Transform3s(a[:3, :3], a[:3, 3]),
                        pieces[j].shape,
                        coal.Transform3s(b[:3, :3], b[:3, 3]),
                        coal.DistanceRequest(),
                        fresh,
                    ),
                )
            if exact < cutoff:
                checked += 1
                assert result.measured[pair]
                assert result.distance[pair] == pytest.approx(exact, abs=1e-6)
                gap = result.point_a[pair] - result.point_b[pair]
                assert np.linalg.norm(gap) == pytest.approx(abs(exact), abs=1e-6)
                if exact > 1e-4:
                    assert np.allclose(gap / np.linalg.norm(gap), result.normal[pair], atol=1e-6)
            else:
                lower_bounded += 1
                assert result.distance[pair] <= exact + 1e-6
        subset = np.array([0, len(near) - 1])
        partial = near.measure(placements, cutoff, only=subset)
        assert np.all(np.isinf(np.delete(partial.distance, subset)))
        assert np.allclose(partial.distance[subset], result.distance[subset], atol=1e-9)
    assert checked > 20 and lower_bounded > 20, (checked, lower_bounded)


def test_motion_bounds_bound_how_far_a_pair_distance_changes(dense_robot):
    """Over random motions, the change of every pair's distance is within its motion bound,
    which is tighter than the lever bound."""
    near = dense_robot.near_pairs
    pairs = np.arange(len(near))
    rng = np.random.default_rng(11)
    tighter = 0
    for q in rng.uniform(-np.pi, np.pi, (40, 6)):
        dq = rng.normal(0.0, 0.05, (3, 6))
        reference = dense_robot.joint_placements_batch(q)[0]
        moved = dense_robot.joint_placements_batch(q + dq)
        bound = near.motion_bound(reference, moved, pairs)
        d0 = near.measure(reference, cutoff=np.inf).distance
        for k in range(3):
            d1 = near.measure(moved[k], cutoff=np.inf).distance
            assert np.all(np.abs(d1 - d0) <= bound[k] + 1e-6)
            tighter += int(np.sum(bound[k] < near.levers @ np.abs(dq[k])))
    assert tighter > 0.9 * 40 * 3 * len(near)


def test_motion_bounds_from_several_references_and_pair_subsets_agree_with_one_at_a_time(
    dense_robot,
):
    """The batched forms the shield uses (A anchors at once, a subset of the pairs) give
    exactly what one reference and every pair give, column by column."""
    near = dense_robot.near_pairs
    rng = np.random.default_rng(12)
    references = dense_robot.joint_placements_batch(rng.uniform(-np.pi, np.pi, (4, 6)))
    moved = dense_robot.joint_placements_batch(rng.uniform(-np.pi, np.pi, (7, 6)))
    every = np.arange(len(near))
    subset = rng.choice(every, size=max(1, len(near) // 2), replace=False)
    batched = near.motion_bound(references, moved, subset)
    assert batched.shape == (4, 7, len(subset))
    for a, reference in enumerate(references):
        one = near.motion_bound(reference, moved, every)
        assert one.shape == (7, len(near))
        assert np.allclose(batched[a], one[:, subset], rtol=0.0, atol=1e-12)
    assert near.motion_bound(references[0], moved, every[:0]).shape == (7, 0)
    assert near.motion_bound(references, moved, every[:0]).shape == (4, 7, 0)


def test_anchor_coverage_is_its_numpy_twin(dense_robot):
    """Which ticks of a motion some measured configuration vouches for, compiled and in
    NumPy, at seeded random anchors, motions, pair subsets and allowances: the same answer,
    with covered and uncovered ticks, and anchors that cannot vouch at all (-inf)."""
    near = dense_robot.near_pairs
    rng = np.random.default_rng(17)
    covered = uncovered = 0
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, 6)
        anchors = dense_robot.joint_placements_batch(q + rng.normal(0.0, 0.1, (5, 6)))
        ticks = dense_robot.joint_placements_batch(q + rng.normal(0.0, 0.1, (12, 6)))
        pairs = np.sort(rng.choice(len(near), int(rng.integers(1, len(near) + 1)), replace=False))
        known = np.array([near.measure(a, cutoff=np.inf).distance[pairs] for a in anchors])
        known[rng.random(known.shape) < 0.2] = -np.inf  # not measured there
        allowed = rng.uniform(-0.01, 0.05, len(pairs))
        compiled = near.coverage(anchors, known, ticks, pairs, allowed)
        reference = near.coverage_reference(anchors, known, ticks, pairs, allowed)
        np.testing.assert_array_equal(compiled, reference)
        covered += int(compiled.sum())
        uncovered += int((~compiled).sum())
    assert covered > 100 and uncovered > 100, (covered, uncovered)
