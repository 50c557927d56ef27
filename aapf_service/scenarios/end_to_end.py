"""The scenario benchmark's end-to-end subset: generated scenes through Zenoh and the PyBullet
robot, one cell of processes per scene (``aapf-scenarios --end-to-end``).

Each static scenario is written as a scene file (:mod:`aapf_service.scenarios.export`) and run
by the demo (``python -m aapf_service.demo --scene FILE``: planner, sim robot and the
perception stand-in publishing the scene's spheres, or with ``--camera`` the sim's depth camera
and ``aapf-perception``), headless and unrecorded. Its ``summary.json`` becomes one line of
``end_to_end.jsonl``: reached (converged and settled), time, final errors, contacts counted by
the sim every physics step, the least distance to the meshes, overruns. ``end_to_end.md``
tables them, next to the offline run of the same scenario where ``runs.jsonl`` has it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from aapf_service.scenarios.export import export
from aapf_service.scenarios.families import Scenario

STARTUP_AND_SUMMARY = 60.0
"""Time a demo may take beyond its goal timeout: starting the processes, writing [s]."""


def run_one(scene: Path, out: Path, camera: bool, timeout: float) -> dict[str, Any]:
    """One scene file through the demo; its summary with the scene's name and the mode."""
    name = scene.stem
    mode = "camera" if camera else "stand-in"
    directory = out / mode / name
    command = [sys.executable, "-m", "aapf_service.demo", "--scene", str(scene)]
    command += ["--out", str(directory), "--no-view", "--no-record", "--timeout", str(timeout)]
    if camera:
        command.append("--camera")
    started = time.monotonic()
    row: dict[str, Any] = {"scenario": name, "obstacles": mode}
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / "demo.log").open("w") as log:
        try:
            finished = subprocess.run(
                command,
                stdout=log,
                stderr=subprocess.STDOUT,
                timeout=timeout + STARTUP_AND_SUMMARY,
                check=False,
            )
        except subprocess.TimeoutExpired:
            row["error"] = f"the demo did not finish in {timeout + STARTUP_AND_SUMMARY:.0f} s"
            return row
    row["wall_time"] = round(time.monotonic() - started, 1)
    summary_file = directory / "summary.json"
    if not summary_file.exists():
        row["error"] = f"no summary (exit {finished.returncode}; see {directory / 'demo.log'})"
        return row
    summary = json.loads(summary_file.read_text())
    row.update({k: summary.get(k) for k in SUMMARY_FIELDS})
    row["success"] = bool(summary.get("reached")) and summary.get("contact_steps") == 0
    return row


SUMMARY_FIELDS = (
    "reached",
    "time_to_goal",
    "final_state",
    "final_position_error",
    "final_orientation_error",
    "min_clearance_planner",
    "min_distance_sim",
    "contact_steps",
    "overruns",
)


def run_end_to_end(
    scenarios: Iterable[Scenario], out: Path, modes: Sequence[bool], timeout: float
) -> list[dict[str, Any]]:
    """Every static scenario in each mode (``True``: camera obstacles), appended to
    ``out/end_to_end.jsonl`` as it finishes; the rows."""
    scenes = export(scenarios, out / "end_to_end" / "scenes")
    rows = []
    with (out / "end_to_end.jsonl").open("a") as lines:
        for count, scene in enumerate(scenes, 1):
            for camera in modes:
                row = run_one(scene, out / "end_to_end", camera, timeout)
                lines.write(json.dumps(row) + "\n")
                lines.flush()
                rows.append(row)
                verdict = "error" if "error" in row else ("ok" if row["success"] else "FAIL")
                print(
                    f"[{count}/{len(scenes)}] {row['scenario']} ({row['obstacles']}): {verdict} "
                    f"{row.get('error', '')}",
                    flush=True,
                )
    return rows


def _cell(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown(rows: list[dict[str, Any]], offline: list[dict[str, Any]]) -> str:
    """The end-to-end rows as a table, with the offline run of each scene by the method the
    service runs (``project``)."""
    alone = {r["scenario"]: r for r in offline if r.get("method") == "project"}
    lines = [
        "| scenario | obstacles | reached | time [s] | final error [m, rad] | contacts | "
        "least distance to the meshes [m] | overruns | offline (project) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        if "error" in row:
            lines.append(f"| {row['scenario']} | {row['obstacles']} | error: {row['error']} |")
            continue
        other = alone.get(row["scenario"])
        verdict = "-" if other is None else ("ok" if other.get("success") else "fail")
        error = f"{_cell(row['final_position_error'], 4)}, {_cell(row['final_orientation_error'])}"
        lines.append(
            f"| {row['scenario']} | {row['obstacles']} | {'yes' if row['reached'] else 'no'} "
            f"| {_cell(row['time_to_goal'], 1)} | {error} | {row['contact_steps']} "
            f"| {_cell(row['min_distance_sim'])} | {row['overruns']} | {verdict} |"
        )
    for mode in sorted({r["obstacles"] for r in rows}):
        mine = [r for r in rows if r["obstacles"] == mode]
        reached = sum(1 for r in mine if r.get("success"))
        lines.append("")
        lines.append(f"{mode}: {reached} of {len(mine)} reached without contact")
    return "\n".join(lines) + "\n"
