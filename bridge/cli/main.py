"""The `lvd` command line."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from importlib import metadata
from typing import Any

import argcomplete

from bridge.can.bus import CanSettings, CanSetupError
from bridge.cli.conventions import add_preset, add_verbosity, apply_verbosity
from bridge.cli.registry import registered
from bridge.runtime.aio import wait_event
from bridge.runtime.log_lines import configure_logging
from bridge.runtime.periodic import prefer_timely_threads
from bridge.runtime.stop_signal import stop_event
from bridge.sim.can_bench import run_bench
from bridge.sim.ecu_service import EcuService
from perception.weight_files import SHIPPED_FILES, default_weights, describe
from vehicle.params import preset

BENCH_CHANNEL = "lvd-bench"  # python-can virtual channel of the in-process bench
SIM_CHANNEL = "lvd-sim"  # python-can virtual channel of `lvd sim run`
ECU_REPORT_PERIOD = 1.0  # s between ecu-sim status lines
DISTRIBUTION = "lvd-nmpc"
VERSION_DEPS = ("torch", "eclipse-zenoh", "python-can", "osqp", "mcap", "numpy")  # in `lvd --version -v`


def _add_can_arguments(parser: argparse.ArgumentParser, *, default_interface: str | None) -> None:
    group = parser.add_argument_group("CAN bus (python-can conventions; unset -> CAN_* env / ~/.canrc)")
    group.add_argument(
        "--interface", default=default_interface, help="python-can interface (socketcan, pcan, virtual...)"
    )
    group.add_argument("--channel", default=None, help="channel, e.g. vcan0 or can0")
    group.add_argument("--bitrate", type=int, default=None, help="bit/s (interfaces that need it)")
    group.add_argument("--can-config-context", default=None, help="section of the python-can config file")


def _can_settings(args: argparse.Namespace, default_channel: str | None = None) -> CanSettings:
    channel = args.channel
    if channel is None and args.interface == "virtual":
        channel = default_channel
    return CanSettings(
        interface=args.interface,
        channel=channel,
        bitrate=args.bitrate,
        config_context=args.can_config_context,
    )


def _requested(argv: Sequence[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `argv`, only the command it names gets its full arguments (the other
    commands are listed for --help without importing their modules)."""
    parser = argparse.ArgumentParser(prog="lvd", description="LVD-NMPC vehicle control service")
    parser.add_argument(
        "--version", action="store_true", help="print the version and exit (with -v: the weights and dependencies)"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="CAN bench: scripted manoeuvre through the bridge to simulated ECUs")
    _add_can_arguments(bench, default_interface="virtual")
    add_preset(bench, default="passenger-car", old_vehicle=True)
    bench.add_argument("--duration", type=float, default=10.0, help="s (default 10)")
    bench.add_argument(
        "--external-ecus", action="store_true", help="do not start in-process ECUs (run `lvd ecu-sim` elsewhere)"
    )

    ecu = sub.add_parser("ecu-sim", help="simulated steering and powertrain ECUs on a CAN bus")
    _add_can_arguments(ecu, default_interface=None)
    add_preset(ecu, default="passenger-car", old_vehicle=True)
    ecu.add_argument("--duration", type=float, default=None, help="s; default: until SIGINT/SIGTERM")

    wanted = None if argv is None else _requested(argv)
    for lazy in registered():
        if argv is None or wanted in lazy.commands:
            add = getattr(importlib.import_module(lazy.module), lazy.add)
            add(sub, _add_can_arguments) if lazy.can else add(sub)
        else:
            for name, text in zip(lazy.commands, lazy.help.split(" | "), strict=True):
                stub = sub.add_parser(name, help=text, add_help=False)
                stub.add_argument("rest", nargs=argparse.REMAINDER)
    add_verbosity(parser)
    return parser


def _run_lazy(args: argparse.Namespace) -> int | None:
    for lazy in registered():
        if args.command in lazy.commands:
            run: Any = getattr(importlib.import_module(lazy.module), lazy.run)
            if lazy.module == "bridge.cli.sim":
                settings = _can_settings(args, SIM_CHANNEL) if args.sim_command == "run" else None
                return int(run(args, settings))
            return int(run(args))
    return None


async def _bench(args: argparse.Namespace) -> int:
    settings = _can_settings(args, BENCH_CHANNEL)
    params = preset(args.preset)
    print(f"lvd bench: {params.name} on {settings.describe()}, {args.duration:.1f} s", flush=True)
    result = await run_bench(
        params,
        settings,
        None if args.external_ecus else settings,
        duration=args.duration,
        report=lambda line: print(line, flush=True),
    )
    return 0 if result.engaged else 1


async def _ecu_sim(args: argparse.Namespace) -> int:
    settings = _can_settings(args)
    params = preset(args.preset)
    stop = stop_event(args.duration)
    async with EcuService(settings, params) as service:
        print(f"lvd ecu-sim: {params.name} ECUs on {settings.describe()}", flush=True)
        while not stop.is_set():
            await wait_event(stop, ECU_REPORT_PERIOD)
            eps, pt = service.steering, service.powertrain
            print(
                f"EPS {eps.state.name}/{eps.fault.name} angle {eps.angle:+.3f} rad  "
                f"PT {pt.state.name}/{pt.fault.name} speed {pt.speed:5.2f} m/s  "
                f"controller={eps.controller_state} rx={service.link.counters['rx']} "
                f"rejected={eps.monitor.rejected + pt.monitor.rejected}",
                flush=True,
            )
    return 0


def version_text(verbose: bool) -> str:
    """`lvd --version`: the package's version; with -v the weight files the defaults load (path,
    SHA-256, sidecar check) and the versions of the main dependencies, for a bug report."""
    lines = [f"lvd {metadata.version(DISTRIBUTION)}"]
    if verbose:
        lines += [f"{kind} weights: {describe(default_weights(kind))}" for kind in SHIPPED_FILES]
        deps = ", ".join(f"{d} {metadata.version(d)}" for d in VERSION_DEPS)
        lines.append(f"python {sys.version.split()[0]}, {deps}")
    return "\n".join(lines)


def _wants_version(words: Sequence[str]) -> bool:
    """--version before any subcommand (the subcommand is otherwise required)."""
    command = _requested(words)
    head = words if command is None else words[: list(words).index(command)]
    return "--version" in head


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:
        # the reader went away (`lvd status --watch | head -3`): no traceback, and nothing more to
        # write (the interpreter's own flush at exit would fail again); 128 + SIGPIPE, as a shell says
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _main(argv: Sequence[str] | None) -> int:
    words = list(argv) if argv is not None else sys.argv[1:]
    if _wants_version(words):
        print(version_text("-v" in words or "--verbose" in words))
        return 0
    if argv is None and "_ARGCOMPLETE" in os.environ:
        # shell completion (`eval "$(register-python-argcomplete lvd)"`): the parser of the command
        # being typed (the others as names only: importing them all would take seconds a Tab);
        # argcomplete answers and exits here
        typed = os.environ.get("COMP_LINE", "").split()[1:]
        argcomplete.autocomplete(build_parser(typed))
    parser = build_parser(words)
    args = parser.parse_args(words)
    args.argv = words  # the exact command, for reports
    apply_verbosity(parser, args)
    configure_logging(args.verbose, quiet=args.quiet)
    if not args.verbose:
        logging.getLogger("can").setLevel(logging.WARNING)  # python-can's INFO chatter per socket
    if args.command in ("run", "engage", "demo", "sim", "bench", "ecu-sim"):
        prefer_timely_threads()
    try:
        result = _run_lazy(args)
        if result is not None:
            return result
        runner = {"bench": _bench, "ecu-sim": _ecu_sim}[args.command]
        return asyncio.run(runner(args))
    except CanSetupError as exc:
        print(f"lvd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
