"""The live view's pieces, in process: the arm's meshes where the collision model is, the status
text, the clearance colours, the fading of obstacle sets."""

from __future__ import annotations

import itertools
import math
import time
import urllib.request
from contextlib import ExitStack

import numpy as np
import pytest
from support import endpoint, free_port, open_session, running

from aapf_service.config import ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.inbox import DecodedSet
from aapf_service.kinematics import RobotModel
from aapf_service.obstacles import ObstacleArrays
from aapf_service.protocol import Keys, RobotStatus, decode_goal
from aapf_service.scene import load_scene
from aapf_service.view.arm_meshes import arm_meshes
from aapf_service.view.feed import CellSnapshot
from aapf_service.view.panel import status_markdown
from aapf_service.view.scene3d import CLEARANCE_GREEN, clearance_colours, fade


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel(ServiceConfig().model)


@pytest.mark.parametrize("kind", ["collision", "visual"])
def test_every_mesh_lies_on_its_bodys_collision_spheres_at_random_configurations(robot, kind):
    """Posed through the project's kinematics, the UR5's meshes (both sets) cover the same space as
    the planner's spheres of the same body (fitted to the collision meshes): nearly every
    vertex lies within 2 cm of one of them. A mesh on the wrong joint, or a placement applied
    the wrong way round, puts most of its vertices tens of centimetres away."""
    meshes = {mesh.name: mesh for mesh in arm_meshes(robot, kind)}
    bodies = {p.body for p in robot.control_points}
    assert {"shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3", "tool"} <= bodies
    body_of_mesh = {f"{body}_link_0": body for body in bodies} | {"tool": "tool"}
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(5):
        q = rng.uniform(robot.lower_limits, robot.upper_limits)
        config = robot.configuration(q)
        for name, body in body_of_mesh.items():
            if name not in meshes:
                continue
            mesh = meshes[name]
            placement = mesh.placement(config)
            vertices = mesh.vertices[:: max(1, len(mesh.vertices) // 400)]
            world = vertices @ placement[:3, :3].T + placement[:3, 3]
            mine = np.array([p.body == body for p in robot.control_points])
            centres, radii = config.point_positions[mine], robot.radii[mine]
            gap = np.linalg.norm(world[:, None] - centres[None], axis=2) - radii[None]
            inside = np.mean(np.min(gap, axis=1) < 0.02)
            assert inside > 0.95, (name, q, inside)
            checked += 1
    assert checked == 5 * 7


def test_the_tool_mesh_reaches_from_the_flange_to_the_grasp_point(robot):
    tool = next(mesh for mesh in arm_meshes(robot) if mesh.name == "tool")
    config = robot.configuration(np.array([0.3, -1.2, 1.1, -1.4, -1.2, 0.4]))
    placement = tool.placement(config)
    world = tool.vertices @ placement[:3, :3].T + placement[:3, 3]
    axis = placement[:3, 2]
    along = (world - placement[:3, 3]) @ axis
    assert along.min() == pytest.approx(0.0, abs=1e-9)
    assert along.max() == pytest.approx(robot.params.tool.length, abs=1e-9)
    tip = placement[:3, 3] + robot.params.tool.length * axis
    assert np.linalg.norm(tip - config.grasp_position) < 1e-6


def test_clearance_colours_go_from_red_at_the_safety_distance_to_green():
    colours = clearance_colours(np.array([-0.01, 0.01, 0.05, CLEARANCE_GREEN, math.inf]), 0.01)
    red, _, yellowish, green, far = colours.astype(int)
    assert red[0] > 200 and red[1] < 60  # red
    assert np.array_equal(colours[0], colours[1])  # at and inside the safety distance alike
    assert yellowish[0] > 100 and yellowish[1] > 100  # between: red and green both
    assert green[1] > 200 and green[0] < 60 and np.array_equal(green, far)


def test_an_obstacle_set_fades_over_the_second_half_of_its_ttl():
    arrays = ObstacleArrays.pack((), 1.0)
    entry = DecodedSet("perception", arrays, ttl=0.5, received=10.0)
    assert entry.remaining(10.0) == 1.0
    assert entry.remaining(10.25) == pytest.approx(0.5)
    assert entry.remaining(10.5) == 0.0 and entry.remaining(99.0) == 0.0
    drawn = [fade(entry.remaining(10.0 + t)) for t in np.linspace(0.0, 0.6, 61)]
    assert all(d == 1.0 for d in drawn[:26])  # refreshed within half its ttl: never fades
    assert drawn[38] == pytest.approx(0.5) and drawn[50] == 0.0 and drawn[-1] == 0.0
    assert all(a >= b for a, b in itertools.pairwise(drawn))
    assert len(set(drawn)) <= 12  # in steps of a tenth: few changes sent to the browser


def test_the_status_text_is_rounded_with_units_and_says_what_is_wrong():
    status = {
        "state": "halted",
        "goal_id": "printer",
        "position_error": 0.003703474469662332,
        "orientation_error": math.nan,
        "attractive_force": 1.234567,
        "repulsive_force": 0.0,
        "min_clearance": math.inf,
        "self_clearance": 0.0123456,
        "compute_p50": 0.0031234,
        "compute_p99": 0.0061234,
        "overruns": 3,
        "obstacles": 180,
        "near_obstacles": 12,
        "message": "no joint state for 0.210 s: stopping",
    }
    robot = RobotStatus(1.0, "stopping", "command stream stale", "running", "normal", False, 0)
    text = status_markdown(
        CellSnapshot(status=status, robot_status=robot, rejected=2, last_rejection="bad ttl")
    )
    assert "`halted`" in text and "goal `printer`" in text
    assert "3.70 mm" in text and "0.003703" not in text
    assert "orientation error -" in text and "clearance none" in text
    assert "1.2 cm" in text and "3.12 ms" in text and "6.12 ms" in text and "overruns 3" in text
    assert "no joint state for 0.210 s" in text
    assert "`stopping`" in text and "command stream stale" in text
    assert "ignored 2 messages" in text and "bad ttl" in text
    assert "no status yet" in status_markdown(CellSnapshot())


# -- the view on a live cell (integration) -----------------------------------------------------
PRINTER_SPHERES = len(load_scene("printer").obstacles)


@pytest.fixture()
def live_cell(tmp_path):
    """Planner, sim robot and perception (the printer) as processes; a session to them."""
    port = free_port()
    with ExitStack() as stack:
        stack.enter_context(
            running(["-m", "aapf_service", "--listen", endpoint(port)], tmp_path / "planner.log")
        )
        stack.enter_context(
            running(
                ["-m", "sim_robot", "--scene", "printer", "--connect", endpoint(port)],
                tmp_path / "sim.log",
            )
        )
        stack.enter_context(
            running(
                ["-m", "sim_robot.perception", "--scene", "printer", "--connect", endpoint(port)],
                tmp_path / "perception.log",
            )
        )
        session = stack.enter_context(open_session(port))
        yield port, session, tmp_path


def refresh_until(view, predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        snapshot = view.refresh()
        if predicate(snapshot):
            return snapshot
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s; last: {view.snapshot.status}")


@pytest.mark.integration
def test_the_view_shows_the_live_cell_and_its_goal_controls_drive_the_arm(live_cell, robot):
    """The view, on a running cell: the arm's meshes at the measured joint state, every sphere
    of every live perception source (as many as the planner counts), the status topic's state
    in the panel; the gizmo's pose sent with the panel's button arrives on ``{ns}/goal`` as
    that pose, and the arm goes there. The page is served; what a browser renders of it is
    not checked here (no browser test yet: docs/view.md)."""
    import viser

    from aapf_service.view.app import CellView

    _, session, _ = live_cell
    keys = Keys("ur5")
    goals: list = []
    heard = session.declare_subscriber(
        keys.goal, lambda s: goals.append(decode_goal(str(s.key_expr), s.payload.to_bytes()))
    )
    web_port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=web_port, verbose=False)
    view = CellView(session, keys, server, ServiceConfig())
    try:
        page = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10).read()
        assert b"<html" in page.lower()
        snapshot = refresh_until(
            view,
            lambda s: (
                s.status is not None
                and s.joint_state is not None
                and set(view.scene.sources_drawn) == set(s.status["obstacle_sources"])
                and sum(view.scene.sources_drawn.values()) == s.status["obstacles"]
                and s.status["obstacles"] == PRINTER_SPHERES
            ),
            60.0,
            "status, joint state and obstacles",
        )
        assert view.panel.state.value == snapshot.status["state"]
        config = robot.configuration(snapshot.joint_state.position)
        for mesh, handle in zip(view.scene._meshes, view.scene._mesh_handles, strict=True):
            placement = mesh.placement(config)
            assert np.allclose(handle.position, placement[:3, 3], atol=1e-6), mesh.name
        start = config.grasp_position

        target = goal_of("printer", robot)
        view.panel.gizmo.position = target.position
        x, y, z, w = target.quaternion
        view.panel.gizmo.wxyz = (w, x, y, z)
        sent = view.panel.send_gizmo_pose()
        deadline = time.monotonic() + 10.0
        while not any(getattr(g, "id", "") == sent.id for g in goals):
            assert time.monotonic() < deadline, "the view's goal never arrived on {ns}/goal"
            time.sleep(0.05)
        arrived = next(g for g in goals if g.id == sent.id)
        assert np.allclose(arrived.position, target.position, atol=1e-9)
        assert np.allclose(arrived.quaternion, target.quaternion, atol=1e-6)
        done = refresh_until(
            view,
            lambda s: s.status["goal_id"] == sent.id and s.status["state"] == "converged",
            90.0,
            "convergence on the view's goal",
        )
        assert view.panel.state.value == "converged"
        assert done.goal is not None and done.goal.id == sent.id
        assert view.scene._goal.visible
        final = robot.configuration(done.joint_state.position).grasp_position
        assert np.linalg.norm(final - np.array(target.position)) < 0.02
        assert np.linalg.norm(start - np.array(target.position)) > 0.1  # it did move there
        assert len(view.scene.trail) > 20

        view.panel.cancel_goal()  # what the panel's Cancel button does
        refresh_until(view, lambda s: s.goal is None, 10.0, "the cancel")
    finally:
        heard.undeclare()
        view.close()
        server.stop()


def test_aapf_view_says_what_is_wrong_with_its_options(capsys):
    from aapf_service.view.__main__ import cli

    assert cli(["--port", "0"]) == 2
    assert "port" in capsys.readouterr().err
    assert cli(["--rate", "1000"]) == 2
    assert "rate" in capsys.readouterr().err
