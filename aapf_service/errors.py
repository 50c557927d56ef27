"""The project's exceptions: one base, specific subclasses that carry what was wrong."""

from __future__ import annotations


class AapfError(Exception):
    """Base of every error raised on purpose by this project."""


class ConfigError(AapfError):
    """A parameter has an invalid value.

    Attributes:
        name: Dotted name of the parameter.
        value: The value that was given.
        valid: Description of what would have been accepted.
    """

    def __init__(self, name: str, value: object, valid: str) -> None:
        super().__init__(f"invalid {name} = {value!r}: expected {valid}")
        self.name = name
        self.value = value
        self.valid = valid


class ModelError(AapfError):
    """The robot model cannot be loaded or lacks a frame or joint the project needs.

    Attributes:
        what: The missing or invalid item (file path, frame or joint name).
    """

    def __init__(self, what: str, detail: str) -> None:
        super().__init__(f"{what}: {detail}")
        self.what = what
        self.detail = detail


class GoalError(AapfError):
    """A goal cannot be accepted (malformed, unreachable).

    Attributes:
        reason: Why the goal was rejected, in words.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class PlannerError(AapfError):
    """A computation of the planner failed at run time (a solver, a trajectory).

    Attributes:
        what: The computation that failed.
        detail: What went wrong.
    """

    def __init__(self, what: str, detail: str) -> None:
        super().__init__(f"{what}: {detail}")
        self.what = what
        self.detail = detail


class RobotError(AapfError):
    """The real robot cannot be reached or driven (ur_rtde missing, connection refused).

    Attributes:
        robot: The robot's address.
        detail: What went wrong, in words.
    """

    def __init__(self, robot: str, detail: str) -> None:
        super().__init__(f"robot {robot}: {detail}")
        self.robot = robot
        self.detail = detail


class RecordingError(AapfError):
    """A recording cannot be written, read or replayed.

    Attributes:
        path: The recording's file.
        detail: What went wrong, in words.
    """

    def __init__(self, path: str, detail: str) -> None:
        super().__init__(f"{path}: {detail}")
        self.path = path
        self.detail = detail
