"""Figures of the paper experiment, one curve per method (like the paper's Figs. 4 to 7)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from aapf_service import JOINT_NAMES
from aapf_service.experiments.paper import Trace

FIGURES = {
    "distance.png": ("position_error", "Distance of the grasp point to the goal", "distance [m]"),
    "attractive_force.png": (
        "attractive_force",
        "Attractive force on the grasp point",
        "|F_att| [N]",
    ),
    "repulsive_force.png": (
        "repulsive_force",
        "Repulsive force (root sum of squares over the control points)",
        "|F_rep| [N]",
    ),
    "orientation_error.png": (
        "orientation_error",
        "Orientation error of the grasp frame",
        "angle to goal orientation [rad]",
    ),
}


def write_figures(traces: Sequence[tuple[str, Trace]], out: Path) -> list[Path]:
    """Write the figures to ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (attribute, title, ylabel) in FIGURES.items():
        # Errors also on a log scale: the methods differ by millimetres near the goal.
        scales = ("linear", "log") if attribute.endswith("error") else ("linear",)
        figure, panels = plt.subplots(len(scales), 1, figsize=(9, 4.5 * len(scales)), squeeze=False)
        for axes, scale in zip(panels[:, 0], scales, strict=True):
            for label, trace in traces:
                values = np.asarray(getattr(trace, attribute), dtype=np.float64)
                if scale == "log":
                    values = np.maximum(values, 1e-6)
                axes.plot(trace.time, values, label=label, linewidth=1.2)
            axes.set_yscale(scale)
            axes.set_title(title + (" (log scale)" if scale == "log" else ""))
            axes.set_xlabel("time [s]")
            axes.set_ylabel(ylabel)
            if attribute == "position_error":
                axes.axhline(
                    0.01, color="grey", linestyle=":", linewidth=1, label="tolerance 0.01 m"
                )
            if attribute == "orientation_error":
                axes.axhline(
                    0.05, color="grey", linestyle=":", linewidth=1, label="tolerance 0.05 rad"
                )
            axes.grid(True, alpha=0.3)
            axes.legend(fontsize=8)
        figure.tight_layout()
        path = out / name
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)

    figure, grid = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for index, joint in enumerate(JOINT_NAMES):
        axes = grid[index // 2][index % 2]
        for label, trace in traces:
            axes.plot(trace.time, np.array(trace.q)[:, index], label=label, linewidth=1.2)
        axes.set_title(joint, fontsize=10)
        axes.set_ylabel("angle [rad]")
        axes.grid(True, alpha=0.3)
    for axes in grid[-1]:
        axes.set_xlabel("time [s]")
    grid[0][0].legend(fontsize=7)
    figure.suptitle("Joint angles")
    figure.tight_layout()
    path = out / "joint_angles.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)
    return written
