"""A run's figures, from the demo's own subscriptions or from any recording (``aapf-plot``).

Both build the same :class:`RunSeries` and draw it with :func:`write_plots`, so a recording of
the demo plots as the demo did. Times are the messages' own ``stamp`` fields relative to the
first status shown [s]: the planner's and the robot side's clocks, which are the same clock
when they run on one machine (``time.monotonic``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aapf_service import JOINT_NAMES
from aapf_service.protocol import Keys, ProtocolError, decode_joint_state, decode_status
from aapf_service.recording.mcap_file import RecordedMessage

ERRORS_AND_FORCES = "errors_and_forces.png"
JOINTS = "joint_angles.png"


@dataclass(frozen=True)
class RunSeries:
    """What the figures show.

    Attributes:
        status: The planner's status messages, in order (decoded maps).
        joint_stamp: The measured joint states' stamps [s], shape (n,).
        joint_position: Their positions [rad], shape (n, 6).
        joint_velocity: Their velocities [rad/s], shape (n, 6).
    """

    status: tuple[dict[str, Any], ...]
    joint_stamp: np.ndarray
    joint_position: np.ndarray
    joint_velocity: np.ndarray

    @classmethod
    def from_messages(cls, messages: Iterable[RecordedMessage], keys: Keys) -> RunSeries:
        """The statuses and joint states among ``messages`` (invalid ones left out)."""
        status = []
        stamps, positions, velocities = [], [], []
        for message in messages:
            try:
                if message.key == keys.status:
                    status.append(decode_status(message.key, message.payload))
                elif message.key == keys.joint_states:
                    state = decode_joint_state(message.key, message.payload)
                    stamps.append(state.stamp)
                    positions.append(state.position)
                    velocities.append(state.velocity)
            except ProtocolError:
                continue
        return cls.of(status, stamps, positions, velocities)

    @classmethod
    def of(
        cls,
        status: Iterable[dict[str, Any]],
        joint_stamp: Iterable[float],
        joint_position: Iterable[Iterable[float]],
        joint_velocity: Iterable[Iterable[float]],
    ) -> RunSeries:
        return cls(
            tuple(status),
            np.array(list(joint_stamp), dtype=float).reshape(-1),
            np.array([list(q) for q in joint_position], dtype=float).reshape(-1, 6),
            np.array([list(v) for v in joint_velocity], dtype=float).reshape(-1, 6),
        )

    def between(self, first: float, last: float) -> RunSeries:
        """The part stamped from ``first`` to ``last`` [s], both included."""
        keep = (self.joint_stamp >= first) & (self.joint_stamp <= last)
        return RunSeries(
            tuple(s for s in self.status if first <= float(s["stamp"]) <= last),
            self.joint_stamp[keep],
            self.joint_position[keep],
            self.joint_velocity[keep],
        )

    @property
    def origin(self) -> float:
        """Time zero of the figures: the first status's stamp [s]."""
        if self.status:
            return float(self.status[0]["stamp"])
        return float(self.joint_stamp[0]) if self.joint_stamp.size else 0.0

    def status_time(self) -> np.ndarray:
        """The statuses' times from :attr:`origin` [s]."""
        return np.array([float(s["stamp"]) for s in self.status]) - self.origin

    def column(self, name: str) -> np.ndarray:
        """One numeric status field over the run (NaN where a status lacks it)."""
        values = []
        for s in self.status:
            value = s.get(name)
            values.append(float(value) if isinstance(value, int | float) else math.nan)
        return np.array(values, dtype=float)


def write_plots(series: RunSeries, out: Path, title: str) -> list[Path]:
    """Errors, forces and clearance, and joint angles and speeds, against time (PNG files in
    ``out``); the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    if series.status:
        times = series.status_time()
        figure, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
        axes[0].plot(times, series.column("position_error"))
        axes[0].axhline(0.01, color="grey", linestyle=":", label="tolerance")
        axes[0].set_ylabel("grasp point to goal [m]")
        axes[0].set_yscale("log")
        axes[0].legend()
        axes[1].plot(times, series.column("orientation_error"))
        axes[1].axhline(0.05, color="grey", linestyle=":", label="tolerance")
        axes[1].set_ylabel("orientation error [rad]")
        axes[1].set_yscale("log")
        axes[2].plot(times, series.column("attractive_force"), label="attractive")
        axes[2].plot(times, series.column("repulsive_force"), label="repulsive")
        axes[2].set_ylabel("force [N]")
        axes[2].legend()
        axes[3].plot(times, series.column("min_clearance"), label="to the obstacles")
        axes[3].plot(times, series.column("self_clearance"), label="to the arm itself")
        axes[3].set_ylabel("least clearance [m]")
        axes[3].set_xlabel("time [s]")
        axes[3].legend()
        for a in axes:
            a.grid(True, alpha=0.3)
        figure.suptitle(title)
        figure.tight_layout()
        path = out / ERRORS_AND_FORCES
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)
    if series.joint_stamp.size:
        times = series.joint_stamp - series.origin
        figure, axes = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
        for index, name in enumerate(JOINT_NAMES):
            axes[0].plot(times, series.joint_position[:, index], label=name)
            axes[1].plot(times, series.joint_velocity[:, index], label=name)
        axes[0].set_ylabel("measured joint angle [rad]")
        axes[1].set_ylabel("measured joint speed [rad/s]")
        axes[1].set_xlabel("time [s]")
        axes[0].legend(fontsize=8)
        for a in axes:
            a.grid(True, alpha=0.3)
        figure.suptitle(title)
        figure.tight_layout()
        path = out / JOINTS
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)
    return written
