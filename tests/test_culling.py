"""The obstacle cull: what it leaves out is provably far from the arm, whatever the motion."""

from __future__ import annotations

import numpy as np
import pytest

from aapf_service.bench.scenes import surface_cloud
from aapf_service.culling import CullParams, NearbyObstacles, SourceObstacles, within_reach
from aapf_service.errors import ConfigError
from aapf_service.fields import surface_distance_matrix
from aapf_service.perception import ObstacleStore, pack_set
from aapf_service.protocol import ObstacleSet, Sphere


def cloud_source(count: int, seed: int, version: int = 1) -> SourceObstacles:
    message = ObstacleSet(0.0, 1.0, surface_cloud(count, seed))
    return SourceObstacles(pack_set("camera", message, 1e-4), version)


def test_left_out_obstacles_are_beyond_the_bound_while_the_arm_moves(dense_robot):
    """Random configurations and motions smaller than the rebuild distance: every obstacle
    left out is at least ``omitted_clearance`` from every control sphere, and beyond its own
    influence plus what is left of the skin; both small and tree-screened sources."""
    rng = np.random.default_rng(2)
    params = CullParams(skin=0.2, rebuild_distance=0.05)
    checked = kept_some = 0
    for trial in range(12):
        cull = NearbyObstacles(params)
        sources = {"camera": cloud_source(3000, trial), "small": cloud_source(40, 100 + trial)}
        q = rng.uniform(-np.pi, np.pi, 6)
        q[1] = rng.uniform(-2.5, -0.6)  # mostly above the floor
        for _ in range(4):
            q = q + rng.normal(0.0, 0.01, 6)
            positions = dense_robot.configuration(q).point_positions
            near, omitted = cull.select(sources, positions, dense_robot.radii)
            kept = set(near.ids)
            kept_some += len(kept) > 0
            for source in sources.values():
                arrays = source.arrays
                left = np.array([k for k, i in enumerate(arrays.ids) if i not in kept], dtype=int)
                if not left.size:
                    continue
                distance = surface_distance_matrix(
                    positions, dense_robot.radii, arrays.centers[left], arrays.radii[left]
                ).min(axis=0)
                assert np.all(distance >= omitted - 1e-9)
                assert omitted >= params.skin - params.rebuild_distance - 1e-9
                checked += left.size
    assert checked > 10_000 and kept_some > 20


def test_the_same_selection_is_returned_until_something_changes(dense_robot):
    cull = NearbyObstacles()
    sources = {"camera": cloud_source(2000, 0)}
    positions = dense_robot.configuration(np.zeros(6)).point_positions
    first, _ = cull.select(sources, positions, dense_robot.radii)
    again, _ = cull.select(sources, positions + 0.001, dense_robot.radii)
    assert again is first
    sources["camera"] = cloud_source(2000, 1, version=2)
    changed, _ = cull.select(sources, positions, dense_robot.radii)
    assert changed is not first
    moved, _ = cull.select(sources, positions + 0.2, dense_robot.radii)
    assert moved is not changed and cull.rebuilds == 2


def test_moving_spheres_are_always_kept(dense_robot):
    far = Sphere("ball", (5.0, 5.0, 5.0), 0.05, 0.05, velocity=(-1.0, -1.0, -1.0))
    still = Sphere("rock", (5.0, -5.0, 5.0), 0.05, 0.05)
    message = ObstacleSet(0.0, 1.0, (far, still))
    sources = {"camera": SourceObstacles(pack_set("camera", message, 1e-4), 1)}
    positions = dense_robot.configuration(np.zeros(6)).point_positions
    near, omitted = NearbyObstacles().select(sources, positions, dense_robot.radii)
    assert near.ids == ("camera/ball",)
    assert omitted == pytest.approx(CullParams().skin)


def test_cull_parameters_are_checked():
    with pytest.raises(ConfigError):
        CullParams(skin=0.05)
    with pytest.raises(ConfigError):
        CullParams(skin=0.3, rebuild_distance=0.3)
    with pytest.raises(ConfigError):
        CullParams(skin=0.3, stop_skin=0.2)
    with pytest.raises(ConfigError):
        CullParams(stop_skin=1.0, stop_rebuild_distance=1.0)


def test_the_shield_checks_every_obstacle_when_a_stop_could_leave_the_selection(dense_robot):
    """Moving at 1 rad/s, the stop reaches further than a selection bound of 2 cm: the shield
    asks for every obstacle, and one in the way makes it intervene."""
    from aapf_service.clearance import ArmClearance, ClearanceParams
    from aapf_service.obstacles import Obstacle, ObstacleArrays
    from aapf_service.shield import StopShield
    from aapf_service.smoothing import MotionLimits, SmoothedState

    shield = StopShield(ArmClearance(dense_robot, ClearanceParams()), MotionLimits(), 0.008)
    q = np.array([0.0, -1.2, 1.0, -1.4, -1.57, 0.0])
    velocity = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    current = SmoothedState(q, velocity, np.zeros(6))
    candidate = SmoothedState(q + velocity * 0.008, velocity, np.zeros(6))
    stop = shield.stop_trajectory(candidate)
    ahead = np.array(stop.at_time(stop.duration)[0])
    tip = dense_robot.configuration(ahead).grasp_position
    blocker = ObstacleArrays.pack((Obstacle("wall", tuple(tip), 0.05, 0.02),), 1e-4)
    asked: list[float] = []

    def within(positions: np.ndarray, reach: float) -> ObstacleArrays:
        """The blocker if it is within ``reach`` of the spheres at ``positions``."""
        np.testing.assert_allclose(positions, dense_robot.configuration(q).point_positions)
        asked.append(reach)
        gap = surface_distance_matrix(
            positions, dense_robot.radii, blocker.centers, blocker.radii
        ).min()
        return blocker if gap <= reach else empty

    empty = ObstacleArrays.pack((), 1e-4)
    decision = shield.choose(current, candidate, empty, None, 1, 0.02, within)
    # asked for as far as the stop can carry a sphere, which is past the blocker
    assert asked and asked[0] > 0.02 and decision.intervened
    # the caller's distances at the current state (the arm's own pairs) are kept, the obstacle
    # pairs taken against the wider set: the same decision
    shield.reset()
    arm = shield.clearance
    given = arm.distances(dense_robot.configuration(q), empty)
    again = shield.choose(current, candidate, empty, given, 1, 0.02, within)
    assert again.intervened and len(asked) == 2
    np.testing.assert_array_equal(again.state.position, decision.state.position)
    shield.reset()
    unchecked = shield.choose(current, candidate, empty, None, 1, np.inf, within)
    assert len(asked) == 2 and not unchecked.intervened


def test_obstacles_within_reach_are_exactly_those_that_close(dense_robot):
    """``within_reach`` on large and small sources, scalar and per-obstacle reach:
    it keeps every obstacle whose surface gap to a control sphere is at most the reach, and
    no other (checked against the full distance matrix)."""
    rng = np.random.default_rng(5)
    kept_some = left_some = 0
    for trial in range(6):
        positions = dense_robot.configuration(rng.uniform(-np.pi, np.pi, 6)).point_positions
        for source in (cloud_source(3000, trial), cloud_source(40, 50 + trial)):
            arrays = source.arrays
            gaps = surface_distance_matrix(
                positions, dense_robot.radii, arrays.centers, arrays.radii
            ).min(axis=0)
            for reach, each in ((0.3, None), (0.1, rng.uniform(0.0, 0.6, len(arrays)))):
                kept = within_reach(source, positions, dense_robot.radii, reach, each)
                expected = np.flatnonzero(gaps <= reach + (0.0 if each is None else each))
                np.testing.assert_array_equal(kept, expected)
                kept_some += int(kept.size > 0)
                left_some += int(kept.size < len(arrays))
    assert kept_some > 6 and left_some > 6


def test_the_store_gives_the_shield_every_obstacle_within_reach_of_every_source(dense_robot):
    """Within the wider list's skin the store answers with that list (all it needs, and the
    same object while the arm stays near its reference); beyond it, with everything."""
    store = ObstacleStore(1e-4, cull=CullParams(stop_skin=0.6, stop_rebuild_distance=0.1))
    store.update("camera", ObstacleSet(0.0, 1.0, surface_cloud(3000, 1)), 0.0)
    store.update("table", ObstacleSet(0.0, 1.0, surface_cloud(30, 2)), 0.0)
    q = np.array([0.0, -1.2, 1.0, -1.4, -1.57, 0.0])
    positions = dense_robot.configuration(q).point_positions
    merged = store.arrays
    gaps = surface_distance_matrix(positions, dense_robot.radii, merged.centers, merged.radii).min(
        axis=0
    )
    for reach in (0.1, 0.4):
        needed = {i for i, gap in zip(merged.ids, gaps, strict=True) if gap <= reach}
        given = store.within(positions, dense_robot.radii, reach)
        assert needed <= set(given.ids) and len(needed) > 0 and len(given) < len(merged)
    moved = dense_robot.configuration(q + 0.01).point_positions
    assert store.within(moved, dense_robot.radii, 0.4) is given
    assert store.within(positions, dense_robot.radii, 0.7) is merged


def test_the_shields_reach_is_how_far_its_stops_carry_a_sphere(dense_robot):
    """Seeded random states: the reach the shield asks with is the largest displacement of a
    control sphere at its stops' ticks (each placed afresh by forward kinematics), or the
    joints' lever bound where that already leaves enough room; a selection bound between the
    two no longer sends the shield to the wide list."""
    from aapf_service.clearance import ArmClearance, ClearanceParams
    from aapf_service.obstacles import ObstacleArrays
    from aapf_service.shield import StopShield
    from aapf_service.smoothing import MotionLimits, SmoothedState, sample_every

    shield = StopShield(ArmClearance(dense_robot, ClearanceParams()), MotionLimits(), 0.008)
    rng = np.random.default_rng(31)
    empty = ObstacleArrays.pack((), 1e-4)
    asked: list[float] = []

    def within(positions: np.ndarray, reach: float) -> ObstacleArrays:
        asked.append(reach)
        return empty

    spared = 0
    for _ in range(20):
        q = rng.uniform(-2.5, 2.5, 6)
        velocity = rng.uniform(-1.0, 1.0, 6)
        current = SmoothedState(q, velocity, np.zeros(6))
        candidate = SmoothedState(q + velocity * 0.008, velocity, np.zeros(6))
        stops = [shield.stop_trajectory(candidate), shield.stop_trajectory(current)]
        start = dense_robot.configuration(q).point_positions
        moved = 0.0
        for stop in stops:
            for position in sample_every(stop, 0.0, 0.008)[1]:
                at = dense_robot.configuration(position).point_positions
                moved = max(moved, float(np.max(np.linalg.norm(at - start, axis=1))))
        exact = shield._reach(q, start, stops, enough=0.0)
        bound = shield._reach(q, start, stops, enough=np.inf)
        assert exact == pytest.approx(moved, abs=1e-9)
        assert bound >= exact - 1e-12 and bound > 1.2 * exact
        between = (exact + bound) / 2.0
        assert shield._reach(q, start, stops, enough=between) == pytest.approx(exact)
        # a selection that leaves out nothing within the exact reach is not widened
        safety = shield.clearance.params.safety_distance
        asked.clear()
        shield.reset()
        shield.choose(current, candidate, empty, None, 1, between + safety, within)
        spared += int(not asked)
    assert spared == 20
