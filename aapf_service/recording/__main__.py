"""``aapf-record``, ``aapf-replay`` and ``aapf-plot`` (``python -m aapf_service.recording
record|replay|plot ...``)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from aapf_service.processes import (
    add_log_argument,
    configure_logging,
    exit_status,
    stop_on_signals,
)
from aapf_service.session import add_zenoh_arguments, client_options, zenoh_options_from_args

log = logging.getLogger("aapf_service.recording")

MISSING_EXTRA = "needs the record extra: pip install 'aapf[record]'"


def _run(prog: str, body: Callable[[], int]) -> int:
    """``body()``, with a missing extra, the project's errors and no network said in words."""
    try:
        return exit_status(prog, body)
    except ImportError as error:
        print(f"{prog} {MISSING_EXTRA} ({error})", file=sys.stderr)
        return 2


def record_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="aapf-record", description="record every topic of a namespace to an MCAP file"
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="the MCAP file to write (with --split a directory)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="stop after this long [s] (default: Ctrl-C)"
    )
    parser.add_argument(
        "--split",
        type=float,
        default=None,
        metavar="SECONDS",
        help="a new file every SECONDS: --out is then a directory of {ns}-{UTC time}.mcap files",
    )
    parser.add_argument(
        "--keep", type=int, default=0, help="with --split, keep only the newest KEEP files"
    )
    parser.add_argument(
        "--sensors", action="store_true", help="also record depth images and point clouds"
    )
    add_zenoh_arguments(parser)
    add_log_argument(parser)
    args = parser.parse_args(argv)
    configure_logging(args)

    def body() -> int:
        from aapf_service.recording.recorder import RecorderConfig, main

        options = client_options(zenoh_options_from_args(args))
        config = RecorderConfig(
            options, args.out, args.duration, args.split, args.keep, sensors=args.sensors
        )
        return main(config, stop_on_signals())

    return _run("aapf-record", body)


def replay_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="aapf-replay",
        description="publish a recording back on the wire at its pace (never into a live cell)",
    )
    parser.add_argument("recording", type=Path, help="an MCAP file from aapf-record")
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (2: twice as fast)")
    parser.add_argument(
        "--wait-for-subscriber",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="wait up to this long for a subscriber of the status topic before starting",
    )
    add_zenoh_arguments(parser)
    add_log_argument(parser)
    args = parser.parse_args(argv)
    configure_logging(args)

    def body() -> int:
        from aapf_service.recording.replay import ReplayConfig, main

        options = client_options(zenoh_options_from_args(args))
        config = ReplayConfig(
            options, args.recording, args.ns or "", args.speed, args.wait_for_subscriber
        )
        return main(config, stop_on_signals())

    return _run("aapf-replay", body)


def plot_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="aapf-plot",
        description="errors, forces, clearance, joint angles and speeds of a recorded run (PNG)",
    )
    parser.add_argument("recording", type=Path, help="an MCAP file from aapf-record")
    parser.add_argument("--out", type=Path, default=Path("."), help="directory for the PNGs")
    parser.add_argument(
        "--from-goal",
        action="store_true",
        help="start at the first goal in the recording (as the demo's own figures do)",
    )
    add_log_argument(parser)
    args = parser.parse_args(argv)
    configure_logging(args)

    def body() -> int:
        from aapf_service.recording.mcap_file import RecordingFile
        from aapf_service.recording.plots import RunSeries, write_plots

        recording = RecordingFile(args.recording)
        messages = list(recording.messages())
        if args.from_goal:
            sent = [m.log_time_ns for m in messages if m.key == recording.keys.goal]
            if not sent:
                print(f"aapf-plot: {args.recording} has no goal message", file=sys.stderr)
                return 2
            messages = [m for m in messages if m.log_time_ns >= sent[0]]
        series = RunSeries.from_messages(messages, recording.keys)
        written = write_plots(series, args.out, f"{args.recording.name} (recording)")
        if not written:
            print(f"aapf-plot: no status or joint state in {args.recording}", file=sys.stderr)
            return 2
        print("wrote " + ", ".join(str(p) for p in written))
        return 0

    return _run("aapf-plot", body)


def cli(argv: list[str] | None = None) -> int:
    commands = {"record": record_cli, "replay": replay_cli, "plot": plot_cli}
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in commands:
        print(f"usage: python -m aapf_service.recording {{{','.join(commands)}}} ...")
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(cli())
