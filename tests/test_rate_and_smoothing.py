"""The fixed-rate scheduler (fake clock) and the Ruckig smoother's limits (property-based)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from aapf_service.errors import ConfigError, PlannerError
from aapf_service.rate import Rate
from aapf_service.smoothing import MotionLimits, MotionSmoother, StopPlanner


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, duration: float) -> None:
        assert duration >= 0.0
        self.sleeps.append(duration)
        self.now += duration


def test_deadlines_are_absolute():
    fake = FakeClock()
    rate = Rate(0.01, fake.clock, fake.sleep)
    starts = []
    for work in (0.002, 0.007, 0.001, 0.009):
        starts.append(fake.now)
        fake.now += work
        assert rate.sleep() == pytest.approx(0.01 - work)
    assert np.allclose(np.diff(starts), 0.01)
    assert rate.overruns == 0


def test_overrun_skips_missed_ticks_without_catch_up_burst():
    fake = FakeClock()
    rate = Rate(0.01, fake.clock, fake.sleep)
    starts = []
    for work in (0.002, 0.035, 0.002, 0.002, 0.002):
        starts.append(fake.now - 100.0)
        fake.now += work
        rate.sleep()
    assert starts == pytest.approx([0.0, 0.01, 0.05, 0.06, 0.07])
    assert rate.overruns == 1 and rate.skipped == 3
    summary = rate.summary()
    assert summary.compute_max == pytest.approx(0.035)
    assert summary.slack_min == pytest.approx(-0.025)
    assert summary.overruns == 1


def test_invalid_period():
    with pytest.raises(ConfigError):
        Rate(0.0)


LIMITS = MotionLimits()
LOWER, UPPER = -np.full(6, 6.28), np.full(6, 6.28)


def check_limits(states, period, limits=LIMITS):
    positions = np.array([s.position for s in states])
    velocities = np.array([s.velocity for s in states])
    accelerations = np.array([s.acceleration for s in states])
    assert np.all(np.abs(velocities) <= np.array(limits.max_velocity) + 1e-9)
    assert np.all(np.abs(accelerations) <= np.array(limits.max_acceleration) + 1e-9)
    jerk = np.diff(accelerations, axis=0) / period
    assert np.all(np.abs(jerk) <= np.array(limits.max_jerk) * (1 + 1e-6) + 1e-6)
    # The position is the integral of the velocity (trapezoid, to the step's accuracy).
    increments = np.diff(positions, axis=0) / period
    assert np.allclose(increments, (velocities[1:] + velocities[:-1]) / 2, atol=2e-3)


@given(
    targets=st.lists(
        st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6), min_size=1, max_size=8
    ),
    hold=st.integers(1, 60),
)
def test_commands_stay_within_velocity_acceleration_jerk(targets, hold):
    smoother = MotionSmoother(LIMITS, 0.008, LOWER, UPPER)
    smoother.reset(np.zeros(6))
    states = [smoother.state()]
    for target in targets:
        states += [smoother.track(np.array(target)) for _ in range(hold)]
    states += [smoother.stop() for _ in range(200)]
    check_limits(states, 0.008)
    assert np.allclose(states[-1].velocity, 0.0) and np.allclose(states[-1].acceleration, 0.0)


@given(
    direction=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).filter(
        lambda v: max(abs(x) for x in v) > 0.05
    ),
    speed=st.floats(0.01, 1.0),
)
def test_from_rest_the_motion_and_its_stop_stay_on_the_commanded_direction(direction, speed):
    """Phase synchronisation: from rest every joint follows the same profile scaled, so the
    commanded positions lie on the line of the target velocity (the clearance layer's
    direction is the one the arm moves along), and so does the stop from the steady motion.
    (A stop from the middle of a ramp may not be phase-synchronisable; the shield checks
    every stop whatever its shape.)"""
    target = np.array(direction) / max(abs(x) for x in direction) * speed
    unit = target / np.linalg.norm(target)

    def off_line(position: np.ndarray) -> float:
        return float(np.max(np.abs(position - np.dot(position, unit) * unit)))

    smoother = MotionSmoother(LIMITS, 0.008, LOWER, UPPER)
    smoother.reset(np.zeros(6))
    for _ in range(150):  # to the target velocity (at most 0.63 s at these limits)
        state = smoother.track(target)
        assert off_line(state.position) < 1e-9
        assert np.dot(state.position, unit) >= 0.0
    assert np.allclose(state.velocity, target) and np.allclose(state.acceleration, 0.0)
    stop = StopPlanner(LIMITS).plan(state)
    for t in np.linspace(0.0, stop.duration, 9):
        assert off_line(np.array(stop.at_time(float(t))[0])) < 1e-9


def test_joint_limits_are_never_crossed():
    lower, upper = -np.full(6, 1.0), np.full(6, 1.0)
    smoother = MotionSmoother(LIMITS, 0.008, lower, upper)
    smoother.reset(np.full(6, 0.5), np.full(6, 0.9))
    states = [smoother.track(np.full(6, 5.0)) for _ in range(500)]
    peak = max(float(np.max(s.position)) for s in states)
    assert peak <= 1.0 - LIMITS.position_margin + 1e-9
    check_limits(states, 0.008)
    states = [smoother.track(np.full(6, -5.0)) for _ in range(800)]
    assert min(float(np.min(s.position)) for s in states) >= -1.0 + LIMITS.position_margin - 1e-9


def test_reset_clips_measured_velocity_and_requires_seed():
    smoother = MotionSmoother(LIMITS, 0.008, LOWER, UPPER)
    with pytest.raises(PlannerError, match="not seeded"):
        smoother.track(np.zeros(6))
    smoother.reset(np.zeros(6), np.full(6, 10.0))
    assert np.allclose(smoother.state().velocity, LIMITS.max_velocity)
    check_limits([smoother.state()] + [smoother.stop() for _ in range(100)], 0.008)


def test_invalid_limits_name_the_field():
    with pytest.raises(ConfigError, match=r"limits\.max_jerk"):
        MotionLimits(max_jerk=(1.0,) * 5)
    with pytest.raises(ConfigError, match=r"limits\.max_velocity"):
        MotionLimits(max_velocity=(1.0,) * 5 + (-1.0,))
