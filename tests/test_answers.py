"""Answering joint states with prepared commands (``loop.answer``), against an echo robot in
simulated time: the same commands as computing each answer, sent at once; a robot off the
commanded path, or one back from a silence, answered by the tick computed from its state."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aapf_service.answers import Answers
from aapf_service.config import LoopParams, ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.errors import ConfigError
from aapf_service.loop import NO_INPUTS, PlannerLoop, TickInputs
from aapf_service.protocol import (
    GoalCancel,
    GoalRequest,
    JointCommand,
    JointState,
    ObstacleSet,
    Sphere,
)
from aapf_service.scene import load_scene

FREE_GOAL = GoalRequest("free", (0.4, 0.2, 0.3), rpy=(np.pi, 0.0, 0.0))


class EchoRun:
    """An :class:`Answers` ticked in simulated time: each state is the last command sent,
    plus ``offset`` [rad]; the robot can fall silent."""

    def __init__(self, robot, prepares: bool, scene: str | None = None) -> None:
        config = ServiceConfig()
        self.loop = PlannerLoop(config, robot)
        self.answers = Answers(self.loop, prepares)
        self.period = config.loop.period
        self.t = 0.0
        self.seq = 0
        self.sent: list[JointCommand] = []
        self.answered: list[tuple[int, int]] = []
        """(state seq, how many commands its cycle sent) of each cycle with a state."""
        self.offset = np.zeros(6)
        self.alive = True
        self.follows_silently = True
        """While not reporting, the robot still follows the commands (else it stays put)."""
        start = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
        if scene is not None:
            loaded = load_scene(scene)
            start = loaded.scene.start
            spheres = tuple(
                Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive)
                for o in loaded.obstacles
            )
            self.loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
        self.q = np.array(start, dtype=float)

    def cycle(self, goals=()) -> None:
        inputs = NO_INPUTS
        before = len(self.sent)
        if self.alive:
            self.seq += 1
            state = JointState(self.t, self.seq, tuple(self.q + self.offset), (0.0,) * 6)
            inputs = TickInputs(state, goals=tuple(goals))
        elif goals:
            inputs = TickInputs(goals=tuple(goals))
        self.answers.cycle(inputs, self.t, self.sent.append)
        if self.alive:
            self.answered.append((self.seq, len(self.sent) - before))
        if self.sent and (self.alive or self.follows_silently):
            self.q = np.array(self.sent[-1].position)
        self.t += self.period

    def late(self, periods: int) -> None:
        """The next state comes ``periods`` late (the robot's host paused it)."""
        self.t += periods * self.period

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.period)):
            self.cycle()

    def positions(self) -> np.ndarray:
        return np.array([c.position for c in self.sent])


def assert_unbroken(run: EchoRun) -> None:
    """Every command sent is within the velocity limit of the one before over the time between
    their stamps (at least a period: the UR bridge's jump check), unless it re-seeds the
    motion."""
    velocity = np.array(run.loop.config.limits.max_velocity)
    positions = run.positions()
    for k in range(1, len(positions)):
        if not run.sent[k].resync:
            elapsed = max(run.sent[k].stamp - run.sent[k - 1].stamp, run.period)
            step = np.abs(positions[k] - positions[k - 1])
            assert np.all(step <= velocity * elapsed * (1 + 1e-6) + 1e-12), (k, step, elapsed)


@pytest.mark.parametrize("scene", [None, "printer"])
def test_prepared_answers_are_the_commands_computed_answers_would_be(dense_robot, scene):
    """Free space and the printer's window: every state answered by exactly one command, each
    labelled with the state it answers and sent at once; the same positions as computing each
    answer after its state, one period later from the goal on (the goal acts on the command
    after the one its state was answered with)."""
    runs = {}
    for prepares in (False, True):
        run = EchoRun(dense_robot, prepares, scene)
        run.run(0.1)
        run.cycle(goals=(goal_of(scene, dense_robot) if scene else FREE_GOAL,))
        run.run(10.0)
        runs[prepares] = run
    computed, prepared = runs[False], runs[True]
    assert computed.answers.released == 0
    assert prepared.answers.computed == 1 and prepared.answers.released == len(prepared.sent) - 1
    assert all(count == 1 for _, count in prepared.answered)
    goal_cycle = round(0.1 / prepared.period)
    moved = np.max(np.abs(prepared.positions()[-1] - prepared.positions()[0]))
    assert moved > 0.3  # the arm went somewhere: the comparison covers a motion
    np.testing.assert_allclose(
        prepared.positions()[:goal_cycle], computed.positions()[:goal_cycle], atol=0
    )
    np.testing.assert_allclose(
        prepared.positions()[goal_cycle + 1 :],
        computed.positions()[goal_cycle:-1],
        rtol=0,
        atol=1e-9,
    )
    assert [c.state_seq for c in prepared.sent] == [seq for seq, _ in prepared.answered]
    assert [c.stamp for c in prepared.sent] == pytest.approx(  # prompt states: their times
        [k * prepared.period for k in range(len(prepared.sent))]
    )
    assert prepared.loop.state == computed.loop.state == "converged"
    assert_unbroken(prepared)


def test_goals_and_cancels_under_way_never_break_the_command_stream(dense_robot):
    """A new goal while the arm moves fast, then a cancel: the answers stay prepared ones and
    every command is one step from the one before."""
    run = EchoRun(dense_robot, prepares=True)
    run.run(0.1)
    run.cycle(goals=(FREE_GOAL,))
    run.run(1.0)
    assert np.max(np.abs(run.sent[-1].velocity)) > 0.3  # under way
    other = GoalRequest("other", (0.3, -0.3, 0.4), rpy=(np.pi, 0.0, 0.0))
    run.cycle(goals=(other,))
    run.run(0.5)
    assert run.loop.goal is not None and run.loop.goal.id == "other"
    run.cycle(goals=(GoalCancel("other"),))
    run.run(1.5)
    assert run.loop.state == "idle"
    assert np.max(np.abs(run.sent[-1].velocity)) < 1e-9
    assert run.answers.computed == 1
    assert_unbroken(run)


def test_a_late_state_never_makes_the_next_answer_a_step_of_several_periods(dense_robot):
    """States coming two and five periods late, at full speed: the tick after a late state
    advances by the periods that passed, and its command, sent a period later right after
    the one before, is stamped for when it is the reference (its tick's time plus a period),
    so it is within the velocity limit over the time between the stamps (stamped when sent,
    it was a step of several periods in one)."""
    run = EchoRun(dense_robot, prepares=True)
    run.run(0.1)
    run.cycle(goals=(FREE_GOAL,))
    run.run(1.0)
    assert np.max(np.abs(run.sent[-1].velocity)) > 0.3  # under way
    for lateness in (2, 5, 1, 3):
        run.late(lateness)
        run.run(5 * run.period)
    assert run.answers.computed == 1
    assert_unbroken(run)


def test_a_state_off_the_commanded_path_is_answered_by_the_tick_computed_from_it(dense_robot):
    """The robot reports itself 0.1 rad off (more than ``loop.resync_threshold``): the prepared
    command is not sent; the answer is the tick's, re-seeded where the robot is, and the next
    states are answered with prepared commands again."""
    run = EchoRun(dense_robot, prepares=True)
    run.run(0.1)
    run.cycle(goals=(FREE_GOAL,))
    run.run(0.5)
    released, computed = run.answers.released, run.answers.computed
    run.offset[1] = 0.1
    run.cycle()
    assert run.answers.computed == computed + 1 and run.answers.released == released
    answer = run.sent[-1]
    assert answer.resync and answer.state_seq == run.seq
    # re-seeded at the measured position (the previous command + 0.1 rad on the shoulder):
    # the answer is one step from there, not on the old path
    assert abs(answer.position[1] - (run.sent[-2].position[1] + 0.1)) < 0.02
    run.offset[:] = 0.0  # the robot is where the re-seeded commands go
    run.run(0.2)
    assert run.answers.released == released + round(0.2 / run.period)
    assert run.answers.computed == computed + 1
    assert_unbroken(run)


@pytest.mark.parametrize("followed", [True, False], ids=["only-silent", "stopped-short"])
def test_after_a_silence_the_answer_resumes_as_a_computed_one_would(dense_robot, followed):
    """Ticks without a state release the prepared command (restamped, the last state's seq).
    Back after a stale stream (``loop.state_timeout``): a robot that only stopped reporting
    (it followed the commands) is answered with the prepared command, the stream unbroken; one
    that stopped short, off the commands, by the tick that re-seeds from where it is."""
    run = EchoRun(dense_robot, prepares=True)
    run.run(0.1)
    run.cycle(goals=(FREE_GOAL,))
    run.run(0.8)
    run.alive, run.follows_silently = False, followed
    last_seq = run.seq
    for _ in range(3):
        run.cycle()
        assert run.sent[-1].state_seq == last_seq
        assert run.sent[-1].stamp == pytest.approx(run.t - run.period)
    run.run(0.3)  # longer than the state timeout: halted
    assert run.loop.state == "halted"
    computed = run.answers.computed
    run.alive = True
    run.cycle()
    assert run.sent[-1].state_seq == run.seq
    assert run.answers.computed == computed + (0 if followed else 1)
    assert run.sent[-1].resync == (not followed)
    run.run(0.3)
    assert run.loop.state == "moving"
    assert run.answers.computed == computed + (0 if followed else 1)
    assert_unbroken(run)


def test_the_prepared_command_is_taken_once_for_the_stop_that_follows_it(dense_robot):
    run = EchoRun(dense_robot, prepares=True)
    run.run(0.1)
    prepared = run.answers.prepared
    assert prepared is not None
    taken = run.answers.take_prepared()
    assert taken == replace(prepared, stamp=prepared.stamp + run.period)
    assert run.answers.take_prepared() is None and run.answers.prepared is None


def test_prepared_answers_need_the_fields_on_the_commanded_state():
    with pytest.raises(ConfigError, match=r"loop\.answer"):
        LoopParams(plan_from="measured")
    assert not LoopParams(plan_from="measured", answer="computed").prepares
    assert not LoopParams(trigger="clock").prepares
    assert LoopParams().prepares
    with pytest.raises(ConfigError, match=r"loop\.answer"):
        LoopParams(answer="soon")  # type: ignore[arg-type]
