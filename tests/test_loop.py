"""The planner loop's state machine and motion, in simulated time against an echo robot."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from test_rate_and_smoothing import check_limits

from aapf_service.config import LoopParams, ServiceConfig
from aapf_service.goal_solver import GoalSolveResult
from aapf_service.inbox import DecodedSet
from aapf_service.loop import (
    CONVERGED_GRACE,
    NO_INPUTS,
    WAITING_FOR_ARM,
    PlannerLoop,
    TickInputs,
)
from aapf_service.method import PROJECT_METHOD, FieldParams, Goal
from aapf_service.perception import pack_set
from aapf_service.planner import FieldPlanner
from aapf_service.protocol import (
    GoalCancel,
    GoalRequest,
    JointState,
    ObstacleSet,
    PlannerState,
    ProtocolError,
    Sphere,
)
from aapf_service.smoothing import MotionLimits, SmoothedState, StopPlanner, state_at

START = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
TOOL_DOWN = (np.pi, 0.0, 0.0)
FREE_GOAL = GoalRequest("free", (0.4, 0.2, 0.3), rpy=TOOL_DOWN)


class Bench:
    """Ticks a PlannerLoop in simulated time; the robot applies each command one tick later."""

    def __init__(self, robot, config: ServiceConfig | None = None, goal_solver=None) -> None:
        self.config = config if config is not None else ServiceConfig()
        self.loop = PlannerLoop(self.config, robot, goal_solver)
        self.period = self.config.loop.period
        self.t = 0.0
        self.q = np.array(START)
        self.v = np.zeros(6)
        self.seq = 0
        self.robot_alive = True
        self.offset = np.zeros(6)  # what the robot reports minus where it was commanded [rad]
        self.outputs = []

    def disconnect(self) -> None:
        """The robot stops talking; its own controller brings it to rest."""
        self.robot_alive = False
        self.v = np.zeros(6)

    def run(self, seconds: float, until=None):
        for _ in range(round(seconds / self.period)):
            inputs = NO_INPUTS
            if self.robot_alive:
                self.seq += 1
                measured = tuple(self.q + self.offset)
                inputs = TickInputs(JointState(self.t, self.seq, measured, tuple(self.v)))
            output = self.loop.tick(inputs, self.t)
            self.outputs.append((self.t, output))
            if output.command is not None and self.robot_alive:
                self.q = np.array(output.command.position)
                self.v = np.array(output.command.velocity)
            self.t += self.period
            if until is not None and until(output):
                return output
        return self.outputs[-1][1]

    def commands(self, since: float = -1.0):
        return [
            SmoothedState(
                np.array(o.command.position),
                np.array(o.command.velocity),
                np.array(o.command.acceleration),
            )
            for t, o in self.outputs
            if o.command is not None and t >= since
        ]

    def states(self):
        return [o.state for _, o in self.outputs]


@pytest.fixture()
def bench(dense_robot):
    return Bench(dense_robot)


def test_nothing_is_commanded_before_the_first_joint_state(dense_robot):
    bench = Bench(dense_robot)
    bench.robot_alive = False
    output = bench.run(0.05)
    assert output.command is None and output.state == "waiting_for_robot"
    bench.robot_alive = True
    output = bench.run(0.05)
    assert output.state == "idle"
    np.testing.assert_allclose(output.command.position, START)
    assert np.allclose(output.command.velocity, 0.0)


def test_free_space_goal_converges_within_limits(bench):
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged", output.message
    bench.run(2.0)  # settles at the bottom of the well, stays converged
    final = bench.loop.last_evaluation
    assert bench.states()[-1] == "converged"
    assert final.position_error < 0.005 and final.orientation_error < 0.02
    assert "moving" in bench.states()
    check_limits(bench.commands(), bench.period)
    assert np.max(np.abs(bench.commands()[-1].velocity)) < 0.01


def test_stale_joint_states_halt_smoothly_and_resume(bench):
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.5)
    assert bench.states()[-1] == "moving"
    moving_speed = np.max(np.abs(bench.commands()[-1].velocity))
    assert moving_speed > 0.1
    lost = bench.t
    bench.disconnect()
    bench.run(1.0)
    halted_at = next(t for t, o in bench.outputs if t >= lost and o.state == "halted")
    assert halted_at - lost <= bench.config.loop.state_timeout + 2 * bench.period
    message = next(o.message for t, o in bench.outputs if t == halted_at)
    assert "no joint state" in message
    stopping = bench.commands(since=lost)
    check_limits(stopping, bench.period)
    assert np.allclose(stopping[-1].velocity, 0.0) and np.allclose(stopping[-1].acceleration, 0.0)
    bench.robot_alive = True
    resumed, measured = bench.t, bench.q.copy()
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged"
    after = bench.commands(since=resumed)
    # Motion resumes from where the robot is, not from where the stop commands went.
    assert np.max(np.abs(after[0].position - measured)) <= 1.0 * bench.period
    check_limits(after, bench.period)


def test_fault_drops_the_goal_and_needs_a_new_one(bench):
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.0)
    bench.disconnect()
    bench.run(2.2)
    assert bench.states()[-1] == "fault"
    assert bench.loop.goal is None
    bench.robot_alive = True
    output = bench.run(0.5)
    assert output.state == "fault" and "new goal" in output.message
    assert np.allclose(output.command.velocity, 0.0)
    assert "no joint state for" in output.message  # the back-again status keeps the reason
    bench.loop.on_goal(replace(FREE_GOAL, id="again"), bench.t)
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged"


def test_a_goal_sent_while_the_robot_is_away_waits_for_it_and_is_not_dropped(bench):
    """After a fault the robot can come back later than a new goal does (a restarted router
    carries the goal before the joint states): the goal is taken, waits for the robot, with
    nothing commanded beyond the stop, and is followed once the robot is back; it is not
    dropped by the same fault again."""
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.0)
    bench.disconnect()
    bench.run(2.2)
    assert bench.states()[-1] == "fault"
    bench.loop.on_goal(replace(FREE_GOAL, id="again"), bench.t)
    output = bench.run(3.0)  # the fault timeout again, and more, still without the robot
    assert output.state == "waiting_for_robot", output.message
    assert output.status.goal_id == "again" and bench.loop.goal is not None
    assert "waiting for the robot" in output.message
    assert np.allclose(output.command.velocity, 0.0)
    bench.robot_alive = True
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged", output.message
    assert "moving" in bench.states()


def test_required_source_gates_motion(dense_robot):
    config = ServiceConfig(loop=LoopParams(required_sources=("camera",)))
    bench = Bench(dense_robot, config)
    bench.loop.on_goal(FREE_GOAL, 0.0)
    output = bench.run(0.3)
    assert output.state == "halted" and "camera" in output.message
    assert np.allclose(bench.q, START)
    empty = ObstacleSet(0.0, 0.5, ())
    bench.loop.on_obstacles("camera", empty, bench.t)
    output = bench.run(0.3)
    assert output.state == "moving"
    output = bench.run(0.5)  # the set expires after its ttl: halted again
    assert output.state == "halted"


def test_obstacle_sets_replace_merge_and_expire(bench):
    loop = bench.loop
    ball = Sphere("ball", (0.5, 0.0, 0.5), 0.05, 0.1)
    loop.on_obstacles("camera", ObstacleSet(0.0, 1.0, (ball,)), 0.0)
    loop.on_obstacles("lidar", ObstacleSet(0.0, 0.2, (ball, replace(ball, id="b2"))), 0.0)
    assert sorted(loop.obstacles.arrays.ids) == ["camera/ball", "lidar/b2", "lidar/ball"]
    loop.on_obstacles("lidar", ObstacleSet(0.1, 0.2, ()), 0.1)
    assert loop.obstacles.arrays.ids == ("camera/ball",)
    loop.on_obstacles("lidar", ObstacleSet(0.2, 0.2, (ball,)), 0.2)
    assert loop.obstacles.expire(0.5) == ["lidar"]
    assert loop.obstacles.arrays.ids == ("camera/ball",)


def test_cancel_stops_smoothly_and_unknown_cancel_is_rejected(bench):
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.5)
    bench.loop.on_goal(GoalCancel("someone-else"), bench.t)
    assert bench.loop.rejected == 1 and bench.states()[-1] == "moving"
    cancelled = bench.t
    bench.loop.on_goal(GoalCancel("free"), bench.t)
    output = bench.run(1.5)
    assert output.state == "idle" and "cancelled" in output.message
    stopping = bench.commands(since=cancelled)
    check_limits(stopping, bench.period)
    assert np.allclose(stopping[-1].velocity, 0.0)


def test_unreachable_goal_is_rejected_and_nothing_changes(bench):
    bench.run(0.1)
    bench.loop.on_goal(GoalRequest("far", (2.0, 0.0, 0.5)), bench.t)
    output = bench.run(0.1)
    assert bench.loop.rejected == 1
    assert output.state == "idle" and bench.loop.goal is None
    assert "out of reach" in output.message and "far" in output.message


@pytest.mark.parametrize("crowd", [0, 400], ids=["alone", "among-400-far-spheres"])
def test_a_goal_whose_tool_pose_is_in_collision_is_rejected(bench, crowd):
    """Also among spheres of the same source far from the goal (behind the base), which the
    check at the goal pose leaves out with a bound on their distance."""
    bench.run(0.1)
    # The tool at the goal would pass through this sphere (tool down, flange at z = 0.45).
    block = Sphere("block", (0.4, 0.2, 0.5), 0.08, 0.15)
    far = np.random.default_rng(2).uniform((-1.2, -1.2, 0.0), (-0.9, -0.9, 0.8), (crowd, 3))
    spheres = (*(Sphere(f"p{k}", tuple(c), 0.02, 0.05) for k, c in enumerate(far)), block)
    bench.loop.on_obstacles("camera", ObstacleSet(0.0, 60.0, spheres), bench.t)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(0.1)
    assert bench.loop.rejected == 1 and bench.loop.goal is None
    assert output.state == "idle"
    assert "camera/block" in output.message and "safety distance" in output.message
    accepted = bench.loop.validator.accept(FREE_GOAL)
    pairs = bench.loop.clearance.pairs
    centres, radii = pairs.goal_pose_spheres(accepted.goal.position, accepted.goal.rotation)
    near, omitted = bench.loop.obstacles.near(centres, radii, place="goal pose")
    assert len(near) == 1 and omitted > 0.1  # the crowd was left out, with its bound


def test_a_goal_pose_a_changing_obstacle_keeps_covering_stays_stalled_until_it_is_clear(bench):
    """A camera's sphere lands on the accepted goal's tool pose and moves a millimetre every
    frame without clearing it: stalled throughout, never moving again between the frames
    (retrying waits for the goal's check among the changed obstacles, which finds it still in
    collision). Gone: moving again at once."""
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(0.2)
    assert bench.states()[-1] == "moving"
    for frame in range(60):
        block = Sphere("block", (0.4, 0.2, 0.5 + 0.001 * (frame % 3)), 0.08, 0.15)
        bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, (block,)), bench.t)
        bench.run(bench.period)
    states = bench.states()[-59:]
    assert set(states) == {"stalled"}, states
    assert "goal pose in collision" in bench.outputs[-1][1].message
    bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, ()), bench.t)
    bench.run(0.1)
    assert bench.states()[-1] == "moving"


def test_stalled_reports_the_balance_and_retries_when_obstacles_change(dense_robot):
    # The state machine under test, with AAPF on the tool against the marked obstacles only:
    # with the default whole-arm method the arm stalls against this block in another pose,
    # from which the free-space field ends 9.4 cm short (a local minimum, reported in the note).
    method = replace(PROJECT_METHOD, adaptive_obstacles="marked", whole_arm=False)
    config = ServiceConfig(loop=LoopParams(stall_window=1.5), method=method)
    bench = Bench(dense_robot, config)
    bench.run(0.1)
    # A big sphere just above the pre-grasp point: attraction and repulsion balance near it.
    block = Sphere("block", (0.4, 0.2, 0.68), 0.08, 0.15, gain=2e-3)
    bench.loop.on_obstacles("camera", ObstacleSet(0.0, 60.0, (block,)), bench.t)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(20.0, until=lambda o: o.state == "stalled")
    assert output.state == "stalled"
    assert "balanced by repulsion" in output.message and "camera/block" in output.message
    bench.run(0.5)
    assert np.max(np.abs(bench.commands()[-1].velocity)) < 1e-9
    bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, ()), bench.t)
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    assert output.state == "converged"


def test_commanded_state_is_reseeded_when_the_robot_diverges(bench):
    bench.run(0.2)
    bench.q = bench.q + np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])  # pushed by hand
    output = bench.run(0.05)
    np.testing.assert_allclose(output.command.position, bench.q, atol=1e-9)
    # the command after the re-seed says so (its stream steps there); the others do not
    flags = [o.command.resync for _, o in bench.outputs if o.command is not None]
    assert sum(flags) == 1 and flags.index(True) == round(0.2 / bench.period)


def test_a_robot_that_follows_late_is_not_reseeded(dense_robot, caplog):
    """The robot applies each command 12 ticks (96 ms) late, as after a host pause: it is on
    the commanded path, so the command stream stays continuous (no re-seeding)."""

    class LateBench(Bench):
        def run(self, seconds, until=None):
            for _ in range(round(seconds / self.period)):
                self.seq += 1
                state = JointState(self.t, self.seq, tuple(self.q), tuple(self.v))
                output = self.loop.tick(TickInputs(state), self.t)
                self.outputs.append((self.t, output))
                self.t += self.period
                late = [o for _, o in self.outputs[-13:-12] if o.command is not None]
                if late:
                    self.q = np.array(late[0].command.position)
                    self.v = np.array(late[0].command.velocity)
            return self.outputs[-1][1]

    bench = LateBench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    with caplog.at_level("WARNING", logger="aapf_service"):
        bench.run(3.0)
    moved = bench.commands()
    assert np.max(np.abs(moved[-1].position - moved[0].position)) > 0.3
    assert "re-seeding" not in caplog.text
    assert not any(o.command.resync for _, o in bench.outputs if o.command is not None)
    check_limits(moved, bench.period, bench.config.limits)


def test_converged_is_said_of_the_measured_arm_not_only_of_the_commanded_state(dense_robot):
    """The arm follows the commands 0.04 rad off on the base joint (inside the 0.05 rad the
    loop counts as on its path, so it never re-seeds): the fields converge on the commanded
    state, but with the measured grasp point about 2 cm away the status says moving, waiting
    for the arm, not converged. Once the arm is where it was commanded: converged. (As seen
    in CI with two robots on one loaded host: converged, and the arm 4.3 cm off a second
    later.)"""
    lag = np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.0])

    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.offset = lag
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(8.0)
    assert "converged" not in bench.states()
    assert output.state == "moving" and output.status.message == WAITING_FOR_ARM
    measured = dense_robot.configuration(tuple(bench.q + lag)).grasp_position
    assert np.linalg.norm(measured - np.array(FREE_GOAL.position)) > 0.01  # really off
    assert output.status.evaluation.position_error < 0.01  # the commanded state is there
    bench.offset = np.zeros(6)
    assert bench.run(0.5).state == "converged"


def test_an_arm_that_settles_outside_the_tolerance_is_no_longer_said_converged(dense_robot):
    """Converged on a free goal, the arm then follows 0.03 rad off on the base joint: its grasp
    point sits between one and two tolerances from the goal. A moment of that stays
    ``converged`` (no flip on a brief excursion); longer than ``CONVERGED_GRACE`` and the
    status says moving, waiting for the arm (before: held ``converged`` anywhere inside twice the
    tolerance, for ever). Back on the commands, converged again."""
    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    assert bench.run(8.0, until=lambda o: o.state == "converged").state == "converged"
    lag = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    measured = dense_robot.configuration(tuple(bench.q + lag)).grasp_position
    off = float(np.linalg.norm(measured - np.array(FREE_GOAL.position)))
    tolerance = ServiceConfig().loop.position_tolerance
    assert tolerance < off < 2 * tolerance, off  # between one and two tolerances
    bench.offset = lag
    assert bench.run(0.6 * CONVERGED_GRACE).state == "converged"  # a brief excursion
    bench.offset = np.zeros(6)
    assert bench.run(0.2).state == "converged"
    bench.offset = lag
    output = bench.run(CONVERGED_GRACE + 0.1)
    assert output.state == "moving", output.status.message
    assert output.status.message == WAITING_FOR_ARM  # the commanded state is there, not the arm
    bench.offset = np.zeros(6)
    assert bench.run(1.0, until=lambda o: o.state == "converged").state == "converged"


def test_a_robot_found_on_the_stop_of_a_recent_command_is_rejoined_on_it(dense_robot, caplog):
    """In mid-motion the robot side stops hearing commands and follows the stop that came with
    the last one it heard (as robot_bridge.node does), while the planner, sent another goal,
    commands elsewhere. Once the robot is further than ``resync_threshold`` from every recent
    command, the loop finds it on that stop and goes on from the stop's state there: the next
    command is one jerk-limited period on from the robot's position, velocity and
    acceleration (a re-seed would take the acceleration as 0), and nothing is re-seeded."""

    class DeafBench(Bench):
        def __init__(self, robot) -> None:
            super().__init__(robot)
            self.deaf_since: float | None = None
            self.heard = None
            self.robot = None
            self.rejoined: list = []

        def run(self, seconds, until=None):
            for _ in range(round(seconds / self.period)):
                self.seq += 1
                state = JointState(self.t, self.seq, tuple(self.q), tuple(self.v))
                before = caplog.text.count("on the stop sent with one")
                output = self.loop.tick(TickInputs(state), self.t)
                if caplog.text.count("on the stop sent with one") > before:
                    self.rejoined.append((self.robot, output.command))
                self.outputs.append((self.t, output))
                self.t += self.period
                if self.deaf_since is None:
                    self.heard = output.command
                    self.robot = SmoothedState(
                        np.array(output.command.position),
                        np.array(output.command.velocity),
                        np.array(output.command.acceleration),
                    )
                else:  # along the last heard command's stop, from its due time on
                    spec = self.heard.stop
                    origin = SmoothedState(
                        np.array(spec.position),
                        np.array(spec.velocity),
                        np.array(spec.acceleration),
                    )
                    stop = StopPlanner(
                        MotionLimits(spec.max_velocity, spec.max_acceleration, spec.max_jerk)
                    ).plan(origin)
                    self.robot = state_at(stop, spec.elapsed + self.t - self.deaf_since)
                self.q, self.v = self.robot.position, self.robot.velocity
            return self.outputs[-1][1]

    bench = DeafBench(dense_robot)
    with caplog.at_level("WARNING", logger="aapf_service"):
        bench.run(0.1)
        bench.loop.on_goal(FREE_GOAL, bench.t)
        bench.run(0.6)
        assert np.max(np.abs(bench.v)) > 0.5  # in mid-motion
        bench.deaf_since = bench.t
        bench.loop.on_goal(GoalRequest("elsewhere", (0.3, 0.35, 0.6), rpy=TOOL_DOWN), bench.t)
        bench.run(0.6)
    assert bench.rejoined, caplog.text[-400:]
    assert "re-seeding" not in caplog.text
    # the commands after a rejoin, and only those, say that the stream was resynchronised
    rejoined_seqs = {command.seq for _, command in bench.rejoined}
    resynced = {o.command.seq for _, o in bench.outputs if o.command and o.command.resync}
    assert resynced == rejoined_seqs
    limits, period = bench.config.limits, bench.period
    for robot, command in bench.rejoined:
        # one period on from the robot's full state, within the smoother's limits
        assert np.all(np.abs(command.position - robot.position) <= 1.0 * period + 5e-3)
        jerk = np.abs(np.array(command.acceleration) - robot.acceleration) / period
        assert np.all(jerk <= np.array(limits.max_jerk) * 1.05), jerk


def test_a_robot_that_was_only_silent_resumes_on_an_unbroken_command_stream(dense_robot):
    """The robot keeps following but reports nothing for 0.2 s (a paused bridge): halted, a
    smooth stop, then on its return the motion goes on from the commanded state, within the
    jerk limit across the gap."""

    class SilentBench(Bench):
        silent = False

        def run(self, seconds, until=None):
            for _ in range(round(seconds / self.period)):
                inputs = NO_INPUTS
                if not self.silent:
                    self.seq += 1
                    inputs = TickInputs(JointState(self.t, self.seq, tuple(self.q), tuple(self.v)))
                output = self.loop.tick(inputs, self.t)
                self.outputs.append((self.t, output))
                if output.command is not None:
                    self.q = np.array(output.command.position)
                    self.v = np.array(output.command.velocity)
                self.t += self.period
            return self.outputs[-1][1]

    bench = SilentBench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.0)
    bench.silent = True
    assert bench.run(0.2).state == "halted"
    bench.silent = False
    assert bench.run(0.5).state == "moving"
    check_limits(bench.commands(), bench.period, bench.config.limits)


def test_cancel_without_a_robot_keeps_waiting(dense_robot):
    bench = Bench(dense_robot)
    bench.robot_alive = False
    bench.loop.on_goal(FREE_GOAL, 0.0)
    bench.run(0.05)
    bench.loop.on_goal(GoalCancel("*"), bench.t)
    output = bench.run(0.05)
    assert output.state == "waiting_for_robot" and bench.loop.goal is None
    assert output.command is None


def test_after_a_missed_tick_the_command_advances_by_the_time_that_passed(bench):
    """A command's position is the reference at its stamp: after an overrun the motion is not
    one period behind (the robot, which follows the commands on in time, would overshoot)."""
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(1.0)
    before = bench.commands()[-1]
    assert np.abs(before.velocity).max() > 0.3  # cruising
    bench.t += bench.period  # one tick missed
    bench.run(bench.period)
    after = bench.commands()[-1]
    # two periods of motion at about the commanded velocity (Ruckig's jerk limit bends it little)
    expected = before.position + before.velocity * 2 * bench.period
    assert (
        np.abs(after.position - expected).max() < 0.1 * np.abs(before.velocity).max() * bench.period
    )
    check_limits([before, after], 2 * bench.period)


def test_one_tick_takes_its_inputs_and_reports_everything_in_its_snapshot(dense_robot):
    """The one-way tick: decoded messages and rejections in, command and status out; the
    service reads nothing else of the loop."""
    loop = PlannerLoop(ServiceConfig(), dense_robot)
    first = loop.tick(NO_INPUTS, 0.0)
    assert first.command is None and first.status.state == PlannerState.WAITING_FOR_ROBOT
    wall = ObstacleSet(0.0, 10.0, (Sphere("w", (0.0, 0.6, 0.4), 0.05, 0.1),))
    inputs = TickInputs(
        joint_state=JointState(0.0, 1, tuple(START), (0.0,) * 6),
        obstacles=(DecodedSet("cam", pack_set("cam", wall, 1e-4), 10.0, 0.0),),
        goals=(FREE_GOAL, GoalCancel("nobody")),
        rejections=(ProtocolError("ur5/goal", "position", "missing"),),
    )
    output = loop.tick(inputs, 0.008)
    status = output.status
    assert output.state_changed and status.state == PlannerState.MOVING
    assert status.goal_id == "free" and status.evaluation is not None
    assert status.obstacle_sources == ("cam",) and status.obstacles == 1
    # the malformed message and the cancel of an unknown goal: two rejections, the last shown
    assert status.rejected == 2 and "cancel of goal nobody" in status.last_rejection
    assert output.command is not None and output.command.state_seq == 1
    quiet = loop.tick(NO_INPUTS, 0.016)
    assert not quiet.state_changed and quiet.status.rejected == 2


def test_an_exception_while_taking_inputs_is_a_fault_with_a_stop(bench, monkeypatch):
    """Anything unexpected in a tick, also while its inputs are applied, is a fault: the arm
    stops smoothly from the last command and the loop goes on ticking."""
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(0.8)
    assert np.abs(bench.commands()[-1].velocity).max() > 0.1

    def broken(message):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(bench.loop.validator, "accept", broken)
    output = bench.loop.tick(TickInputs(goals=(FREE_GOAL,)), bench.t)
    bench.t += bench.period
    assert output.state == PlannerState.FAULT and "ZeroDivisionError" in output.message
    assert output.command is not None and output.command.stop is not None
    bench.run(1.5)
    assert bench.loop.state == PlannerState.FAULT
    assert np.abs(bench.commands()[-1].velocity).max() < 1e-9


def test_a_goal_configuration_that_cannot_be_found_again_is_retried_less_and_less_often(
    dense_robot, monkeypatch
):
    """A camera's obstacles change every frame. Once the whole-arm goal configuration collides
    and no other one is clear, the loop re-solves the IK (60-120 ms inside a tick) after 1 s,
    then 2, 4, 8... s later (up to 16), not once a second while the obstacles keep changing."""
    bench = Bench(dense_robot)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    bench.run(0.05)
    goal = bench.loop.goal
    assert goal is not None and goal.goal.configuration is not None
    elbow = dense_robot.configuration(goal.goal.configuration).point_positions[8]
    solves: list[float] = []
    solver = bench.loop.goal_solver

    def nothing_clear(request):
        solves.append(bench.t)
        solver._result = GoalSolveResult(request.ticket, None, "none clear (patched)", 0.1)

    monkeypatch.setattr(solver, "submit", nothing_clear)
    for k in range(round(8.0 / (8 * bench.period))):  # a new set every 8 ticks, for 8 s
        jitter = 1e-3 * np.sin(k)
        block = Sphere("block", tuple(elbow + jitter), 0.05, 0.05)
        bench.loop.on_obstacles("camera", ObstacleSet(bench.t, 60.0, (block,)), bench.t)
        bench.run(8 * bench.period)
    gaps = np.diff(solves)
    assert len(solves) == 3, solves  # 1, 3 and 7 s after the goal was accepted
    np.testing.assert_allclose(gaps, [2.0, 4.0], atol=0.1)


@pytest.mark.parametrize(
    ("gain", "joint_speed", "stalls"),
    [(1.0, 0.2, False), (1.0, 0.01, True), (0.0, 0.2, True)],
)
def test_descending_the_joint_attraction_is_progress_though_the_grasp_point_recedes(
    dense_robot, gain, joint_speed, stalls
):
    """On the escape's second approach the joint attraction folds the arm over to the goal's
    branch, and the grasp point can move away from the goal for seconds while it does (found
    on a generated table scene: 5.1 -> 2.8 rad nearer the goal configuration in 2.7 s while
    the grasp point went 36 -> 47 cm from the goal, and the loop called it a stall). Such
    motion is progress when the joint attraction acts (``gain`` > 0) and the arm gets nearer
    the goal configuration by ``stall_configuration_progress`` in the window; without the
    attraction, or creeping slower, it is a stall."""
    window = 1.0
    loop = PlannerLoop(ServiceConfig(loop=LoopParams(stall_window=window)), dense_robot)
    start = np.array([0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0])
    planner = FieldPlanner(dense_robot, FieldParams(configuration_gain=gain))
    planner.set_goal(Goal(np.array([0.4, 0.1, 0.4]), orientation_control=False))
    planner.set_goal_configuration(start + 1.0)
    loop.planner = planner
    direction = np.ones(6) / np.sqrt(6.0)
    period = loop.config.loop.period
    stalled = []
    for k in range(int(2.5 * window / period)):
        t = k * period
        q = start + joint_speed * t * direction  # toward start + 1.0, every joint
        evaluation = SimpleNamespace(target_distance=0.3 + 0.01 * t, orientation_error=0.1)
        stalled.append(loop._is_stalled(t, evaluation, q))
    assert not any(stalled[: int(0.9 * window / period)])  # the window is not full yet
    assert any(stalled) == stalls


def test_the_stall_window_starts_again_when_the_pregrasp_is_reached(dense_robot):
    """Reaching the pre-grasp moves the attracting target 20 cm on, to the goal: the grasp
    point's distance to its target jumps up. Compared across that switch, an approach still
    closing in on the goal looked like no progress one stall window later, and a shelf-slot
    goal took a 20 s escape 5 cm from the goal while it was approaching at 5 cm/s. With a
    short stall window (0.5 s: far less than the 20 cm from the pre-grasp take), the free-space
    approach reports no local minimum and converges."""
    config = ServiceConfig(loop=LoopParams(stall_window=0.5))
    bench = Bench(dense_robot, config)
    bench.run(0.1)
    bench.loop.on_goal(FREE_GOAL, bench.t)
    output = bench.run(20.0, until=lambda o: o.state == "converged")
    phases = {o.status.phase for _, o in bench.outputs}
    assert {"pregrasp", "grasp"} <= phases  # the switch happened on the way
    messages = [o.message for _, o in bench.outputs]
    assert not [m for m in messages if "local minimum" in m], output.message
    assert output.state == "converged", output.message
