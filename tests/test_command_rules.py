"""The robot sides' one rule set (``robot_bridge/command_rules.py``), against its definition."""

from __future__ import annotations

import numpy as np
import pytest

from aapf_service.errors import ConfigError
from aapf_service.protocol import JointCommand
from robot_bridge.command_rules import FollowedCommand, JumpRule, speed_limits
from robot_bridge.node import NodeParams

START = np.array([0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0])
SPEED = np.array([1.0, 1.0, 1.5, 2.0, 2.0, 3.0])


def command(seq: int, target: np.ndarray, stamp: float, **changes) -> JointCommand:
    return JointCommand(stamp, seq, seq, tuple(target), (0.0,) * 6, (0.0,) * 6, **changes)


def test_a_step_is_a_jump_exactly_where_the_speed_limit_times_the_margin_ends(rng):
    """Seeded random steps and stamp gaps: a step is refused iff some joint moves further
    than its limit x the gap (at least one robot period) x the margin; the reason names the
    first such joint."""
    rule = JumpRule(tuple(SPEED), 1.5, 0.008)
    refused = followed = 0
    for k in range(400):
        gap = float(rng.choice([0.0, 0.001, 0.008, 0.016, 0.05]))
        elapsed = max(gap, 0.008)
        allowed = SPEED * elapsed * 1.5
        step = rng.uniform(-1.3, 1.3, 6) * allowed
        previous = FollowedCommand(k, START, 10.0)
        problem = rule.problem(
            command(k + 1, START + step, 10.0 + gap), START + step, previous, START
        )
        over = np.flatnonzero(np.abs(step) > allowed)
        if over.size:
            refused += 1
            assert problem.startswith(f"the command jumps joint {over[0]} by"), problem
        else:
            followed += 1
            assert problem == ""
    assert refused > 50 and followed > 50  # both sides of the limit were reached


def test_a_resynchronised_command_is_measured_from_the_arm_over_one_planner_period():
    """``resync``: the planner re-seeded from the measured state, so the step counts from the
    measured positions, over its period (at least the robot's), whatever the previous
    command was."""
    rule = JumpRule((1.0,) * 6, 1.0, 0.002)
    behind = START - 0.06  # the arm 0.06 rad behind the last command on every joint
    previous = FollowedCommand(1, START, 5.0)
    near_arm = behind + 0.0079
    assert (
        rule.problem(
            command(2, near_arm, 5.008, resync=True, period=0.008), near_arm, previous, behind
        )
        == ""
    )
    assert "jumps joint 0" in rule.problem(
        command(2, near_arm, 5.008, period=0.008), near_arm, previous, behind
    )  # unmarked: 0.052 rad from the last command in 8 ms
    assert "jumps joint 0" in rule.problem(
        command(2, behind + 0.003, 5.008, resync=True, period=0.001),
        behind + 0.003,
        previous,
        behind,
    )  # 3 mm in max(1 ms, 2 ms) at 1 rad/s
    # without any previous command, a resync command is still checked from the arm
    assert "jumps" in rule.problem(command(2, START, 5.0, resync=True), START, None, behind)


def test_the_previous_command_itself_and_the_first_command_never_jump():
    rule = JumpRule()
    far = START + 1.0
    assert rule.problem(command(7, far, 1.0), far, FollowedCommand(7, START, 1.0), START) == ""
    assert rule.problem(command(7, far, 1.0), far, None, START) == ""


def test_rule_parameters_and_speed_limits_out_of_range_are_config_errors():
    with pytest.raises(ConfigError, match="max_velocity"):
        JumpRule((1.0,) * 5)
    with pytest.raises(ConfigError, match="max_velocity"):
        JumpRule((1.0,) * 5 + (0.0,))
    with pytest.raises(ConfigError, match="jump_margin"):
        JumpRule(margin=0.9)
    with pytest.raises(ConfigError, match="period"):
        JumpRule(robot_period=0.0)
    with pytest.raises(ConfigError, match="max_velocity"):  # the sim's node checks them so
        NodeParams(max_velocity=(1.0,) * 5)
    with pytest.raises(ConfigError, match="jump_margin"):
        NodeParams(jump_margin=0.5)
    assert speed_limits([2.0]) == (2.0,) * 6
    assert speed_limits([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    with pytest.raises(ConfigError, match="max-velocity"):
        speed_limits([1.0, 2.0])
