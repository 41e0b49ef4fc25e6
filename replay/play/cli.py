"""`lvd replay play LOG` and `lvd replay diff A B`.

The `lvd` CLI (bridge/cli/main.py) wires these in with

    add_replay_commands(sub)                    # in build_parser(), `sub` = its subparsers
    if args.command == "replay":                # in main(), before the asyncio runners
        return run_replay_command(args)

Until then: `python -m replay.play.cli replay play LOG`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import termios
import tty
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from typing import Any, TextIO

from bridge.cli.conventions import add_list
from bridge.record.live_view import DEFAULT_ENDPOINT as LIVE_VIEW_ENDPOINT
from bridge.record.live_view import LiveView
from bridge.record.log_format import LogFormatError
from bridge.runtime.periodic import prefer_timely_threads
from bridge.runtime.stop_signal import stop_event
from bridge.zenoh.session import ZenohSettings
from replay.log.cli_support import run_subcommand, standalone_main
from replay.log.diff import DEFAULT_IGNORE, DEFAULT_IGNORE_TOPICS, Tolerances, diff_logs
from replay.play.live import LiveMirror
from replay.play.player import (
    INPUT_TOPICS,
    MAX_RATE,
    MIN_RATE,
    Player,
    PlayOptions,
    PlayProgress,
    progress_line,
    resolve_topics,
)
from vehicle.progress import Progress

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"  # where `lvd sim run` listens: the player stands in for it


def add_replay_commands(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `replay` command (with `play` and `diff`) to an argparse subparsers object."""
    parser: argparse.ArgumentParser = subparsers.add_parser("replay", help="play logs on Zenoh, compare logs")
    sub = parser.add_subparsers(dest="replay_command", required=True)

    play = sub.add_parser("play", help="publish a log's camera/odometry/route on Zenoh at the recorded timing")
    play.add_argument("log", help="a part-NNNN.mcap file or a run directory")
    speed = play.add_mutually_exclusive_group()
    speed.add_argument(
        "--rate", type=float, default=1.0, help=f"playback speed, {MIN_RATE:g} to {MAX_RATE:g} (default 1)"
    )
    speed.add_argument("--fast", action="store_true", help="as fast as possible")
    play.add_argument("--start", type=float, default=0.0, help="s from the log's start (default 0)")
    play.add_argument("--end", type=float, default=None, help="s from the log's start (default: its end)")
    play.add_argument("--loop", action="store_true", help="play again and again (until Ctrl-C)")
    names = ", ".join(INPUT_TOPICS)
    add_list(play, "--topics", default=None, help=f"comma-separated, only these channels ({names} or /lvd/... topics)")
    add_list(play, "--exclude", default=[], help="comma-separated, not these channels")
    play.add_argument("--vehicle", default=None, help="Zenoh key prefix lvd/<vehicle>/ (default: the log's, else sim)")
    play.add_argument(
        "--wait-for-subscribers", type=float, default=0.0, metavar="S", help="wait up to S s for a subscriber"
    )
    play.add_argument(
        "--foxglove",
        nargs="?",
        const=LIVE_VIEW_ENDPOINT,
        default=None,
        metavar="HOST:PORT",
        help=f"also serve every channel of the log live to Foxglove at the playback's pace "
        f"(default {LIVE_VIEW_ENDPOINT}; loopback only; after LOG, or --foxglove=HOST:PORT)",
    )
    zenoh = play.add_argument_group("Zenoh (loopback only, multicast scouting off)")
    zenoh.add_argument("--zenoh-listen", action="append", default=None, help=f"default {DEFAULT_ZENOH_LISTEN}")
    zenoh.add_argument("--zenoh-connect", action="append", default=None)
    play.set_defaults(replay_handler=_play)

    diff = sub.add_parser("diff", help="compare two logs channel by channel (exit 0 same, 1 differ, 2 error)")
    diff.add_argument("a")
    diff.add_argument("b")
    diff.add_argument(
        "--atol", action="append", default=[], metavar="[FIELD=]VALUE", help="absolute tolerance (default 0)"
    )
    diff.add_argument(
        "--rtol", action="append", default=[], metavar="[FIELD=]VALUE", help="relative tolerance (default 0)"
    )
    diff.add_argument(
        "--ignore",
        action="append",
        default=[],
        metavar="[TOPIC:]FIELD",
        help=f"also ignore these fields (fnmatch; default ignored: {', '.join(DEFAULT_IGNORE)})",
    )
    diff.add_argument(
        "--ignore-topic", action="append", default=[], help=f"ignore a whole channel (default {DEFAULT_IGNORE_TOPICS})"
    )
    diff.add_argument("--no-default-ignore", action="store_true", help="compare the default-ignored fields too")
    add_list(diff, "--topics", default=None, help="comma-separated, only these channels")
    diff.add_argument("--json", action="store_true", help="machine-readable output")
    diff.set_defaults(replay_handler=_diff)

    rerun = sub.add_parser(
        "rerun",
        help="re-run a drive's logged inputs through the daemon's pipeline offline (no Zenoh, no CAN) into a new log",
    )
    rerun.add_argument("log", help="a run directory or part file written by `lvd run` / `lvd demo`")
    rerun.add_argument("-o", "--out", default="logs/rerun", help="directory for the new log (default logs/rerun)")
    rerun.add_argument("--policy", default=None, help="another policy than the logged one")
    rerun.add_argument("--weights", default=None, help="another weight file than the logged configuration's")
    rerun.add_argument(
        "--diff", action="store_true", help="then diff the plans against the original (exit 1 if they differ)"
    )
    rerun.set_defaults(replay_handler=_rerun)
    return parser


def _rerun(args: argparse.Namespace) -> int:
    from pathlib import Path

    from control.policies.factory import PolicyError
    from perception.weights import WeightsError
    from replay.play.rerun import PLAN_TOPIC, RerunError, rerun_log

    try:
        report = rerun_log(
            args.log,
            args.out,
            policy=args.policy,
            weights=Path(args.weights) if args.weights else None,
            progress=lambda line: print(line, flush=True),
        )
    except (RerunError, PolicyError, WeightsError) as exc:
        print(f"lvd replay rerun: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"lvd replay rerun: {report.steps} control steps and {report.frames} frames of {report.log_duration_s:.1f} s "
        f"in {report.wall_s:.2f} s ({report.speed_x:.1f}x real time; {report.start_s:.1f} s to start) "
        f"-> {report.output}"
    )
    if report.missing_frames:
        print(f"  {report.missing_frames} perception record(s) had no camera frame in the log (skipped)")
    if report.deadline_fallbacks:
        print(f"  {report.deadline_fallbacks} step(s) fell back on the MPC deadline live; the re-run solved them")
    if report.weights_hash_logged and report.weights_hash_used != report.weights_hash_logged:
        print(f"  note: weights differ from the log's ({report.weights_hash_used} vs {report.weights_hash_logged})")
    if not args.diff or report.output is None:
        return 0
    diff = diff_logs(args.log, report.output, Tolerances(atol=1e-9), topics=[PLAN_TOPIC])
    print(diff.format())
    return 0 if diff.same else 1


def run_replay_command(args: argparse.Namespace) -> int:
    """Run a parsed `replay ...` command: play 0 / error 2; diff 0 same / 1 differ / 2 error."""
    try:
        return run_subcommand(args, "replay", (LogFormatError, OSError, ValueError))
    except KeyboardInterrupt:
        return 130


# -- play ---------------------------------------------------------------------------------------


def _play(args: argparse.Namespace) -> int:
    options = PlayOptions(
        rate=args.rate,
        fast=args.fast,
        start_s=args.start,
        end_s=args.end,
        loop=args.loop,
        topics=resolve_topics(args.topics) if args.topics else None,
        exclude=resolve_topics(args.exclude),
        vehicle=args.vehicle,
        wait_for_subscribers_s=args.wait_for_subscribers,
    )
    listen = args.zenoh_listen
    connect = args.zenoh_connect or []
    if listen is None:
        listen = [] if connect else [DEFAULT_ZENOH_LISTEN]
    settings = ZenohSettings(listen=listen, connect=connect)
    prefer_timely_threads()  # the read-ahead thread must not hold the GIL past a deadline (5 ms -> 0.5 ms)
    return asyncio.run(_play_async(args, options, settings))


async def _play_async(args: argparse.Namespace, options: PlayOptions, settings: ZenohSettings) -> int:
    out = sys.stderr
    shown = Progress("play")  # log seconds played; the bar on a terminal, lines into a pipe

    def show(progress: PlayProgress) -> None:
        shown.update(progress.position_s, progress_line(progress, options), total=progress.duration_s)

    period_s = 0.25 if out.isatty() else 1.0
    player = Player(args.log, settings, options, on_progress=show, progress_period_s=period_s)
    for line in player.damage_report():
        print(f"lvd replay play: warning: {line}", file=sys.stderr)
    stop = stop_event()
    view = None if args.foxglove is None else LiveView.open(args.foxglove)  # ValueError/OSError: exit 2
    mirror = None if view is None else LiveMirror(player, view)
    with shown:
        try:
            async with player:
                if view is not None and mirror is not None:
                    mirror.start()
                    print(
                        f"lvd replay play: live view on {view.url} (Foxglove: Open connection > Foxglove WebSocket)",
                        file=out,
                    )
                keys = ", ".join(player.keys)
                hint = "; space/Enter pauses and resumes" if sys.stdin.isatty() else ""
                where = f"listen={settings.listen} connect={settings.connect}"
                print(f"lvd replay play: {args.log} -> {keys} ({where}){hint}", file=out)
                with _pause_keys(sys.stdin, player):
                    done = asyncio.ensure_future(player.wait())
                    stopped = asyncio.ensure_future(stop.wait())
                    await asyncio.wait({done, stopped}, return_when=asyncio.FIRST_COMPLETED)
                    stopped.cancel()
                    if mirror is not None:  # its last records first (it ends after the pass), then the server
                        await asyncio.to_thread(mirror.close, 2.0 if done.done() else 0.0)
                    if view is not None:
                        view.close()
                    if done.done():
                        done.result()  # re-raise what stopped playback
                    else:
                        done.cancel()
        finally:
            if view is not None:
                view.close()  # idempotent: also when the player did not start
    p = player.progress
    counts = ", ".join(f"{t} {n}" for t, n in sorted(p.published.items()))
    print(f"lvd replay play: published {p.total} message(s) ({counts}); late {p.late}, rejected {p.rejected}", file=out)
    return 0


@contextlib.contextmanager
def _pause_keys(stdin: TextIO, player: Player) -> Iterator[None]:
    """Space or Enter on a terminal toggles pause (cbreak mode, restored on exit)."""
    if not stdin.isatty():
        yield
        return
    fd = stdin.fileno()
    saved = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()

    def on_key() -> None:
        keys = os.read(fd, 256)  # every key typed so far (not through the TextIO buffer)
        for _ in range(sum(keys.count(k) for k in (b" ", b"\n", b"\r"))):
            player.toggle_pause()

    try:
        tty.setcbreak(fd)
        loop.add_reader(fd, on_key)
        yield
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


# -- diff ---------------------------------------------------------------------------------------


def tolerance_args(atol: Sequence[str], rtol: Sequence[str]) -> tuple[float, float, dict[str, tuple[float, float]]]:
    """(default atol, default rtol, per-field (atol, rtol)) of `[FIELD=]VALUE` options."""
    default = {"atol": 0.0, "rtol": 0.0}
    fields: dict[str, dict[str, float]] = {}
    for kind, values in (("atol", atol), ("rtol", rtol)):
        for text in values:
            name, sep, value = text.rpartition("=")
            try:
                number = float(value)
            except ValueError:
                raise ValueError(f"--{kind} {text!r}: expected [FIELD=]NUMBER") from None
            if sep:
                fields.setdefault(name, {})[kind] = number
            else:
                default[kind] = number
    per_field = {
        name: (tol.get("atol", default["atol"]), tol.get("rtol", default["rtol"])) for name, tol in fields.items()
    }
    return default["atol"], default["rtol"], per_field


def _diff(args: argparse.Namespace) -> int:
    atol, rtol, per_field = tolerance_args(args.atol, args.rtol)
    base_ignore = () if args.no_default_ignore else DEFAULT_IGNORE
    base_topics = () if args.no_default_ignore else DEFAULT_IGNORE_TOPICS
    tolerances = Tolerances(
        atol=atol,
        rtol=rtol,
        per_field=per_field,
        ignore=(*base_ignore, *args.ignore),
        ignore_topics=(*base_topics, *args.ignore_topic),
    )
    report = diff_logs(args.a, args.b, tolerances, topics=args.topics)
    if args.json:
        first = report.first
        print(
            json.dumps(
                {
                    "same": report.same,
                    "first": asdict(first) if first else None,
                    "damage": report.damage,
                    "channels": [
                        {**asdict(c), "same": c.same, "divergences": [asdict(d) for d in c.divergences]}
                        for c in report.channels
                    ],
                },
                indent=2,
                default=str,
            )
        )
    else:
        print(report.format())
    return 0 if report.same else 1


def main(argv: Sequence[str] | None = None) -> int:
    return standalone_main("LVD-NMPC replay tools", add_replay_commands, run_replay_command, argv)


if __name__ == "__main__":
    sys.exit(main())
