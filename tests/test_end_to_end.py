"""Sim robot, planner and perception as three processes over Zenoh on loopback.

Every process is stopped by the fixture, also when a test fails; the port is free per test.
Wall-clock limits are generous: these run on a shared 2-core machine (``make soak`` runs them
ten times in a row).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import endpoint, free_port, open_session, running

from aapf_service.client import PlannerClient
from aapf_service.config import ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.experiments.metrics import ArmProbe
from aapf_service.fields import surface_distance_matrix
from aapf_service.kinematics import RobotModel
from aapf_service.orientation import angle_between, rotation_from_quaternion
from aapf_service.protocol import (
    GoalRequest,
    Keys,
    RobotStatus,
    SimContacts,
    decode_joint_state,
    decode_obstacles,
    decode_robot_status,
    decode_sim_contacts,
    decode_status,
)
from aapf_service.recording.__main__ import plot_cli
from aapf_service.recording.mcap_file import RecordingFile
from aapf_service.recording.plots import RunSeries
from aapf_service.smoothing import MotionLimits

pytestmark = pytest.mark.integration  # processes and Zenoh in real time: run alone

TIMEOUT = 90.0


@dataclass
class Observer:
    """Everything the test hears: measured joint states, obstacle sets, sim contact reports."""

    joint_states: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    obstacles: list[tuple[float, list]] = field(default_factory=list)
    contacts: list[SimContacts] = field(default_factory=list)
    statuses: list[dict] = field(default_factory=list)
    robot_statuses: list[RobotStatus] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def subscribe(self, session: zenoh.Session, keys: Keys) -> list:
        def on_state(sample):
            state = decode_joint_state(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.joint_states.append(
                    (time.monotonic(), np.array(state.position), np.array(state.velocity))
                )

        def on_obstacles(sample):
            message = decode_obstacles(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.obstacles.append((time.monotonic(), list(message.spheres)))

        def on_contacts(sample):
            report = decode_sim_contacts(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.contacts.append(report)

        def on_status(sample):
            status = decode_status(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.statuses.append(status)

        def on_robot_status(sample):
            status = decode_robot_status(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                self.robot_statuses.append(status)

        return [
            session.declare_subscriber(keys.status, on_status),
            session.declare_subscriber(keys.joint_states, on_state),
            session.declare_subscriber(keys.obstacles_all, on_obstacles),
            session.declare_subscriber(keys.sim_contacts, on_contacts),
            session.declare_subscriber(keys.robot_status, on_robot_status),
        ]


@dataclass
class Cell:
    port: int
    keys: Keys
    client: PlannerClient
    observer: Observer
    stack: ExitStack
    logs: Path
    sim: object = None

    def start_sim(self, scene: str) -> None:
        self.sim = self.stack.enter_context(
            running(
                ["-m", "sim_robot", "--scene", scene, "--connect", endpoint(self.port)],
                self.logs / f"sim-{time.monotonic():.0f}.log",
            )
        )

    def kill_sim(self) -> None:
        os.killpg(self.sim.pid, signal.SIGKILL)  # a crash, not a clean stop
        self.sim.wait(timeout=10)


@pytest.fixture()
def cell(tmp_path, request) -> Iterator[Cell]:
    scene, perception = request.param
    port = free_port()
    keys = Keys("ur5")
    with ExitStack() as stack:
        stack.enter_context(
            running(["-m", "aapf_service", "--listen", endpoint(port)], tmp_path / "planner.log")
        )
        session = stack.enter_context(open_session(port))
        observer = Observer()
        subscribers = observer.subscribe(session, keys)
        stack.callback(lambda: [s.undeclare() for s in subscribers])
        cell = Cell(port, keys, PlannerClient(session, keys), observer, stack, tmp_path)
        cell.start_sim(scene)
        stack.enter_context(
            running(
                ["-m", "sim_robot.perception", *perception, "--connect", endpoint(port)],
                tmp_path / "perception.log",
            )
        )
        yield cell


def wait_state(client, states, timeout=TIMEOUT, goal_id=None):
    status = client.wait_for(
        lambda s: s["state"] in states and (goal_id is None or s.get("goal_id") == goal_id),
        timeout,
    )
    assert status is not None, f"no {states} within {timeout} s; last: {client.last_status}"
    return status


def grasp_errors(robot: RobotModel, q: np.ndarray, goal: GoalRequest) -> tuple[float, float]:
    config = robot.configuration(q)
    position = float(np.linalg.norm(config.grasp_position - np.array(goal.position)))
    assert goal.quaternion is not None
    angle = angle_between(config.grasp_rotation, rotation_from_quaternion(goal.quaternion))
    return position, angle


PRINTER = ("printer", ["--scene", "printer"])


def send_scene_goal(cell: Cell, scene: str) -> tuple[RobotModel, GoalRequest]:
    """Wait until the planner is idle and sees every sphere of ``scene``, then send its goal."""
    from aapf_service.scene import load_scene

    wait_state(cell.client, ["idle"], timeout=TIMEOUT)
    count = len(load_scene(scene).obstacles)
    seen = cell.client.wait_for(lambda s: s.get("obstacles", 0) == count, 30)
    assert seen is not None, f"the planner never saw the {count} spheres of {scene}"
    robot = RobotModel()
    goal = goal_of(scene, robot)
    cell.client.send_goal(goal)
    return robot, goal


@pytest.mark.parametrize("cell", [PRINTER], indirect=True)
def test_printer_goal_is_reached_without_contact_within_the_limits(cell):
    client = cell.client
    robot, goal = send_scene_goal(cell, "printer")
    status = wait_state(client, ["converged", "stalled", "fault"], goal_id=goal.id)
    assert status["state"] == "converged", status
    time.sleep(1.5)  # settle, and let a few more contact reports arrive
    # Since the collision model's true-size spheres the arm first reaches the tolerance at
    # about 9.8 mm and may leave it again while settling (docs/safety.md): it must be
    # converged again, within the limits and without contact.
    status = wait_state(client, ["converged"], timeout=30.0, goal_id=goal.id)
    with cell.observer.lock:
        states = list(cell.observer.joint_states)
        contacts = list(cell.observer.contacts)
    # Independently of the planner: forward kinematics of the measured joints.
    position_error, orientation_error = grasp_errors(robot, states[-1][1], goal)
    assert position_error <= 0.01 and orientation_error <= 0.05
    assert contacts and contacts[-1].steps > 1000
    assert contacts[-1].contact_steps == 0, contacts[-1]
    assert contacts[-1].min_distance_ever > 0.0
    # Measured joint speeds: within the UR5's own limits, and within 10 % of the commands'
    # limit. The commands meet that limit exactly (test_service_integration); the sim's drive
    # adds its position correction on top: peaks of 1.002 to 1.056 rad/s were measured over
    # the soak runs for commands capped at 1.0.
    peaks = np.abs(np.array([v for _, _, v in states])).max(axis=0)
    assert np.all(peaks <= robot.velocity_limits)
    assert np.all(peaks <= 1.10 * np.array(MotionLimits().max_velocity)), peaks
    assert peaks.max() > 0.3  # it really moved
    assert_robot_followed_every_command(cell)


def assert_robot_followed_every_command(cell: Cell) -> None:
    """The sim refused none of the planner's commands for a reason the real bridge stops the
    arm for: each was inside the joint limits and continued the previous one within the speed
    limit (the jump rule). Each refusal is in a status's reason (published on every change).
    Commands refused after a silence (computed before it, from where the planner believed the
    arm to be) are the robot side's protection, not the planner's fault: a loaded machine
    pauses the planner for 0.1 s now and then (soak run 4 of session 31: one, 0.014 rad
    from the arm), and the planner's next command from a fresh state was followed."""
    time.sleep(0.3)  # the robot's status comes at 10 Hz
    with cell.observer.lock:
        robot = list(cell.observer.robot_statuses)
    assert robot and robot[-1].state in ("servoing", "ready"), robot[-1:]
    refusing = [s for s in robot if "jumps" in s.reason or "outside its limits" in s.reason]
    assert not refusing, refusing[0]


# A ball of 5 cm radius crossing the arm's path at up to 0.39 m/s (1 m back and forth in 8 s),
# along a line that cuts the path of the arm's links but stays 0.27 m from the arm at its goal
# and 0.18 m from the arm at rest at the start (measured offline with the planner).
# Perception publishes it 2 cm larger: what it travels in one 50 ms publication period, so that
# the planner's view is never behind the real ball.
BALL_RADIUS = 0.05
INFLATION = 0.02
MOVING = (
    "",
    [
        "--move-from", "0.3", "-0.4", "0.9",
        "--move-to", "0.3", "0.6", "0.9",
        "--move-period", "8.0",
        "--move-radius", str(BALL_RADIUS + INFLATION),
        "--move-influence", "0.2",
        "--move-gain", "2e-3",
    ],
)  # fmt: skip


def ball_center_at(t: float, obstacles: list[tuple[float, list]]) -> np.ndarray:
    """The ball's centre at time ``t``, interpolated between the messages around it."""
    times = np.array([time_ for time_, _ in obstacles])
    centers = np.array([spheres[-1].center for _, spheres in obstacles])
    return np.array([np.interp(t, times, centers[:, k]) for k in range(3)])


@pytest.mark.parametrize("cell", [MOVING], indirect=True)
def test_a_moving_obstacle_crossing_the_path_is_avoided(cell):
    client = cell.client
    wait_state(client, ["idle"], timeout=TIMEOUT)
    # Send the goal as the ball passes y = 0 toward +y: it crosses the arm's y (about 0.2 m)
    # half a second later, while the arm leaves its start 0.18 m from the ball's line.
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        with cell.observer.lock:
            latest = cell.observer.obstacles[-1][1][-1] if cell.observer.obstacles else None
        if latest is not None and -0.1 <= latest.center[1] <= 0.0 and latest.velocity[1] > 0.0:
            break
        time.sleep(0.005)
    else:
        pytest.fail("the ball never passed y = 0 toward +y")
    goal = GoalRequest("across", (0.4, 0.2, 0.3), rpy=(math.pi, 0.0, 0.0))
    client.send_goal(goal)
    sent = time.monotonic()
    constrained = client.wait_for(lambda s: s.get("constraints", 0) > 0, TIMEOUT)
    assert constrained is not None, "the ball never came within the clearance layer's reach"
    status = wait_state(client, ["converged", "stalled", "fault"], goal_id=goal.id)
    assert status["state"] == "converged", status
    with cell.observer.lock:
        states = list(cell.observer.joint_states)
        obstacles = list(cell.observer.obstacles)
    probe = ArmProbe()
    assert all(spheres[-1].id == "moving" for _, spheres in obstacles)
    states = [s for s in states if obstacles[0][0] <= s[0] <= obstacles[-1][0]]
    worst, worst_time = math.inf, math.nan
    for t, q, _ in states:
        distance = surface_distance_matrix(
            probe.positions(q),
            probe.robot.radii,
            ball_center_at(t, obstacles)[None, :],
            np.array([BALL_RADIUS]),
        ).min()
        if distance < worst:
            worst, worst_time = float(distance), t - sent
    # Clear of the real ball at every measured state, and it did come close.
    assert worst > 0.0, f"{worst:.4f} m at {worst_time:.2f} s after the goal"
    assert worst < 0.2, "the ball stayed beyond its influence: nothing was avoided"


@pytest.mark.parametrize("cell", [PRINTER], indirect=True)
def test_killing_the_sim_halts_the_planner_and_a_restarted_sim_completes_a_new_goal(cell):
    client = cell.client
    _, goal = send_scene_goal(cell, "printer")
    wait_state(client, ["moving"], goal_id=goal.id)
    time.sleep(1.5)
    cell.kill_sim()
    status = wait_state(client, ["halted"], timeout=5.0)
    assert "no joint state" in status["message"]
    status = wait_state(client, ["fault"], timeout=10.0)
    assert "goal dropped" in status["message"]
    cell.start_sim("printer")
    status = wait_state(client, ["fault"], timeout=TIMEOUT)
    back = client.wait_for(lambda s: "robot is back" in s.get("message", ""), TIMEOUT)
    assert back is not None, f"the planner never said the robot is back: {client.last_status}"
    again = GoalRequest("again", goal.position, quaternion=goal.quaternion)
    client.send_goal(again)
    status = wait_state(client, ["converged", "stalled", "fault"], goal_id="again")
    assert status["state"] == "converged", status


SIDE_WINDOW = ("side_window", ["--scene", "side_window"])
SHELF_SLOT = ("shelf_slot", ["--scene", "shelf_slot"])


def judge_on_meshes(cell: Cell, scene: str) -> None:
    """No contact, judged without the planner's spheres: the sim's contact report, and the coal
    distances between the URDF's meshes (with the tool) and the scene's bodies, and between the
    arm's own bodies two or more joints apart, at every tenth measured state; never converged
    closer than the safety distance."""
    from aapf_service.experiments.meshes import MeshJudge
    from aapf_service.scene import load_scene

    with cell.observer.lock:
        states = list(cell.observer.joint_states)
        contacts = list(cell.observer.contacts)
        statuses = list(cell.observer.statuses)
    assert contacts and contacts[-1].steps > 1000
    assert contacts[-1].contact_steps == 0, contacts[-1]
    judge = MeshJudge(load_scene(scene).bodies)
    judged = [judge.distances(q) for _, q, _ in states[::10]]
    worst = min(d.scene for d in judged)
    assert worst > 0.0, f"the arm's meshes came {worst:.4f} m into the scene"
    worst_self = min(judged, key=lambda d: d.self)
    assert worst_self.self > 0.0, f"the arm touched itself: {worst_self}"
    safety = ServiceConfig().clearance.safety_distance
    converged = [s for s in statuses if s["state"] == "converged"]
    assert all(s["min_clearance"] > safety for s in converged)
    # and the layer was really tested: it constrained the motion at some point
    assert max(s.get("constraints", 0) for s in statuses) > 0


@pytest.mark.parametrize("cell", [SHELF_SLOT], indirect=True)
def test_a_slot_in_a_shelf_is_reached_without_contact(cell):
    """From the upright (singular) start the fields mostly take the elbow branch on which the
    wrist folds onto the forearm before the slot, and stall 20 cm short; the escape retraces,
    takes the joint path to the goal's branch, and the fields with the joint attraction finish
    at the goal configuration (in some runs the first approach takes that branch by itself).
    The slot is tight for the model: at the goal configuration wrist 1 is 0.6 mm above its
    safety distance from the upper board. The arm converges and settles on the goal to a
    millimetre, touching nothing on the way, the shelf or itself."""
    _, goal = send_scene_goal(cell, "shelf_slot")
    status = wait_state(cell.client, ["converged", "stalled", "fault"], goal_id=goal.id)
    assert status["state"] == "converged", (status["message"], status["position_error"])
    time.sleep(2.0)
    with cell.observer.lock:
        settled = cell.observer.statuses[-1]
    assert settled["state"] == "converged", settled
    assert settled["position_error"] < 1e-3, settled
    judge_on_meshes(cell, "shelf_slot")
    assert_robot_followed_every_command(cell)


BODIES = {"base", "shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3", "tool"}
PAUSE_TOLERANCE = 5e-3
"""How far inside a safety distance a pair may get while the sim is paused [m], half the 1 cm
ones: the robot side's own stop from the measured state (when the arm is off the command's
stop) and the planner's re-seeds that follow are not verified (docs/safety.md). Measured with
the pauses on 3fc0d3d: 0 mm in the two runs that printed it; nine soak runs within the then
1 mm bound (their depth not recorded) and the tenth 2.4 mm; before those fixes 13.6 mm in
one run."""


def deepest_incursion(statuses: list[dict]) -> tuple[float, dict | None]:
    """How far the planner's reported pairs went inside their safety distances [m] (sphere
    pairs of the arm 5 mm, the near body pairs and obstacles 1 cm), and that status."""
    c = ServiceConfig().clearance
    deepest, worst = 0.0, None
    for status in statuses:
        pair = status.get("closest_self_pair", "")
        near = bool(pair) and set(pair.split(" / ")) <= BODIES
        safety = c.near_safety_distance if near else c.self_safety_distance
        inside = max(
            safety - status.get("self_clearance", math.inf),
            c.safety_distance - status.get("min_clearance", math.inf),
        )
        if inside > deepest:
            deepest, worst = inside, status
    return deepest, worst


@pytest.mark.parametrize("cell", [SIDE_WINDOW], indirect=True)
def test_a_window_in_a_side_wall_is_reached_without_touching_it_by_a_sim_paused_by_its_host(cell):
    """The fields alone stall 20 cm short (a local minimum); with the escape the arm reaches
    the goal through the window, clear of the wall and of itself, while the sim's process is
    paused for 0.2 s every 0.9 s (a loaded host). Each pause leaves the planner's commands
    late or unheard: the sim steps the missed time along the last command's stop, and the
    planner rejoins the arm on that stop. Before both (session 7's CI failures) the arm ran on
    past the verified stops, and a sphere pair of the arm went 13.6 mm inside its 5 mm safety
    distance in one such run; now every reported pair stays within ``PAUSE_TOLERANCE`` of its
    safety distance, and the meshes never touch."""
    _, goal = send_scene_goal(cell, "side_window")
    stop = threading.Event()

    def pause_now_and_then() -> None:
        while not stop.wait(0.7):
            os.killpg(cell.sim.pid, signal.SIGSTOP)
            time.sleep(0.2)
            os.killpg(cell.sim.pid, signal.SIGCONT)

    pauser = threading.Thread(target=pause_now_and_then, daemon=True)
    pauser.start()
    try:
        status = wait_state(
            cell.client, ["converged", "stalled", "fault"], timeout=3 * TIMEOUT, goal_id=goal.id
        )
    finally:
        stop.set()
        pauser.join()
        os.killpg(cell.sim.pid, signal.SIGCONT)
    assert status["state"] == "converged", (status["message"], status["position_error"])
    time.sleep(1.0)
    with cell.observer.lock:
        statuses = list(cell.observer.statuses)
    deepest, worst = deepest_incursion(statuses)
    assert deepest <= PAUSE_TOLERANCE, (
        f"{1000 * deepest:.2f} mm inside: {worst and worst.get('closest_self_pair')} at "
        f"{worst and worst.get('self_clearance')}, {worst and worst.get('closest_pair')} at "
        f"{worst and worst.get('min_clearance')}"
    )
    judge_on_meshes(cell, "side_window")


def test_the_demo_reaches_the_printer_goal_and_logs_plain_lines_with_units(tmp_path):
    """``make demo`` as a newcomer runs it (``--stay``), its output piped into a log: every
    process up, the view's address printed, the goal reached without contact, the live status
    as plain lines (no carriage returns), the summary rounded with units, its files written;
    then the cell stays up with the view's page served until SIGINT, which stops it all."""
    out = tmp_path / "demo"
    log = tmp_path / "demo.log"
    view_port = free_port()
    args = ["-m", "aapf_service.demo", "--out", str(out), "--stay", "--view-port", str(view_port)]
    with running(args, log) as demo:
        deadline = time.monotonic() + 3 * TIMEOUT
        while "the cell keeps running" not in log.read_text():
            assert demo.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.5)
        page = urllib.request.urlopen(f"http://127.0.0.1:{view_port}/", timeout=10).read()
        assert b"<html" in page.lower()
        os.killpg(demo.pid, signal.SIGINT)
        code = demo.wait(timeout=60)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert f"view: http://127.0.0.1:{view_port}" in text
    with pytest.raises(OSError):  # the view stopped with the demo
        socket.create_connection(("127.0.0.1", view_port), timeout=2).close()
    assert "redrawing the view failed" not in (out / "view.log").read_text()
    assert "\r" not in text
    status_lines = [line for line in text.splitlines() if " s  " in line and "goal=" in line]
    assert 2 <= len(status_lines) <= 200, len(status_lines)
    assert any("converged" in line for line in status_lines)
    assert "goal reached: yes, after" in text
    assert " mm, " in text or " cm, " in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached"] and summary["contact_steps"] == 0
    assert (out / "errors_and_forces.png").stat().st_size > 10_000
    assert f"recorded the run: {out / 'run.mcap'}" in text
    check_the_demo_recording(out, tmp_path)


def status_text(status: dict) -> str:
    return json.dumps(status, sort_keys=True, default=str)


def check_the_demo_recording(out: Path, tmp_path: Path) -> None:
    """The demo's ``run.mcap``: the planner's parameters; over the demo's run the very statuses
    the demo drew its figures from, in the same order; both figures from ``aapf-plot``; replayed
    into another namespace it publishes the recorded status sequence again, whole and in
    order."""
    recording = RecordingFile(out / "run.mcap")
    assert recording.config is not None and "loop" in recording.config
    messages = list(recording.messages())
    recorded = [
        status_text(decode_status(m.key, m.payload))
        for m in messages
        if m.key == recording.keys.status
    ]
    shown = json.loads((out / "status.json").read_text())
    assert len(shown) >= 10
    first, last = float(shown[0]["stamp"]), float(shown[-1]["stamp"])
    series = RunSeries.from_messages(messages, recording.keys).between(first, last)
    # the demo's figures and the recording's over the same time: the same statuses, in the
    # same order, where both have one (a subscriber on a loaded host may miss one; statuses
    # are delivered without waiting on subscribers: docs/protocol.md)
    recorded_by_stamp = {s["stamp"]: status_text(s) for s in series.status}
    shown_by_stamp = {s["stamp"]: status_text(s) for s in shown}
    both = [stamp for stamp in shown_by_stamp if stamp in recorded_by_stamp]
    assert [shown_by_stamp[s] for s in both] == [recorded_by_stamp[s] for s in both]
    assert [s["stamp"] for s in shown] == sorted(s["stamp"] for s in shown)
    assert [s["stamp"] for s in series.status] == sorted(s["stamp"] for s in series.status)
    union = len(set(recorded_by_stamp) | set(shown_by_stamp))
    assert len(both) >= 0.97 * union, (len(both), len(recorded_by_stamp), len(shown_by_stamp))
    assert series.joint_stamp.size >= 10 * len(shown) // 4  # robot at 125 Hz, status >= 25
    assert plot_cli([str(out / "run.mcap"), "--out", str(tmp_path / "plots"), "--from-goal"]) == 0
    for name in ("errors_and_forces.png", "joint_angles.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 10_000
    port = free_port()
    replayed: list[str] = []
    args = [
        "-m", "aapf_service.recording", "replay", str(out / "run.mcap"), "--ns", "replayed",
        "--listen", endpoint(port), "--speed", "4", "--wait-for-subscriber", "60",
    ]  # fmt: skip
    with running(args, tmp_path / "replay.log") as replay:
        session = open_session(port)
        try:
            session.declare_subscriber(
                "replayed/status",
                lambda s: replayed.append(
                    status_text(decode_status(str(s.key_expr), s.payload.to_bytes()))
                ),
            )
            code = replay.wait(timeout=3 * TIMEOUT)
            deadline = time.monotonic() + 10.0
            while len(replayed) < len(recorded) and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            session.close()
    assert code == 0, (tmp_path / "replay.log").read_text()[-2000:]
    assert replayed == recorded
