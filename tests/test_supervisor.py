"""The UR bridge's state machine, rule by rule, without a robot: it servos only on fresh
commands that start at the measured position, stops on stale, jumping, out-of-limit or
runaway commands and on a controller that stopped the arm, and never keeps the last command;
and the bridge's cycle around it, with stand-ins for ur_rtde's interfaces."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from aapf_service.errors import ConfigError
from aapf_service.kinematics import urdf_joint_limits
from aapf_service.protocol import (
    CommandStop,
    JointCommand,
    Keys,
    RobotSideState,
    RobotStatus,
    decode_robot_status,
    encode_robot_status,
)
from robot_bridge.bridge import BridgeLoop
from robot_bridge.command_stop import PlannedStop
from robot_bridge.inbox import Received
from robot_bridge.supervisor import Action, BridgeSupervisor, SupervisorParams
from robot_bridge.ur_rtde import ControllerState, ServoParams

PERIOD = 0.008
LOWER, UPPER = urdf_joint_limits()  # the UR5's, from example-robot-data's URDF


def params(**changes) -> SupervisorParams:
    """The bridge's rules with the UR5's joint limits."""
    return SupervisorParams(**{"lower_limits": LOWER, "upper_limits": UPPER, **changes})


START = np.array([0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0])


def reading(position=START, velocity=None, robot_mode="running", safety_mode="normal"):
    return ControllerState(
        np.array(position, dtype=float),
        np.zeros(6) if velocity is None else np.array(velocity, dtype=float),
        robot_mode,
        safety_mode,
    )


def command(
    seq: int,
    position,
    stamp: float | None = None,
    speed: float | None = None,
    resync: bool = False,
) -> JointCommand:
    """A command to ``position``; with ``speed`` [rad/s of joint 0] it moves and carries its
    stop (the planner's, from the command's own state); ``resync``: the planner re-seeded
    from the measured robot before it."""
    velocity = (0.0,) * 6 if speed is None else (speed, 0.0, 0.0, 0.0, 0.0, 0.0)
    stop = None
    if speed is not None:
        stop = CommandStop(
            tuple(float(v) for v in position),
            velocity,
            (0.0,) * 6,
            0.0,
            (1.0,) * 6,
            (2.0,) * 6,
            (15.0,) * 6,
        )
    return JointCommand(
        stamp=seq * PERIOD if stamp is None else stamp,
        seq=seq,
        position=tuple(float(v) for v in position),
        velocity=velocity,
        acceleration=(0.0,) * 6,
        state_seq=seq,
        stop=stop,
        period=PERIOD,
        resync=resync,
    )


class Stream:
    """A planner commanding a ramp of joint 0 at ``speed`` [rad/s] from START, one command per
    cycle, and an arm that follows exactly; the supervisor stepped on it."""

    def __init__(
        self, supervisor: BridgeSupervisor, speed: float = 0.5, stops: bool = False
    ) -> None:
        self.supervisor = supervisor
        self.speed = speed
        self.stops = stops
        self.seq = 0
        self.now = 0.0
        self.q = START.copy()
        self.received: Received | None = None

    def next_command(self, offset: float = 0.0) -> JointCommand:
        self.seq += 1
        target = self.q.copy()
        target[0] += self.speed * PERIOD + offset
        return command(self.seq, target, self.now, self.speed if self.stops else None)

    def cycle(self, new: JointCommand | None = None, arm=None):
        self.now += PERIOD
        if new is not None:
            self.received = Received(new, self.now)
        decision = self.supervisor.step(
            arm if arm is not None else reading(self.q), self.received, self.now
        )
        if decision.action == Action.SERVO:
            assert decision.target is not None
            self.q = decision.target.copy()
        return decision


def servoing(dry_run: bool = False, stops: bool = False, **changes) -> Stream:
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=dry_run, **changes))
    stream = Stream(supervisor, stops=stops)
    assert stream.cycle().status.state == RobotSideState.READY
    for _ in range(5):
        decision = stream.cycle(stream.next_command())
        assert decision.action == Action.SERVO, decision.status
    assert supervisor.state == RobotSideState.SERVOING
    return stream


def test_before_any_reading_it_is_connecting_and_does_nothing():
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    decision = supervisor.step(None, None, 0.0)
    assert decision.action == Action.NONE and decision.status.state == "connecting"


def test_a_fresh_stream_from_the_measured_position_is_servoed_command_by_command():
    stream = servoing()
    assert stream.q[0] == pytest.approx(START[0] + 5 * 0.5 * PERIOD)
    assert stream.supervisor.refused == 0


def test_a_dry_run_never_servos_even_on_a_perfect_stream():
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=True))
    stream = Stream(supervisor)
    for _ in range(20):
        decision = stream.cycle(stream.next_command())
        assert decision.action == Action.NONE
        assert decision.status.state == "ready" and decision.status.dry_run


def test_a_stale_stream_stops_the_arm_never_keeps_the_last_command_then_ready_at_rest():
    stream = servoing()
    last = stream.received.arrived if stream.received else 0.0
    moving = [0.2, 0, 0, 0, 0, 0]  # the arm still decelerating
    while (decision := stream.cycle(arm=reading(stream.q, moving))).action == Action.SERVO:
        pass  # nothing new: the last command ages (sent again, unchanged, while fresh)
    assert decision.action == Action.STOP
    assert stream.now - last == pytest.approx(0.1, abs=1.5 * PERIOD)
    assert stream.supervisor.state == RobotSideState.STOPPING
    assert "no fresh command" in stream.supervisor.reason
    decelerating = stream.cycle(arm=reading(stream.q, moving))
    assert decelerating.action == Action.STOP  # not at rest yet: the stop goes on
    rest = stream.cycle(arm=reading(stream.q))
    assert rest.status.state == "ready" and rest.action == Action.NONE


def test_a_late_command_is_not_held_the_arm_goes_on_along_its_stop_then_back_on_the_stream():
    """No newer command a period after one arrived: the target is the planner's stop from
    that command, ``late`` seconds on (moving on, slower), not the command's position; the
    next command is followed again."""
    stream = servoing(stops=True)
    assert stream.received is not None
    held = np.array(stream.received.command.position)
    stop = PlannedStop(stream.received.command.stop)  # type: ignore[arg-type]
    for _ in range(3):
        decision = stream.cycle()
        late = stream.now - stream.received.arrived
        assert decision.action == Action.SERVO and decision.status.state == "servoing"
        assert decision.target == pytest.approx(stop.at(late).position)
        assert decision.target[0] > held[0]  # on, not held
    assert stream.q[0] < held[0] + 3 * 0.5 * PERIOD  # and slowing down
    follow = stream.next_command()
    assert stream.cycle(follow).target == pytest.approx(follow.position)


def test_a_stale_stream_follows_the_last_commands_stop_to_its_end_then_ready():
    """The stream goes stale while the arm moves at 0.5 rad/s: stopping, with servoJ along
    the last command's stop (verified by the planner) every cycle, never servoStop, until the
    stop has ended and the arm is at rest; then ready."""
    stream = servoing(stops=True)
    assert stream.received is not None
    stop = PlannedStop(stream.received.command.stop)  # type: ignore[arg-type]
    actions, positions, reasons = [], [], set()
    while (decision := stream.cycle()).status.state != "ready":
        actions.append(decision.action)
        positions.append(stream.q[0])
        reasons.add(decision.status.reason)
        assert len(actions) < 200
    assert set(actions) == {Action.SERVO}
    assert all(b >= a for a, b in itertools.pairwise(positions))  # onwards, never back
    end = stop.at(10.0).position
    assert stream.q == pytest.approx(end)
    assert any("following the planner's stop" in r for r in reasons), reasons
    assert "at rest after" in decision.status.reason


def test_an_arm_off_the_commands_stop_is_stopped_by_the_controller():
    stream = servoing(stops=True)
    while stream.supervisor.state == RobotSideState.SERVOING:
        stream.cycle()
    assert stream.supervisor.state == RobotSideState.STOPPING
    off = stream.q + np.array([0.06, 0.0, 0.0, 0.0, 0.0, 0.0])
    decision = stream.cycle(arm=reading(off, [0.3, 0, 0, 0, 0, 0]))
    assert decision.action == Action.STOP
    assert "off the planner's stop: servoStop" in decision.status.reason


@pytest.mark.parametrize("offset", [0.05, -0.05, 0.5])
def test_a_command_that_jumps_further_than_the_speed_limit_allows_stops_the_arm(offset):
    stream = servoing()
    before = stream.q.copy()
    decision = stream.cycle(stream.next_command(offset=offset))
    assert decision.action == Action.STOP
    assert "jumps joint 0" in decision.status.reason
    assert np.array_equal(stream.q, before)  # the jump never went out
    assert decision.status.refused == 1


def test_a_step_just_inside_the_speed_limit_is_followed():
    stream = servoing(max_velocity=(1.0,) * 6, jump_margin=1.0)
    stream.speed = 0.999
    assert stream.cycle(stream.next_command()).action == Action.SERVO


@pytest.mark.parametrize("resync", [False, True])
def test_a_resynchronised_command_steps_from_the_measured_position_not_from_the_last(resync):
    """An arm the controller slows (reduced mode) falls behind its commands; the planner
    re-seeds from the measured state, so its next command lies a period's step from where the
    arm is, 0.06 rad behind the last command. Marked ``resync`` it is followed; the same
    command unmarked is a jump from the last one, and stops the arm."""
    stream = servoing()
    behind = stream.q.copy()
    behind[0] -= 0.06  # within the tracking tolerance: the arm follows, late
    target = behind.copy()
    target[0] += stream.speed * PERIOD
    stream.seq += 1
    decision = stream.cycle(
        command(stream.seq, target, stamp=stream.now, resync=resync), arm=reading(behind)
    )
    if resync:
        assert decision.action == Action.SERVO and decision.status.state == "servoing"
        assert decision.target is not None and np.allclose(decision.target, target)
        # and the stream goes on from there, checked against that command again
        stream.q = target
        assert stream.cycle(stream.next_command()).action == Action.SERVO
    else:
        assert decision.action == Action.STOP and "jumps joint 0" in decision.status.reason


def test_a_resynchronised_command_far_from_the_measured_position_is_a_jump():
    """``resync`` is no licence: the command must still start within a period's step at the
    speed limit of where the arm is (here 0.03 rad past it, against 0.012 allowed)."""
    stream = servoing()
    target = stream.q.copy()
    target[3] += 0.03
    stream.seq += 1
    decision = stream.cycle(command(stream.seq, target, stamp=stream.now, resync=True))
    assert decision.action == Action.STOP
    assert "jumps joint 3" in decision.status.reason and decision.status.refused == 1


def test_a_command_outside_the_joint_limits_is_never_sent():
    stream = servoing(lower_limits=(-2.0,) * 6, upper_limits=(1.6,) * 6)
    near_limit = stream.q.copy()
    near_limit[4] = 1.6 + 1e-4  # wrist 2 starts at 1.5707, a 0.03 rad step: not a jump
    stream.seq += 1
    decision = stream.cycle(command(stream.seq, near_limit, stamp=stream.now))
    assert decision.action == Action.STOP
    assert "joint 4" in decision.status.reason and "outside its limits" in decision.status.reason


def test_an_arm_that_does_not_follow_is_stopped():
    stream = servoing()
    lagging = stream.q.copy()
    lagging[2] -= 0.3
    decision = stream.cycle(stream.next_command(), arm=reading(lagging))
    assert decision.action == Action.STOP and "not following" in decision.status.reason


def test_servoing_resumes_only_on_a_command_that_starts_at_the_measured_position():
    stream = servoing()
    for _ in range(int(0.1 / PERIOD) + 3):
        stream.cycle()
    assert stream.cycle(arm=reading(stream.q)).status.state == "ready"
    # the planner comes back with commands from where it believed the arm to be
    far = stream.q.copy()
    far[1] += 0.05
    stream.seq += 1
    stale_belief = command(stream.seq, far, stamp=stream.now)
    for _ in range(3):
        decision = stream.cycle(stale_belief)
        assert decision.action == Action.NONE
    assert decision.status.refused == 1  # one command, counted once
    stream.seq += 1
    decision = stream.cycle(command(stream.seq, far, stamp=stream.now))
    assert decision.action == Action.NONE and decision.status.refused == 2
    assert "from the measured position" in decision.status.reason
    decision = stream.cycle(stream.next_command())
    assert decision.action == Action.SERVO and decision.status.state == "servoing"


@pytest.mark.parametrize(
    ("robot_mode", "safety_mode", "words"),
    [
        ("running", "protective stop", "protective stop"),
        ("running", "robot emergency stop", "robot emergency stop"),
        ("power off", "normal", "not running"),
    ],
)
def test_a_controller_that_stopped_the_arm_is_an_error_until_it_runs_normally_again(
    robot_mode, safety_mode, words
):
    stream = servoing()
    halted = reading(stream.q, None, robot_mode, safety_mode)
    stopped = stream.cycle(stream.next_command(), arm=halted)
    assert stopped.action == Action.STOP  # servoStop once, from servoing
    assert stopped.status.state == "error" and words in stopped.status.reason
    assert stopped.status.safety_mode == safety_mode and stopped.status.robot_mode == robot_mode
    again = stream.cycle(stream.next_command(), arm=halted)
    assert again.action == Action.NONE and again.status.state == "error"
    back = stream.cycle(stream.next_command())
    assert back.status.state in ("ready", "servoing")  # the fresh stream starts at the arm
    assert stream.supervisor.state == RobotSideState.SERVOING


def test_reduced_mode_keeps_servoing_and_says_so():
    stream = servoing()
    decision = stream.cycle(
        stream.next_command(), arm=reading(stream.q, None, "running", "reduced")
    )
    assert decision.action == Action.SERVO and decision.status.safety_mode == "reduced"


def test_a_lost_connection_is_an_error_with_a_stop():
    stream = servoing()
    stream.now += PERIOD
    decision = stream.supervisor.step(None, stream.received, stream.now)
    assert decision.action == Action.STOP and decision.status.state == "error"
    assert "no connection" in decision.status.reason


def test_the_status_round_trips_and_bad_ones_are_rejected():
    status = RobotStatus(
        1.5, "stopping", "no fresh command for 0.104 s", "running", "normal", False, 3
    )
    key = Keys("cell").robot_status
    assert key == "cell/robot_status"
    assert decode_robot_status(key, encode_robot_status(status)) == status
    from aapf_service.protocol import ProtocolError, encode_map

    for bad in (
        {"state": "dancing"},
        {"refused": -1},
        {"dry_run": "no"},
        {"reason": 7},
        {"stamp": math.nan},
    ):
        body = {
            "stamp": 1.0,
            "state": "ready",
            "reason": "",
            "robot_mode": "running",
            "safety_mode": "normal",
            "dry_run": True,
            "refused": 0,
            **bad,
        }
        with pytest.raises(ProtocolError):
            decode_robot_status(key, encode_map(body))


def test_parameters_out_of_range_are_config_errors():
    with pytest.raises(ConfigError):
        params(period=0.0)
    with pytest.raises(ConfigError):
        params(jump_margin=0.5)
    with pytest.raises(ConfigError):
        params(lower_limits=(1.0,) * 6, upper_limits=(0.0,) * 6)
    with pytest.raises(ConfigError):
        params(max_velocity=(1.0,) * 5)


# -- the bridge's cycle, with stand-ins for ur_rtde's interfaces -----------------------------
class FakeController:
    """Receiver and motion at once: an arm that is wherever it was last servoed to."""

    def __init__(self) -> None:
        self.q = START.copy()
        self.calls: list[str] = []
        self.fail_servo: Exception | None = None
        self.fail_read: Exception | None = None
        self.fail_stop: Exception | None = None
        self.safety_mode = "normal"
        self.connected = True

    def read(self) -> ControllerState:
        if self.fail_read is not None:
            raise self.fail_read
        return reading(self.q, safety_mode=self.safety_mode)

    def servo(self, target: np.ndarray) -> None:
        self.calls.append("servo")
        if self.fail_servo is not None:
            raise self.fail_servo
        self.q = np.array(target)

    def stop(self) -> None:
        self.calls.append("stop")
        if self.fail_stop is not None:
            raise self.fail_stop

    def kick(self) -> None:
        self.calls.append("kick")


def bridge_loop() -> tuple[BridgeLoop, FakeController]:
    controller = FakeController()
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    return BridgeLoop(supervisor, controller, controller), controller


def ramp(loop: BridgeLoop, controller: FakeController, cycles: int, start_seq: int = 1):
    outputs = []
    for k in range(cycles):
        seq = start_seq + k
        target = controller.q.copy()
        target[0] += 0.5 * PERIOD
        now = seq * PERIOD
        outputs.append(loop.cycle(Received(command(seq, target, stamp=now), now), now))
    return outputs


def test_the_bridge_servos_a_stream_kicks_the_watchdog_every_cycle_and_reports_the_arm():
    loop, controller = bridge_loop()
    outputs = ramp(loop, controller, 10)
    assert [o.action for o in outputs] == [Action.SERVO] * 10
    assert controller.calls == ["servo", "kick"] * 10
    assert controller.q[0] == pytest.approx(START[0] + 10 * 0.5 * PERIOD)
    states = [o.joint_state for o in outputs]
    assert all(s is not None for s in states)
    assert [s.seq for s in states] == list(range(1, 11))  # type: ignore[union-attr]
    assert outputs[-1].status.state == "servoing"


def test_a_controller_that_refuses_a_call_is_an_error_with_a_stop_and_the_bridge_goes_on(caplog):
    loop, controller = bridge_loop()
    ramp(loop, controller, 3)
    controller.fail_servo = RuntimeError("RTDE control script is not running")
    controller.calls.clear()
    outputs = ramp(loop, controller, 5, start_seq=4)
    failed = outputs[0]
    assert failed.action == Action.STOP and failed.status.state == "error"
    assert "RuntimeError: RTDE control script is not running" in failed.status.reason
    assert controller.calls[:2] == ["servo", "stop"]
    assert all(o.status.state == "error" or o.action != Action.SERVO for o in outputs)
    logged = [r for r in caplog.records if "refused a command" in r.getMessage()]
    assert len(logged) == 1  # the same failure logged once, with its traceback
    controller.fail_servo = None
    after = ramp(loop, controller, 3, start_seq=9)
    assert after[-1].action == Action.SERVO and after[-1].status.state == "servoing"


def test_a_reading_that_fails_is_no_connection_an_error_and_a_stop():
    loop, controller = bridge_loop()
    ramp(loop, controller, 3)
    controller.fail_read = OSError("connection reset")
    controller.calls.clear()
    output = loop.cycle(None, 1.0)
    assert output.joint_state is None
    assert output.status.state == "error" and "no connection" in output.status.reason
    assert controller.calls == ["stop", "kick"]


def test_a_bridge_that_can_move_nothing_must_be_a_dry_run():
    controller = FakeController()
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    with pytest.raises(ConfigError):
        BridgeLoop(supervisor, controller, None)


@pytest.mark.parametrize(
    "changes",
    [
        {"lookahead_time": 0.02},
        {"lookahead_time": 0.25},
        {"gain": 99.0},
        {"gain": 2001.0},
        {"stop_deceleration": 0.0},
        {"watchdog_frequency": 0.5},
    ],
)
def test_servo_parameters_outside_ur_rtdes_ranges_are_config_errors(changes):
    ServoParams()  # the defaults are valid
    with pytest.raises(ConfigError):
        ServoParams(**changes)


def test_the_bridge_command_line_refuses_servo_parameters_out_of_range(capsys):
    from robot_bridge.__main__ import cli

    with pytest.raises(SystemExit) as exited:
        cli(["--robot-ip", "127.0.0.1", "--lookahead-time", "0.5"])
    assert exited.value.code == 2
    assert "lookahead-time" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("values", "refused"), [(["1.0", "2.0"], "max-velocity"), (["-1.0"], "max-velocity")]
)
def test_the_bridge_and_sim_command_lines_refuse_a_bad_speed_limit(capsys, values, refused):
    """``--max-velocity``: one value or six, each > 0 [rad/s], on both robot sides."""
    from robot_bridge.__main__ import cli as bridge_cli
    from sim_robot.__main__ import cli as sim_cli

    for cli, argv in ((bridge_cli, ["--robot-ip", "127.0.0.1"]), (sim_cli, [])):
        with pytest.raises(SystemExit) as exited:
            cli([*argv, "--max-velocity", *values])
        assert exited.value.code == 2
        assert refused in capsys.readouterr().err


def test_with_the_connection_down_nothing_is_sent_to_the_controller():
    """A dropped connection: error, no joint state, and no servo, stop or kick (each would
    block on ur_rtde's own reconnection attempts; the controller's watchdog stops the arm)."""
    loop, controller = bridge_loop()
    ramp(loop, controller, 3)
    controller.connected = False
    controller.calls.clear()
    output = loop.cycle(None, 1.0)
    assert output.joint_state is None
    assert output.status.state == "error" and "no connection" in output.status.reason
    assert controller.calls == []


def test_a_stop_refused_during_a_protective_stop_keeps_the_protective_stop_as_the_reason():
    """The controller protective-stops the arm mid-servo and refuses the bridge's stop too
    (ur_rtde returns false): the error says protective stop, not "refused a command"."""
    loop, controller = bridge_loop()
    ramp(loop, controller, 3)
    controller.safety_mode = "protective stop"
    controller.fail_stop = RuntimeError("servoStop refused")
    output = ramp(loop, controller, 1, start_seq=4)[0]
    assert output.action == Action.STOP and output.status.state == "error"
    assert output.status.reason == "the controller stopped the arm: protective stop"


def test_a_servo_refused_by_a_protective_stop_after_the_reading_says_protective_stop():
    """The controller protective-stops the arm between the cycle's reading (still normal) and
    the servoJ, which it refuses: the bridge reads again, and the error names the protective
    stop, not the refusal; a refusal with the controller still normal stays a refusal."""

    class StopsOnServo(FakeController):
        def servo(self, target: np.ndarray) -> None:
            self.calls.append("servo")
            self.safety_mode = "protective stop"
            raise RuntimeError("servoJ refused (is the control script running?)")

    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    controller = StopsOnServo()
    loop = BridgeLoop(supervisor, controller, controller)
    output = ramp(loop, controller, 1)[0]
    assert output.action == Action.STOP and output.status.state == "error"
    assert output.status.reason == "the controller stopped the arm: protective stop"
    assert output.status.safety_mode == "protective stop"
    assert controller.calls == ["servo", "stop"]

    loop, controller = bridge_loop()
    controller.fail_servo = RuntimeError("servoJ refused (is the control script running?)")
    output = ramp(loop, controller, 1)[0]
    assert output.status.state == "error" and "refused a command" in output.status.reason


def test_a_call_that_fails_because_the_connection_went_down_is_no_connection():
    """The controller goes away between the cycle's connection check and the call (ur_rtde
    then fails inside the call): the error is the lost connection, and nothing more is sent."""

    class DiesOnServo(FakeController):
        def servo(self, target: np.ndarray) -> None:
            self.calls.append("servo")
            self.connected = False
            raise RuntimeError("Timeout connecting to UR dashboard server.")

    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    controller = DiesOnServo()
    loop = BridgeLoop(supervisor, controller, controller)
    output = ramp(loop, controller, 1)[0]
    assert output.status.state == "error" and "no connection" in output.status.reason
    assert controller.calls == ["servo"]


class Readings:
    """The receive interface alone, reading the arm of a :class:`FakeController`."""

    def __init__(self, arm: FakeController) -> None:
        self.arm = arm
        self.connected = True

    def read(self) -> ControllerState:
        return self.arm.read()


def test_a_control_connection_lost_while_readings_arrive_is_no_connection_until_it_is_back():
    """ur_rtde's control interface drops while its receive interface still reads (a call
    then fails with "Timeout connecting to UR dashboard server"): the error is the lost
    control connection, not a refusal; nothing more is sent while it is down, the readings
    are still published, fresh commands do not bring it back to ``ready``; once the control
    connection is back, a stream from the arm is servoed again."""

    class LosesControlOnServo(FakeController):
        def servo(self, target: np.ndarray) -> None:
            if self.fail_servo is not None:
                self.calls.append("servo")
                self.connected = False
                raise self.fail_servo
            super().servo(target)

    controller = LosesControlOnServo()
    readings = Readings(controller)
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    loop = BridgeLoop(supervisor, readings, controller)
    ramp(loop, controller, 3)
    assert loop.connected
    controller.fail_servo = RuntimeError("Timeout connecting to UR dashboard server.")
    controller.calls.clear()
    failed = ramp(loop, controller, 1, start_seq=4)[0]
    assert failed.status.state == "error"
    assert "no connection to the controller's control interface" in failed.status.reason
    assert "refused" not in failed.status.reason
    assert failed.joint_state is not None  # the readings still go out
    assert not loop.connected
    controller.calls.clear()
    later = ramp(loop, controller, 20, start_seq=5)
    assert controller.calls == []  # nothing sent through the dropped connection
    assert all(o.status.state == "error" and o.action != Action.SERVO for o in later)
    assert all(o.joint_state is not None for o in later)
    assert [o.joint_state.seq for o in later] == sorted(  # type: ignore[union-attr]
        {o.joint_state.seq for o in later}  # type: ignore[union-attr]
    )

    controller.fail_servo = None
    controller.connected = True  # reconnected
    back = ramp(loop, controller, 3, start_seq=25)
    assert loop.connected
    assert back[-1].status.state == "servoing" and back[-1].action == Action.SERVO
    assert "servo" in controller.calls


def test_a_receive_connection_lost_with_the_control_still_up_sends_nothing_either():
    loop_controller = FakeController()
    readings = Readings(loop_controller)
    supervisor = BridgeSupervisor(params(period=PERIOD, dry_run=False))
    loop = BridgeLoop(supervisor, readings, loop_controller)
    ramp(loop, loop_controller, 3)
    readings.connected = False
    loop_controller.calls.clear()
    output = loop.cycle(None, 1.0)
    assert output.joint_state is None and not loop.connected
    assert output.status.state == "error" and "no connection to the controller" in (
        output.status.reason
    )
    assert loop_controller.calls == []


def test_the_controllers_rate_is_read_from_its_software_version():
    from aapf_service.errors import ConfigError
    from robot_bridge.ur_rtde import rate_of_version

    assert rate_of_version("URSoftware 3.15.7.106331 (Dec 06 2021)") == 125.0
    assert rate_of_version("URSoftware 5.11.1.108318 (Dec 06 2021)") == 500.0
    assert rate_of_version("5.11.1.108318") == 500.0
    assert rate_of_version("URSoftware 10.7.0 (PolyScope X)") == 500.0
    for answer in ("URSoftware 1.8.2", "could not understand: 'PolyscopeVersion'", ""):
        with pytest.raises(ConfigError, match="controller version"):
            rate_of_version(answer)
