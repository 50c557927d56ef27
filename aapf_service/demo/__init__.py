"""The main job, end to end: sim robot, planner and perception as processes over Zenoh.

``python -m aapf_service.demo`` (``make demo``) starts the three processes on an embedded
loopback Zenoh (multicast scouting off, a free port), sends the paper's printer goal, shows the
progress on one live line, stops everything when the goal is reached (or a timeout passes),
prints a summary and writes plots of the run; ``aapf-record`` records every topic of the run
to ``run.mcap`` beside them (replay it with ``aapf-replay``, plot it with ``aapf-plot``).
"""

from __future__ import annotations

import json
import math
import socket
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from aapf_service.client import PlannerClient, status_line
from aapf_service.console import LiveLine
from aapf_service.kinematics import RobotModel
from aapf_service.orientation import quaternion_from_rotation, rotation_from_quaternion
from aapf_service.processes import Stoppable, child_process, free_port, stop_on_signals
from aapf_service.protocol import (
    GoalRequest,
    Keys,
    ProtocolError,
    decode_joint_state,
    decode_sim_contacts,
    decode_status,
)
from aapf_service.recording.plots import RunSeries
from aapf_service.recording.plots import write_plots as write_plots_of
from aapf_service.scene import OVERVIEW_CAMERA, load_scene
from aapf_service.session import ZenohOptions
from aapf_service.smoothing import MotionLimits

CAMERA_SIZE = ("--size", "320", "240")
"""The demo's camera image: a quarter of a common RGB-D camera's (the sim camera's default),
so that its render and the perception leave the planner and the sim some of the two cores."""


@dataclass
class Recording:
    """What the demo saw, per message, from the moment the goal is sent (every status, from a
    subscription of their own, not only those the live line showed)."""

    capturing: bool = False
    status: list[dict[str, object]] = field(default_factory=list)
    joint_stamp: list[float] = field(default_factory=list)
    joint_position: list[list[float]] = field(default_factory=list)
    joint_velocity: list[list[float]] = field(default_factory=list)
    contact_steps: int = 0
    min_distance_ever: float = math.inf
    contact_examples: list[tuple[str, str, float]] = field(default_factory=list)


@dataclass(frozen=True)
class DemoConfig:
    """The demo.

    Attributes:
        out: Directory for logs, plots and the summary.
        scene: Scene name or file.
        timeout: Longest wait for the goal [s].
        settle: Converged for this long ends the run [s].
        startup_timeout: Longest wait for the processes to be up [s].
        view: Start the live view (``aapf-view``) too and print its address.
        record: Record the run's topics to ``out/run.mcap`` (``aapf-record``).
        view_port: Its port (taken: a free one instead).
        stay: After the summary, keep the cell running (for the view) until SIGINT.
        camera: The obstacles from the sim's depth camera (``aapf-sim-camera`` and
            ``aapf-perception --from-camera``) instead of the scene's spheres; the planner
            requires that source (a stopped camera halts the arm).
    """

    out: Path
    scene: str = "printer"
    timeout: float = 60.0
    settle: float = 1.0
    startup_timeout: float = 60.0
    view: bool = True
    record: bool = True
    view_port: int = 8080
    stay: bool = False
    camera: bool = False


def port_or_free(preferred: int) -> int:
    """``preferred`` if it is free on the loopback interface, else a free port."""
    with socket.socket() as probe:
        try:
            probe.bind(("127.0.0.1", preferred))
        except OSError:
            return free_port()
    return preferred


def view_available() -> str:
    """``""`` when the view extra is installed, else why not."""
    try:
        import viser  # noqa: F401
    except ImportError as error:
        return f"the view extra is not installed (pip install 'aapf[view]'): {error}"
    return ""


def record_available() -> str:
    """``""`` when the record extra is installed, else why not."""
    try:
        import mcap  # noqa: F401
    except ImportError as error:
        return f"the record extra is not installed (pip install 'aapf[record]'): {error}"
    return ""


def wait_for_token(session: zenoh.Session, key: str, timeout: float) -> bool:
    """Whether the liveliness token ``key`` is held within ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = session.liveliness().get(key, timeout=1.0)
        if any(reply.ok is not None for reply in replies):
            return True
        time.sleep(0.1)
    return False


def wait_for_interrupt(stop: Stoppable) -> None:
    while not stop.is_set():
        time.sleep(0.2)


def goal_of(scene_name: str, robot: RobotModel) -> GoalRequest:
    """The scene's goal as a goal message (orientation: the scene's or the start's)."""
    scene = load_scene(scene_name).scene
    if scene.goal_quaternion is not None:
        rotation = rotation_from_quaternion(scene.goal_quaternion)
    else:
        rotation = robot.configuration(scene.start).grasp_rotation
    x, y, z, w = (float(v) for v in quaternion_from_rotation(rotation))
    return GoalRequest(scene.name, scene.goal_position, quaternion=(x, y, z, w))


def record(
    session: zenoh.Session, keys: Keys, recording: Recording
) -> list[zenoh.Subscriber[None]]:
    """Subscribe the recording to joint states, statuses and sim contacts (callbacks only
    append)."""

    def on_state(sample: zenoh.Sample) -> None:
        if not recording.capturing:
            return
        try:
            state = decode_joint_state(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError:
            return
        recording.joint_stamp.append(state.stamp)
        recording.joint_position.append(list(state.position))
        recording.joint_velocity.append(list(state.velocity))

    def on_status(sample: zenoh.Sample) -> None:
        if not recording.capturing:
            return
        try:
            status = decode_status(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError:
            return
        recording.status.append(status)

    def on_contacts(sample: zenoh.Sample) -> None:
        try:
            report = decode_sim_contacts(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError:
            return
        recording.contact_steps = max(recording.contact_steps, report.contact_steps)
        recording.min_distance_ever = min(recording.min_distance_ever, report.min_distance_ever)
        if report.contacts and len(recording.contact_examples) < 10:
            recording.contact_examples.extend(report.contacts[:2])

    return [
        session.declare_subscriber(keys.joint_states, on_state),
        session.declare_subscriber(keys.sim_contacts, on_contacts),
        session.declare_subscriber(keys.status, on_status),
    ]


def summarize(recording: Recording, reached_at: float | None, started: float) -> dict[str, object]:
    """The run in numbers."""
    last = recording.status[-1] if recording.status else {}
    velocities = np.abs(np.array(recording.joint_velocity)) if recording.joint_velocity else None
    limit = np.array(MotionLimits().max_velocity)
    return {
        "reached": reached_at is not None,
        "time_to_goal": None if reached_at is None else round(reached_at - started, 3),
        "final_state": last.get("state"),
        "final_position_error": last.get("position_error"),
        "final_orientation_error": last.get("orientation_error"),
        "min_clearance_planner": min(
            (float(s["min_clearance"]) for s in recording.status if "min_clearance" in s),  # type: ignore[arg-type]
            default=math.inf,
        ),
        "min_distance_sim": recording.min_distance_ever,
        "contact_steps": recording.contact_steps,
        "contacts": recording.contact_examples,
        "max_joint_velocity": None
        if velocities is None
        else velocities.max(axis=0).round(4).tolist(),
        "joint_velocity_limit": limit.tolist(),
        "overruns": last.get("overruns"),
        "rejected": last.get("rejected"),
    }


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The run's figures for people: rounded, with units (``summary.json`` keeps them all)."""

    def metres(value: Any) -> str:
        if value is None or not math.isfinite(float(value)):
            return "-"
        value = float(value)
        if abs(value) < 0.001:
            return f"{1000 * value:.3f} mm"
        return f"{1000 * value:.1f} mm" if abs(value) < 0.01 else f"{100 * value:.1f} cm"

    def radians(value: Any) -> str:
        if value is None:
            return "-"
        value = float(value)
        return f"{1000 * value:.2f} mrad" if abs(value) < 0.01 else f"{value:.3f} rad"

    time_to_goal = summary.get("time_to_goal")
    reached = "no" if time_to_goal is None else f"yes, after {float(time_to_goal):.2f} s"
    lines = [
        f"goal reached: {reached} (final state {summary.get('final_state')})",
        f"final error: {metres(summary.get('final_position_error'))}, "
        f"{radians(summary.get('final_orientation_error'))}",
        f"least clearance: {metres(summary.get('min_clearance_planner'))} (planner's model), "
        f"{metres(summary.get('min_distance_sim'))} (sim's meshes)",
        f"contacts: {summary.get('contact_steps')} steps",
    ]
    speeds = summary.get("max_joint_velocity")
    if speeds:
        limit = summary.get("joint_velocity_limit") or []
        shown = " ".join(f"{float(v):.2f}" for v in speeds)
        caps = " ".join(f"{float(v):.2f}" for v in limit)
        lines.append(f"peak measured joint speeds: {shown} rad/s (limits {caps})")
    lines.append(
        f"overruns: {summary.get('overruns')}, rejected messages: {summary.get('rejected')}"
    )
    return lines


def write_plots(recording: Recording, out: Path) -> list[Path]:
    """The run's figures (:mod:`aapf_service.recording.plots`, as ``aapf-plot`` draws them)."""
    series = RunSeries.of(
        recording.status,
        recording.joint_stamp,
        recording.joint_position,
        recording.joint_velocity,
    )
    return write_plots_of(series, out, "Printer approach, end to end")


def main(config: DemoConfig) -> int:
    """Run the demo; exit status 0 when the goal was reached without any contact."""
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    options = ZenohOptions(connect=(endpoint,), mode="client")
    keys = options.keys
    robot = RobotModel()
    goal = goal_of(config.scene, robot)
    print(f"starting planner, sim robot and perception on {endpoint} ...", flush=True)
    recording = Recording()
    started = time.monotonic()
    reached_at: float | None = None
    with ExitStack() as cell:
        scene = load_scene(config.scene)
        cameras = [c.name for c in scene.cameras or (OVERVIEW_CAMERA,)] if config.camera else []
        sources = [f"camera_{name}" for name in cameras]
        required = ["--set", f"loop.required_sources={','.join(sources)}"] if sources else []
        cell.enter_context(
            child_process(
                ["-m", "aapf_service", "--listen", endpoint, *required], out / "planner.log"
            )
        )
        cell.enter_context(
            child_process(
                ["-m", "sim_robot", "--scene", config.scene, "--connect", endpoint],
                out / "sim.log",
            )
        )
        perception = [
            # 320 x 240: at 640 x 480 the render alone takes 40-57 ms of a frame's 67
            process
            for name in cameras
            for process in (
                (
                    ["sim_robot.camera_node", "--scene", config.scene, "--name", name]
                    + list(CAMERA_SIZE),
                    f"camera_{name}.log" if len(cameras) > 1 else "camera.log",
                ),
                (
                    ["perception", "--from-camera", name, "--source", f"camera_{name}"],
                    f"perception_{name}.log" if len(cameras) > 1 else "perception.log",
                ),
            )
        ] or [(["sim_robot.perception", "--scene", config.scene], "perception.log")]
        for args, log_name in perception:
            cell.enter_context(child_process(["-m", *args, "--connect", endpoint], out / log_name))
        view_address = ""
        if config.view:
            missing = view_available()
            if missing:
                print(f"no view: {missing}", flush=True)
            else:
                view_port = port_or_free(config.view_port)
                view_address = f"http://127.0.0.1:{view_port}"
                cell.enter_context(
                    child_process(
                        [
                            "-m",
                            "aapf_service.view",
                            "--port",
                            str(view_port),
                            "--connect",
                            endpoint,
                        ],
                        out / "view.log",
                    )
                )
                print(f"view: {view_address} (open it in a browser)", flush=True)
        run_file: Path | None = out / "run.mcap" if config.record else None
        if run_file is not None:
            missing = record_available()
            if missing:
                print(f"no recording: {missing}", flush=True)
                run_file = None
            else:
                cell.enter_context(
                    child_process(
                        [
                            "-m",
                            "aapf_service.recording",
                            "record",
                            "--out",
                            str(run_file),
                            "--connect",
                            endpoint,
                        ],
                        out / "record.log",
                    )
                )
        session = cell.enter_context(options.open())
        client = PlannerClient(session, keys)
        subscribers = record(session, keys, recording)
        if run_file is not None:
            if not wait_for_token(session, keys.alive_recorder, config.startup_timeout):
                print(f"the recorder did not come up; logs in {out}")
                return 2
            print(f"recording: {run_file}", flush=True)
        # the camera's spheres are whatever it sees (maybe none): its source must be heard
        expected = 0 if config.camera else len(scene.obstacles)
        ready = client.wait_for(
            lambda s: (
                s["state"] == "idle"
                and int(s.get("obstacles", 0)) >= expected
                and all(source in s.get("obstacle_sources", ()) for source in sources)
            ),
            config.startup_timeout,
        )
        if ready is None:
            print(f"the processes did not come up: {client.last_status}; logs in {out}")
            return 2
        print(f"up: {ready['obstacles']} obstacle spheres; sending goal {goal.id}", flush=True)
        started = time.monotonic()
        recording.capturing = True
        client.send_goal(goal)
        deadline = started + config.timeout
        live = LiveLine()
        while time.monotonic() < deadline:
            status = client.poll_status()
            if status is None:
                time.sleep(0.01)
                continue
            line = f"{time.monotonic() - started:6.2f} s  " + status_line(status)
            live.show(line, str(status["state"]))
            if status["state"] == "converged" and status.get("goal_id") == goal.id:
                reached_at = reached_at or time.monotonic()
                if time.monotonic() - reached_at >= config.settle:
                    break
            else:
                if status["state"] in ("stalled", "fault"):
                    break
                reached_at = None
        live.close()
        for subscriber in subscribers:
            subscriber.undeclare()
        summary = summarize(recording, reached_at, started)
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        (out / "status.json").write_text(json.dumps(recording.status, default=str) + "\n")
        plots = write_plots(recording, out)
        print("summary:")
        for line in summary_lines(summary):
            print(f"  {line}")
        print("wrote " + ", ".join(str(p) for p in [out / "summary.json", *plots]), flush=True)
        if config.stay:
            where = f" for the view at {view_address}" if view_address else ""
            print(
                f"the cell keeps running{where}: drag the goal and send it from the page; "
                "Ctrl-C stops everything",
                flush=True,
            )
            wait_for_interrupt(stop_on_signals())
    if run_file is not None:  # complete now: the recorder stopped with the cell
        print(f"recorded the run: {run_file} (aapf-replay, aapf-plot)", flush=True)
    success = bool(summary["reached"]) and summary["contact_steps"] == 0
    return 0 if success else 1
