"""``python -m aapf_service.demo [--out DIR] [--scene NAME] [--timeout S]``: the main job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aapf_service.demo import DemoConfig, main


def cli(argv: list[str] | None = None) -> int:
    """Command line of the demo."""
    parser = argparse.ArgumentParser(prog="python -m aapf_service.demo")
    parser.add_argument("--out", type=Path, default=Path("results/demo"))
    parser.add_argument("--scene", default="printer")
    parser.add_argument("--timeout", type=float, default=60.0, help="[s]")
    args = parser.parse_args(argv)
    return main(DemoConfig(args.out, args.scene, args.timeout))


if __name__ == "__main__":
    sys.exit(cli())
