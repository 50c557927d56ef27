"""The perception's memory of what the arm hides (perception/memory.py): an obstacle the arm
comes near, or passes in front of, stays in the obstacle sets; what left is forgotten."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from aapf_service.errors import ConfigError
from aapf_service.protocol import Sphere
from aapf_service.scene import Body
from perception.depth import depth_points_in_world, sensor_in_world
from perception.memory import MemoryParams, RayView, VoxelMemory, enclosing
from perception.pipeline import CloudParams, CloudPipeline
from perception.self_filter import RobotSurface

VOXEL = 0.04
REMEMBERING = CloudParams(memory=MemoryParams(enabled=True))
"""The pipeline with the memory on (it is off by default: see perception/memory.py)."""


# -- the pieces -------------------------------------------------------------------------------
def test_the_enclosing_sphere_holds_both_and_is_no_larger_than_needed(rng):
    """Seeded random pairs, nested ones among them: every point of both spheres lies in the
    union, and its radius is half the pair's extent along the line of their centres (or the
    larger sphere when one holds the other)."""
    nested = 0
    for _ in range(300):
        a = Sphere("a", tuple(rng.normal(size=3) * 0.02), float(rng.uniform(0.005, 0.05)), 0.08)
        b = Sphere("b", tuple(rng.normal(size=3) * 0.02), float(rng.uniform(0.005, 0.05)), 0.08)
        union = enclosing(a, b)
        gap = float(np.linalg.norm(np.subtract(a.center, b.center)))
        if gap + min(a.radius, b.radius) <= max(a.radius, b.radius):
            nested += 1
            assert union.radius == pytest.approx(max(a.radius, b.radius))
        else:
            assert union.radius == pytest.approx((gap + a.radius + b.radius) / 2.0)
        assert union.id == "a"
        for s in (a, b):
            directions = rng.normal(size=(50, 3))
            directions /= np.linalg.norm(directions, axis=1)[:, None]
            points = np.asarray(s.center) + s.radius * directions
            assert np.all(np.linalg.norm(points - union.center, axis=1) <= union.radius + 1e-12)
    assert 10 < nested < 290


def test_a_ray_view_sees_past_what_is_in_front_of_a_wall_and_not_behind_it():
    """A sensor at the origin looking along +x (its z axis) at a wall 2 m away: points on the
    rays short of the wall are seen free, points behind it or just in front of it are not;
    directions without any return are free."""
    rotation = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # z -> world x
    y, z = np.meshgrid(np.linspace(-0.5, 0.5, 60), np.linspace(-0.5, 0.5, 60))
    wall = np.column_stack((np.full(y.size, 2.0), y.ravel(), z.ravel()))
    view = RayView(wall, rotation, np.zeros(3), bin_degrees=1.0)
    probes = np.array([[1.0, 0.1, 0.1], [1.97, 0.0, -0.2], [2.5, 0.2, 0.0], [1.99, 0.0, 0.0]])
    assert view.seen_free(probes, 0.04).tolist() == [True, False, False, False]
    assert view.seen_free(probes, 0.5).tolist() == [True, False, False, False]
    assert view.seen_free(probes, 0.0).tolist() == [True, True, False, True]
    behind_the_sensor = np.array([[-1.0, 0.0, 0.0]])
    assert view.seen_free(behind_the_sensor, 0.04).tolist() == [True]  # no return that way


def test_memory_parameters_are_checked():
    for changes in ({"hold": -1.0}, {"ray_bin": 0.0}, {"see_through": float("nan")}):
        with pytest.raises(ConfigError, match="memory"):
            MemoryParams(**changes)


def ball(center, velocity=(0.0, 0.0, 0.0)) -> Sphere:
    return Sphere("b", tuple(center), 0.03, 0.08, velocity=tuple(velocity))


def cell(point) -> np.ndarray:
    return np.floor(np.asarray(point, dtype=float).reshape(-1, 3) / VOXEL).astype(np.int64)


def test_a_hidden_voxel_is_kept_until_seen_free_or_too_old():
    """One voxel seen, then lacking: kept while something is in front of it or the self-filter
    removed points in it; forgotten when a frame sees past it, or ``hold`` after it was last
    seen; never kept with the memory off."""
    rotation, origin = np.eye(3), np.zeros(3)  # a sensor at the origin looking along +z
    centre = np.array([0.01, 0.01, 1.01])
    seen = ball(centre)
    wall = np.array([[0.01, 0.01, 2.0]])
    in_front = np.array([[0.01, 0.01, 0.5]])
    none = np.zeros((0, 3), np.int64)
    memory = VoxelMemory(MemoryParams(enabled=True, hold=1.0), VOXEL)

    def frame(stamp, spheres, returns, filtered=none):
        cells = cell([s.center for s in spheres]) if spheres else none
        means = np.array([s.center for s in spheres]).reshape(-1, 3)
        view = RayView(returns, rotation, origin, 1.0)
        return memory.recall(stamp, tuple(spheres), cells, means, filtered, view)

    assert frame(0.0, [seen], np.vstack((centre, wall))).spheres == (seen,)
    hidden = frame(0.1, [], in_front)  # the arm in front of it
    assert hidden.spheres == (seen,) and hidden.held == 1
    masked = frame(0.2, [], wall, filtered=cell(centre))  # the arm in its voxel: no evidence
    assert masked.spheres == (seen,) and masked.held == 1
    assert frame(1.1, [], in_front).held == 0  # last seen 1.1 s ago: expired
    assert frame(1.2, [seen], np.vstack((centre, wall))).spheres == (seen,)  # seen again
    cleared = frame(1.3, [], wall)  # the wall seen through it
    assert cleared.spheres == () and cleared.seen_free == 1
    assert frame(1.4, [], in_front).spheres == ()  # forgotten is forgotten
    off = VoxelMemory(MemoryParams(enabled=False), VOXEL)
    view = RayView(in_front, rotation, origin, 1.0)
    off.recall(0.0, (seen,), cell(centre), centre[None], none, None)
    assert off.recall(0.1, (), none, np.zeros((0, 3)), none, view).spheres == ()


def test_a_voxel_seen_in_fewer_frames_than_settled_is_kept_only_briefly():
    """What appeared in one or two frames may be passing by (a ball before it has a velocity):
    hidden, it is kept ``hold_moving``; one seen in ``settled`` frames is kept ``hold``."""
    rotation, origin = np.eye(3), np.zeros(3)
    none = np.zeros((0, 3), np.int64)
    in_front = RayView(np.array([[0.01, 0.01, 0.5]]), rotation, origin, 1.0)
    centre = np.array([0.01, 0.01, 1.01])
    for sightings, kept in ((2, False), (3, True)):
        memory = VoxelMemory(MemoryParams(True, hold=5.0, hold_moving=0.3, settled=3), VOXEL)
        for k in range(sightings):
            memory.recall(0.1 * k, (ball(centre),), cell(centre), centre[None], none, None)
        later = memory.recall(1.0, (), none, np.zeros((0, 3)), none, in_front)
        assert (later.held == 1) is kept, sightings


def test_a_hidden_moving_voxel_goes_on_moving_and_is_dropped_where_it_is_seen():
    """A voxel with a velocity, then hidden: held where it has gone since (moved along its
    velocity), for ``hold_moving`` at most; dropped when the frame has a voxel where it went."""
    rotation, origin = np.eye(3), np.zeros(3)
    none = np.zeros((0, 3), np.int64)
    memory = VoxelMemory(MemoryParams(enabled=True, hold_moving=0.3), VOXEL)
    start = np.array([0.21, 0.01, 1.01])
    moving = ball(start, (-0.6, 0.0, 0.0))
    memory.recall(0.0, (moving,), cell(start), start[None], none, None)
    arm = np.array([[x, 0.01, 0.6] for x in np.linspace(-0.3, 0.3, 40)])  # in front of its path
    view = RayView(arm, rotation, origin, 1.0)
    held = memory.recall(0.1, (), none, np.zeros((0, 3)), none, view)
    assert held.held == 1
    np.testing.assert_allclose(held.spheres[0].center, start + [-0.06, 0.0, 0.0], atol=1e-12)
    assert held.spheres[0].velocity == moving.velocity
    assert memory.recall(0.35, (), none, np.zeros((0, 3)), none, view).held == 0  # too old
    memory.recall(1.0, (moving,), cell(start), start[None], none, None)
    there = start + [-0.06, 0.0, 0.0]
    found = ball(there, moving.velocity)
    again = memory.recall(1.1, (found,), cell(there), there[None], none, view)
    assert again.spheres == (found,)  # the one seen where it went, not a copy as well


# -- the class of problem: a rendered arm near a board, and in front of it ------------------------
@pytest.fixture(scope="module")
def surface(dense_robot) -> RobotSurface:
    return RobotSurface(dense_robot, step=0.005)


def tool_tip(robot, q) -> np.ndarray:
    model, data = robot.model, robot.model.createData()
    pin.forwardKinematics(model, data, np.asarray(q, float))
    pin.updateFramePlacements(model, data)
    tool0 = data.oMf[model.getFrameId("tool0")]
    return np.asarray(tool0.act(np.array([0.0, 0.0, robot.params.tool.length])))


def covered(points, spheres) -> np.ndarray:
    centres = np.array([s.center for s in spheres]).reshape(-1, 3)
    radii = np.array([s.radius for s in spheres])
    if len(centres) == 0:
        return np.zeros(len(points), dtype=bool)
    gaps = np.linalg.norm(points[:, None] - centres[None], axis=2) - radii[None]
    return np.asarray(np.min(gaps, axis=1) <= 0.0)


@pytest.mark.parametrize("gap", [0.005, 0.012, 0.02])
def test_a_board_the_gripper_comes_near_stays_covered_where_the_filter_takes_its_points(
    dense_robot, surface, gap
):
    """PyBullet renders the arm and a board below the gripper; after three frames 15 cm above
    it, the gripper moves down, frame by frame, to ``gap`` above the board (closer than the
    self-filter's 3 cm margin). Every point of the board covered in the third frame stays
    inside a published sphere in every frame
    (without the memory, the points near the gripper are not: the test reaches what it
    claims). Then the board is taken away: held while the arm is at it; with the arm swung
    away, no sphere is left where it was (nothing behind it: the camera sees past)."""
    from sim_robot.camera import CameraParams, DepthCamera
    from sim_robot.pybullet_backend import PyBulletUR5, SimParams

    q_low = np.array([0.3, -1.1, 1.6, -2.07, -1.57, 0.3])  # the tool pointing down
    tip = tool_tip(dense_robot, q_low)
    half = (0.12, 0.12, 0.01)
    board = Body("board", "box", (tip[0], tip[1], tip[2] - gap - half[2]), half_extents=half)
    camera = CameraParams(width=320, height=240, position=(1.4, -0.8, 1.2), target=tuple(tip))
    # shoulder lift: the gripper 15 cm up for three frames (the board settles in the memory),
    # then down
    ups = np.concatenate((np.full(2, 0.35), np.linspace(0.35, 0.0, 8)))
    world = PyBulletUR5(SimParams(), q_low, (board,))
    try:
        lens = DepthCamera(world.client, camera)

        def frame(pipeline: CloudPipeline, q, stamp: float):
            world.place(q)
            image = lens.image(stamp, round(10 * stamp))
            points = depth_points_in_world(image, 4.0, 2)
            return points, pipeline.process(points, q, stamp, sensor_in_world(image.pose))

        remembering = CloudPipeline(surface, REMEMBERING)
        forgetting = CloudPipeline(surface, CloudParams(memory=MemoryParams(enabled=False)))
        lost_without = 0
        for k, up in enumerate(ups):
            q = q_low + np.array([0.0, -up, up * 0.6, 0.0, 0.0, 0.0])
            points, result = frame(remembering, q, 0.1 * k)
            _, without = frame(forgetting, q, 0.1 * k)
            if k < 3:
                on_board = np.all(np.abs(points - board.center) <= np.array(half) + 0.003, axis=1)
                seen = covered(points[on_board], result.spheres)
                assert np.mean(seen) > 0.9  # all but the voxels of too few points
                first_points = points[on_board][seen]
                assert len(first_points) > 150
                assert np.linalg.norm(tool_tip(dense_robot, q) - tip) > 0.1
                continue
            inside = covered(first_points, result.spheres)
            assert np.all(inside), (k, np.count_nonzero(~inside))
            lost_without = max(
                lost_without, int(np.count_nonzero(~covered(first_points, without.spheres)))
            )
        assert lost_without > 20, lost_without  # the filter did take board points
        assert result.on_robot > 0

        # the board taken away: held while the arm is at it, forgotten once the arm is away
        world.remove_body(next(iter(world.bodies)))
        _, result = frame(remembering, q, 1.0)
        assert result.held > 0 and np.mean(covered(first_points, result.spheres)) > 0.2
        away = q_low + np.array([-1.5, -0.35, 0.21, 0.0, 0.0, 0.0])
        for k in range(2):
            _, result = frame(remembering, away, 1.1 + 0.1 * k)
        assert result.held == 0 and not np.any(covered(first_points, result.spheres))
    finally:
        world.close()


def test_a_board_the_arm_passes_in_front_of_is_kept_while_hidden(dense_robot, surface):
    """A board behind the forearm as the camera sees it: first the arm away, the board seen
    whole; then the arm swung between them. The board's points the arm hides are still
    covered (and the points it hides are many: the case is reached)."""
    from sim_robot.camera import CameraParams, DepthCamera
    from sim_robot.pybullet_backend import PyBulletUR5, SimParams

    q_away = np.array([-1.2, -1.2, 1.4, -1.8, -1.57, 0.0])
    q_front = np.array([0.0, -1.2, 1.4, -1.8, -1.57, 0.0])
    elbow = tool_tip(dense_robot, q_front)
    camera_at = np.array([1.5, -0.2, 0.9])
    direction = elbow - camera_at
    direction /= np.linalg.norm(direction)
    behind = elbow + 0.35 * direction  # the board past the wrist, as the camera looks
    half = (0.02, 0.25, 0.25)
    board = Body("board", "box", tuple(behind), half_extents=half)
    camera = CameraParams(width=320, height=240, position=tuple(camera_at), target=tuple(behind))
    world = PyBulletUR5(SimParams(), q_away, (board,))
    try:
        lens = DepthCamera(world.client, camera)
        pipeline = CloudPipeline(surface, REMEMBERING)
        world.place(q_away)
        image = lens.image(0.0, 0)
        points = depth_points_in_world(image, 4.0, 2)
        first = pipeline.process(points, q_away, 0.0, sensor_in_world(image.pose))
        on_board = np.all(np.abs(points - board.center) <= np.array(half) + 0.003, axis=1)
        whole = points[on_board][covered(points[on_board], first.spheres)]  # (in the crop box)
        world.place(q_front)
        image = lens.image(0.1, 1)
        now = depth_points_in_world(image, 4.0, 2)
        result = pipeline.process(now, q_front, 0.1, sensor_in_world(image.pose))
        visible = np.all(np.abs(now - board.center) <= np.array(half) + 0.003, axis=1)
        assert np.count_nonzero(visible) < np.count_nonzero(on_board) - 100  # the arm hides some
        assert result.held > 3
        assert np.all(covered(whole, result.spheres))
    finally:
        world.close()
