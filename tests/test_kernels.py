"""The compiled kernels against their NumPy twins and the formulas they stand for (seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from aapf_service import kernels
from aapf_service.fields import surface_distance_matrix, surface_distance_matrix_reference
from aapf_service.shield import doubtful_pairs_reference


def test_surface_distances_equal_the_numpy_matrix_and_the_plain_formula(rng):
    points, centers = rng.uniform(-1, 1, (9, 3)), rng.uniform(-1, 1, (13, 3))
    point_radii, radii = rng.uniform(0, 0.1, 9), rng.uniform(0, 0.3, 13)
    compiled = surface_distance_matrix(points, point_radii, centers, radii)
    plain = (
        np.linalg.norm(points[:, None] - centers[None], axis=2)
        - point_radii[:, None]
        - radii[None, :]
    )
    np.testing.assert_allclose(compiled, plain, atol=1e-14)
    np.testing.assert_allclose(
        surface_distance_matrix_reference(points, point_radii, centers, radii), plain, atol=1e-8
    )
    assert np.any(compiled < 0.0) and np.any(compiled > 0.0)  # overlapping and apart pairs
    # strided views and no obstacles take the same path
    np.testing.assert_allclose(
        surface_distance_matrix(points[::2], point_radii[::2], centers, radii), plain[::2]
    )
    assert surface_distance_matrix(points, point_radii, centers[:0], radii[:0]).shape == (9, 0)


def test_nearest_gaps_are_the_column_minima_of_the_distance_matrix(rng):
    points, centers = rng.uniform(-1, 1, (9, 3)), rng.uniform(-1, 1, (300, 3))
    point_radii, radii = rng.uniform(0, 0.1, 9), rng.uniform(0, 0.3, 300)
    expected = surface_distance_matrix(points, point_radii, centers, radii).min(axis=0)
    np.testing.assert_allclose(
        kernels.nearest_gaps(centers, radii, points, point_radii), expected, atol=1e-15
    )
    assert kernels.nearest_gaps(centers[:0], radii[:0], points, point_radii).shape == (0,)


def test_the_obstacles_within_reach_are_those_whose_gap_is_within_it_and_the_moving_ones(rng):
    """Which obstacles are within their reach of a sphere, with the bounding-box shortcut: the
    same as each gap compared with the reach, for obstacles inside and outside the box,
    reaches of zero and far, one reach for all and one each; an obstacle with a velocity is
    always in; with no spheres only the moving ones are."""
    points, centers = rng.uniform(-0.3, 0.3, (9, 3)), rng.uniform(-1.5, 1.5, (3000, 3))
    point_radii, radii = rng.uniform(0, 0.1, 9), rng.uniform(0, 0.05, 3000)
    still = np.zeros((3000, 3))
    gaps = kernels.nearest_gaps(centers, radii, points, point_radii)
    zeros = np.zeros(3000)
    for reach, each in ((0.0, zeros), (0.3, zeros), (0.1, rng.uniform(0.0, 1.0, 3000))):
        kept = kernels.within_reach_indices(centers, radii, each, reach, still, points, point_radii)
        np.testing.assert_array_equal(kept, np.flatnonzero(gaps <= reach + each))
        assert 0 < kept.size < 3000
    moving = still.copy()
    moving[[5, 2999], 1] = 0.1
    kept = kernels.within_reach_indices(centers, radii, zeros, 0.0, moving, points, point_radii)
    np.testing.assert_array_equal(kept, np.union1d(np.flatnonzero(gaps <= 0.0), [5, 2999]))
    none = kernels.within_reach_indices(
        centers, radii, zeros, 1.0, moving, points[:0], point_radii[:0]
    )
    np.testing.assert_array_equal(none, [5, 2999])


def test_nearest_centers_are_numpys_argmin_and_its_distance(rng):
    points, centers = rng.uniform(-1, 1, (500, 3)), rng.uniform(-1, 1, (7, 3))
    centers[3] = centers[1]  # a duplicate centre: the first of a tie owns, as argmin says
    owner, distance = kernels.nearest_centers(points, centers)
    matrix = np.linalg.norm(points[:, None] - centers[None], axis=2)
    np.testing.assert_array_equal(owner, np.argmin(matrix, axis=1))
    np.testing.assert_allclose(distance, matrix.min(axis=1), atol=1e-15)
    assert 3 not in owner and 1 in owner


def test_largest_displacements_are_the_largest_distances_from_the_start(rng):
    positions = rng.normal(0.0, 0.2, (17, 8, 3))
    start = rng.normal(0.0, 0.2, (8, 3))
    expected = np.linalg.norm(positions - start[None], axis=2).max(axis=0)
    np.testing.assert_allclose(kernels.largest_displacements(positions, start), expected)


def test_excursions_are_the_largest_joint_distances_from_the_origin(rng):
    for count in (1, 2, 40):
        samples = rng.normal(0.0, 1.0, (count, 6))
        for origin in (samples[0], rng.normal(0.0, 1.0, 6)):
            expected = np.max(np.abs(samples - origin[None]), axis=0)
            np.testing.assert_array_equal(kernels.excursions(samples, origin), expected)


@pytest.mark.parametrize("obstacles", [0, 1, 37])
def test_doubtful_pairs_are_their_numpy_twins(rng, obstacles):
    """Every split of the pairs is reached: none in doubt, some, all (and no obstacles)."""
    spheres, base, pairs = 9, 3, 25
    first = rng.integers(0, spheres, pairs)
    second = rng.integers(0, spheres + base, pairs)
    splits: dict[str, set[str]] = {"obstacle": set(), "self": set()}
    for scale in (0.0, 0.05, 0.2, 10.0):
        reach = np.concatenate((rng.uniform(0.5 * scale, scale, spheres), np.zeros(base)))
        lowest = 0.0 if scale == 0.0 else -0.01  # no reach, no margin closed: none in doubt
        obstacle_slack = rng.uniform(lowest, 0.3, (spheres, obstacles))
        self_slack = rng.uniform(lowest, 0.3, pairs)
        got = kernels.doubtful_pairs(reach, obstacle_slack, self_slack, first, second)
        expected = doubtful_pairs_reference(reach, obstacle_slack, self_slack, first, second)
        for kind, g, e, total in zip(
            splits, got, expected, (spheres * obstacles, pairs), strict=True
        ):
            assert g.dtype == np.int64
            np.testing.assert_array_equal(g, e)
            splits[kind].add("none" if g.size == 0 else "all" if g.size == total else "some")
    assert splits["self"] == {"none", "some", "all"}
    assert splits["obstacle"] == ({"none"} if obstacles == 0 else {"none", "some", "all"})


def test_deepest_incursion_against_moving_and_standing_spheres(rng):
    """Pairs with a moving second sphere (self pairs) and a standing one (obstacles): the
    deepest ``allowed - gap`` over every tick and pair, as a plain NumPy expression."""
    ticks, spheres = 11, 6
    positions = rng.normal(0.0, 0.3, (ticks, spheres, 3))
    first = rng.integers(0, spheres, 20)
    second = rng.integers(0, spheres, 20)
    first_radii, second_radii = rng.uniform(0, 0.1, 20), rng.uniform(0, 0.1, 20)
    allowed = rng.uniform(0.0, 0.05, 20)

    def plain(second_centres: np.ndarray) -> float:
        gap = (
            np.linalg.norm(positions[:, first] - second_centres[:, second], axis=2)
            - first_radii[None]
            - second_radii[None]
        )
        return float((allowed[None] - gap).max())

    moving = kernels.deepest_incursion(
        positions, first, positions, second, first_radii, second_radii, allowed
    )
    assert moving == np.float64(plain(positions))
    obstacles = rng.normal(0.0, 0.3, (1, spheres, 3))
    standing = kernels.deepest_incursion(
        positions, first, obstacles, second, first_radii, second_radii, allowed
    )
    np.testing.assert_allclose(standing, plain(np.repeat(obstacles, ticks, axis=0)), atol=1e-15)
    empty = np.zeros(0, dtype=np.int64)
    none = kernels.deepest_incursion(
        positions, empty, positions, empty, np.zeros(0), np.zeros(0), np.zeros(0)
    )
    assert none == -np.inf


def test_compiled_motion_bounds_equal_their_numpy_twin(rng, dense_robot):
    near = dense_robot.near_pairs
    references = dense_robot.joint_placements_batch(rng.uniform(-np.pi, np.pi, (5, 6)))
    moved = dense_robot.joint_placements_batch(rng.uniform(-np.pi, np.pi, (9, 6)))
    every = np.arange(len(near))
    subset = rng.choice(every, size=max(1, len(near) // 2), replace=False)
    for pairs in (every, subset):
        np.testing.assert_allclose(
            near.motion_bound(references, moved, pairs),
            near.motion_bound_reference(references, moved, pairs),
            rtol=0.0,
            atol=1e-12,
        )
        np.testing.assert_allclose(
            near.motion_bound(references[2], moved, pairs),
            near.motion_bound_reference(references[2], moved, pairs),
            rtol=0.0,
            atol=1e-12,
        )
    # the same anchor and tick: no motion at all
    same = near.motion_bound(references[1], references[1:2], every)
    np.testing.assert_allclose(same, 0.0, atol=1e-7)


def test_compiled_piece_screen_equals_its_numpy_twin(rng, dense_robot):
    """The near pairs' bounding-sphere screen: the far pairs' bounds, the close piece pairs in
    order with their gaps, and the placed pieces, at cutoffs that leave pairs on both sides,
    for every body pair and a subset."""
    near = dense_robot.near_pairs
    subset = np.array([1, len(near) - 2])
    sides = np.zeros(2, dtype=int)
    for q in rng.uniform(-np.pi, np.pi, (30, 6)):
        placements = dense_robot.joint_placements_batch(q)[0]
        for cutoff in (0.012, 0.05, 0.2):
            for only in (None, subset):
                index = near._subset(only)
                compiled = kernels.piece_screen(
                    placements,
                    near._piece_joint,
                    near._piece_center,
                    near._piece_radius,
                    near._piece_placement,
                    near._first[index],
                    near._second[index],
                    near._owner[index],
                    cutoff,
                    len(near),
                )
                reference = near.screen_reference(placements, cutoff, only)
                np.testing.assert_array_equal(compiled[1], reference[1])
                np.testing.assert_array_equal(compiled[3], reference[3])
                for got, expected in zip(compiled, reference, strict=True):
                    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-12)
                sides += (len(compiled[1]) > 0, np.isfinite(compiled[0]).any())
    assert np.all(sides > 10), sides  # close pairs and far pairs both met, often


def test_a_stops_ticks_from_its_phases_are_ruckigs_own_numbers(rng):
    """The compiled evaluation of a stop's ticks equals ``Trajectory.at_time`` bit for bit, on
    seeded stops from rest, from steady motion and from states beyond the limits (Ruckig then
    brakes first: both brake phases, the phases after, the end and past it), at the planner's
    500 and 125 Hz from the stop's start and from later on."""
    from aapf_service.smoothing import (
        MotionLimits,
        SmoothedState,
        StopPlanner,
        jerk_profile,
        positions_at,
        sample_every,
    )

    planner = StopPlanner(MotionLimits())
    braked = phases_met = 0
    for _ in range(300):
        moving = rng.integers(0, 2, 6)
        state = SmoothedState(
            rng.uniform(-3.0, 3.0, 6),
            rng.uniform(-1.5, 1.5, 6) * moving,  # up to 1.5 times the velocity limit
            rng.uniform(-4.0, 4.0, 6) * rng.integers(0, 2, 6),  # and twice the acceleration
        )
        stop = planner.plan(state)
        rows = jerk_profile(stop)
        assert rows is not None and rows.shape == (6, kernels.JERK_PROFILE_COLUMNS)
        braked += bool(np.any(rows[:, 38] > 0.0))
        phases_met += int(np.count_nonzero(rows[:, :7] > 0.0))
        for start, period in ((0.0, 0.002), (0.0123, 0.008)):
            times, positions = sample_every(stop, start, period)
            np.testing.assert_array_equal(positions, positions_at(stop, times))
        after = np.array([stop.duration + 0.5])
        np.testing.assert_array_equal(
            kernels.jerk_profile_positions(after, rows, stop.duration), positions_at(stop, after)
        )
    assert braked > 50 and phases_met > 300 * 6  # brakes met, and more than one phase a joint


def test_kernels_are_compiled_at_import_and_refuse_other_types():
    """No tick waits for a compiler: one signature each, compiled when imported; another dtype
    is refused rather than compiled."""
    for kernel in (
        kernels.chain_placements,
        kernels.points_at,
        kernels.surface_distances,
        kernels.nearest_gaps,
        kernels.largest_displacements,
        kernels.deepest_incursion,
        kernels.motion_bounds,
        kernels.nearest_centers,
        kernels.piece_screen,
        kernels.within_reach_indices,
        kernels.sphere_damper_rows,
        kernels.chain_kinematics,
        kernels.floor_lowest,
        kernels.pair_gaps,
        kernels.jerk_profile_positions,
    ):
        assert len(kernel.signatures) == 1, kernel
    with pytest.raises(TypeError):
        kernels.largest_displacements(np.zeros((2, 3, 3), dtype=np.float32), np.zeros((3, 3)))


def test_self_pair_gaps_are_their_numpy_twins(dense_robot, rng):
    """The self pairs' surface distances, compiled and in NumPy, at seeded random
    configurations: equal to round-off, overlapping and apart pairs among them."""
    from aapf_service.clearance import ArmClearance
    from aapf_service.config import ServiceConfig

    arm = ArmClearance(dense_robot, ServiceConfig().clearance)
    signs = set()
    for q in rng.uniform(-np.pi, np.pi, (20, 6)):
        positions = dense_robot.configuration(q).point_positions
        compiled = arm.self_distances(positions)
        np.testing.assert_allclose(compiled, arm.self_distances_reference(positions), atol=1e-14)
        signs |= set(np.sign(compiled).tolist())
    assert {-1.0, 1.0} <= signs


def test_sphere_damper_rows_are_their_numpy_twins(dense_robot, rng):
    """The sphere pairs' dampers, compiled and in NumPy, at seeded random configurations
    among moving obstacles, with the arm commanded at random velocities: the same rows in the
    same order, obstacle and self pairs both present, obstacles closing and receding."""
    import dataclasses

    from aapf_service.clearance import ArmClearance
    from aapf_service.config import ServiceConfig
    from aapf_service.obstacles import ObstacleArrays
    from aapf_service.protocol import Sphere

    arm = ArmClearance(dense_robot, ServiceConfig().clearance)
    obstacle_rows = self_rows = closing = 0
    for k, q in enumerate(rng.uniform(-np.pi, np.pi, (30, 6))):
        config = dense_robot.configuration(q)
        spheres = [
            Sphere(
                f"s{i}",
                tuple(rng.uniform(-0.6, 0.6, 3)),
                float(rng.uniform(0.01, 0.1)),
                0.1,
                velocity=tuple(rng.normal(0.0, 0.3, 3)),
            )
            for i in range(40 if k % 5 else 0)  # some configurations without obstacles
        ]
        obstacles = ObstacleArrays.pack(spheres, 1e-4)
        velocity = rng.normal(0.0, 0.5, 6)
        distances = arm.distances(config, obstacles)
        rows, bounds = arm.sphere_rows(config, obstacles, distances, velocity)
        rows_ref, bounds_ref = arm.sphere_rows_reference(config, obstacles, distances, velocity)
        assert rows.shape == rows_ref.shape
        np.testing.assert_allclose(rows, rows_ref, atol=1e-12)
        np.testing.assert_allclose(bounds, bounds_ref, atol=1e-12)
        # how many rows each kind of pair gave: the same call with the other kind out of reach
        no_self = dataclasses.replace(distances, self=np.full_like(distances.self, np.inf))
        from_obstacles = len(arm.sphere_rows(config, obstacles, no_self, velocity)[1])
        obstacle_rows += from_obstacles
        self_rows += len(bounds) - from_obstacles
        closing += int(np.sum(bounds < 0.0))
    assert obstacle_rows > 50 and self_rows > 50 and closing > 10, (
        obstacle_rows,
        self_rows,
        closing,
    )
