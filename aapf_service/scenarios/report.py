"""The scenario benchmark's summary: per family and method, and overall (JSON, Markdown, plots)."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from aapf_service.scenarios.families import FAMILIES
from aapf_service.scenarios.runner import METHODS


def _median(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def _cause(row: dict[str, Any]) -> str:
    """A failure's cause in a few words (for counting)."""
    if "error" in row:
        return "error: " + row["error"].split(":")[0]
    if row["contact"]:
        return "contact"
    reason = row["reason"]
    for key in ("time limit", "stalled", "no progress", "not moving", "fault", "converged"):
        if key in reason:
            return "short of the goal: " + key
    return "short of the goal"


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success, contacts, times, path ratios, clearances, jerk and causes per family and method."""
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    families = [f for f in FAMILIES if any(r["family"] == f for r in rows)]

    def cell(selected: list[dict[str, Any]]) -> dict[str, Any]:
        judged = [r for r in selected if "error" not in r]
        ok = [r for r in judged if r["success"]]
        return {
            "runs": len(selected),
            "success": len(ok),
            "success_rate": len(ok) / len(selected) if selected else math.nan,
            "contacts": sum(bool(r["contact"]) for r in judged),
            "errors": len(selected) - len(judged),
            "median_time_to_goal_s": _median([r["time_to_goal_s"] for r in ok]),
            "median_path_ratio": _median([r["path_ratio"] for r in ok]),
            "min_scene_clearance_m": min(
                (r["min_scene_clearance_m"] for r in judged), default=math.nan
            ),
            "min_self_clearance_m": min(
                (r["min_self_clearance_m"] for r in judged), default=math.nan
            ),
            "median_peak_jerk_rad_s3": _median([r["peak_jerk_rad_s3"] for r in judged]),
            "median_final_error_m": _median([r["position_error_m"] for r in ok]),
            "failures": dict(Counter(_cause(r) for r in selected if not r.get("success"))),
        }

    table = {
        family: {
            method: cell([r for r in rows if r["family"] == family and r["method"] == method])
            for method in methods
        }
        for family in families
    }
    overall = {method: cell([r for r in rows if r["method"] == method]) for method in methods}
    tolerances = sorted(
        {
            (r.get("position_tolerance_m", 0.01), r.get("orientation_tolerance_rad", 0.05))
            for r in rows
            if "error" not in r
        }
    )
    return {
        "methods": methods,
        "families": families,
        "by_family": table,
        "overall": overall,
        "tolerances": tolerances,
    }


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(summary: dict[str, Any]) -> str:
    methods = summary["methods"]
    within = " or ".join(
        f"{1000 * position:g} mm and {orientation:g} rad"
        for position, orientation in summary.get("tolerances", [])
    )
    lines = [f"Success: within {within or '-'} of the goal, no contact.", ""]
    lines += ["| family | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for family in summary["families"] + ["overall"]:
        cells = summary["overall"] if family == "overall" else summary["by_family"][family]
        row = []
        for method in methods:
            c = cells[method]
            contacts = (
                f", {c['contacts']} contact{'s' * (c['contacts'] != 1)}" if c["contacts"] else ""
            )
            row.append(f"{c['success']}/{c['runs']}{contacts}")
        name = f"**{family}**" if family == "overall" else family
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    lines += [
        "",
        "| method | success | contacts | median time to goal [s] | median final error [mm] | "
        "median path / straight line | least clearance to the scene / itself [m] | "
        "median peak jerk [rad/s^3] | failures |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        c = summary["overall"][method]
        failures = "; ".join(f"{k}: {v}" for k, v in sorted(c["failures"].items())) or "-"
        lines.append(
            f"| {method} | {c['success']}/{c['runs']} ({100 * c['success_rate']:.0f} %) | "
            f"{c['contacts']} | {_fmt(c['median_time_to_goal_s'])} | "
            f"{_fmt(1000 * c['median_final_error_m'], 1)} | "
            f"{_fmt(c['median_path_ratio'])} | {_fmt(c['min_scene_clearance_m'], 3)} / "
            f"{_fmt(c['min_self_clearance_m'], 3)} | "
            f"{_fmt(c['median_peak_jerk_rad_s3'], 0)} | {failures} |"
        )
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], path: Path) -> None:
    """One panel per family: success rate per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families, methods = summary["families"], summary["methods"]
    columns = 4
    rows = math.ceil((len(families) + 1) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    for index, family in enumerate(families + ["overall"]):
        ax = axes[index // columns][index % columns]
        cells = summary["overall"] if family == "overall" else summary["by_family"][family]
        rates = [100 * cells[m]["success_rate"] for m in methods]
        contacts = [cells[m]["contacts"] for m in methods]
        bars = ax.bar(range(len(methods)), rates, color="tab:blue")
        for bar, count in zip(bars, contacts, strict=True):
            if count:
                ax.text(
                    bar.get_x() + bar.get_width() / 2,
                    2,
                    f"{count}x",
                    ha="center",
                    color="tab:red",
                    fontsize=8,
                )
        ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(f"{family} (n={cells[methods[0]]['runs']})", fontsize=9)
        ax.set_ylabel("success [%]", fontsize=8)
    for index in range(len(families) + 1, rows * columns):
        axes[index // columns][index % columns].axis("off")
    figure.suptitle("Scenario benchmark: success per family and method (red: runs with contact)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def write_report(rows: list[dict[str, Any]], out: Path) -> str:
    """Write ``summary.json``, ``summary.md`` and ``success.png`` in ``out``; returns the
    Markdown."""
    summary = summarise(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    text = markdown(summary)
    (out / "summary.md").write_text(text)
    plot(summary, out / "success.png")
    return text
