"""The planner service's parameters: frozen dataclasses, defaults <- TOML file <- command line.

A TOML file has one table per section (``[loop]``, ``[limits]``, ``[model]``, ``[fields]``,
``[method]``, ``[step]``, ``[clearance]``, ``[culling]``, ``[zenoh]``) whose keys are the fields
of the matching dataclass; unknown sections or keys are errors. Command-line overrides use the
same dotted names (``--set loop.rate=500``). ``step.period`` is always the loop's period.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from aapf_service.clearance import ClearanceParams
from aapf_service.culling import CullParams
from aapf_service.errors import ConfigError
from aapf_service.escape import EscapeParams
from aapf_service.joint_paths import PathParams
from aapf_service.kinematics import ModelParams
from aapf_service.method import PROJECT_METHOD, FieldParams, MethodParams, StepParams
from aapf_service.session import ZenohOptions
from aapf_service.smoothing import MotionLimits


@dataclass(frozen=True)
class LoopParams:
    """The fixed-rate loop and its safety timeouts.

    Attributes:
        rate: Loop rate [Hz], 1 to 1000 (125: a CB3 controller's rate).
        status_rate: Status messages per second besides those sent on every state change [Hz].
        state_timeout: No joint state for this long: smooth stop, ``halted`` [s].
        fault_timeout: No joint state for this long: ``fault``, the goal is dropped [s].
        resync_threshold: Re-seed the smoother from the measured state when the measured
            position is further than this on some joint [rad] from every position commanded
            over the last ``RESYNC_WINDOW`` (a robot that follows the path late is following).
        stall_window: No progress over this long while not converged: ``stalled`` [s] (the
            window starts again when the target moves on from the pre-grasp to the goal).
        stall_position_progress: Progress means the grasp point got this much closer to its
            target [m] ...
        stall_orientation_progress: ... or its orientation error shrank this much [rad] ...
        stall_configuration_progress: ... or, while the joint attraction pulls the arm to the
            goal configuration (the escape's second approach), the joint-space distance to it
            shrank this much [rad]: the arm folding over to the goal's branch can carry the
            grasp point away from the goal for seconds while it descends that attraction.
        position_tolerance: Default goal tolerance [m].
        orientation_tolerance: Default goal tolerance [rad].
        required_sources: Perception sources that must be fresh for the arm to move.
        goal_reach_margin: A goal farther than the arm's sampled reach times this is rejected.
        plan_from: ``"command"``: the fields run on the last commanded state, so the motion is
            the same whatever the timing of the measurements (the measured state seeds the
            motion, and re-seeds it when the two diverge by ``resync_threshold``);
            ``"measured"``: on the newest measured state.
        trigger: ``"state"``: a tick runs as soon as a joint state arrives (phase-locked to the
            robot's clock, states faster than ``rate`` are decimated), and after one period
            without any (the watchdog: the loop still ticks, and halts on a stale stream);
            ``"clock"``: on absolute deadlines of the loop's own clock.
        answer: With ``trigger = "state"``: ``"prepared"``: a joint state is answered at once
            with the command the previous tick prepared, if the state confirms it (the robot
            is on the commanded path: the check ``resync_threshold`` makes; else the answer is
            computed from the state), and the tick then prepares the next one; the command
            reaches the robot within the answer's time instead of a whole tick's, and the
            obstacles and goals a command was computed with are one period older.
            ``"computed"``: every answer is computed by a tick after the state arrives.
            ``"prepared"`` needs ``plan_from = "command"`` (with ``"measured"`` the fields
            would run on the state before the one answered). Ignored with ``"clock"``.
    """

    rate: float = 125.0
    status_rate: float = 25.0
    state_timeout: float = 0.1
    fault_timeout: float = 2.0
    resync_threshold: float = 0.05
    stall_window: float = 3.0
    stall_position_progress: float = 0.005
    stall_orientation_progress: float = 0.02
    stall_configuration_progress: float = 0.05
    position_tolerance: float = 0.01
    orientation_tolerance: float = 0.05
    required_sources: tuple[str, ...] = ()
    goal_reach_margin: float = 1.02
    plan_from: Literal["command", "measured"] = "command"
    trigger: Literal["state", "clock"] = "state"
    answer: Literal["prepared", "computed"] = "prepared"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 1.0 <= self.rate <= 1000.0):
            raise ConfigError("loop.rate", self.rate, "a rate in [1, 1000] Hz")
        if not (math.isfinite(self.status_rate) and 20.0 <= self.status_rate <= self.rate):
            raise ConfigError("loop.status_rate", self.status_rate, "a rate in [20, loop.rate] Hz")
        for name in (
            "state_timeout",
            "fault_timeout",
            "resync_threshold",
            "stall_window",
            "stall_position_progress",
            "stall_orientation_progress",
            "stall_configuration_progress",
            "position_tolerance",
            "orientation_tolerance",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"loop.{name}", value, "a finite value > 0")
        if self.fault_timeout <= self.state_timeout:
            raise ConfigError("loop.fault_timeout", self.fault_timeout, "> loop.state_timeout")
        if not (1.0 <= self.goal_reach_margin <= 1.5):
            raise ConfigError("loop.goal_reach_margin", self.goal_reach_margin, "[1, 1.5]")
        if self.trigger not in ("state", "clock"):
            raise ConfigError("loop.trigger", self.trigger, '"state" or "clock"')
        if self.plan_from not in ("command", "measured"):
            raise ConfigError("loop.plan_from", self.plan_from, '"command" or "measured"')
        if self.answer not in ("prepared", "computed"):
            raise ConfigError("loop.answer", self.answer, '"prepared" or "computed"')
        if self.answer == "prepared" and self.plan_from != "command":
            raise ConfigError(
                "loop.answer",
                self.answer,
                '"computed" with loop.plan_from = "measured" (a prepared command was planned '
                "from the state before the one it answers)",
            )

    @property
    def prepares(self) -> bool:
        """Whether the service answers joint states with prepared commands."""
        return self.trigger == "state" and self.answer == "prepared"

    @property
    def period(self) -> float:
        """Loop period [s]."""
        return 1.0 / self.rate


@dataclass(frozen=True)
class ServiceConfig:
    """Everything the planner service runs with."""

    loop: LoopParams = field(default_factory=LoopParams)
    limits: MotionLimits = field(default_factory=MotionLimits)
    model: ModelParams = field(default_factory=ModelParams)
    fields: FieldParams = field(default_factory=FieldParams)
    method: MethodParams = PROJECT_METHOD
    step: StepParams = field(default_factory=StepParams)
    clearance: ClearanceParams = field(default_factory=ClearanceParams)
    culling: CullParams = field(default_factory=CullParams)
    escape: EscapeParams = field(default_factory=EscapeParams)
    paths: PathParams = field(default_factory=PathParams)
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)

    def __post_init__(self) -> None:
        if self.step.period != self.loop.period:
            object.__setattr__(self, "step", replace(self.step, period=self.loop.period))

    def as_dict(self) -> dict[str, Any]:
        """All parameters as plain data (the ``{ns}/config`` reply)."""
        return dataclasses.asdict(self)


SECTIONS: tuple[str, ...] = tuple(f.name for f in fields(ServiceConfig))


def _section_types() -> dict[str, type]:
    hints = typing.get_type_hints(ServiceConfig)
    return {name: hints[name] for name in SECTIONS}


def _coerce(section: str, name: str, hint: Any, value: Any) -> Any:
    """Convert a TOML or command-line value to the annotated type of a field."""
    where = f"{section}.{name}"
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        empty = value is None or (isinstance(value, str) and value.lower() in ("", "none"))
        if empty and type(None) in args:
            return None
        return _coerce(section, name, options[0], value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(where, value, " or ".join(repr(a) for a in args))
        return value
    if origin is tuple:
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, list | tuple):
            raise ConfigError(where, value, "a list")
        item_type = args[0] if args else str
        items = [i.strip() if isinstance(i, str) else i for i in items if i != ""]
        return tuple(_coerce(section, name, item_type, i) for i in items)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(where, value, "true or false")
    if hint is int:
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(where, value, "an integer") from None
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(where, value, "a number")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(where, value, "a number") from None
    if hint is str:
        return str(value)
    raise ConfigError(where, value, f"a value of type {hint}")


def build_section(section: str, cls: type, values: Mapping[str, Any], base: Any) -> Any:
    """``base`` (a frozen dataclass of type ``cls``) with ``values`` (TOML or command-line
    values, converted to the fields' types), checked by its ``__post_init__``."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}", values[unknown[0]], f"one of {sorted(known)}")
    converted = {k: _coerce(section, k, hints[k], v) for k, v in values.items()}
    return replace(base, **converted)


def read_layers(
    path: str | Path | None, overrides: Iterable[str], sections: Iterable[str]
) -> list[dict[str, dict[str, Any]]]:
    """The TOML file at ``path`` (if any) and the ``section.key=value`` ``overrides``, as two
    layers of ``{section: {key: value}}`` to apply in that order; only ``sections`` are
    allowed, each a table."""
    known = sorted(sections)
    layers: list[dict[str, dict[str, Any]]] = []
    if path:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError("--config", str(path), "an existing TOML file") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError("--config", str(path), f"valid TOML ({error})") from None
        for section, table in data.items():
            if section not in known:
                raise ConfigError(section, table, f"a section among {known}")
            if not isinstance(table, dict):
                raise ConfigError(section, table, "a table")
        layers.append(data)
    command_line: dict[str, dict[str, Any]] = {}
    for item in overrides:
        name, sep, value = item.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot or section not in known:
            raise ConfigError("--set", item, f"section.key=value, a section among {known}")
        command_line.setdefault(section, {})[key.strip()] = value.strip()
    layers.append(command_line)
    return layers


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: ServiceConfig | None = None,
) -> ServiceConfig:
    """Defaults, then the TOML file at ``path``, then ``section.key=value`` overrides."""
    config = base if base is not None else ServiceConfig()
    layers = read_layers(path, overrides, SECTIONS)
    types_by_section = _section_types()
    for layer in layers:
        for section, values in layer.items():
            if section == "step" and "period" in values:
                # The step rule's period is the loop's: one setting, not two that disagree.
                raise ConfigError("step.period", values["period"], "unset: set loop.rate")
            current = getattr(config, section)
            updated = build_section(section, types_by_section[section], values, current)
            config = replace(config, **{section: updated})
    return config
