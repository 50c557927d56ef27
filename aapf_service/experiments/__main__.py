"""``python -m aapf_service.experiments paper --out results/paper``: the paper's experiment."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from aapf_service.experiments.gnron import gnron_table, run_gnron
from aapf_service.experiments.metrics import ArmProbe
from aapf_service.experiments.paper import (
    Row,
    RunParams,
    Trace,
    markdown_table,
    paper_methods,
    project_ablations,
    run_method,
)
from aapf_service.scene import paper_printer_scene


@dataclass(frozen=True)
class PaperExperimentConfig:
    """What ``paper`` runs.

    Attributes:
        out: Directory for figures and tables.
        run: When each run ends.
        methods: Keys of the methods to run (empty: all).
        gnron: Also run the GNRON sweep (``gnron.md``, ``gnron.json``).
    """

    out: Path
    run: RunParams
    methods: tuple[str, ...] = ()
    gnron: bool = True


def main(config: PaperExperimentConfig) -> list[Row]:
    """Run the paper experiment, write figures and tables, print the table."""
    from aapf_service.experiments.plots import write_figures

    scene = paper_printer_scene()
    probe = ArmProbe()
    specs = [s for s in paper_methods() if not config.methods or s.key in config.methods]
    labels = {s.key: s.label for s in specs}
    rows: list[Row] = []
    traces: list[tuple[str, Trace]] = []
    for spec in specs:
        print(f"running {spec.label} ...", file=sys.stderr, flush=True)
        row, trace = run_method(spec, scene, config.run, probe)
        rows.append(row)
        traces.append((spec.label, trace))
    config.out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows, labels)
    (config.out / "table.md").write_text(table)
    (config.out / "table.json").write_text(json.dumps([r.as_dict() for r in rows], indent=2) + "\n")
    figures = write_figures(traces, config.out)
    print(table)
    if config.gnron:
        print("running the GNRON sweep ...", file=sys.stderr, flush=True)
        sweep = run_gnron(scene)
        (config.out / "gnron.md").write_text(gnron_table(sweep))
        (config.out / "gnron.json").write_text(
            json.dumps([asdict(r) for r in sweep], indent=2) + "\n"
        )
        print(gnron_table(sweep))
        figures.append(config.out / "gnron.json")
    print("wrote " + ", ".join(str(p) for p in [config.out / "table.json", *figures]))
    return rows


def ablation(out: Path, run: RunParams) -> list[Row]:
    """Run the project's method with one improvement removed at a time; write ``ablation.md``."""
    scene = paper_printer_scene()
    probe = ArmProbe()
    specs = project_ablations()
    rows = []
    for spec in specs:
        print(f"running {spec.label} ...", file=sys.stderr, flush=True)
        rows.append(run_method(spec, scene, run, probe)[0])
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows, {s.key: s.label for s in specs})
    (out / "ablation.md").write_text(table)
    (out / "ablation.json").write_text(json.dumps([r.as_dict() for r in rows], indent=2) + "\n")
    print(table)
    return rows


def cli(argv: list[str] | None = None) -> int:
    """Command line: ``paper [--out DIR] [--max-time S] [--method KEY ...]``."""
    parser = argparse.ArgumentParser(prog="python -m aapf_service.experiments")
    commands = parser.add_subparsers(dest="command", required=True)
    paper = commands.add_parser("paper", help="the paper's printer experiment, all methods")
    paper.add_argument("--out", type=Path, default=Path("results/paper"), help="output directory")
    paper.add_argument("--max-time", type=float, default=RunParams.max_time, help="[s] per run")
    paper.add_argument(
        "--method", action="append", default=[], help="run only this method key (repeatable)"
    )
    paper.add_argument("--no-gnron", action="store_true", help="skip the GNRON gain sweep")
    ablate = commands.add_parser("ablation", help="the project's method minus one improvement")
    ablate.add_argument("--out", type=Path, default=Path("results/paper"), help="output directory")
    ablate.add_argument("--max-time", type=float, default=RunParams.max_time, help="[s] per run")
    args = parser.parse_args(argv)
    if args.command == "ablation":
        if args.max_time <= 0:
            parser.error("--max-time must be > 0")
        ablation(args.out, RunParams(max_time=args.max_time))
        return 0
    if args.max_time <= 0:
        parser.error("--max-time must be > 0")
    known = {s.key for s in paper_methods()}
    unknown = sorted(set(args.method) - known)
    if unknown:
        parser.error(f"unknown method {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    rows = main(
        PaperExperimentConfig(
            args.out, RunParams(max_time=args.max_time), tuple(args.method), not args.no_gnron
        )
    )
    project = [r for r in rows if r.method == "project"]
    return 0 if all(r.converged and not r.through_panel for r in project) else 1


if __name__ == "__main__":
    sys.exit(cli())
