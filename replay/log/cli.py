"""`lvd log info LOG`, `lvd log recover FILE -o OUT` and `lvd log export LOG --format csv|asc|blf`
(LOG: a part-NNNN.mcap file or a run directory).

The `lvd` CLI (bridge/cli/main.py) wires these in with

    add_log_commands(sub)                       # in build_parser(), `sub` = its subparsers
    if args.command == "log":                   # in main(), before the asyncio runners
        return run_log_command(args)

Until then: `python -m replay.log.cli log info FILE`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bridge.cli.conventions import add_list, add_out
from bridge.record.log_format import LogFormatError
from bridge.record.log_writer import COMPRESSION_TYPES
from replay.log.can_export import CAN_FORMATS, export_can
from replay.log.cli_support import run_subcommand, standalone_main
from replay.log.csv_export import export_csv
from replay.log.tools import format_info, log_info, recover_log
from vehicle.progress import Progress


def add_log_commands(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `log` command (with `info` and `recover`) to an argparse subparsers object."""
    parser: argparse.ArgumentParser = subparsers.add_parser("log", help="inspect and repair MCAP logs")
    sub = parser.add_subparsers(dest="log_command", required=True)

    info = sub.add_parser("info", help="channels, rates, times, sequence gaps, truncation")
    info.add_argument("file", help="a part-NNNN.mcap file or a run directory")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(log_handler=_info)

    recover = sub.add_parser("recover", help="rebuild a valid, indexed file from a damaged one")
    recover.add_argument("file", help="the damaged .mcap file")
    add_out(recover, required=True, help="the new file")
    recover.add_argument("--compression", choices=sorted(COMPRESSION_TYPES), default="zstd")
    recover.add_argument("--force", action="store_true", help="overwrite the new file if it exists")
    recover.set_defaults(log_handler=_recover)

    export = sub.add_parser(
        "export",
        help="numeric channels to one CSV file per channel (pandas, spreadsheets), or the CAN frames to ASC / BLF",
    )
    export.add_argument("file", help="a part-NNNN.mcap file or a run directory")
    export.add_argument(
        "--format",
        choices=["csv", *CAN_FORMATS],
        default="csv",
        help="csv: a directory of CSV files; asc, blf: the CAN frames (/can/tx, /can/rx) by python-can's writers",
    )
    add_out(
        export,
        default=None,
        help="output directory (csv) or file (asc, blf); default: <log name>-csv or <log name>.<format> beside it",
        old_output=False,
    )
    add_list(export, "--topics", default=None, help="comma-separated channels, exactly these (default: numeric ones)")
    export.set_defaults(log_handler=_export)
    return parser


def run_log_command(args: argparse.Namespace) -> int:
    """Run a parsed `log ...` command: 0 on success, 2 on a file that is not a readable log."""
    return run_subcommand(args, "log", (LogFormatError, OSError))


def _info(args: argparse.Namespace) -> int:
    info = log_info(args.file)
    if args.json:
        print(json.dumps(info.as_dict(), indent=2))
    else:
        print(format_info(info))
    return 0


def _recover(args: argparse.Namespace) -> int:
    report = recover_log(args.file, args.out, compression=args.compression, overwrite=args.force)
    state = "truncated" if report.truncated else "complete"
    print(
        f"recovered {report.messages} messages on {report.channels} channels "
        f"({report.metadata} metadata, {report.attachments} attachments) from a {state} file into "
        f"{report.output}; {report.bytes_lost} byte(s) lost"
        + (f", {report.bad_chunks} bad chunk(s) skipped" if report.bad_chunks else "")
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    source = Path(args.file)
    if args.format in CAN_FORMATS:
        return _export_can(source, args)
    out = Path(args.out) if args.out else source.with_name(source.stem + "-csv")
    if args.topics:
        known = sorted(c.topic for c in log_info(source).channels)
        unknown = [t for t in args.topics if t not in known]
        if unknown:
            print(
                f"lvd log export: error: no channel {', '.join(unknown)} in {source}; its channels: {', '.join(known)}",
                file=sys.stderr,
            )
            return 2

    with Progress("export") as shown:  # the total is unknown until the log has been read

        def progress(messages: int, log_time_s: float) -> None:
            if math.isnan(log_time_s):
                shown.update(messages)
                shown.say(f"lvd log export: {messages} message(s) read, done")
            else:
                shown.update(messages, f"lvd log export: {messages} message(s) read, log time {log_time_s:.3f} s")

        report = export_csv(source, out, topics=args.topics, progress=progress)
    for line in report.damage:
        print(f"lvd log export: warning: {line}", file=sys.stderr)
    for topic, path in sorted(report.files.items()):
        print(f"{path}  {report.rows[topic]} rows  ({topic})")
    if not report.files:
        print(f"lvd log export: nothing to export from {source} (no numeric channel with messages)", file=sys.stderr)
    return 0


def _export_can(source: Path, args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else source.with_name(f"{source.stem}.{args.format}")
    if out.suffix.lower() != f".{args.format}":
        out = out.with_name(f"{out.name}.{args.format}")
    report = export_can(source, out)
    for line in report.damage:
        print(f"lvd log export: warning: {line}", file=sys.stderr)
    print(f"{report.output}  {report.frames} CAN frames")  # none: the reader warned (log.raw_can=false)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return standalone_main("LVD-NMPC log tools", add_log_commands, run_log_command, argv)


if __name__ == "__main__":
    sys.exit(main())
