"""The wire contract: round trips, and every kind of malformed message rejected by name."""

from __future__ import annotations

import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from aapf_service.protocol import (
    MAX_PAYLOAD_BYTES,
    CommandStop,
    GoalCancel,
    GoalRequest,
    JointCommand,
    JointState,
    Keys,
    ObstacleSet,
    ProtocolError,
    Sphere,
    SphereColumns,
    Status,
    decode_goal,
    decode_joint_command,
    decode_joint_state,
    decode_obstacles,
    decode_status,
    encode_cancel,
    encode_goal,
    encode_joint_command,
    encode_joint_state,
    encode_obstacle_columns,
    encode_obstacles,
    encode_status,
)

STATE = JointState(1.5, 7, (0.0, -1.5, 0.1, -1.5, 1.5, 0.0), (0.0,) * 6)


def pack(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def state_body(**changes) -> dict:
    body = {"v": 1, "stamp": 1.0, "seq": 3, "position": [0.0] * 6, "velocity": [0.0] * 6}
    body.update(changes)
    return body


def test_keys_of_a_namespace():
    keys = Keys("cell_a")
    assert keys.joint_states == "cell_a/joint_states"
    assert keys.joint_command == "cell_a/joint_command"
    assert keys.obstacles("camera") == "cell_a/obstacles/camera"
    assert keys.obstacles_all == "cell_a/obstacles/*"
    assert keys.goal == "cell_a/goal" and keys.status == "cell_a/status"
    assert keys.config == "cell_a/config"
    assert keys.alive_planner == "cell_a/alive/planner"
    assert keys.alive_robot == "cell_a/alive/robot"
    assert keys.source_of("cell_a/obstacles/camera") == "camera"
    with pytest.raises(ProtocolError):
        keys.source_of("cell_b/obstacles/camera")
    for bad in ("", "a/*", "/abs"):
        with pytest.raises(ProtocolError):
            Keys(bad)


def test_round_trips():
    assert decode_joint_state("t", encode_joint_state(STATE)) == STATE
    command = JointCommand(2.0, 9, 7, (0.1,) * 6, (0.2,) * 6, (0.3,) * 6)
    assert decode_joint_command("t", encode_joint_command(command)) == command
    stop = CommandStop(
        (0.4,) * 6, (0.5,) * 6, (0.6,) * 6, 0.024, (1.0,) * 6, (2.0,) * 6, (15.0,) * 6
    )
    with_stop = JointCommand(2.0, 9, 7, (0.1,) * 6, (0.2,) * 6, (0.3,) * 6, stop)
    assert decode_joint_command("t", encode_joint_command(with_stop)) == with_stop
    at_500_hz = JointCommand(2.0, 9, 7, (0.1,) * 6, (0.2,) * 6, (0.3,) * 6, stop, period=0.002)
    assert decode_joint_command("t", encode_joint_command(at_500_hz)) == at_500_hz
    resynced = JointCommand(2.0, 9, 7, (0.1,) * 6, (0.2,) * 6, (0.3,) * 6, stop, resync=True)
    assert decode_joint_command("t", encode_joint_command(resynced)) == resynced
    assert b"resync" not in encode_joint_command(at_500_hz)  # only said when it is so
    obstacles = ObstacleSet(
        3.0,
        0.5,
        (Sphere("a", (1.0, 2.0, 3.0), 0.1, 0.2), Sphere("b", (0, 0, 0), 0, 0.1, 1e-3, True)),
    )
    assert decode_obstacles("t", encode_obstacles(obstacles)) == obstacles
    goal = GoalRequest("g", (0.1, 0.2, 0.3), quaternion=(0, 0, 0, 1), position_tolerance=0.02)
    assert decode_goal("t", encode_goal(goal)) == goal
    goal_rpy = GoalRequest("g", (0.1, 0.2, 0.3), rpy=(3.1, 0.0, 0.2), method="apf")
    assert decode_goal("t", encode_goal(goal_rpy)) == goal_rpy
    assert decode_goal("t", encode_cancel(GoalCancel("g"))) == GoalCancel("g")
    status = Status(
        1.0,
        "moving",
        "g",
        0.1,
        math.nan,
        1.0,
        0.0,
        math.inf,
        0.008,
        1e-3,
        2e-3,
        3e-3,
        5e-3,
        0,
        2,
        "x",
    )
    decoded = decode_status("t", encode_status(status))
    assert (
        decoded["state"] == "moving"
        and decoded["rejected"] == 2
        and math.isnan(decoded["orientation_error"])
    )


def test_position_only_goal_has_no_orientation_control():
    goal = decode_goal("t", pack({"v": 1, "id": "g", "position": [0.1, 0.2, 0.3]}))
    assert isinstance(goal, GoalRequest)
    assert goal.quaternion is None and goal.rpy is None and not goal.orientation_control
    assert goal.method is None  # the planner's own method.adaptive decides
    assert "method" not in msgpack.unpackb(encode_goal(GoalRequest("g", (0.1, 0.2, 0.3))))


@pytest.mark.parametrize(
    ("configured", "requested", "adaptive"),
    [(True, None, True), (False, None, False), (False, "aapf", True), (True, "apf", False)],
)
def test_a_goal_without_a_method_runs_the_planners_configured_one(
    configured, requested, adaptive, paper_robot
):
    """The goal's ``method`` chooses AAPF or classic APF for that goal; without one, the
    planner's ``method.adaptive`` does (every goal said ``aapf`` before, so a planner
    configured for classic APF ran AAPF anyway)."""
    from aapf_service.goals import GoalValidator
    from aapf_service.method import MethodParams

    validator = GoalValidator(paper_robot, MethodParams(adaptive=configured), 0.01, 0.05, 0.97)
    accepted = validator.accept(GoalRequest("g", (0.4, 0.1, 0.3), method=requested))
    assert accepted.method.adaptive is adaptive


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b"\xc1\xc1 not msgpack", ""),
        (pack([1, 2, 3]), ""),
        (pack(state_body(v=2)), "v"),
        (pack({k: v for k, v in state_body().items() if k != "v"}), "v"),
        (pack({k: v for k, v in state_body().items() if k != "position"}), "position"),
        (pack(state_body(position=[0.0] * 5)), "position"),
        (pack(state_body(position=[0.0] * 5 + ["x"])), "position"),
        (pack(state_body(position=[0.0] * 5 + [math.nan])), "position"),
        (pack(state_body(velocity=[0.0] * 5 + [math.inf])), "velocity"),
        (pack(state_body(stamp="now")), "stamp"),
        (pack(state_body(stamp=math.nan)), "stamp"),
        (pack(state_body(seq=1.5)), "seq"),
        (pack(state_body(seq=True)), "seq"),
        (pack(state_body(position=[True] * 6)), "position"),
    ],
)
def test_malformed_joint_states_are_rejected(payload, field):
    with pytest.raises(ProtocolError) as error:
        decode_joint_state("ur5/joint_states", payload)
    assert error.value.field == field
    assert error.value.topic == "ur5/joint_states"


def command_body(**stop_changes) -> dict:
    stop = {
        "position": [0.0] * 6,
        "velocity": [0.0] * 6,
        "acceleration": [0.0] * 6,
        "elapsed": 0.0,
        "max_velocity": [1.0] * 6,
        "max_acceleration": [2.0] * 6,
        "max_jerk": [15.0] * 6,
    }
    stop.update(stop_changes)
    body = {"v": 1, "stamp": 1.0, "seq": 3, "state_seq": 2, "stop": stop}
    body.update({name: [0.0] * 6 for name in ("position", "velocity", "acceleration")})
    return body


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({**command_body(), "stop": [1, 2]}, "stop"),
        (command_body(elapsed=-0.1), "stop.elapsed"),
        (command_body(elapsed=math.inf), "stop.elapsed"),
        (command_body(position=[0.0] * 5), "stop.position"),
        (command_body(velocity=[math.nan] * 6), "stop.velocity"),
        (command_body(max_jerk=[15.0] * 5 + [0.0]), "stop.max_jerk"),
        (command_body(max_velocity=[-1.0] * 6), "stop.max_velocity"),
        ({**command_body(), "stop": {"elapsed": 0.0}}, "stop.position"),
        ({**command_body(), "period": 0.0}, "period"),
        ({**command_body(), "period": 2.0}, "period"),
        ({**command_body(), "period": math.nan}, "period"),
        ({**command_body(), "period": "8ms"}, "period"),
        ({**command_body(), "resync": 1}, "resync"),
    ],
)
def test_malformed_command_stops_are_rejected(body, field):
    with pytest.raises(ProtocolError) as error:
        decode_joint_command("ur5/joint_command", pack(body))
    assert error.value.field == field


def test_oversized_payload_is_rejected_before_decoding():
    payload = pack(state_body(padding="x" * MAX_PAYLOAD_BYTES))
    with pytest.raises(ProtocolError, match="exceeds"):
        decode_joint_state("t", payload)


def sphere(**changes) -> dict:
    body = {"id": "s", "center": [0.0, 0.0, 0.0], "radius": 0.1, "influence": 0.1}
    body.update(changes)
    return body


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"v": 1, "stamp": 0.0}, "spheres"),
        ({"v": 1, "stamp": 0.0, "spheres": "none"}, "spheres"),
        ({"v": 1, "stamp": 0.0, "ttl": -1.0, "spheres": []}, "ttl"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(radius=-0.1)]}, "spheres[0].radius"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(influence=0.0)]}, "spheres[0].influence"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(center=[0.0, 0.0])]}, "spheres[0].center"),
        (
            {"v": 1, "stamp": 0.0, "spheres": [sphere(center=[0.0, 0.0, math.nan])]},
            "spheres[0].center",
        ),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(gain=-1.0)]}, "spheres[0].gain"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(adaptive="yes")]}, "spheres[0].adaptive"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(), sphere()]}, "spheres[1].id"),
        ({"v": 1, "stamp": 0.0, "spheres": [sphere(id="")]}, "spheres[0].id"),
        ({"v": 1, "stamp": 0.0, "spheres": [7]}, "spheres[0]"),
    ],
)
def test_malformed_obstacles_are_rejected(body, field):
    with pytest.raises(ProtocolError) as error:
        decode_obstacles("ur5/obstacles/cam", pack(body))
    assert error.value.field == field


def test_empty_obstacle_list_is_valid_and_ttl_defaults_to_one_second():
    message = decode_obstacles("t", pack({"v": 1, "stamp": 0.0, "spheres": []}))
    assert message.spheres == () and message.ttl == 1.0


def goal_body(**changes) -> dict:
    body = {"v": 1, "id": "g", "position": [0.3, 0.2, 0.4]}
    body.update(changes)
    return body


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"v": 1, "position": [0, 0, 0]}, "id"),
        (goal_body(id=5), "id"),
        (goal_body(position=[0, 0]), "position"),
        (goal_body(orientation={"quaternion": [0, 0, 0]}), "quaternion"),
        (goal_body(orientation={"quaternion": [0, 0, 0, 0]}), "orientation.quaternion"),
        (goal_body(orientation={"euler": [0, 0, 0]}), "orientation"),
        (goal_body(orientation={"rpy": [0, 0, 0], "quaternion": [0, 0, 0, 1]}), "orientation"),
        (goal_body(orientation=[0, 0, 0, 1]), "orientation"),
        (goal_body(orientation_control=True), "orientation_control"),
        (goal_body(method="rrt"), "method"),
        (goal_body(tolerance={"position": -0.01}), "tolerance.position"),
        (goal_body(tolerance=0.01), "tolerance"),
        (goal_body(cancel="yes"), "cancel"),
    ],
)
def test_malformed_goals_are_rejected(body, field):
    with pytest.raises(ProtocolError) as error:
        decode_goal("ur5/goal", pack(body))
    assert error.value.field == field
    assert field in str(error.value)


def test_unknown_status_state_is_rejected():
    with pytest.raises(ProtocolError):
        decode_status("t", pack({"v": 1, "state": "dancing"}))


def test_obstacles_round_trip_in_the_compact_layout():
    """Spheres with and without the optional fields, sent as columns: decoded to the same
    spheres (the floats exactly), to the spheres named by their index when sent without ids."""
    spheres = (
        Sphere("a", (1.0, 2.0, 3.0), 0.1, 0.2, velocity=(0.1, 0.0, -0.3)),
        Sphere("b", (0.1 / 3, 0, 0), 0, 0.1, None, True),
    )
    message = ObstacleSet(3.0, 0.5, spheres)
    assert decode_obstacles("t", encode_obstacles(message, layout="columns")) == message
    with_gains = ObstacleSet(3.0, 0.5, tuple(replace(s, gain=2e-4) for s in spheres))
    assert decode_obstacles("t", encode_obstacles(with_gains, layout="columns")) == with_gains
    columns = SphereColumns.of(spheres)
    anonymous = replace(columns, ids=None)
    decoded = decode_obstacles("t", encode_obstacle_columns(3.0, 0.5, anonymous))
    assert decoded.spheres == tuple(replace(s, id=str(k)) for k, s in enumerate(spheres))
    empty = ObstacleSet(1.0, 1.0, ())
    assert decode_obstacles("t", encode_obstacles(empty, layout="columns")) == empty
    many = ObstacleSet(
        0.0, 1.0, tuple(Sphere(f"s{k}", (k / 7, 0.5, 0.25), 0.02, 0.05) for k in range(100))
    )
    assert len(encode_obstacles(many, layout="columns")) < len(encode_obstacles(many))
    with pytest.raises(ValueError, match="gain"):  # some with a gain, some without
        encode_obstacles(ObstacleSet(0.0, 1.0, (with_gains.spheres[0], spheres[1])), "columns")


def columns_body(**changes) -> dict:
    """Three spheres in the compact layout, with ``changes`` to its columns."""
    count = 3
    rng = np.random.default_rng(3)
    columns = {
        "count": count,
        "centers": rng.uniform(-1, 1, (count, 3)).astype("<f8").tobytes(),
        "radii": np.full(count, 0.02, "<f8").tobytes(),
        "influences": np.full(count, 0.05, "<f8").tobytes(),
    }
    columns.update(changes)
    return {"v": 1, "stamp": 0.0, "sphere_columns": columns}


def f8(*values: float) -> bytes:
    return np.array(values, "<f8").tobytes()


@pytest.mark.parametrize(
    ("body", "field", "reason"),
    [
        ({"v": 1, "stamp": 0.0, "sphere_columns": [1, 2]}, "sphere_columns", "map"),
        ({**columns_body(), "spheres": []}, "spheres", "not both"),
        (columns_body(count=-1), "sphere_columns.count", "0 to 512"),
        (columns_body(count=513), "sphere_columns.count", "0 to 512"),
        (columns_body(count=2.0), "sphere_columns.count", "integer"),
        (columns_body(centers=f8(0, 0, 0)), "sphere_columns.centers", "expected 72 bytes"),
        (columns_body(radii=[0.1, 0.1, 0.1]), "sphere_columns.radii", "binary"),
        (columns_body(radii=f8(0.1, -0.1, 0.1)), "sphere_columns.radii", "row 1 is -0.1"),
        (columns_body(influences=f8(0.1, 0.1, 0.0)), "sphere_columns.influences", "> 0"),
        (columns_body(radii=f8(0.1, math.nan, 0.1)), "sphere_columns.radii", "row 1"),
        (
            columns_body(centers=f8(0, 0, 0, 0, math.inf, 0, 0, 0, 0)),
            "sphere_columns.centers",
            "row 1",
        ),
        (columns_body(gains=f8(1, 1, -1)), "sphere_columns.gains", "row 2"),
        (columns_body(velocities=f8(0, 0, 0)), "sphere_columns.velocities", "bytes"),
        (columns_body(adaptive=b"\x00\x02\x00"), "sphere_columns.adaptive", "0 or 1"),
        (columns_body(adaptive=b"\x00"), "sphere_columns.adaptive", "expected 3 bytes"),
        (columns_body(ids=["a", "b"]), "sphere_columns.ids", "3 strings"),
        (columns_body(ids=["a", "b", "a"]), "sphere_columns.ids", "distinct"),
        (columns_body(ids=["a", "", "c"]), "sphere_columns.ids", "1 to 128"),
        (columns_body(ids=["a", 2, "c"]), "sphere_columns.ids", "strings"),
        (columns_body(colour=b""), "sphere_columns.colour", "unknown"),
        (
            {"v": 1, "stamp": 0.0, "sphere_columns": {"count": 0, "radii": b"", "influences": b""}},
            "sphere_columns.centers",
            "missing",
        ),
    ],
)
def test_malformed_sphere_columns_are_rejected_naming_the_column(body, field, reason):
    with pytest.raises(ProtocolError) as error:
        decode_obstacles("ur5/obstacles/cam", pack(body))
    assert error.value.field == field
    assert reason in str(error.value)
