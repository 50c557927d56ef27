"""The collision model covers the real arm: every mesh vertex and surface point inside its link's
spheres (meshes loaded with coal), the sim robot's gripper inside the tool's spheres."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest

from aapf_service.collision_model import (
    LINK_BODIES,
    SELF_COLLISION_CHAIN_DISTANCE,
    ToolParams,
    chain_distance,
    fit_spheres,
    geometry_surface_points,
    load_collision_geometry,
    minimax_kmeans,
    minimax_kmeans_reference,
    tool_spheres,
)
from aapf_service.errors import ConfigError
from aapf_service.kinematics import HOME, ModelParams, RobotModel, example_robot_data_dir


def _spheres_of(robot: RobotModel, body: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Centres in the parent joint's frame, radii and the joint of one body's spheres."""
    if body == "base":
        return robot.base_centers, robot.base_radii, 0
    rows = [k for k, p in enumerate(robot.control_points) if p.body == body]
    joint = int(robot.point_joints[rows[0]])
    return robot.point_local[rows], robot.radii[rows], joint


def _inside(points: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    distance = np.linalg.norm(points[:, None] - centres[None], axis=2) - radii[None]
    return np.asarray(distance.min(axis=1))


def test_every_collision_mesh_lies_inside_its_links_spheres(dense_robot):
    robot = dense_robot
    geometry = load_collision_geometry(
        robot.model, robot.urdf_path, example_robot_data_dir().parent.parent
    )
    link_body = dict(LINK_BODIES)
    checked = set()
    for item in geometry.geometryObjects:
        frame = robot.model.frames[item.parentFrame].name
        body = link_body.get(frame, "wrist_3")  # ee_link's box rides on wrist 3
        centres, radii, joint = _spheres_of(robot, body)
        assert joint == item.parentJoint, item.name
        # Every vertex, and the faces sampled at 2 mm (finer than the 1 cm grid of the fit).
        vertices = (
            np.array(item.geometry.vertices()) if hasattr(item.geometry, "vertices") else None
        )
        surface = geometry_surface_points(item.geometry, 0.002)
        for points, slack in ((vertices, 1e-9), (surface, 1e-9)):
            if points is None:
                continue
            in_joint = points @ item.placement.rotation.T + item.placement.translation
            worst = float(_inside(in_joint, centres, radii).max())
            assert worst <= slack, f"{item.name}: a point {worst * 1000:.2f} mm outside"
        checked.add(body)
    assert checked == {body for _, body in LINK_BODIES}


def test_the_sim_robots_gripper_lies_inside_the_tool_spheres(dense_robot):
    """The cylinder PyBullet simulates (read back from PyBullet) is inside the tool's spheres."""
    from sim_robot.pybullet_backend import GRIPPER_LINK, PyBulletUR5, SimParams

    sim = PyBulletUR5(SimParams(), np.array(HOME))
    try:
        link = next(k for k, name in sim.link_names.items() if name == GRIPPER_LINK)
        cid = sim._client
        # PyBullet turns the URDF's cylinder into a convex mesh, in the link's inertial frame,
        # which sits at the URDF's inertial origin in tool0's frame.
        _, vertices = pybullet.getMeshData(sim.robot, link, physicsClientId=cid)
        inertial_origin = pybullet.getDynamicsInfo(sim.robot, link, physicsClientId=cid)[3]
    finally:
        sim.close()
    points = np.array(vertices) + np.array(inertial_origin)
    assert len(points) >= 32
    assert np.isclose(points[:, 2].min(), 0.0) and np.isclose(points[:, 2].max(), 0.15)
    centres, radii = tool_spheres(dense_robot.params.tool)
    assert float(_inside(points, centres, radii).max()) <= 1e-9


@pytest.mark.parametrize(
    "tool",
    [ToolParams(), ToolParams(length=0.22, radius=0.04, finger_length=0.06, finger_opening=0.08)],
)
def test_tool_spheres_contain_the_tools_envelope(tool, rng):
    centres, radii = tool_spheres(tool)
    points = []
    for _ in range(4000):
        z = rng.uniform(0.0, tool.length)
        r = tool.finger_radius if z > tool.length - tool.finger_length else tool.radius
        a = rng.uniform(0.0, 2 * np.pi)
        points.append((r * math.cos(a), r * math.sin(a), z))
    assert float(_inside(np.array(points), centres, radii).max()) <= 1e-9
    assert np.isclose(centres[-1, 2], tool.length)  # a sphere is centred on the tip


def test_fit_spheres_contains_every_point_and_is_deterministic(rng):
    points = rng.normal(size=(3000, 3)) * (0.2, 0.05, 0.05)
    centres, radii = fit_spheres(points, 6)
    assert len(radii) <= 6
    assert float(_inside(points, centres, radii).max()) <= 1e-12
    again = fit_spheres(points, 6)
    np.testing.assert_array_equal(centres, again[0])
    # tighter than one bounding sphere
    assert radii.max() < np.linalg.norm(points - points.mean(axis=0), axis=1).max()


@pytest.mark.parametrize("iterations", [0, 1, 15])
def test_the_compiled_kmeans_equals_its_numpy_twin(rng, iterations):
    """The fit's assignment step is compiled; the spheres it gives are the NumPy form's."""
    points = rng.normal(size=(2000, 3)) * (0.3, 0.05, 0.08)
    start = points[rng.choice(len(points), 8, replace=False)]
    start[-1] = (5.0, 5.0, 5.0)  # a centre no point is nearest: dropped by both
    centres, radii = minimax_kmeans(points, start, iterations)
    reference = minimax_kmeans_reference(points, start, iterations)
    assert len(radii) == 7
    np.testing.assert_allclose(centres, reference[0], atol=1e-15)
    np.testing.assert_allclose(radii, reference[1], atol=1e-15)


def test_self_collision_pairs_follow_their_rule(dense_robot):
    robot = dense_robot
    bodies = [p.body for p in robot.control_points] + ["base"] * len(robot.base_radii)
    assert len(robot.self_pairs) > 100
    for a, b in robot.self_pairs:
        assert chain_distance(bodies[a], bodies[b]) >= SELF_COLLISION_CHAIN_DISTANCE
    # clear at home, where they were chosen
    centres = robot.sphere_centers(robot.configuration(HOME).point_positions)
    radii = robot.sphere_radii
    a, b = robot.self_pairs[:, 0], robot.self_pairs[:, 1]
    gaps = np.linalg.norm(centres[a] - centres[b], axis=1) - radii[a] - radii[b]
    assert np.all(gaps > 0.0)
    # the tool is checked against the upper arm and the base (the arm folding onto itself)
    pairs = {tuple(sorted((bodies[a], bodies[b]))) for a, b in robot.self_pairs}
    assert ("tool", "upper_arm") in pairs and ("base", "tool") in pairs


def test_tool_parameters_are_validated():
    with pytest.raises(ConfigError, match="tool_radius"):
        ModelParams(tool_radius=-0.01)
    with pytest.raises(ConfigError, match="tool_finger_length"):
        ToolParams(length=0.1, finger_length=0.2)
