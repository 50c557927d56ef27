"""Deployment: every Zenoh file in deploy/ loads and keeps scouting off; a cell across three
hosts (network namespaces) through one router; two robots through one router."""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh
from netns import (
    CellNetwork,
    cell_network,
    delayed_link,
    drop_at_random,
    dropped,
    skip_reason,
)
from support import ROOT
from test_end_to_end import TIMEOUT, Observer, grasp_errors, send_scene_goal, wait_state
from test_service_integration import GOAL

from aapf_service.client import PlannerClient
from aapf_service.orientation import angle_between, rotation_from_rpy
from aapf_service.processes import child_process, free_port
from aapf_service.protocol import Keys
from aapf_service.session import ZenohOptions

pytestmark = pytest.mark.integration  # processes and Zenoh in real time: run alone

DEPLOY = ROOT / "deploy"
ZENOH_FILES = sorted((DEPLOY / "zenoh").rglob("*.json5"))
NETNS_SKIP = skip_reason()


@pytest.mark.parametrize("path", ZENOH_FILES, ids=[str(p.relative_to(DEPLOY)) for p in ZENOH_FILES])
def test_every_zenoh_file_loads_says_who_uses_it_and_keeps_scouting_off(path: Path):
    config = zenoh.Config.from_file(str(path))
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("scouting/gossip/enabled") == "false"
    assert "Used by:" in path.read_text()
    mode = config.get_json("mode").strip('"')
    assert mode in ("peer", "client", "router")
    if mode == "client":
        assert config.get_json("connect/endpoints") != "[]"  # explicit, never discovered


def test_the_files_of_a_cell_are_there():
    names = {p.name for p in ZENOH_FILES}
    assert {"router.json5", "planner.json5", "robot.json5", "perception.json5"} <= names


class Host:
    """Processes started on one host (network namespace) of a cell; stopped on leaving."""

    def __init__(self, stack: ExitStack, network: CellNetwork, logs: Path) -> None:
        self.stack, self.network, self.logs = stack, network, logs

    def run(self, host: str, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        return self.stack.enter_context(
            child_process(
                args, self.logs / f"{name}.log", cwd=ROOT, prefix=self.network.prefix(host)
            )
        )


ROUTER_ARGS = ["-m", "aapf_service.router", "--zenoh-config", str(DEPLOY / "zenoh/router.json5")]


def joined(module: str, config: Path, endpoint: str) -> list[str]:
    """``python -m module`` with a Zenoh file and the endpoint to connect to."""
    return ["-m", module, "--zenoh-config", str(config), "--connect", endpoint]


@pytest.fixture()
def cell(tmp_path) -> Iterator[tuple[Host, str]]:
    """Hosts ``router``, ``planner`` and ``robot``; the router listening on its address."""
    if NETNS_SKIP:
        pytest.skip(NETNS_SKIP)
    with ExitStack() as stack:
        network = stack.enter_context(cell_network(["router", "planner", "robot"]))
        router = f"tcp/{network.addresses['router']}:{free_port()}"
        host = Host(stack, network, tmp_path)
        host.run("router", "router", [*ROUTER_ARGS, "--listen", router])
        yield host, router


def start_robot(host: Host, router: str, ns: str, scene: str) -> None:
    """A planner on the planner host, the sim (and perception) on the robot host, all clients
    of the router, with the deploy files and the router's address over them."""
    files = DEPLOY / "zenoh"
    connect = ["--connect", router, "--ns", ns]
    host.run(
        "planner",
        f"planner-{ns}",
        ["-m", "aapf_service", "--zenoh-config", str(files / "planner.json5"), *connect],
    )
    scene_args = ["--scene", scene] if scene else []
    host.run(
        "robot",
        f"sim-{ns}",
        ["-m", "sim_robot", *scene_args, "--zenoh-config", str(files / "robot.json5"), *connect],
    )
    if scene:
        host.run(
            "robot",
            f"perception-{ns}",
            [
                "-m",
                "sim_robot.perception",
                "--scene",
                scene,
                "--zenoh-config",
                str(files / "perception.json5"),
                *connect,
            ],
        )


class Watcher:
    """The test's own client of the router (from its own namespace), for one robot."""

    def __init__(
        self, stack: ExitStack, router: str, ns: str, config: zenoh.Config | None = None
    ) -> None:
        """``config``: a Zenoh configuration to connect with (its endpoints replaced by
        ``router``), else the built-in client configuration."""
        import json

        keys = Keys(ns)
        if config is None:
            opened = ZenohOptions(connect=(router,), mode="client", ns=ns).open()
        else:
            config.insert_json5("connect/endpoints", json.dumps([router]))
            opened = zenoh.open(config)
        session = stack.enter_context(opened)
        self.session = session
        self.observer = Observer()
        subscribers = self.observer.subscribe(session, keys)
        stack.callback(lambda: [s.undeclare() for s in subscribers])
        self.client = PlannerClient(session, keys)
        self.observer_keys = keys

    @property
    def last_joint_state(self) -> np.ndarray:
        with self.observer.lock:
            return np.array(self.observer.joint_states[-1][1])


class SceneCell:
    """What :func:`send_scene_goal` needs of a cell."""

    def __init__(self, watcher: Watcher) -> None:
        self.client = watcher.client


def test_the_printer_approach_completes_across_three_hosts_through_the_router(cell):
    host, router = cell
    with ExitStack() as stack:
        start_robot(host, router, "ur5", "printer")
        watcher = Watcher(stack, router, "ur5")
        robot, goal = send_scene_goal(SceneCell(watcher), "printer")  # type: ignore[arg-type]
        status = wait_state(watcher.client, ["converged", "stalled", "fault"], goal_id=goal.id)
        assert status["state"] == "converged", status
        time.sleep(1.0)
        position, angle = grasp_errors(robot, watcher.last_joint_state, goal)
        assert position < 0.012 and angle < 0.06, (position, angle)


def test_two_robots_reach_their_goals_at_once_through_one_router_without_crosstalk(cell):
    """Robot a approaches the printer, robot b a free-space goal, at the same time, each with
    its own planner; both on the same hosts and router, in their own topic namespaces. Had
    either heard the other's commands it would not end at its own goal."""
    host, router = cell
    with ExitStack() as stack:
        start_robot(host, router, "robot_a", "printer")
        start_robot(host, router, "robot_b", "")
        a, b = Watcher(stack, router, "robot_a"), Watcher(stack, router, "robot_b")
        robot, printer_goal = send_scene_goal(SceneCell(a), "printer")  # type: ignore[arg-type]
        wait_state(b.client, ["idle"], timeout=TIMEOUT)
        b.client.send_goal(GOAL)
        for watcher, goal in ((a, printer_goal), (b, GOAL)):
            status = wait_state(
                watcher.client, ["converged", "stalled", "fault"], goal_id=goal.id, timeout=180.0
            )
            assert status["state"] == "converged", status
        time.sleep(1.0)
        position, angle = grasp_errors(robot, a.last_joint_state, printer_goal)
        assert position < 0.012 and angle < 0.06, (position, angle)
        config = robot.configuration(b.last_joint_state)
        assert GOAL.rpy is not None
        position = float(np.linalg.norm(config.grasp_position - np.array(GOAL.position)))
        angle = angle_between(config.grasp_rotation, rotation_from_rpy(GOAL.rpy))
        assert position < 0.012 and angle < 0.06, (position, angle)


UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


def console_scripts() -> set[str]:
    import tomllib

    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


@pytest.mark.parametrize("unit", UNITS, ids=[u.name for u in UNITS])
def test_every_unit_runs_a_project_command_with_files_from_deploy(unit: Path, tmp_path):
    """Each unit starts one of the project's console scripts as the dedicated user, restarts on
    failure, stops with SIGINT (the smooth stop), reads only files that deploy/ provides, and
    passes ``systemd-analyze verify`` (with the programs where this checkout has them)."""
    import configparser
    import shlex
    import shutil
    import subprocess
    import sys

    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(unit)
    service = parser["Service"]
    assert service["User"] == "aapf" and service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGINT"
    command = shlex.split(service["ExecStart"])
    program = Path(command[0])
    assert program.parent == Path("/opt/aapf/.venv/bin") and program.name in console_scripts()
    for flag, value in itertools.pairwise(command):
        if flag in ("--zenoh-config", "--config"):
            provided = DEPLOY / ("zenoh" if flag == "--zenoh-config" else "") / Path(value).name
            assert Path(value).parent == Path("/etc/aapf") and provided.is_file(), value
    if shutil.which("systemd-analyze") is None:
        return
    local = tmp_path / unit.name
    bin_dir = str(Path(sys.executable).parent)
    local.write_text(unit.read_text().replace("/opt/aapf/.venv/bin", bin_dir))
    verified = subprocess.run(
        ["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60
    )
    assert verified.returncode == 0, verified.stderr


def test_the_planner_parameter_file_of_deploy_loads():
    from aapf_service.config import load_config

    config = load_config(DEPLOY / "planner.toml")
    assert config.loop.rate == 125.0 and config.escape.enabled


# -- TLS, authentication and access control (deploy/zenoh/secure/) ---------------------------
SECURE = DEPLOY / "zenoh" / "secure"
ROLES = ("planner", "robot", "perception", "operator")


def make_certificates(directory: Path, address: str = "127.0.0.1") -> None:
    """A certificate authority and the router's certificate for ``address`` (openssl)."""
    import subprocess

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True)

    curve = ("-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256")
    run("genpkey", *curve, "-out", "ca.key")
    run(
        "req",
        "-x509",
        "-new",
        "-key",
        "ca.key",
        "-sha256",
        "-days",
        "2",
        "-subj",
        "/CN=aapf test CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        "-out",
        "ca.pem",
    )
    run("genpkey", *curve, "-out", "router.key")
    run("req", "-new", "-key", "router.key", "-subj", "/CN=router", "-out", "router.csr")
    (directory / "ext.cnf").write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
        f"extendedKeyUsage=serverAuth\nsubjectAltName=IP:{address}\n"
    )
    run(
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-sha256",
        "-extfile",
        "ext.cnf",
        "-out",
        "router.pem",
    )
    # A second authority the router's certificate does not come from.
    run("genpkey", *curve, "-out", "other.key")
    run(
        "req",
        "-x509",
        "-new",
        "-key",
        "other.key",
        "-sha256",
        "-days",
        "2",
        "-subj",
        "/CN=another CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-out",
        "other.pem",
    )


def secure_config(name: str, **overrides: object) -> zenoh.Config:
    """A file of deploy/zenoh/secure/ with the test's paths and endpoints over it."""
    import json

    config = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
    for key, value in overrides.items():
        config.insert_json5(key, json.dumps(value))
    return config


class SecureCell:
    def __init__(self, directory: Path, stack: ExitStack) -> None:
        self.directory, self.stack = directory, stack
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        (directory / "credentials.txt").write_text("".join(f"{role}:pw-{role}\n" for role in ROLES))
        router = secure_config(
            "router",
            **{
                "listen/endpoints": [self.endpoint],
                "transport/link/tls/listen_certificate": str(directory / "router.pem"),
                "transport/link/tls/listen_private_key": str(directory / "router.key"),
                "transport/auth/usrpwd/dictionary_file": str(directory / "credentials.txt"),
            },
        )
        self.stack.enter_context(zenoh.open(router))

    def client(self, role: str, password: str = "", authority: str = "ca.pem") -> zenoh.Session:
        config = secure_config(
            role,
            **{
                "connect/endpoints": [self.endpoint],
                "connect/timeout_ms": {"client": 3000},
                "transport/link/tls/root_ca_certificate": str(self.directory / authority),
                "transport/auth/usrpwd/password": password or f"pw-{role}",
            },
        )
        return self.stack.enter_context(zenoh.open(config))


@pytest.fixture()
def secure_cell(tmp_path) -> Iterator[SecureCell]:
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make the test's certificates")
    make_certificates(tmp_path)
    with ExitStack() as stack:
        yield SecureCell(tmp_path, stack)


def heard(session: zenoh.Session, key: str) -> list[bytes]:
    received: list[bytes] = []
    session.declare_subscriber(key, lambda sample: received.append(sample.payload.to_bytes()))
    return received


def test_with_tls_and_authentication_wrong_credentials_or_certificates_get_nowhere(secure_cell):
    operator = secure_cell.client("operator")
    status = heard(operator, "ur5/status")
    planner = secure_cell.client("planner")
    time.sleep(0.5)
    planner.put("ur5/status", b"fine")
    for intruder in (
        lambda: secure_cell.client("planner", password="guessed"),
        lambda: secure_cell.client("planner", authority="other.pem"),  # not the cell's CA
        lambda: secure_cell.client("planner", authority="router.pem"),  # no CA at all
    ):
        with pytest.raises(zenoh.ZError):
            intruder()
    time.sleep(0.5)
    assert status == [b"fine"]  # the authenticated ones talk; nobody else got in


@pytest.mark.parametrize(
    ("key", "owner"),
    [
        ("ur5/joint_command", "planner"),
        ("ur5/joint_states", "robot"),
        ("ur5/obstacles/camera", "perception"),
    ],
)
def test_with_access_control_only_the_owner_publishes_its_topic(secure_cell, key, owner):
    """Every role publishes on the topic; what reaches a reader (here the other roles, the
    robot side among them for the commands) is the owner's alone."""
    sessions = {role: secure_cell.client(role) for role in ROLES}
    readers = {role: heard(session, key) for role, session in sessions.items()}
    time.sleep(0.5)
    for role, session in sessions.items():
        session.put(key, role.encode())
    time.sleep(1.0)
    for role, received in readers.items():
        # A session hears its own puts without the router; from others, only the owner's.
        others = [message for message in received if message != role.encode()]
        assert others == ([owner.encode()] if role != owner else []), (role, received)


def test_cutting_the_planners_link_mid_motion_stops_the_robot_and_a_new_goal_completes_after(
    cell,
):
    """The planner host's link goes down while the arm moves: the robot side gets no more
    commands and brings the arm to rest on the stop that came with the last one, within its
    command timeout plus that stop; the planner, hearing no joint state, halts and says so.
    With the link back, a new goal completes."""
    import subprocess

    host, router = cell
    network = host.network
    with ExitStack() as stack:
        start_robot(host, router, "ur5", "")
        watcher = Watcher(stack, router, "ur5")
        wait_state(watcher.client, ["idle"], timeout=TIMEOUT)
        watcher.client.send_goal(GOAL)
        moving = watcher.client.wait_for(
            lambda s: s["state"] == "moving" and s.get("goal_id") == GOAL.id, TIMEOUT
        )
        assert moving is not None
        time.sleep(1.0)  # well into the motion, and moving: on a loaded host the robot side
        # sometimes rests on a stop for a moment (docs/safety.md), so wait for it to move
        deadline, speed = time.monotonic() + 5.0, 0.0
        while time.monotonic() < deadline and speed <= 0.05:
            with watcher.observer.lock:
                speed = float(np.max(np.abs(watcher.observer.joint_states[-1][2])))
            time.sleep(0.01)
        assert speed > 0.05, "the arm was not moving when the link went down"
        planner_link = ["ip", "-n", network.namespaces["planner"], "link", "set", "v1h"]
        subprocess.run([*planner_link, "down"], check=True)
        try:
            cut = time.monotonic()
            time.sleep(2.5)
            with watcher.observer.lock:
                after = [(t, v) for t, _, v in watcher.observer.joint_states if t > cut]
            assert after, "the robot side stopped publishing"
            # at rest within the command timeout plus the stop from 1 rad/s (0.65 s), with a
            # margin for this machine
            resting = [t - cut for t, v in after if float(np.max(np.abs(v))) < 1e-3]
            assert resting and resting[0] < 1.5, resting[:1]
        finally:
            subprocess.run([*planner_link, "up"], check=True)
        restored = time.monotonic()
        log = (host.logs / "planner-ur5.log").read_text()
        assert "no joint state for" in log  # the planner halted on the stale stream
        # The planner's status again, stamped after the link came back (one clock per machine)
        recovered = watcher.client.wait_for(lambda s: s["stamp"] > restored, 60.0)
        assert recovered is not None, "the planner never came back through the router"
        complete_a_new_goal(watcher)


def complete_a_new_goal(watcher: Watcher) -> None:
    """After a fault the planner needs a new goal: it is taken and reached. Its subscriptions
    come back through the router a moment after its publications: deliver_goal sends again
    until the planner's status shows the goal."""
    from dataclasses import replace

    again = replace(GOAL, id="again")
    accepted = watcher.client.deliver_goal(again, timeout=30.0)
    assert accepted is not None, "the planner never took a goal after the fault"
    status = wait_state(
        watcher.client, ["converged", "stalled", "fault"], goal_id="again", timeout=120.0
    )
    assert status["state"] == "converged", status["message"]


def test_a_fleet_of_cell_routers_linked_to_a_site_router_carries_every_robots_topics(tmp_path):
    """Three hosts: the site's router, and two cells' routers (deploy/zenoh/cell-router.json5)
    linked to it. A robot's status published in cell a reaches a tool connected to cell b's
    router, and a goal sent from cell b reaches cell a; the namespaces keep them apart."""
    if NETNS_SKIP:
        pytest.skip(NETNS_SKIP)
    with ExitStack() as stack:
        network = stack.enter_context(cell_network(["site", "cell_a", "cell_b"]))
        host = Host(stack, network, tmp_path)
        port = free_port()
        site = f"tcp/{network.addresses['site']}:{port}"
        host.run("site", "site", ["-m", "aapf_service.router", "--listen", site])
        cells = {}
        for cell_name in ("cell_a", "cell_b"):
            cells[cell_name] = f"tcp/{network.addresses[cell_name]}:{port}"
            host.run(
                cell_name,
                cell_name,
                [
                    "-m",
                    "aapf_service.router",
                    "--zenoh-config",
                    str(DEPLOY / "zenoh/cell-router.json5"),
                    "--listen",
                    cells[cell_name],
                    "--connect",
                    site,
                ],
            )

        def client(cell_name: str) -> zenoh.Session:
            options = ZenohOptions(connect=(cells[cell_name],), mode="client")
            return stack.enter_context(options.open())

        in_a, in_b = client("cell_a"), client("cell_b")
        statuses = heard(in_b, "*/status")
        goals = heard(in_a, "cell_a_ur5/goal")
        other = heard(in_a, "cell_b_ur5/goal")
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (statuses and goals):
            in_a.put("cell_a_ur5/status", b"a")
            in_b.put("cell_a_ur5/goal", b"to a")
            time.sleep(0.2)
        assert statuses and set(statuses) == {b"a"}, statuses
        assert goals and set(goals) == {b"to a"} and not other


def test_killing_the_router_mid_motion_stops_the_robot_and_a_restarted_router_carries_on(cell):
    """The cell's router dies while the arm moves (nobody hears anybody): the robot side
    follows the last command's verified stop to rest, the planner halts; a router started
    again on the same address reconnects everyone, and a new goal completes."""
    import signal

    host, router = cell
    with ExitStack() as stack:
        # a second router process of our own (the fixture's one is stopped first)
        start_robot(host, router, "ur5", "")
        watcher = Watcher(stack, router, "ur5")
        wait_state(watcher.client, ["idle"], timeout=TIMEOUT)
        watcher.client.send_goal(GOAL)
        assert watcher.client.wait_for(lambda s: s["state"] == "moving", TIMEOUT) is not None
        time.sleep(1.5)
        routers = [p for p in psutil_children_named("aapf_service.router") if router in " ".join(p)]
        assert len(routers) == 1, routers
        os.kill(int(routers[0][0]), signal.SIGKILL)  # a crash, not a clean stop
        time.sleep(3.0)
        host.run("router", "router-again", [*ROUTER_ARGS, "--listen", router])
        restarted = time.monotonic()
        back = watcher.client.wait_for(lambda s: s["stamp"] > restarted, 60.0)
        assert back is not None, "the planner never came back through the new router"
        # The status and the joint states come back over separate routes: wait for both
        fresh = first_joint_velocity_after(watcher, restarted, timeout=60.0)
        assert fresh is not None, "no joint state came through the new router"
        assert float(np.max(np.abs(fresh))) < 1e-3, "the arm was still moving"
        sim_log = (host.logs / "sim-ur5.log").read_text()
        assert "following the planner's stop to rest" in sim_log
        assert "no joint state for" in (host.logs / "planner-ur5.log").read_text()
        complete_a_new_goal(watcher)


def first_joint_velocity_after(watcher: Watcher, since: float, timeout: float):
    """The velocity [rad/s] of the first joint state the watcher heard after ``since``
    (monotonic), waiting up to ``timeout`` [s]; None if none came."""
    deadline = time.monotonic() + timeout
    while True:
        with watcher.observer.lock:
            fresh = [v for t, _, v in watcher.observer.joint_states if t > since]
        if fresh:
            return fresh[0]
        if time.monotonic() > deadline:
            return None
        time.sleep(0.05)


def psutil_children_named(module: str) -> list[list[str]]:
    """``[pid, command line...]`` of this machine's processes running ``python -m module``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            words = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = [w.decode(errors="replace") for w in words if w]
        if "-m" in text and module in text:
            found.append([entry.name, *text])
    return found


def write_secure_file(directory: Path, role: str) -> Path:
    """The deploy file of ``role`` with the test's certificates and passwords, as a process
    reads it (its endpoints come from the command line)."""
    if role == "router":
        overrides = {
            "transport/link/tls/listen_certificate": str(directory / "router.pem"),
            "transport/link/tls/listen_private_key": str(directory / "router.key"),
            "transport/auth/usrpwd/dictionary_file": str(directory / "credentials.txt"),
        }
    else:
        overrides = {
            "transport/link/tls/root_ca_certificate": str(directory / "ca.pem"),
            "transport/auth/usrpwd/password": f"pw-{role}",
        }
    path = directory / f"{role}.json5"
    path.write_text(str(secure_config(role, **overrides)))
    return path


class CommandStream:
    """A client that streams joint commands to the robot, as a planner would: smooth, from
    where the arm is, with the elbow driven at 0.3 rad/s."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.publisher = session.declare_publisher(keys.joint_command)
        self.seq = 0

    def drive(self, start: np.ndarray, seconds: float) -> None:
        from aapf_service.protocol import JointCommand, encode_joint_command
        from aapf_service.smoothing import MotionLimits, MotionSmoother

        smoother = MotionSmoother(MotionLimits(), 0.008, -np.full(6, 6.0), np.full(6, 6.0))
        smoother.reset(start)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            state = smoother.track(np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0]))
            command = JointCommand(
                time.monotonic(),
                self.seq,
                -1,
                tuple(state.position),
                tuple(state.velocity),
                (0.0,) * 6,
                period=0.008,
            )
            self.publisher.put(encode_joint_command(command))
            self.seq += 1
            time.sleep(0.008)


def joint_motion(watcher: Watcher, since: float) -> float:
    """How far the arm's joints went since ``since`` (monotonic) [rad], largest joint."""
    with watcher.observer.lock:
        positions = [q for t, q, _ in watcher.observer.joint_states if t > since]
    assert positions, "no joint state since then"
    return float(np.max(np.ptp(np.array(positions), axis=0)))


@pytest.fixture()
def secure_hosts(tmp_path) -> Iterator[tuple[Host, str, Path]]:
    """Hosts ``router``, ``planner`` and ``robot`` as :func:`cell`, with the router on the
    secure deploy file: TLS on its address, user/password authentication, access control."""
    import shutil

    if NETNS_SKIP:
        pytest.skip(NETNS_SKIP)
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make the test's certificates")
    with ExitStack() as stack:
        network = stack.enter_context(cell_network(["router", "planner", "robot"]))
        address = network.addresses["router"]
        make_certificates(tmp_path, address)
        (tmp_path / "credentials.txt").write_text("".join(f"{role}:pw-{role}\n" for role in ROLES))
        router = f"tls/{address}:{free_port()}"
        host = Host(stack, network, tmp_path)
        host.run(
            "router",
            "router",
            [
                "-m",
                "aapf_service.router",
                "--zenoh-config",
                str(write_secure_file(tmp_path, "router")),
                "--listen",
                router,
            ],
        )
        yield host, router, tmp_path


def secure_watcher(stack: ExitStack, router: str, directory: Path, role: str) -> Watcher:
    """The test's own client of the secure router, authenticated as ``role``."""
    config = zenoh.Config.from_file(str(write_secure_file(directory, role)))
    return Watcher(stack, router, "ur5", config)


def test_across_hosts_with_tls_and_access_control_only_the_planners_commands_move_the_robot(
    secure_hosts,
):
    """The secure deploy files with the real processes on their own hosts: the sim robot
    authenticates as the robot side; a client with the planner's identity drives the arm; the
    same commands from the operator's identity do not reach it; then the planner process,
    authenticated as the planner, takes a goal from the operator and completes it."""
    host, router, directory = secure_hosts
    with ExitStack() as stack:
        host.run(
            "robot",
            "sim",
            joined("sim_robot", write_secure_file(directory, "robot"), router),
        )
        operator = secure_watcher(stack, router, directory, "operator")
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline and not operator.observer.joint_states:
            time.sleep(0.1)
        assert operator.observer.joint_states, "no joint state through the secure router"
        planner_identity = secure_watcher(stack, router, directory, "planner")
        time.sleep(0.5)

        # The planner's identity: its commands move the arm (the commands are good ones).
        started = time.monotonic()
        CommandStream(planner_identity.session, Keys("ur5")).drive(operator.last_joint_state, 1.5)
        time.sleep(1.0)
        moved = joint_motion(operator, started)
        assert moved > 0.1, f"the planner's identity moved the arm only {moved} rad"

        # The operator's identity: the same kind of commands, from where the arm now is.
        time.sleep(1.0)
        started = time.monotonic()
        CommandStream(operator.session, Keys("ur5")).drive(operator.last_joint_state, 1.5)
        time.sleep(1.0)
        moved = joint_motion(operator, started)
        assert moved < 1e-3, f"commands without the planner's identity moved the arm {moved} rad"

        host.run(
            "planner",
            "planner",
            joined("aapf_service", write_secure_file(directory, "planner"), router),
        )
        wait_state(operator.client, ["idle"], timeout=TIMEOUT)
        operator.client.send_goal(GOAL)
        status = wait_state(
            operator.client, ["converged", "stalled", "fault"], goal_id=GOAL.id, timeout=120.0
        )
        assert status["state"] == "converged", status["message"]
    log = (host.logs / "sim.log").read_text()
    assert "tls/" in log  # the sim said where it connected


@pytest.mark.skipif(
    shutil.which("iptables") is None,
    reason="no iptables (the random packet loss): make test installs it when run as root",
)
def test_a_link_with_delay_and_loss_still_reaches_the_goal_within_the_limits(cell):
    """The planner host's link delays every byte by 5 ms each way and loses 1 % of the packets
    both ways (iptables' random drop, and a relay that holds the bytes: this kernel has no
    netem); the free-space goal is still reached and the commands keep the motion limits."""
    from test_service_integration import check_command_stream

    from aapf_service.protocol import decode_joint_command

    host, router = cell
    network = host.network
    address, port = router.removeprefix("tcp/").rsplit(":", 1)
    relay_port = free_port()
    with ExitStack() as stack:
        relayed = stack.enter_context(
            delayed_link((network.own_address, relay_port), (address, int(port)), 0.005)
        )
        drop_at_random(network.namespaces["planner"], 0.01)
        host.run(
            "planner",
            "planner",
            joined(
                "aapf_service",
                DEPLOY / "zenoh/planner.json5",
                f"tcp/{network.own_address}:{relay_port}",
            ),
        )
        host.run(
            "robot",
            "sim",
            joined("sim_robot", DEPLOY / "zenoh/robot.json5", router),
        )
        watcher = Watcher(stack, router, "ur5")
        commands: list = []

        def on_command(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            commands.append((time.monotonic(), decode_joint_command(str(sample.key_expr), payload)))

        subscriber = watcher.session.declare_subscriber(Keys("ur5").joint_command, on_command)
        stack.callback(subscriber.undeclare)
        wait_state(watcher.client, ["idle"], timeout=TIMEOUT)
        watcher.client.send_goal(GOAL)
        status = wait_state(
            watcher.client, ["converged", "stalled", "fault"], goal_id=GOAL.id, timeout=120.0
        )
        assert status["state"] == "converged", status["message"]
        assert status["position_error"] <= 0.01 and status["orientation_error"] <= 0.05
        assert relayed[0] > 100 and relayed[1] > 100  # the planner's traffic went through it
        assert dropped(network.namespaces["planner"]) > 0  # and some of it was lost
    # A retransmission can hold the link past the planner's state timeout: it halts, and the
    # robot, hearing no command, follows the last one's stop; the planner then goes on from
    # that stop (a resync, where the stream may step). A few of those, not one a tick.
    check_command_stream(commands, max_resyncs=5)
    assert len(commands) > 200
