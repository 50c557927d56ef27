"""``python -m aapf_service.bench``: the benchmarks (``make bench``), not tests.

Writes ``results/bench/<name>.json`` and a PNG per benchmark; ``docs/performance.md`` quotes the
latest figures. ``--quick`` runs short variants (what the test suite checks for sanity).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from aapf_service.bench import inprocess

BENCHMARKS = (
    "printer_ticks",
    "obstacle_scaling",
    "memory_growth",
    "scenarios",
    "latency",
    "input_load",
    "soak",
)


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    import os

    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def plot_scaling(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    spheres = [r["spheres"] for r in rows]
    figure, axes = plt.subplots(figsize=(6, 4))
    for key, label in (("p50_ms", "median"), ("p99_ms", "p99"), ("max_ms", "max")):
        axes.loglog(spheres, [r[key] for r in rows], marker="o", label=label)
    axes.set_xlabel("obstacle spheres")
    axes.set_ylabel("tick [ms]")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    axes.set_title("Tick cost against obstacle count (printer approach)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_histogram(values_ms: list[float], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 4))
    axes.hist(values_ms, bins=60, log=True)
    axes.set_xlabel("[ms]")
    axes.set_ylabel("count")
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def run(name: str, quick: bool) -> dict[str, Any]:
    table: dict[str, Callable[[], dict[str, Any]]] = {
        "printer_ticks": lambda: inprocess.printer_ticks(1000 if quick else 10_000),
        "obstacle_scaling": lambda: inprocess.obstacle_scaling(
            (10, 1000) if quick else (10, 100, 1000, 10_000, 100_000), 200 if quick else 1500
        ),
        "memory_growth": lambda: inprocess.memory_growth(1000 if quick else 50_000),
    }
    if name == "scenarios":
        from aapf_service.bench.scenarios import scenarios

        return scenarios()
    if name in ("latency", "input_load", "soak"):
        from aapf_service.bench import network

        table.update(
            {
                "latency": lambda: network.latency(5.0 if quick else 20.0),
                "input_load": lambda: network.input_load(quick),
                "soak": lambda: network.soak(10.0 if quick else 60.0),
            }
        )
    return table[name]()


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-bench", description=__doc__)
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"of {BENCHMARKS}")
    parser.add_argument("--quick", action="store_true", help="short variants")
    parser.add_argument("--out", type=Path, default=Path("results/bench"))
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(BENCHMARKS))
    if unknown:
        parser.error(f"unknown benchmark {', '.join(unknown)}: choose from {', '.join(BENCHMARKS)}")
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.names or BENCHMARKS:
        started = time.perf_counter()
        result = run(name, args.quick)
        result["machine"] = machine()
        result["seconds"] = time.perf_counter() - started
        (args.out / f"{name}.json").write_text(json.dumps(result, indent=2))
        if name == "obstacle_scaling":
            plot_scaling(result, args.out / f"{name}.png")
        for key in ("tick_ms", "latency_ms", "lateness_ms"):
            if key in result:
                plot_histogram(result.pop(key), f"{name}: {key}", args.out / f"{name}_{key}.png")
                (args.out / f"{name}.json").write_text(json.dumps(result, indent=2))
        summary = {k: v for k, v in result.items() if k not in ("machine", "rows", "samples")}
        print(f"{name}: {json.dumps(summary, default=lambda o: round(float(np.mean(o)), 3))}")
        for row in result.get("rows", []) + result.get("samples", []):
            print("   ", json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
