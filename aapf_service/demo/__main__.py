"""``python -m aapf_service.demo [--out DIR] [--scene NAME] [--timeout S]``: the main job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aapf_service.demo import DemoConfig, main
from aapf_service.processes import unwind_on_sigterm


def cli(argv: list[str] | None = None) -> int:
    """Command line of the demo."""
    parser = argparse.ArgumentParser(prog="python -m aapf_service.demo")
    parser.add_argument("--out", type=Path, default=Path("results/demo"))
    parser.add_argument("--scene", default="printer")
    parser.add_argument("--timeout", type=float, default=60.0, help="[s]")
    parser.add_argument("--no-view", action="store_true", help="no live view (headless)")
    parser.add_argument("--no-record", action="store_true", help="no recording of the run")
    parser.add_argument("--view-port", type=int, default=8080, help="the view's port")
    parser.add_argument(
        "--stay", action="store_true", help="keep the cell running after the run, until Ctrl-C"
    )
    parser.add_argument(
        "--camera", action="store_true", help="obstacles from the sim's depth camera"
    )
    args = parser.parse_args(argv)
    unwind_on_sigterm()
    return main(
        DemoConfig(
            args.out,
            args.scene,
            args.timeout,
            view=not args.no_view,
            record=not args.no_record,
            view_port=args.view_port,
            stay=args.stay,
            camera=args.camera,
        )
    )


if __name__ == "__main__":
    sys.exit(cli())
