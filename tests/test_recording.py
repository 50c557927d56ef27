"""Recordings: the MCAP file format, the replay's pacing, the figures from a recording, and a
replay that refuses a live cell (the demo's own recording is replayed in test_end_to_end)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import pytest
from support import endpoint, free_port

from aapf_service.errors import RecordingError
from aapf_service.protocol import (
    GoalRequest,
    JointState,
    Keys,
    ObstacleSet,
    Sphere,
    encode_goal,
    encode_joint_state,
    encode_obstacles,
)
from aapf_service.recording.__main__ import plot_cli
from aapf_service.recording.mcap_file import RecordedMessage, RecordingFile, RecordingWriter
from aapf_service.recording.plots import ERRORS_AND_FORCES, JOINTS, RunSeries, write_plots
from aapf_service.recording.replay import ReplayConfig, replay, retarget
from aapf_service.session import ZenohOptions

KEYS = Keys("cell")
T0 = 1_765_000_000_000_000_000  # [ns]


def status_payload(stamp: float, state: str = "moving", error: float = 0.1) -> bytes:
    body = {
        "v": 1,
        "stamp": stamp,
        "state": state,
        "position_error": error,
        "orientation_error": 0.01,
        "attractive_force": 5.0,
        "repulsive_force": 0.0,
        "min_clearance": math.inf,
        "self_clearance": 0.02,
    }
    return msgpack.packb(body)


def joint_payload(stamp: float, seq: int) -> bytes:
    q = tuple(0.1 * seq + i for i in range(6))
    return encode_joint_state(JointState(stamp, seq, q, (0.5,) * 6))


def sample_messages() -> list[RecordedMessage]:
    goal = encode_goal(GoalRequest("g1", (0.4, 0.1, 0.3)))
    obstacles = encode_obstacles(
        ObstacleSet(stamp=1.0, ttl=1.0, spheres=(Sphere("a", (0.5, 0.0, 0.2), 0.05, 0.1),))
    )
    messages = [
        RecordedMessage(KEYS.status, status_payload(10.0, "idle"), T0),
        RecordedMessage(KEYS.joint_states, joint_payload(10.001, 0), T0 + 1_000_000),
        RecordedMessage(KEYS.goal, goal, T0 + 5_000_000),
        RecordedMessage(KEYS.obstacles("cam"), obstacles, T0 + 6_000_000),
        RecordedMessage("cell/something/else", b"\x00not msgpack", T0 + 7_000_000),
    ]
    for i in range(1, 6):
        messages.append(
            RecordedMessage(KEYS.joint_states, joint_payload(10.0 + 0.1 * i, i), T0 + i * 10**8)
        )
        messages.append(
            RecordedMessage(KEYS.status, status_payload(10.0 + 0.1 * i), T0 + i * 10**8 + 1)
        )
    return messages


def write_file(path: Path, messages: list[RecordedMessage], config: dict | None = None) -> None:
    writer = RecordingWriter(path, KEYS)
    for message in messages:
        writer.write(message)
    if config is not None:
        writer.add_config(config)
    writer.close()


def test_a_recording_reads_back_every_message_as_it_was_on_the_wire(tmp_path):
    path = tmp_path / "run.mcap"
    messages = sample_messages()
    write_file(path, messages, {"v": 1, "loop": {"rate": 125.0}, "limits": {"v": [1.0] * 6}})
    recording = RecordingFile(path)
    assert recording.namespace == "cell"
    assert recording.config == {"loop": {"rate": 125.0}, "limits": {"v": [1.0] * 6}}
    assert list(recording.messages()) == sorted(messages, key=lambda m: m.log_time_ns)


def test_the_json_channels_are_strict_json_of_the_same_maps_with_named_schemas(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    messages = sample_messages()
    write_file(path, messages)
    with path.open("rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.id: s for s in summary.schemas.values()}
        json_messages = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            kind = KEYS.kind_of(channel.metadata["zenoh_key"]) or "unknown"
            assert schema.name == f"aapf.{kind}"
            assert json.loads(schema.data)["properties"]["v"] == {"const": 1}
            if channel.message_encoding == "json":
                assert channel.topic.startswith("json/")
                body = json.loads(message.data)  # strict: no Infinity or NaN
                json_messages.setdefault(channel.topic, []).append(body)
        assert {s.name for s in schemas.values()} >= {"aapf.status", "aapf.obstacles"}
    statuses = json_messages["json/cell/status"]
    assert [s["stamp"] for s in statuses] == [10.0 + 0.1 * i for i in range(6)]
    assert statuses[0]["min_clearance"] is None  # inf on the wire
    assert statuses[1]["self_clearance"] == 0.02
    assert json_messages["json/cell/obstacles/cam"][0]["spheres"][0]["radius"] == 0.05
    assert "json/cell/something/else" not in json_messages  # not a map: raw channel only


def test_files_that_are_not_recordings_are_refused_in_words(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"hello, not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        RecordingFile(garbage)
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as file:
        writer = Writer(file)
        writer.start()
        writer.finish()
    with pytest.raises(RecordingError, match="not an aapf recording"):
        RecordingFile(foreign)
    with pytest.raises(RecordingError, match="cannot read"):
        RecordingFile(tmp_path / "missing.mcap")


class FakeTime:
    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


class Never:
    def is_set(self) -> bool:
        return False


def test_a_replay_keeps_the_recorded_order_and_spacing_scaled_by_its_speed():
    time = FakeTime()
    messages = [
        RecordedMessage("a/x", b"1", T0),
        RecordedMessage("a/y", b"2", T0 + 100_000_000),
        RecordedMessage("a/x", b"3", T0 + 300_000_000),
    ]
    sent: list[tuple[float, str, bytes]] = []

    def publish(key: str, payload: bytes) -> None:
        sent.append((time.now, key, payload))
        if payload == b"2":
            time.now += 0.2  # the machine paused: the next one is late

    report = replay(messages, publish, 2.0, Never(), time.clock, time.sleep)
    assert [(k, p) for _, k, p in sent] == [("a/x", b"1"), ("a/y", b"2"), ("a/x", b"3")]
    assert sent[0][0] == pytest.approx(100.0)
    assert sent[1][0] == pytest.approx(100.05)  # 0.1 s recorded, at twice the speed
    # due at 100.15, the pause made it 100.25: sent at once, not skipped
    assert sent[2][0] == pytest.approx(100.25)
    assert report.messages == 3
    assert report.latest == pytest.approx(0.1)
    assert len(time.slept) == 1


def test_a_stopped_replay_publishes_nothing_more():
    class After:
        def __init__(self, n: int) -> None:
            self.n = n

        def is_set(self) -> bool:
            self.n -= 1
            return self.n < 0

    time = FakeTime()
    messages = [RecordedMessage("a/x", bytes([i]), T0 + i) for i in range(10)]
    sent: list[str] = []
    report = replay(messages, lambda k, p: sent.append(k), 1.0, After(4), time.clock, time.sleep)
    assert report.messages == len(sent) == 4


def test_keys_move_to_the_target_namespace_and_replay_options_are_checked():
    assert retarget("cell/obstacles/cam", Keys("cell"), Keys("view")) == "view/obstacles/cam"
    assert retarget("other/status", Keys("cell"), Keys("view")) == "other/status"
    with pytest.raises(Exception, match="speed"):
        ReplayConfig(ZenohOptions(), Path("x.mcap"), speed=0.0)


def test_the_figures_from_a_recording_are_the_series_the_demo_draws(tmp_path):
    """aapf-plot and the demo build the same series: from a file and from the messages that
    went into it, the same numbers; the time window from the goal leaves out what came
    before it; invalid messages are left out."""
    path = tmp_path / "run.mcap"
    messages = sample_messages()
    write_file(path, messages)
    from_file = RunSeries.from_messages(RecordingFile(path).messages(), KEYS)
    direct = RunSeries.from_messages(messages, KEYS)
    assert from_file.status == direct.status
    assert (from_file.joint_position == direct.joint_position).all()
    assert len(from_file.status) == 6 and from_file.joint_stamp.size == 6
    assert from_file.origin == 10.0
    assert from_file.status_time() == pytest.approx([0.1 * i for i in range(6)])
    assert math.isnan(from_file.column("nonexistent")[0])
    window = from_file.between(10.15, 10.45)
    assert [s["stamp"] for s in window.status] == pytest.approx([10.2, 10.3, 10.4])
    assert window.joint_stamp == pytest.approx([10.2, 10.3, 10.4])
    written = write_plots(window, tmp_path / "figures", "test")
    assert [p.name for p in written] == [ERRORS_AND_FORCES, JOINTS]
    assert plot_cli([str(path), "--out", str(tmp_path / "cli"), "--from-goal"]) == 0
    for name in (ERRORS_AND_FORCES, JOINTS):
        assert (tmp_path / "cli" / name).stat().st_size > 10_000
    empty = tmp_path / "empty.mcap"
    write_file(empty, [])
    assert plot_cli([str(empty), "--out", str(tmp_path / "none")]) == 2
    assert plot_cli([str(empty), "--from-goal"]) == 2
    assert plot_cli([str(tmp_path / "missing.mcap")]) == 2


@pytest.mark.integration
def test_a_replay_into_a_live_cell_is_refused_and_into_another_namespace_goes_out_whole(
    tmp_path,
):
    """A namespace with a robot side's liveliness token: the replay says so and publishes
    nothing (a recorded command would reach the robot). Into another namespace every message
    goes out, in the recorded order, on the same topics there."""
    import time

    from aapf_service.recording.replay import main

    path = tmp_path / "run.mcap"
    messages = sample_messages()
    write_file(path, messages)
    port = free_port()
    with ZenohOptions(listen=(endpoint(port),), mode="peer", ns="cell").open() as cell:
        heard: list[str] = []
        received: list[tuple[str, bytes]] = []
        cell.declare_subscriber("cell/**", lambda s: heard.append(str(s.key_expr)))
        cell.declare_subscriber(
            "elsewhere/**", lambda s: received.append((str(s.key_expr), s.payload.to_bytes()))
        )
        token = cell.liveliness().declare_token(KEYS.alive_robot)
        options = ZenohOptions(connect=(endpoint(port),), mode="client", ns="cell")
        with pytest.raises(RecordingError, match=r"live cell .*cell/alive/robot.*--ns"):
            main(ReplayConfig(options, path), Never())
        config = ReplayConfig(
            options, path, namespace="elsewhere", speed=20.0, wait_for_subscriber=30.0
        )
        assert main(config, Never()) == 0
        deadline = time.monotonic() + 10.0
        while len(received) < len(messages) and time.monotonic() < deadline:
            time.sleep(0.05)
        token.undeclare()
    assert heard == []
    assert received == [
        (retarget(m.key, KEYS, Keys("elsewhere")), m.payload)
        for m in sorted(messages, key=lambda m: m.log_time_ns)
    ]


def test_a_split_recording_starts_a_new_complete_file_on_time_and_keeps_the_newest(tmp_path):
    """``--split``: every file is a recording of its own (namespace, the planner's parameters
    once known, the messages written while it was current), named by its UTC start so that
    names sort by time; ``--keep`` removes the oldest, never the current one nor another
    namespace's files."""
    from aapf_service.recording.recorder import RecorderConfig, RecordingFiles

    clock = FakeTime()
    wall = [1_765_000_000.25]
    foreign = tmp_path / "other-20000101T000000.000Z.mcap"
    foreign.write_bytes(b"someone else's")
    config = RecorderConfig(ZenohOptions(ns="cell"), tmp_path, split=10.0, keep=2)
    files = RecordingFiles(config, KEYS, clock.clock, lambda: wall[0])
    written = []
    for index in range(4):
        message = RecordedMessage(KEYS.status, status_payload(float(index)), T0 + index)
        files.writer.write(message)
        written.append((files.writer.path, message))
        if index == 0:
            files.add_config({"loop": {"rate": 125.0}})
        clock.now += 9.0
        wall[0] += 9.0
        assert not files.rotate_if_due()  # 9 s old: not yet
        clock.now += 1.0
        wall[0] += 1.0
        assert files.rotate_if_due()
    files.close()
    names = [path.name for path, _ in written]
    assert names[0] == "cell-20251206T054640.250Z.mcap"
    assert names == sorted(names) and len(set(names)) == 4
    left = sorted(p.name for p in tmp_path.glob("cell-*.mcap"))
    assert left == sorted([written[3][0].name, files.closed[-1].name])  # the newest two
    assert foreign.exists()
    for path, message in written[3:]:
        recording = RecordingFile(path)
        assert recording.namespace == "cell"
        assert recording.config == {"loop": {"rate": 125.0}}  # carried into every new file
        assert list(recording.messages()) == [message]
    assert list(RecordingFile(files.closed[-1]).messages()) == []  # opened after the last


def test_recorder_options_are_checked():
    from aapf_service.recording.recorder import RecorderConfig

    for bad in ({"split": 0.5}, {"keep": 3}, {"split": 5.0, "keep": -1}, {"duration": 0.0}):
        with pytest.raises(Exception, match="invalid"):
            RecorderConfig(ZenohOptions(), Path("x"), **bad)


def test_depth_images_and_point_clouds_are_left_out_unless_asked():
    """A camera adds megabytes a second: the recorder keeps the obstacles made from it and
    leaves the raw frames out (counted), unless ``sensors``."""
    from types import SimpleNamespace

    from aapf_service.recording.recorder import Recorder

    class Session:
        def declare_subscriber(self, key, callback):
            self.callback = callback
            return SimpleNamespace(undeclare=lambda: None)

    def sample(key):
        return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: b"\x80"))

    keys = Keys("ur5")
    topics = ["ur5/camera/front/depth", "ur5/points/lidar", "ur5/obstacles/camera_front"]
    for sensors, kept in ((False, ["ur5/obstacles/camera_front"]), (True, topics)):
        session = Session()
        recorder = Recorder(session, keys, 10, sensors=sensors)
        for topic in topics:
            session.callback(sample(topic))
        written: list[str] = []
        recorder.drain(SimpleNamespace(write=lambda m, out=written: out.append(m.key)), 0.0)
        assert written == kept
        assert recorder.sensor_messages == (0 if sensors else 2)
