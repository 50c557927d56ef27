"""The paper's printer experiment (Section 5), offline, with the planner the service runs.

Each method starts at the scene's start pose and follows its own planner ticks, the arm ideally
tracking every joint target (no dynamics): ``q[k+1] = step(q[k]).q_next``. A run ends once the
grasp point has stayed within the goal's tolerances for ``settle_time`` or after ``max_time``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
import numpy.typing as npt

from aapf_service.experiments.metrics import ArmProbe, path_length
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.kinematics import ModelParams, RobotModel
from aapf_service.method import PROJECT_METHOD, FieldParams, Goal, MethodParams, StepParams
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import rotation_from_quaternion
from aapf_service.planner import FieldPlanner
from aapf_service.scene import Scene

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MethodSpec:
    """One row of the experiment: a method and everything it is run with.

    Attributes:
        key: Short identifier (file names, JSON).
        label: Name in figures and tables.
        model: Control points the fields act on.
        fields: Gains and distances.
        method: Variant of the method.
        step: Step rule parameters.
        orientation_control: Whether the goal orientation attracts the grasp frame.
    """

    key: str
    label: str
    model: ModelParams
    fields: FieldParams
    method: MethodParams
    step: StepParams
    orientation_control: bool


@dataclass(frozen=True)
class RunParams:
    """When a run ends.

    Attributes:
        max_time: Longest run [s] of planner time (steps times the period).
        settle_time: A run that stays within tolerance this long has converged [s].
    """

    max_time: float = 40.0
    settle_time: float = 0.5


PAPER_FIELDS = FieldParams()
"""Gains shared by every method (the tray and window gains are the scene's)."""
PAPER_STEP = StepParams()


def paper_methods() -> tuple[MethodSpec, ...]:
    """The paper's three methods as the paper states them, and the project's method."""
    paper_model = ModelParams(layout="paper")
    paper_method = MethodParams(adaptive=True)
    return (
        MethodSpec(
            "paper-aapf-oc",
            "AAPF + orientation control (paper)",
            paper_model,
            PAPER_FIELDS,
            paper_method,
            PAPER_STEP,
            True,
        ),
        MethodSpec(
            "paper-apf-oc",
            "APF + orientation control (paper)",
            paper_model,
            PAPER_FIELDS,
            replace(paper_method, adaptive=False),
            PAPER_STEP,
            True,
        ),
        MethodSpec(
            "paper-aapf",
            "AAPF, no orientation control (paper)",
            paper_model,
            PAPER_FIELDS,
            paper_method,
            PAPER_STEP,
            False,
        ),
        project_method(),
    )


def project_method() -> MethodSpec:
    """AAPF with orientation control plus the improvements of ``docs/paper-reproduction.md``."""
    return MethodSpec(
        "project",
        "whole-arm AAPF + orientation control + pre-grasp, DLS, monotone (project)",
        ModelParams(layout="collision"),
        PAPER_FIELDS,
        PROJECT_METHOD,
        PAPER_STEP,
        True,
    )


def project_ablations() -> tuple[MethodSpec, ...]:
    """The project's method with one improvement removed at a time (what each one buys)."""
    base = project_method()
    return (
        base,
        replace(
            base,
            key="no-pregrasp",
            label="project without pre-grasp",
            method=replace(base.method, pregrasp_distance=0.0),
        ),
        replace(
            base,
            key="transpose",
            label="project with the transpose mapping",
            method=replace(base.method, attraction_mapping="transpose"),
        ),
        replace(
            base,
            key="fixed-step",
            label="project with the fixed-gain gradient step",
            method=replace(base.method, step_rule="gradient"),
        ),
        replace(
            base,
            key="aapf-tool",
            label="project with AAPF on the flange and tool only, against the tray only",
            method=replace(base.method, whole_arm=False, adaptive_obstacles="marked"),
        ),
        replace(
            base,
            key="aapf-grasp-only",
            label="project with AAPF on the grasp point only, against the tray only",
            method=replace(
                base.method, whole_arm=False, adaptive_on_tool=False, adaptive_obstacles="marked"
            ),
        ),
        replace(
            base,
            key="paper-points",
            label="project on the paper's six point-sized control points",
            model=ModelParams(layout="paper"),
        ),
    )


@dataclass
class Trace:
    """Everything recorded at each planner tick of one run (lists of per-tick values)."""

    time: list[float] = field(default_factory=list)
    q: list[FloatArray] = field(default_factory=list)
    grasp_position: list[FloatArray] = field(default_factory=list)
    position_error: list[float] = field(default_factory=list)
    orientation_error: list[float] = field(default_factory=list)
    attractive_force: list[float] = field(default_factory=list)
    orientation_force: list[float] = field(default_factory=list)
    repulsive_force: list[float] = field(default_factory=list)
    clearance: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    step_fraction: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class Row:
    """One line of the results table (the keys of ``table.json``)."""

    method: str
    converged: bool
    through_panel: bool
    steps: int
    time: float
    position_error: float
    orientation_error: float
    min_clearance: float
    path_length: float
    straight_line: float
    first_panel_crossing: str

    def as_dict(self) -> dict[str, object]:
        """The row as a JSON-ready dict."""
        return asdict(self)


def goal_for(scene: Scene, robot: RobotModel, orientation_control: bool) -> Goal:
    """The scene's goal; its orientation is the start pose's unless the scene gives one."""
    if scene.goal_quaternion is not None:
        rotation = rotation_from_quaternion(scene.goal_quaternion)
    else:
        rotation = robot.configuration(scene.start).grasp_rotation
    return Goal(np.array(scene.goal_position), rotation, orientation_control)


def run_method(
    spec: MethodSpec, scene: Scene, run: RunParams, probe: ArmProbe
) -> tuple[Row, Trace]:
    """Run one method on ``scene``; measure it with ``probe``."""
    robot = RobotModel(spec.model)
    planner = FieldPlanner(robot, spec.fields, spec.method, spec.step)
    planner.set_obstacles(ObstacleArrays.pack(scene.obstacles, spec.fields.repulsive_gain))
    measured_obstacles = ObstacleArrays.pack(scene.obstacles, spec.fields.repulsive_gain)
    goal = goal_for(scene, robot, spec.orientation_control)
    if spec.method.whole_arm and goal.rotation is not None:
        # Whole-arm AAPF: the goal configuration on the start's IK branch (as the service does).
        solution = solve_grasp_pose(robot, goal.position, goal.rotation, scene.start)
        if solution.reached(1e-6, 1e-6):
            goal = replace(goal, configuration=solution.q)
    planner.set_goal(goal)
    period = spec.step.period
    max_steps = round(run.max_time / period)
    settle_steps = max(1, round(run.settle_time / period))
    trace = Trace()
    q = np.array(scene.start, dtype=np.float64)
    inside = 0
    crossing = ""
    steps = 0
    for steps in range(max_steps + 1):
        result = planner.step(q)
        evaluation = result.evaluation
        positions = probe.positions(q)
        trace.time.append(steps * period)
        trace.q.append(q.copy())
        trace.grasp_position.append(positions[probe.robot.grasp_point_index].copy())
        trace.position_error.append(evaluation.position_error)
        trace.orientation_error.append(evaluation.orientation_error)
        trace.attractive_force.append(float(np.linalg.norm(evaluation.attractive_force)))
        trace.orientation_force.append(float(np.linalg.norm(evaluation.orientation_force)))
        trace.repulsive_force.append(evaluation.repulsive_force_norm)
        trace.clearance.append(probe.clearance(positions, measured_obstacles))
        trace.phase.append(result.phase)
        trace.step_fraction.append(result.step_fraction)
        if scene.panel is not None and not crossing:
            crossings = probe.wall_crossings(probe.chain(q), scene.panel)
            if crossings:
                name, y, z = crossings[0]
                crossing = f"{name} at t={steps * period:.2f} s, y={y:.3f} m, z={z:.3f} m"
        inside = inside + 1 if result.converged else 0
        if inside >= settle_steps or steps == max_steps:
            break
        q = result.q_next
    final_position = trace.position_error[-1]
    final_orientation = trace.orientation_error[-1]
    converged = final_position <= goal.position_tolerance and (
        final_orientation <= goal.orientation_tolerance
    )
    grasp = np.array(trace.grasp_position)
    row = Row(
        method=spec.key,
        converged=bool(converged),
        through_panel=bool(crossing),
        steps=steps,
        time=round(steps * period, 3),
        position_error=round(final_position, 5),
        orientation_error=round(final_orientation, 5),
        min_clearance=round(min(trace.clearance), 5),
        path_length=round(path_length(grasp), 4),
        straight_line=round(float(np.linalg.norm(goal.position - grasp[0])), 4),
        first_panel_crossing=crossing,
    )
    return row, trace


def markdown_table(rows: list[Row], labels: dict[str, str]) -> str:
    """The results as a Markdown table."""
    header = (
        "| method | converged | through panel | steps | time [s] | position error [m] | "
        "orientation error [rad] | min clearance [m] | path length [m] | straight line [m] |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in rows:
        lines.append(
            f"| {labels.get(row.method, row.method)} | {'yes' if row.converged else 'no'} | "
            f"{'YES' if row.through_panel else 'no'} | {row.steps} | {row.time:.2f} | "
            f"{row.position_error:.4f} | {row.orientation_error:.4f} | "
            f"{row.min_clearance:.4f} | {row.path_length:.3f} | {row.straight_line:.3f} |"
        )
    notes = [
        f"- {labels.get(r.method, r.method)}: first panel crossing {r.first_panel_crossing}"
        for r in rows
        if r.first_panel_crossing
    ]
    return header + "\n".join(lines) + ("\n\n" + "\n".join(notes) if notes else "") + "\n"
