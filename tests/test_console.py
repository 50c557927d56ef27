"""The live status line: in place on a terminal, plain lines at a bounded rate in a log."""

from __future__ import annotations

import io

from aapf_service.console import LiveLine
from aapf_service.demo import summary_lines


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_in_a_log_one_plain_line_a_second_and_every_change_of_state():
    stream, clock = io.StringIO(), Clock()
    live = LiveLine(stream, interval=1.0, clock=clock, terminal=False)
    for k in range(300):  # 3 s of statuses at 100 Hz
        clock.now = k * 0.01
        state = "moving" if k < 150 else "converged"
        live.show(f"{state} {k}", state)
    live.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert lines == ["moving 0", "moving 100", "converged 150", "converged 250", "converged 299"]


def test_on_a_terminal_the_line_is_redrawn_in_place_and_ended_once():
    stream = io.StringIO()
    live = LiveLine(stream, terminal=True)
    for k in range(5):
        live.show(f"moving {k}", "moving")
    live.close()
    text = stream.getvalue()
    assert text.count("\r") == 5 and text.count("\n") == 1
    assert text.rstrip().endswith("moving 4")


def test_a_stream_that_is_not_a_terminal_is_treated_as_a_log():
    assert not LiveLine(io.StringIO()).terminal


def test_the_demo_summary_is_rounded_and_says_its_units():
    summary = {
        "reached": True,
        "time_to_goal": 5.802,
        "final_state": "converged",
        "final_position_error": 0.003703474469662332,
        "final_orientation_error": 2.879277840265971e-05,
        "min_clearance_planner": 0.0193272270976864,
        "min_distance_sim": 0.047309804467594946,
        "contact_steps": 0,
        "max_joint_velocity": [0.214, 0.5328, 1.0505, 0.8737, 0.238, 0.0145],
        "joint_velocity_limit": [1.0] * 6,
        "overruns": 86,
        "rejected": 0,
    }
    lines = summary_lines(summary)
    assert lines[0] == "goal reached: yes, after 5.80 s (final state converged)"
    assert lines[1] == "final error: 3.7 mm, 0.03 mrad"
    assert lines[2] == "least clearance: 1.9 cm (planner's model), 4.7 cm (sim's meshes)"
    assert "0.21 0.53 1.05 0.87 0.24 0.01 rad/s (limits 1.00" in lines[4]
    missed = summary_lines({**summary, "reached": False, "time_to_goal": None})
    assert missed[0].startswith("goal reached: no")
