"""The perception's parameters: defaults, then a TOML file (``--config``), then
``--set section.key=value``, then the command line's own options.

Sections (each a frozen dataclass, its fields by name and unit in its documentation):
``[perception]`` (:class:`perception.process.FrameParams`: ttl, stride, max_lead...),
``[cloud]`` (:class:`perception.pipeline.CloudParams`: crop box, range, self-filter margin),
``[spheres]`` (:class:`perception.spheres.SphereParams`), ``[tracking]``
(:class:`perception.tracking.TrackParams`), ``[memory]`` (:class:`perception.memory.MemoryParams`:
what the arm hides is kept until seen free) and ``[model]`` (the robot and tool the self-filter
removes, :class:`aapf_service.kinematics.ModelParams`: it must be the planner's). Example:
``deploy/perception.toml``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

from aapf_service.config import build_section, read_layers
from aapf_service.errors import ConfigError
from aapf_service.kinematics import ModelParams
from perception.memory import MemoryParams
from perception.pipeline import CloudParams
from perception.process import FrameParams, Input
from perception.spheres import SphereParams
from perception.tracking import TrackParams

SECTIONS = ("perception", "cloud", "spheres", "tracking", "memory", "model")
NESTED = {
    "perception": ("input", "name", "cloud", "model"),
    "cloud": ("spheres", "tracking", "memory"),
}
"""Fields a section does not set: they are sections of their own (or the command line's)."""


def _apply(params: FrameParams, section: str, values: dict[str, Any]) -> FrameParams:
    for key in NESTED.get(section, ()):
        if key in values:
            raise ConfigError(f"{section}.{key}", values[key], "not set here")
    cloud = params.cloud
    if section == "perception":
        return build_section(section, FrameParams, values, params)
    if section == "cloud":
        return replace(params, cloud=build_section(section, CloudParams, values, cloud))
    if section == "spheres":
        spheres = build_section(section, SphereParams, values, cloud.spheres)
        return replace(params, cloud=replace(cloud, spheres=spheres))
    if section == "tracking":
        tracking = build_section(section, TrackParams, values, cloud.tracking)
        return replace(params, cloud=replace(cloud, tracking=tracking))
    if section == "memory":
        memory = build_section(section, MemoryParams, values, cloud.memory)
        return replace(params, cloud=replace(cloud, memory=memory))
    return replace(params, model=build_section(section, ModelParams, values, params.model))


def load_frame_params(
    input: Input, name: str, path: str | Path | None = None, overrides: Iterable[str] = ()
) -> FrameParams:
    """The parameters of a process reading ``input`` ``name``: defaults, the TOML file at
    ``path``, then the ``section.key=value`` ``overrides``."""
    layers = read_layers(path, overrides, SECTIONS)
    params = FrameParams(input=input, name=name)
    for layer in layers:
        for section, values in layer.items():
            params = _apply(params, section, values)
    return params
