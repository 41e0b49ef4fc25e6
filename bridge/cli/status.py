"""`lvd status`: the live health of a running daemon, from `lvd/<vehicle>/status` over Zenoh.

The `lvd` CLI (bridge/cli/main.py) wires it in with

    add_status_command(sub)                     # in build_parser(), `sub` = its subparsers
    if args.command == "status":                # in main(), before the asyncio runners
        return run_status_command(args)

It joins Zenoh as a peer that only connects (to the daemon's listen endpoint; loopback only,
scouting off; `--config FILE`: the session of that file's `[zenoh]` table, e.g. mutual TLS), waits
for one `Status` (or keeps printing them with `--watch`), and exits 1 when none arrives within
`--timeout` seconds of the session opening; 2 on bad arguments.
Until then: `python -m bridge.cli.status --vehicle sim`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import sys
import time
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from pydantic import ValidationError
from rich.console import Console
from rich.live import Live
from rich.text import Text

from bridge.cli.client_session import client_settings
from bridge.cli.conventions import add_verbosity, add_zenoh_endpoints, apply_verbosity
from bridge.runtime.log_lines import configure_logging
from bridge.runtime.stop_signal import stop_event
from bridge.wire.messages import InputHealth, Status, key_expr
from bridge.zenoh.pubsub import LatestSubscriber, SubscriberClosedError
from bridge.zenoh.session import ZenohSettings, open_session

DEFAULT_VEHICLE = "sim"  # the daemon's default `<vehicle>` key chunk
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # the daemon's default listen endpoint
DEFAULT_TIMEOUT = 3.0  # s; the daemon publishes at 1 Hz
# Pipeline order of the stages whose latency the daemon reports; others follow alphabetically.
STAGE_ORDER = (
    "camera", "decode", "vision", "perception", "perception_compute", "plan", "control_compute", "mpc",
    "envelope", "mpc_to_can", "can", "can_tx", "camera_to_can", "end_to_end", "total",
)  # fmt: skip
# `<stage>_<statistic>` latency keys (the daemon's `mpc_p50`, `mpc_p99`) share one row per stage.
_STAT_KEY = re.compile(r"(?P<stage>.+)_(?P<stat>p\d+(?:\.\d+)?|max|min|mean)")


def add_status_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `status` command to an argparse subparsers object."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "status", help="live health of a running daemon (lvd/<vehicle>/status)"
    )
    parser.add_argument("--vehicle", default=DEFAULT_VEHICLE, help=f"Zenoh vehicle name (default {DEFAULT_VEHICLE})")
    add_zenoh_endpoints(
        parser,
        listen_help=None,
        connect_help=f"the daemon's Zenoh endpoint, loopback only (default {DEFAULT_CONNECT}; repeatable)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML or JSON file whose [zenoh] table is this session (mutual TLS: tls.*); --zenoh-connect replaces "
        "its endpoints",
    )
    parser.add_argument("--watch", action="store_true", help="keep printing each status until Ctrl-C")
    parser.add_argument("--count", type=int, default=None, help="exit after N statuses (implies --watch)")
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT, help=f"s to wait for a status (default {DEFAULT_TIMEOUT:g})"
    )
    parser.add_argument("--json", action="store_true", help="print the raw message as JSON, one line each")
    return parser


def run_status_command(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """Run a parsed `status` command: 0 once shown, 1 when no status arrived in time, 2 on bad arguments."""
    out = sys.stdout if out is None else out
    problem = None
    if not args.timeout > 0:
        problem = f"--timeout must be positive, got {args.timeout:g}"
    elif args.count is not None and args.count < 1:
        problem = f"--count must be at least 1, got {args.count}"
    else:
        try:
            key_expr(args.vehicle, Status)
            settings = client_settings(args.config, args.zenoh_connect, default_connect=DEFAULT_CONNECT, mode="peer")
        except ValidationError as exc:
            problem = "; ".join(error["msg"].removeprefix("Value error, ") for error in exc.errors())
        except ValueError as exc:
            problem = str(exc)
    if problem is not None:
        print(f"lvd status: error: {problem}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_status(args, settings, settings.connect, out))
    except KeyboardInterrupt:
        return 130


async def _status(args: argparse.Namespace, settings: ZenohSettings, connect: list[str], out: TextIO) -> int:
    watch = args.watch or (args.count is not None and args.count > 1)
    limit = args.count if args.count is not None else (None if watch else 1)
    where = f"lvd/{args.vehicle}/status at {', '.join(connect)}"
    stop = _stop_on_signals() if watch else asyncio.Event()
    # on a terminal --watch redraws one status in place (rich); piped, every status is printed
    redraw = watch and not args.json and out.isatty()
    live = Live(console=Console(file=out), auto_refresh=False, transient=False) if redraw else None
    with open_session(settings) as session, live if live is not None else contextlib.nullcontext():
        async with LatestSubscriber(session, args.vehicle, Status) as sub:
            shown = 0
            silent = False  # a "no status" warning was printed for the current gap
            while limit is None or shown < limit:
                try:
                    status = await _next_or_stop(sub, stop, args.timeout)
                except TimeoutError:
                    if shown == 0:
                        message = f"no daemon publishing on {where} within {args.timeout:g} s"
                        print(f"lvd status: {message}{_rejected_text(sub)}", file=sys.stderr)
                        return 1
                    if not silent:
                        print(f"lvd status: no status for {args.timeout:g} s on {where}", file=sys.stderr)
                        silent = True
                    continue
                except SubscriberClosedError:
                    break
                if status is None:  # stopped by a signal
                    break
                silent = False
                if args.json:
                    print(status.model_dump_json(), file=out, flush=True)
                elif live is not None:
                    live.update(Text(format_status(status, now=time.time())), refresh=True)
                else:
                    if shown:
                        print(file=out)
                    print(format_status(status, now=time.time()), file=out, flush=True)
                shown += 1
    return 0


def _stop_on_signals() -> asyncio.Event:
    """SIGINT/SIGTERM end `--watch`; off the main thread (no signal handlers) only `--count` does."""
    try:
        return stop_event()
    except (RuntimeError, ValueError, NotImplementedError):
        return asyncio.Event()


async def _next_or_stop(sub: LatestSubscriber[Status], stop: asyncio.Event, timeout: float) -> Status | None:
    """The next status; None once `stop` is set; TimeoutError after `timeout` s without one."""
    receive = asyncio.ensure_future(sub.next(timeout))
    stopped = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait((receive, stopped), return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (receive, stopped):
            task.cancel()
    if receive.done() and not receive.cancelled():
        return receive.result()  # raises its TimeoutError / SubscriberClosedError
    return None


def _rejected_text(sub: LatestSubscriber[Status]) -> str:
    if not sub.rejected:
        return ""
    reasons = ", ".join(f"{reason} x{count}" for reason, count in sorted(sub.rejected.items()))
    return f" ({sum(sub.rejected.values())} invalid payload(s) rejected: {reasons})"


# -- formatting (pure) --------------------------------------------------------------------------


def format_status(status: Status, *, now: float | None = None) -> str:
    """`status` as readable text; `now` (s since the epoch) adds how old it is.

    Shows the fields a Status may carry beyond the basic ones (policy, reasons, values, a `mpc`
    summary, per-input freq_ok / expected_hz, per-stage latency percentiles) when present."""
    published = datetime.fromtimestamp(status.stamp, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    age = f", {max(0.0, now - status.stamp):.1f} s ago" if now is not None else ""
    policy = getattr(status, "policy", "")
    lines = [
        f"state: {status.state}"
        + (f"  policy: {policy}" if policy else "")
        + f"  (seq {status.seq}, {published} UTC{age})"
    ]
    reasons: Iterable[str] = getattr(status, "reasons", None) or getattr(status, "degraded_reasons", None) or ()
    reasons = list(reasons)
    if reasons:
        lines.append("degraded because:")
        lines.extend(f"  - {reason}" for reason in reasons)
    if status.inputs:
        lines.append("inputs:")
        lines.extend("  " + row for row in _table(_input_rows(status.inputs)))
    if status.latencies_ms:
        lines.append("latencies (ms):")
        rows = _latency_rows(status.latencies_ms)
        width = max(len(stage) for stage, _ in rows)
        lines.extend(f"  {stage.ljust(width)}  {text}" for stage, text in rows)
    mpc = getattr(status, "mpc", None)
    groups = _counter_groups(status.counters)
    mpc_counters = groups.pop("mpc", {})
    if mpc is not None or mpc_counters:
        fields = _fields(mpc) | mpc_counters
        lines.append("mpc: " + "  ".join(f"{k} {_number(v)}" for k, v in fields.items()))
    faults = groups.pop("fault", {})
    if faults:
        lines.append("faults: " + "  ".join(f"{k} {v}" for k, v in faults.items()))
    if groups:
        lines.append("counters:")
        for group, counts in groups.items():
            lines.append(f"  {group}: " + "  ".join(f"{k} {v}" if k else str(v) for k, v in counts.items()))
    values: dict[str, float] = getattr(status, "values", None) or {}
    if values:
        lines.append("values: " + "  ".join(f"{k} {_number(v)}" for k, v in sorted(values.items())))
    commands = getattr(status, "commands", None) or ()
    if commands:  # the engage key's latest commands, newest last
        lines.append("commands:")
        lines.extend(
            f"  {c.command or '?'} from {c.key_id or '?'} (counter {c.counter}): {c.outcome}"
            + (f": {c.reason}" if c.reason else "")
            for c in commands
        )
    return "\n".join(lines)


def _input_rows(inputs: dict[str, InputHealth]) -> list[list[str]]:
    rows = [["input", "alive", "rate Hz", "age s", "rejected", "dropped"]]
    for name, health in sorted(inputs.items()):
        rate = f"{health.rate_hz:.1f}"
        expected = getattr(health, "expected_hz", None)
        if expected:
            rate += f"/{expected:g}"
        if getattr(health, "freq_ok", True) is False:
            rate += " LOW"
        age = "never" if health.age_s is None else f"{health.age_s:.3f}"
        rows.append([name, "yes" if health.alive else "NO", rate, age, str(health.rejected), str(health.dropped)])
    return rows


def _table(rows: list[list[str]]) -> list[str]:
    """Rows padded into columns: the first left-aligned, the others right-aligned."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    out = []
    for row in rows:
        cells = [row[0].ljust(widths[0])] + [cell.rjust(w) for cell, w in zip(row[1:], widths[1:], strict=True)]
        out.append("  ".join(cells).rstrip())
    return out


def _latency_rows(latencies: dict[str, Any]) -> list[list[str]]:
    """One row per stage, in pipeline order: `[stage, "p50 3.20  p99 5.10"]` (ms)."""
    stages: dict[str, list[str]] = {}
    for key, value in latencies.items():
        match = _STAT_KEY.fullmatch(key)
        if match is not None and isinstance(value, int | float):
            stages.setdefault(match["stage"], []).append(f"{match['stat']} {value:6.2f}")
        else:
            stages.setdefault(key, []).append(_latency_text(value))
    rank = {stage: i for i, stage in enumerate(STAGE_ORDER)}
    order = sorted(stages, key=lambda stage: (rank.get(stage, len(rank)), stage))
    return [[stage, "  ".join(sorted(stages[stage], key=_stat_rank))] for stage in order]


def _stat_rank(text: str) -> tuple[int, float]:
    """Plain value, min, mean, percentiles (ascending), max."""
    stat = text.split(" ", 1)[0]
    percentile = re.fullmatch(r"p(\d+(?:\.\d+)?)", stat)
    if percentile is not None:
        return (2, float(percentile[1]))
    return ({"min": 0, "mean": 1, "max": 3}.get(stat, -1), 0.0)


def _latency_text(value: object) -> str:
    """A latency in ms: a number, or percentiles of an object with p50_ms / p99_ms / max_ms."""
    if isinstance(value, int | float):
        return f"{value:.2f}"
    parts = [f"{label} {getattr(value, attr):6.2f}" for attr, label in _PERCENTILES if hasattr(value, attr)]
    return "  ".join(parts) if parts else str(value)


_PERCENTILES = (("p50_ms", "p50"), ("p99_ms", "p99"), ("max_ms", "max"))


def _counter_groups(counters: dict[str, int]) -> dict[str, dict[str, int]]:
    """`can.tx`, `can.rx`, `fault.ecu` -> {"can": {"tx": .., "rx": ..}, "fault": {"ecu": ..}}."""
    groups: dict[str, dict[str, int]] = {}
    for name, count in sorted(counters.items()):
        group, _, rest = name.partition(".")
        groups.setdefault(group, {})[rest] = count
    return groups


def _fields(model: object) -> dict[str, object]:
    if model is None:
        return {}
    dump = getattr(model, "model_dump", None)
    fields = dump() if callable(dump) else vars(model)
    return {str(k): v for k, v in fields.items() if not isinstance(v, dict | list | tuple)}


def _number(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value)
    return f"{value:.4g}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lvd", description="LVD-NMPC daemon status")
    add_status_command(parser.add_subparsers(dest="command", required=True))
    add_verbosity(parser)
    args = parser.parse_args(["status", *(sys.argv[1:] if argv is None else argv)])
    apply_verbosity(parser, args)
    configure_logging(args.verbose, quiet=args.quiet)
    return run_status_command(args)


if __name__ == "__main__":
    sys.exit(main())
