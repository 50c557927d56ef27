"""Scenario families: goals the printer tuning never saw, judged on the URDF's meshes.

Each run drives the planner loop in process (the robot is exactly where it was commanded, one
tick later) to a goal, and judges every fifth commanded configuration with the independent mesh
judge (coal on the collision meshes and the tool cylinder against the scene's bodies and the
arm itself). A run is a *contact* if any judged distance is <= 0.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from aapf_service.bench.inprocess import EchoBench
from aapf_service.config import ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.experiments.meshes import MeshJudge
from aapf_service.kinematics import RobotModel
from aapf_service.loop import PlannerLoop
from aapf_service.orientation import quaternion_from_rotation, rotation_from_quaternion
from aapf_service.protocol import GoalRequest, ObstacleSet, Sphere
from aapf_service.scene import load_scene

TIMEOUT = 40.0
"""Longest planner time per run [s]."""


def _pitched(goal: GoalRequest, up: float, pitch: float) -> GoalRequest:
    """The goal moved up by ``up`` [m] and its orientation turned by ``pitch`` [rad] about the
    world y axis (the printer's tool points along -x: a positive pitch points it down)."""
    assert goal.quaternion is not None
    rotation = rotation_from_quaternion(goal.quaternion)
    c, s = math.cos(pitch), math.sin(pitch)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    x, y, z, w = (float(v) for v in quaternion_from_rotation(turn @ rotation))
    position = (goal.position[0], goal.position[1], goal.position[2] + up)
    return replace(
        goal, id=f"{goal.id}_{up:+.2f}m_{pitch:+.2f}rad", position=position, quaternion=(x, y, z, w)
    )


def family() -> list[tuple[str, GoalRequest | None]]:
    """(scene, goal) of every run: the printer goal 5 cm lower/higher and pitched by +-0.35 rad,
    and the shelf slot and the side window at their nominal goals (``None``: the scene's)."""
    runs: list[tuple[str, GoalRequest | None]] = []
    robot = RobotModel()
    printer = goal_of("printer", robot)
    for up in (-0.05, 0.0, 0.05):
        for pitch in (-0.35, 0.0, 0.35):
            runs.append(("printer", _pitched(printer, up, pitch)))
    runs += [("shelf_slot", None), ("side_window", None)]
    return runs


def run_one(scene_name: str, goal: GoalRequest | None, config: ServiceConfig) -> dict[str, object]:
    robot = RobotModel(config.model)
    scene = load_scene(scene_name)
    bench = EchoBench(PlannerLoop(config, robot), np.array(scene.scene.start))
    spheres = tuple(
        Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive) for o in scene.obstacles
    )
    bench.loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
    for _ in range(5):
        bench.tick()
    goal = goal if goal is not None else goal_of(scene_name, robot)
    rejected = bench.loop.rejected
    bench.loop.on_goal(goal, bench.t)
    if bench.loop.rejected > rejected:  # refused at once (a goal pose in collision): said so
        return {
            "scene": scene_name,
            "goal": goal.id,
            "outcome": "rejected",
            "message": bench.loop.last_rejection,
            "time_s": 0.0,
            "position_error_m": math.nan,
            "orientation_error_rad": math.nan,
            "mesh_scene_min_m": math.nan,
            "mesh_self_min_m": math.nan,
            "contact": False,
        }
    start, commanded, state, output = bench.t, [], "", None
    while bench.t - start < TIMEOUT:
        output, _ = bench.tick()
        if output.command is not None:
            commanded.append(np.array(output.command.position))
        state = output.state
        if state in ("converged", "stalled", "fault"):
            break
    judge = MeshJudge(scene.bodies, config.model)
    judged = [judge.distances(q) for q in commanded[::5] + commanded[-1:]]
    scene_min = min(d.scene for d in judged)
    self_min = min(d.self for d in judged)
    evaluation = output.evaluation if output is not None else None
    return {
        "scene": scene_name,
        "goal": goal.id,
        "outcome": state,
        "message": output.message if output is not None else "",
        "time_s": bench.t - start,
        "position_error_m": evaluation.position_error if evaluation else math.nan,
        "orientation_error_rad": evaluation.orientation_error if evaluation else math.nan,
        "mesh_scene_min_m": scene_min,
        "mesh_self_min_m": self_min,
        "contact": bool(scene_min <= 0.0 or self_min <= 0.0),
    }


def scenarios(config: ServiceConfig | None = None) -> dict[str, object]:
    config = config if config is not None else ServiceConfig()
    rows = [run_one(scene, goal, config) for scene, goal in family()]
    return {
        "name": "scenarios",
        "runs": len(rows),
        "converged": sum(r["outcome"] == "converged" for r in rows),
        "rejected": sum(r["outcome"] == "rejected" for r in rows),
        "contacts": sum(bool(r["contact"]) for r in rows),
        "rows": rows,
    }
