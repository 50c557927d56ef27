"""``python -m aapf_service.scenarios`` (``make scenarios``): the scenario benchmark.

Generates ``--per-family`` scenarios of each family (:mod:`aapf_service.scenarios.families`),
runs each method on each (:mod:`aapf_service.scenarios.runner`), each run in a process of its
own, ``--jobs`` at a time, and writes ``results/scenarios/runs.jsonl`` (one judged run a line,
appended as runs finish, so an interrupted benchmark keeps what it measured; ``--resume`` skips
the runs already there),
``summary.json``, ``summary.md`` and one plot per family (:mod:`aapf_service.scenarios.report`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import queue
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from aapf_service.processes import unwind_on_sigterm
from aapf_service.scenarios.families import FAMILIES
from aapf_service.scenarios.runner import METHODS, Task, Tolerance, error_row, serve_one


def _done(path: Path) -> set[tuple[str, str]]:
    if not path.exists():
        return set()
    return {(r["scenario"], r["method"]) for r in map(json.loads, path.read_text().splitlines())}


def run_all(todo: list[Task], jobs: int, tolerance: Tolerance) -> Iterator[dict[str, Any]]:
    """Every task's result as it finishes, each run in a process of its own, ``jobs`` at a
    time (a process that dies without a result yields an error row); no process outlives
    the iteration, finished or interrupted."""
    context = multiprocessing.get_context("spawn")
    results: multiprocessing.Queue[Any] = context.Queue()
    pending = list(todo)
    running: dict[str, tuple[multiprocessing.process.BaseProcess, Task]] = {}

    def key(row: dict[str, Any]) -> str:
        return f"{row['scenario']} {row['method']}"

    try:
        while pending or running:
            while pending and len(running) < max(1, jobs):
                task = pending.pop(0)
                process = context.Process(target=serve_one, args=(task, results, tolerance))
                process.start()
                running[key(error_row(task, ""))] = (process, task)
            try:
                row = results.get(timeout=2.0)
            except queue.Empty:
                for name, (worker, task) in list(running.items()):
                    if not worker.is_alive() and worker.exitcode != 0:
                        del running[name]
                        yield error_row(task, f"the run's process exited with {worker.exitcode}")
                continue
            entry = running.pop(key(row), None)
            if entry is None:
                continue  # already given up on (its process died after sending it)
            entry[0].join()
            yield row
    finally:
        for worker, _ in running.values():
            worker.terminate()
            worker.join()


def tasks_of(families: list[str], seeds: range, methods: list[str]) -> Iterator[Task]:
    for seed in seeds:  # seed-major: an interrupted run covers every family
        for family in families:
            for method in methods:
                yield family, seed, method


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-scenarios", description=__doc__.split("\n")[0])
    parser.add_argument("--per-family", type=int, default=30, help="scenarios per family")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--families", default=",".join(FAMILIES), help="comma-separated")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes")
    parser.add_argument("--out", type=Path, default=Path("results/scenarios"))
    parser.add_argument("--resume", action="store_true", help="keep runs.jsonl, skip its runs")
    parser.add_argument("--report-only", action="store_true", help="only rewrite the summary")
    parser.add_argument(
        "--tolerance",
        type=float,
        nargs=2,
        metavar=("METRES", "RADIANS"),
        default=(Tolerance().position, Tolerance().orientation),
        help="how close to the goal a run must end (the issue's target: 0.001 0.01)",
    )
    parser.add_argument(
        "--export",
        type=Path,
        metavar="DIR",
        help="write the static scenarios as scene files to DIR (for the demo, the sim); run none",
    )
    parser.add_argument(
        "--end-to-end",
        action="store_true",
        help="run the static scenarios through Zenoh and the PyBullet sim (the demo) instead",
    )
    parser.add_argument(
        "--obstacles",
        default="stand-in",
        help="end to end: stand-in (the scene's spheres), camera (the sim's depth camera), or both",
    )
    parser.add_argument("--timeout", type=float, default=60.0, help="end to end: per scene [s]")
    args = parser.parse_args(argv)
    families = [f for f in args.families.split(",") if f]
    methods = [m for m in args.methods.split(",") if m]
    unknown = [f for f in families if f not in FAMILIES] + [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(
            f"unknown: {', '.join(unknown)} (families: {', '.join(FAMILIES)}; "
            f"methods: {', '.join(METHODS)})"
        )
    if args.export is not None:
        from aapf_service.scenarios.export import export
        from aapf_service.scenarios.families import generate

        scenarios = generate(tuple(families), args.per_family, args.first_seed)
        for path in export(scenarios, args.export):
            print(path)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    runs_path = args.out / "runs.jsonl"
    if args.end_to_end:
        return end_to_end(args, families, runs_path)
    if not args.report_only:
        if not args.resume and runs_path.exists():
            runs_path.unlink()
        done = _done(runs_path)
        seeds = range(args.first_seed, args.first_seed + args.per_family)
        todo = [
            t
            for t in tasks_of(families, seeds, methods)
            if (f"{t[0]}-{t[1]:03d}", t[2]) not in done
        ]
        tolerance = Tolerance(*args.tolerance)
        started = time.monotonic()
        with runs_path.open("a") as out:
            for count, row in enumerate(run_all(todo, args.jobs, tolerance), start=1):
                out.write(json.dumps(row) + "\n")
                out.flush()
                verdict = "error" if "error" in row else ("ok" if row["success"] else "FAIL")
                print(
                    f"[{count}/{len(todo)} {time.monotonic() - started:6.0f} s] "
                    f"{row['scenario']} {row['method']}: {verdict} "
                    f"{row.get('reason', row.get('error', ''))[:100]}",
                    flush=True,
                )
    from aapf_service.scenarios.report import write_report

    rows = [json.loads(line) for line in runs_path.read_text().splitlines()]
    summary = write_report(rows, args.out)
    print(summary)
    return 0


def end_to_end(args: argparse.Namespace, families: list[str], runs_path: Path) -> int:
    from aapf_service.scenarios import end_to_end as e2e
    from aapf_service.scenarios.families import generate

    names = [m for m in args.obstacles.split(",") if m]
    if not names or any(m not in ("stand-in", "camera") for m in names):
        raise SystemExit(f"--obstacles: stand-in, camera or both, not {args.obstacles!r}")
    scenarios = generate(tuple(families), args.per_family, args.first_seed)
    rows = e2e.run_end_to_end(scenarios, args.out, [m == "camera" for m in names], args.timeout)
    offline = (
        [json.loads(line) for line in runs_path.read_text().splitlines()]
        if (runs_path.exists())
        else []
    )
    table = e2e.markdown(rows, offline)
    (args.out / "end_to_end.md").write_text(table)
    print(table)
    return 0


def cli() -> None:
    unwind_on_sigterm()  # the end-to-end runs' demos are stopped with it
    sys.exit(main())


if __name__ == "__main__":
    cli()
