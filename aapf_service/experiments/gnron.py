"""GNRON in isolation: does the goal inside the tray's influence stay an equilibrium?

The arm starts exactly at the paper's goal pose (the start's IK branch), the tray is the only
obstacle, and the paper's planner (six points, transpose mapping, gradient rule) runs with
classic APF and with AAPF for a range of attractive gains. Classic APF drifts to where the
attraction balances the tray's repulsion, about ``F_rep(goal) / zeta`` away; AAPF stays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from aapf_service.experiments.paper import PAPER_FIELDS, PAPER_STEP, goal_for
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.kinematics import ModelParams, RobotModel
from aapf_service.method import MethodParams
from aapf_service.obstacles import ObstacleArrays
from aapf_service.planner import FieldPlanner
from aapf_service.scene import Scene

GAINS = (25.0, 50.0, 100.0, 250.0, 500.0, 1000.0)
"""Attractive gains zeta swept [N/m]."""


@dataclass(frozen=True)
class GnronRow:
    """Final grasp point error after ``duration`` from the goal pose, per attractive gain."""

    attractive_gain: float
    apf_position_error: float
    aapf_position_error: float
    apf_repulsive_force_at_goal: float


def run_gnron(scene: Scene, duration: float = 10.0) -> list[GnronRow]:
    """Sweep the attractive gain; see the module's documentation."""
    robot = RobotModel(ModelParams(layout="paper"))
    goal = goal_for(scene, robot, orientation_control=True)
    solution = solve_grasp_pose(robot, goal.position, goal.rotation, scene.start)
    if not solution.reached(1e-9, 1e-9):
        raise RuntimeError("the goal pose of the scene is not reachable from its start branch")
    tray = [o for o in scene.obstacles if o.adaptive]
    rows = []
    for gain in GAINS:
        errors = {}
        force_at_goal = 0.0
        for adaptive in (False, True):
            fields = replace(PAPER_FIELDS, attractive_gain=gain)
            planner = FieldPlanner(robot, fields, MethodParams(adaptive=adaptive), PAPER_STEP)
            planner.set_obstacles(ObstacleArrays.pack(tray, fields.repulsive_gain))
            planner.set_goal(goal)
            q = solution.q.copy()
            if not adaptive:
                force_at_goal = planner.evaluate(robot.configuration(q)).repulsive_force_norm
            for _ in range(round(duration / PAPER_STEP.period)):
                q = planner.step(q).q_next
            errors[adaptive] = planner.evaluate(robot.configuration(q)).position_error
        rows.append(GnronRow(gain, errors[False], errors[True], force_at_goal))
    return rows


def gnron_table(rows: list[GnronRow]) -> str:
    """Markdown table of :func:`run_gnron`."""
    lines = [
        "| zeta [N/m] | APF error [m] | AAPF error [m] | APF tray force at goal [N] | F/zeta [m] |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {r.attractive_gain:g} | {r.apf_position_error:.4f} | {r.aapf_position_error:.2e} | "
        f"{r.apf_repulsive_force_at_goal:.3f} | "
        f"{r.apf_repulsive_force_at_goal / r.attractive_gain:.4f} |"
        for r in rows
    ]
    return "\n".join(lines) + "\n"
