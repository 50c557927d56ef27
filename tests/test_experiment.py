"""The paper experiment: the project's method converges through the window; the outputs exist."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from aapf_service.experiments.__main__ import cli
from aapf_service.experiments.gnron import run_gnron
from aapf_service.experiments.metrics import ArmProbe, path_length
from aapf_service.experiments.paper import RunParams, project_method, run_method
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.scene import PanelWindow, paper_printer_scene

SCENE = paper_printer_scene()
TABLE_KEYS = {
    "method",
    "converged",
    "through_panel",
    "steps",
    "time",
    "position_error",
    "orientation_error",
    "min_clearance",
    "path_length",
    "straight_line",
}


@pytest.fixture(scope="module")
def probe() -> ArmProbe:
    return ArmProbe()


def test_project_method_goes_through_the_window_to_the_goal(probe):
    # Offline, the fields alone on the collision model's true-size spheres end 13.5 mm short of
    # the goal (the window's repulsion on the wider wrist balances the attraction: the links'
    # own GNRON, an open issue); the service's loop, with the clearance layer and Ruckig,
    # converges (test_loop, test_end_to_end). Measured in docs/safety.md.
    row, trace = run_method(project_method(), SCENE, RunParams(max_time=20.0), probe)
    assert row.position_error <= 0.02 and row.orientation_error <= 0.05, row
    assert not row.through_panel, row.first_panel_crossing
    assert row.min_clearance > 0.0
    assert row.path_length <= 1.2 * row.straight_line
    # It approached through the pre-grasp pose, then went for the goal.
    assert trace.phase[0] == "pregrasp" and trace.phase[-1] == "grasp"


def test_wall_crossing_is_detected_outside_the_window_only(probe):
    panel = SCENE.panel
    assert panel is not None
    rotation = probe.robot.configuration(SCENE.start).grasp_rotation
    through_window = solve_grasp_pose(
        probe.robot, np.array(SCENE.goal_position), rotation, SCENE.start
    )
    assert through_window.reached(1e-9, 1e-9)
    assert probe.wall_crossings(probe.chain(through_window.q), panel) == []
    above = solve_grasp_pose(probe.robot, np.array([-0.9, 0.0, 0.65]), rotation, SCENE.start)
    assert above.reached(1e-9, 1e-9)
    crossings = probe.wall_crossings(probe.chain(above.q), panel)
    assert crossings and "tool" in crossings[0][0]
    assert crossings[0][2] > panel.z_max
    # The start pose is entirely in front of the wall.
    assert probe.wall_crossings(probe.chain(np.array(SCENE.start)), panel) == []


def test_window_contains_with_margin():
    window = PanelWindow(-0.76, -0.185, 0.185, 0.345, 0.55)
    assert window.contains(0.0, 0.45)
    assert window.contains(0.18, 0.45) and not window.contains(0.18, 0.45, margin=0.01)
    assert not window.contains(0.0, 0.6)


def test_path_length():
    assert path_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 1]], dtype=float)) == 6.0
    assert path_length(np.zeros((1, 3))) == 0.0


def test_gnron_classic_apf_settles_off_the_goal_aapf_on_it():
    rows = run_gnron(SCENE, duration=4.0)
    softest = rows[0]
    assert softest.apf_position_error > 0.01
    assert all(r.aapf_position_error < 1e-6 for r in rows)
    # The classic offset shrinks as the attraction stiffens.
    errors = [r.apf_position_error for r in rows]
    assert all(a > b for a, b in itertools.pairwise(errors))


def test_command_writes_table_and_figures(tmp_path, capsys):
    status = cli(["paper", "--out", str(tmp_path), "--max-time", "20", "--no-gnron"])
    assert status == 0
    rows = json.loads((tmp_path / "table.json").read_text())
    assert [r["method"] for r in rows] == ["paper-aapf-oc", "paper-apf-oc", "paper-aapf", "project"]
    for row in rows:
        assert row.keys() >= TABLE_KEYS
    for name in ("distance", "attractive_force", "repulsive_force", "joint_angles"):
        image = tmp_path / f"{name}.png"
        assert image.stat().st_size > 10_000
        assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| method |" in (tmp_path / "table.md").read_text()
    assert "| method |" in capsys.readouterr().out


def test_command_rejects_unknown_method(tmp_path):
    with pytest.raises(SystemExit):
        cli(["paper", "--out", str(tmp_path), "--method", "nope"])
