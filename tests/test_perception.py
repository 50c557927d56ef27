"""The depth perception path: images and clouds on the wire, depth to world points against
geometry known exactly, the self-filter against coal's distances to the meshes, the voxel
spheres' coverage."""

from __future__ import annotations

import math
from dataclasses import replace

import msgpack
import numpy as np
import pinocchio as pin
import pytest
from robot_surfaces import distance_to_robot, points_on_surfaces, robot_shapes

from aapf_service.errors import ConfigError
from aapf_service.protocol import (
    MAX_PAYLOAD_BYTES,
    MAX_SENSOR_PAYLOAD_BYTES,
    DepthImage,
    JointState,
    Keys,
    PointCloud,
    ProtocolError,
    SensorPose,
    decode_depth_image,
    decode_point_cloud,
    encode_depth_image,
    encode_joint_state,
    encode_obstacles,
    encode_point_cloud,
)
from perception.depth import cloud_points_in_world, depth_points_in_world, sensor_in_world
from perception.joint_history import JointHistory
from perception.memory import MemoryParams
from perception.pipeline import CloudParams, CloudPipeline
from perception.process import FrameObstacles, FrameParams
from perception.self_filter import RobotSurface
from perception.spheres import SphereParams, voxel_spheres

WIDTH, HEIGHT = 160, 120
FX = FY = 140.0
CX, CY = 79.5, 59.5


def look_at(eye, target) -> SensorPose:
    """An optical frame (z forward, y down) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = pin.Quaternion(np.column_stack((x, y, z)))
    return SensorPose(tuple(eye), (q.x, q.y, q.z, q.w))


def render_sphere(pose: SensorPose, centre, radius) -> np.ndarray:
    """Exact depth image of one sphere (NaN where a ray misses it)."""
    rotation, origin = sensor_in_world(pose)
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    rays = np.stack(((u - CX) / FX, (v - CY) / FY, np.ones_like(u, dtype=float)), axis=-1)
    directions = rays @ rotation.T  # world direction per unit of depth
    offset = origin - np.asarray(centre)
    a = np.einsum("ijk,ijk->ij", directions, directions)
    b = 2.0 * directions @ offset
    c = offset @ offset - radius**2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        depth = (-b - np.sqrt(disc)) / (2 * a)
    depth[disc < 0] = np.nan
    return depth.astype(np.float32)


def image(pose: SensorPose, depth: np.ndarray, seq: int = 1) -> DepthImage:
    return DepthImage(1.5, seq, FX, FY, CX, CY, pose, depth)


# -- the wire ---------------------------------------------------------------------------------
def test_depth_images_and_clouds_round_trip_in_both_encodings(rng):
    pose = look_at((1.0, 0.5, 1.0), (0.0, 0.0, 0.3))
    depth = rng.uniform(0.3, 3.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan  # dropouts
    metres = decode_depth_image("t", encode_depth_image(image(pose, depth), "32FC1"))
    np.testing.assert_array_equal(metres.depth, depth)
    assert (metres.fx, metres.cy, metres.seq, metres.stamp) == (FX, CY, 1, 1.5)
    np.testing.assert_allclose(metres.pose.quaternion, pose.quaternion, atol=1e-12)
    millimetres = decode_depth_image("t", encode_depth_image(image(pose, depth), "16UC1"))
    assert np.array_equal(np.isnan(millimetres.depth), np.isnan(depth))
    finite = ~np.isnan(depth)
    assert np.max(np.abs(millimetres.depth[finite] - depth[finite])) <= 0.0005 + 1e-6
    assert len(encode_depth_image(image(pose, depth), "16UC1")) < 2.1 * WIDTH * HEIGHT

    points = rng.normal(size=(1000, 3)).astype(np.float32)
    cloud = decode_point_cloud("t", encode_point_cloud(PointCloud(2.0, 3, pose, points)))
    np.testing.assert_array_equal(cloud.points, points)
    with_nan = points.copy()
    with_nan[5, 1] = np.nan
    cloud = decode_point_cloud("t", encode_point_cloud(PointCloud(2.0, 3, pose, with_nan)))
    assert len(cloud.points) == 999  # the row with NaN dropped

    keys = Keys("cell")
    assert keys.camera_depth("front") == "cell/camera/front/depth"
    assert keys.kind_of("cell/camera/front/depth") == "depth_image"
    assert keys.points("lidar") == "cell/points/lidar"
    assert keys.kind_of("cell/points/lidar") == "point_cloud"
    with pytest.raises(ProtocolError):
        keys.camera_depth("a/b")


def depth_body(**changes) -> dict:
    body = {
        "v": 1,
        "stamp": 1.0,
        "seq": 1,
        "width": 4,
        "height": 2,
        "intrinsics": [100.0, 100.0, 2.0, 1.0],
        "pose": {"position": [0.0, 0.0, 1.0], "quaternion": [0.0, 0.0, 0.0, 1.0]},
        "encoding": "16UC1",
        "depth": bytes(16),
    }
    body.update(changes)
    return body


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"depth": bytes(15)}, "depth"),
        ({"depth": [0] * 8}, "depth"),
        ({"encoding": "rgb8"}, "encoding"),
        ({"width": 0}, "width"),
        ({"width": 4096, "height": 4096}, "width"),
        ({"intrinsics": [0.0, 100.0, 2.0, 1.0]}, "intrinsics"),
        ({"intrinsics": [100.0, 100.0]}, "intrinsics"),
        ({"pose": {"position": [0, 0, 1], "quaternion": [0, 0, 0, 2]}}, "pose.quaternion"),
        ({"pose": {"position": [0, 0], "quaternion": [0, 0, 0, 1]}}, "pose.position"),
        ({"pose": "world"}, "pose"),
        ({"v": 2}, "v"),
    ],
)
def test_malformed_depth_images_are_rejected_naming_the_field(changes, field):
    decode_depth_image("t", msgpack.packb(depth_body()))  # the unchanged body is fine
    with pytest.raises(ProtocolError) as error:
        decode_depth_image("t", msgpack.packb(depth_body(**changes)))
    assert error.value.field == field


def test_oversized_and_malformed_clouds_are_rejected():
    pose = {"position": [0.0, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    body = {"v": 1, "stamp": 1.0, "seq": 1, "pose": pose, "count": 2, "points": bytes(24)}
    assert len(decode_point_cloud("t", msgpack.packb(body)).points) == 2
    for changes, field in (
        ({"count": 3}, "points"),
        ({"count": -1}, "count"),
        ({"count": 2_000_000}, "count"),
        ({"points": "xyz"}, "points"),
    ):
        with pytest.raises(ProtocolError) as error:
            decode_point_cloud("t", msgpack.packb({**body, **changes}))
        assert error.value.field == field
    with pytest.raises(ProtocolError, match="exceeds"):
        decode_point_cloud("t", bytes(MAX_SENSOR_PAYLOAD_BYTES + 1))


# -- depth to points --------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["32FC1", "16UC1"])
def test_depth_points_lie_on_the_surface_that_was_imaged(encoding):
    """A sphere imaged exactly from an oblique camera: its points, unprojected and moved to
    the world, lie on the sphere (within the encoding's quantisation); a floor plane too."""
    centre, radius = np.array([0.5, 0.2, 0.4]), 0.15
    pose = look_at((1.4, -0.6, 1.1), centre)
    depth = render_sphere(pose, centre, radius)
    assert np.count_nonzero(np.isfinite(depth)) > 500  # the sphere fills part of the image
    decoded = decode_depth_image("t", encode_depth_image(image(pose, depth), encoding))
    points = depth_points_in_world(decoded)
    assert len(points) == np.count_nonzero(np.isfinite(depth))
    error = np.abs(np.linalg.norm(points - centre, axis=1) - radius)
    assert np.max(error) <= (2.5e-3 if encoding == "16UC1" else 1e-4), np.max(error)

    # the floor z = 0 from a camera 1.2 m above it, tilted
    pose = look_at((0.0, -1.0, 1.2), (0.3, 0.5, 0.0))
    rotation, origin = sensor_in_world(pose)
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    rays = np.stack(((u - CX) / FX, (v - CY) / FY, np.ones_like(u, dtype=float)), axis=-1)
    dz = (rays @ rotation.T)[..., 2]
    floor = np.where(dz < 0, -origin[2] / np.where(dz < 0, dz, -1.0), np.nan)
    points = depth_points_in_world(image(pose, floor.astype(np.float32)), max_range=5.0)
    assert len(points) > 0.5 * WIDTH * HEIGHT
    assert np.max(np.abs(points[:, 2])) < 1e-5 * 5.0 + 1e-6
    near = depth_points_in_world(image(pose, floor.astype(np.float32)), max_range=1.5)
    assert 0 < len(near) < len(points)  # max_range cuts by depth


def test_cloud_points_are_moved_from_their_frame_to_the_world(rng):
    pose = look_at((0.3, -0.8, 0.9), (0.0, 0.0, 0.2))
    local = rng.uniform(-1.0, 1.0, (50, 3)).astype(np.float32)
    world = cloud_points_in_world(PointCloud(0.0, 1, pose, local))
    rotation, origin = sensor_in_world(pose)
    np.testing.assert_allclose((world - origin) @ rotation, local, atol=1e-6)
    # distances are kept (a rigid motion)
    np.testing.assert_allclose(
        np.linalg.norm(world[1:] - world[0], axis=1),
        np.linalg.norm(local[1:].astype(float) - local[0], axis=1),
        atol=1e-6,
    )


# -- the self-filter --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def surface(dense_robot) -> RobotSurface:
    return RobotSurface(dense_robot, step=0.005)


def test_the_self_filter_removes_the_arm_and_keeps_what_is_two_centimetres_away(
    dense_robot, surface, rng
):
    """At random configurations: every point on a mesh or the tool (random points on its
    triangles, not the filter's samples) is removed; of random points near the arm, each
    farther than 2 cm from it by coal's distance is kept, each within margin - step / sqrt(3)
    is removed; both kinds occur."""
    margin = 0.015
    guaranteed = margin - surface.step / math.sqrt(3.0)
    removed_near = kept_far = 0
    for q in rng.uniform(dense_robot.lower_limits, dense_robot.upper_limits, (6, 6)):
        shapes = robot_shapes(dense_robot, q)
        on_surface = points_on_surfaces(shapes, rng, per_shape=60)
        assert np.all(surface.on_robot(on_surface, q, margin))
        # points scattered around the arm: surface points pushed out by up to 6 cm
        base = points_on_surfaces(shapes, rng, per_shape=25)
        probes = base + rng.normal(size=base.shape) * 0.03
        flags = surface.on_robot(probes, q, margin)
        for point, flag in zip(probes, flags, strict=True):
            distance = distance_to_robot(shapes, point)
            if distance > 0.02:
                assert not flag, (q, point, distance)
                kept_far += 1
            elif 0.0 < distance <= guaranteed:
                assert flag, (q, point, distance)
                removed_near += 1
    assert kept_far > 100 and removed_near > 100, (kept_far, removed_near)


def test_points_far_from_the_arm_and_an_empty_cloud_are_not_the_robots(dense_robot, surface, rng):
    far = rng.uniform(3.0, 4.0, (1000, 3))
    distances = surface.distances(far, np.zeros(6), 0.02)
    assert np.all(np.isinf(distances))
    assert surface.on_robot(np.zeros((0, 3)), np.zeros(6), 0.02).shape == (0,)


# -- spheres ------------------------------------------------------------------------------------
def test_voxel_spheres_cover_every_point_they_keep(rng):
    dense = rng.uniform(0.0, 0.3, (4000, 3))
    stray = rng.uniform(2.0, 3.0, (5, 3))  # isolated: one point per voxel
    params = SphereParams(voxel_size=0.05, min_points=3, padding=0.005)
    result = voxel_spheres(np.vstack((dense, stray)), params)
    assert result.sparse == 5 and result.over_budget == 0
    centres = np.array([s.center for s in result.spheres])
    radii = np.array([s.radius for s in result.spheres])
    gaps = np.linalg.norm(dense[:, None] - centres[None], axis=2) - radii[None]
    assert np.all(np.min(gaps, axis=1) <= -0.005 + 1e-12)  # inside, by the padding at least
    assert np.all(radii <= 0.05 * math.sqrt(3) / 2 + 0.005 + 1e-9)  # no bigger than a voxel
    assert len({s.id for s in result.spheres}) == len(result.spheres) <= 6**3
    assert all(s.influence == params.influence for s in result.spheres)

    budget = voxel_spheres(dense, SphereParams(voxel_size=0.05, min_points=1, max_spheres=20))
    assert len(budget.spheres) == 20 and budget.over_budget == len(result.spheres) - 20
    assert voxel_spheres(np.zeros((0, 3)), params).spheres == ()


def test_sphere_and_cloud_parameters_are_checked():
    with pytest.raises(ConfigError):
        SphereParams(voxel_size=0.0)
    with pytest.raises(ConfigError):
        SphereParams(min_points=0)
    with pytest.raises(ConfigError):
        CloudParams(crop_min=(0.0, 0.0, 1.0), crop_max=(1.0, 1.0, 0.5))
    with pytest.raises(ConfigError):
        CloudParams(self_margin=0.002, surface_step=0.005)  # the guarantee would be void


def test_the_pipeline_keeps_an_obstacle_next_to_the_arm_and_drops_the_arm(
    dense_robot, surface, rng
):
    """Points on the arm and the tool plus a box face 10 cm from the base and a floor: the
    spheres cover the box only."""
    q = np.array([0.3, -1.2, 1.4, -1.8, -1.57, 0.0])
    arm = points_on_surfaces(robot_shapes(dense_robot, q), rng, per_shape=400)
    face = np.column_stack(
        (np.full(3000, 0.45), rng.uniform(-0.5, -0.3, 3000), rng.uniform(0.1, 0.4, 3000))
    )
    floor = np.column_stack((rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)))
    pipeline = CloudPipeline(surface, CloudParams())
    result = pipeline.process(np.vstack((arm, face, floor)), q)
    assert result.points == len(arm) + len(face) + len(floor)
    assert result.cropped >= len(floor)
    assert result.on_robot >= len(arm) - result.cropped
    centres = np.array([s.center for s in result.spheres])
    assert len(centres) > 10
    assert np.all(np.abs(centres[:, 0] - 0.45) < 0.03)  # only the face is left
    radii = np.array([s.radius for s in result.spheres])
    gaps = np.linalg.norm(face[:, None] - centres[None], axis=2) - radii[None]
    covered = np.min(gaps, axis=1) <= 0.0
    assert np.mean(covered) > 0.99  # all but points of voxels dropped as sparse
    assert set(result.seconds) == {"crop", "self", "voxels", "memory"}


# -- the process without the network -----------------------------------------------------------
def state(stamp: float, q, seq: int = 0) -> JointState:
    return JointState(stamp, seq, tuple(float(v) for v in q), (0.0,) * 6)


def test_the_joint_history_interpolates_at_a_frames_capture_time():
    history = JointHistory(span=1.0, tolerance=0.05)
    assert history.at(0.0) is None
    for k in range(11):
        history.add(state(0.1 * k, np.full(6, float(k))))
    np.testing.assert_allclose(history.at(0.24), np.full(6, 2.4))
    np.testing.assert_allclose(history.at(1.03), np.full(6, 10.0))  # newer, within tolerance
    assert history.at(1.2) is None  # newer than the newest by more than the tolerance
    history.add(state(0.5, np.zeros(6)))  # out of order: ignored
    np.testing.assert_allclose(history.at(0.5), np.full(6, 5.0))
    history.add(state(1.5, np.full(6, 15.0)))  # states older than span dropped
    assert history.at(0.3) is None
    history.add(state(0.0, np.full(6, -1.0)))  # the robot's clock restarted
    np.testing.assert_allclose(history.at(0.0), np.full(6, -1.0))
    assert history.at(1.5) is None


def cloud_payload(points, stamp: float, seq: int = 1) -> bytes:
    pose = SensorPose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    return encode_point_cloud(PointCloud(stamp, seq, pose, np.asarray(points, np.float32)))


def test_frames_become_obstacle_sets_cut_to_size_and_cleared_when_unused(surface, rng):
    # (without the memory: the smaller frame's block would hide the voxels behind it, kept)
    cloud = CloudParams(memory=MemoryParams(enabled=False))
    params = FrameParams(input="points", name="lidar", spheres_per_message=100, cloud=cloud)
    frames = FrameObstacles(params, surface)
    q = np.array([0.0, -1.57, 0.0, -1.57, 0.0, 0.0])
    frames.on_joint_state("t", encode_joint_state(state(1.0, q)))
    frames.on_joint_state("t", b"not msgpack")
    assert frames.counts.rejected == 1
    # a block of 250 filled voxels away from the arm
    grid = np.stack(np.meshgrid(*(np.arange(k) for k in (10, 5, 5)), indexing="ij"), -1)
    centres = 0.04 * grid.reshape(-1, 3) + np.array([0.6, 0.4, 0.28]) + 0.02  # voxel centres
    block = (centres[:, None] + rng.uniform(-0.015, 0.015, (250, 6, 3))).reshape(-1, 3)
    messages = frames.on_frame("t", cloud_payload(block, 1.0))
    assert [s for s, _ in messages] == ["points_lidar", "points_lidar_1", "points_lidar_2"]
    assert sum(len(m.spheres) for _, m in messages) == 250
    for _, message in messages:
        assert message.stamp == 1.0 and message.ttl == params.ttl
        assert len(encode_obstacles(message)) < MAX_PAYLOAD_BYTES  # a full message fits
    # a smaller frame: the sets it no longer needs are cleared once, then not sent again
    messages = frames.on_frame("t", cloud_payload(block[: 6 * 20], 1.01))
    assert [(s, len(m.spheres)) for s, m in messages] == [
        ("points_lidar", 20),
        ("points_lidar_1", 0),
        ("points_lidar_2", 0),
    ]
    messages = frames.on_frame("t", cloud_payload(np.zeros((0, 3)), 1.02))
    assert [(s, len(m.spheres)) for s, m in messages] == [("points_lidar", 0)]
    assert frames.counts.frames == 3
    # no joint state near the capture: nothing is published, the frame is counted
    assert frames.on_frame("t", cloud_payload(block, 5.0)) == []
    assert frames.counts.unmatched == 1
    # a broken frame: counted, and the next good one goes through
    assert frames.on_frame("t", b"\x81\xa1v\x01") == []
    assert frames.counts.rejected == 2 and "count" in frames.counts.last_rejection
    assert len(frames.on_frame("t", cloud_payload(block, 1.0))) == 3


def test_the_arm_seen_by_a_sensor_is_not_an_obstacle(dense_robot, surface, rng):
    """A cloud of the arm itself at the joint state of its capture gives no sphere; the same
    cloud matched to another joint state would (the history is what makes it right)."""
    q = np.array([0.4, -1.0, 1.2, -1.6, -1.57, 0.2])
    arm = points_on_surfaces(robot_shapes(dense_robot, q), rng, per_shape=300)
    frames = FrameObstacles(FrameParams(input="points", name="lidar"), surface)
    frames.on_joint_state("t", encode_joint_state(state(2.0, q)))
    frames.on_joint_state("t", encode_joint_state(state(3.0, q + 0.5)))
    messages = frames.on_frame("t", cloud_payload(arm, 2.0))
    assert [len(m.spheres) for _, m in messages] == [0]
    messages = frames.on_frame("t", cloud_payload(arm, 3.0))
    assert sum(len(m.spheres) for _, m in messages) > 5


# -- the sim camera ---------------------------------------------------------------------------
def test_the_sim_cameras_depth_gives_points_on_the_bodies_it_sees():
    """PyBullet renders a sphere and a box whose geometry is known: every point lies on one of
    them (the box within 3 mm, the sphere within its render's tessellation, 12 mm, and never
    outside it); both are seen; noise and dropouts do what they say."""
    import pybullet

    from sim_robot.camera import CameraParams, DepthCamera

    client = pybullet.connect(pybullet.DIRECT)
    try:

        def body(shape, position, **size):
            collision = pybullet.createCollisionShape(shape, physicsClientId=client, **size)
            visual = pybullet.createVisualShape(shape, physicsClientId=client, **size)
            pybullet.createMultiBody(
                0, collision, visual, basePosition=list(position), physicsClientId=client
            )

        centre, radius = np.array([0.5, 0.1, 0.4]), 0.12
        box_centre, half = np.array([0.4, -0.35, 0.2]), np.array([0.1, 0.08, 0.2])
        body(pybullet.GEOM_SPHERE, centre, radius=radius)
        body(pybullet.GEOM_BOX, box_centre, halfExtents=list(half))
        params = CameraParams(position=(1.5, -0.6, 1.0), target=(0.45, -0.1, 0.3))
        image = DepthCamera(client, params).image(3.0, 7)
        decoded = decode_depth_image("t", encode_depth_image(image, "32FC1"))
        points = depth_points_in_world(decoded)
        to_sphere = np.linalg.norm(points - centre, axis=1) - radius
        q = np.abs(points - box_centre) - half
        to_box = np.abs(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0))
        on_box = to_box < np.abs(to_sphere)
        assert np.count_nonzero(on_box) > 1000 and np.count_nonzero(~on_box) > 300
        assert np.max(to_box[on_box]) < 0.003
        assert np.all((to_sphere[~on_box] > -0.012) & (to_sphere[~on_box] < 0.002))
        assert np.isnan(image.depth).any()  # the background has no return

        noisy = DepthCamera(client, replace(params, noise=0.01, dropout=0.2, seed=1)).render()
        seen = ~np.isnan(image.depth)
        dropped = np.isnan(noisy) & seen
        assert 0.15 < np.count_nonzero(dropped) / np.count_nonzero(seen) < 0.25
        both = seen & ~np.isnan(noisy)
        spread = np.std((noisy[both] - image.depth[both]) / image.depth[both] ** 2)
        assert 0.008 < spread < 0.012
    finally:
        pybullet.disconnect(client)


def test_camera_parameters_are_checked():
    from sim_robot.camera import CameraParams

    with pytest.raises(ConfigError):
        CameraParams(width=8)
    with pytest.raises(ConfigError):
        CameraParams(position=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))  # straight down
    with pytest.raises(ConfigError):
        CameraParams(near=2.0, far=1.0)


def test_a_frame_that_fails_is_counted_and_the_process_goes_on(surface, caplog):
    """An exception while processing a frame (a bug, a library error) is logged once with its
    traceback and counted; the next frame is processed and published."""
    from types import SimpleNamespace

    from aapf_service.session import ZenohOptions
    from perception.process import PerceptionNode

    published: list[tuple[str, bytes]] = []

    class Session:
        def declare_subscriber(self, key, callback):
            return SimpleNamespace(undeclare=lambda: None)

        def declare_publisher(self, key):
            return SimpleNamespace(put=lambda payload: published.append((key, payload)))

    frames = FrameObstacles(FrameParams(input="points", name="lidar"), surface)
    frames.on_joint_state("t", encode_joint_state(state(1.0, np.zeros(6))))
    node = PerceptionNode(Session(), ZenohOptions(), frames)
    calls = {"n": 0}
    real = frames.on_frame

    def flaky(key, payload):
        calls["n"] += 1
        if calls["n"] == 1:
            raise FloatingPointError("a library failed")
        return real(key, payload)

    frames.on_frame = flaky  # type: ignore[method-assign]

    class StopAfter:
        def __init__(self, frames_to_take: int) -> None:
            self.left = frames_to_take

        def is_set(self) -> bool:
            if calls["n"] >= self.left:
                return True
            node._frame.put("ur5/points/lidar", cloud_payload(np.zeros((0, 3)), 1.0))
            return False

    with caplog.at_level("ERROR", logger="perception"):
        node.run(StopAfter(2))
    assert node.failed == 1 and "a library failed" in caplog.text
    assert [key for key, _ in published] == ["ur5/obstacles/points_lidar"]  # the second frame


@pytest.mark.parametrize("max_lead", [0.2, 0.0])
def test_moving_spheres_are_published_where_they_are_at_the_newest_joint_state(
    surface, rng, max_lead
):
    """A ball moving at 0.6 m/s in a cloud, a box standing beside it; each frame arrives with a
    joint state 40 ms newer than its capture: the set is stamped at that state, the ball's
    spheres moved 2.4 cm along its velocity, the box's not (``max_lead`` 0: as captured)."""
    q = np.array([0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0])
    frames = FrameObstacles(FrameParams(input="points", name="lidar", max_lead=max_lead), surface)
    velocity = np.array([0.0, -0.6, 0.0])
    box = rng.uniform((0.5, -0.6, 0.3), (0.6, -0.5, 0.4), size=(2000, 3))
    dt, latency = 1.0 / 15.0, 0.04
    for k in range(5):
        capture = 5.0 + k * dt
        centre = np.array([0.5, 0.3, 0.6]) + velocity * k * dt
        directions = rng.normal(size=(400, 3))
        directions /= np.linalg.norm(directions, axis=1)[:, None]
        ball_points = centre + 0.05 * directions
        frames.on_joint_state("t", encode_joint_state(state(capture, q, 2 * k)))
        frames.on_joint_state("t", encode_joint_state(state(capture + latency, q, 2 * k + 1)))
        messages = frames.on_frame("t", cloud_payload(np.vstack((ball_points, box)), capture))
    lead = min(latency, max_lead)
    ((_, message),) = messages
    assert message.stamp == pytest.approx(5.0 + 4 * dt + lead)
    moving = [s for s in message.spheres if any(s.velocity)]
    still = [s for s in message.spheres if not any(s.velocity)]
    assert moving and still
    assert all(np.linalg.norm(np.subtract(s.velocity, velocity)) < 0.1 for s in moving)
    ball_centre = np.mean([s.center for s in moving], axis=0)
    expected = np.array([0.5, 0.3, 0.6]) + velocity * (4 * dt + lead)
    assert np.linalg.norm(ball_centre - expected) < 0.01  # the voxels' centres, near the ball's
    assert all(s.center[0] >= 0.5 - 0.02 for s in still)  # the box where it is
