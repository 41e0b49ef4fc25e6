"""`lvd run` (the vehicle daemon) and `lvd demo` (`lvd engage`: bridge.cli.engage)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path
from typing import Any

import zenoh

from bridge.can.bus import CanSetupError
from bridge.cli.conventions import add_out, add_preset, add_zenoh_endpoints
from bridge.daemon.config import ConfigError, DaemonSettings, load_settings, settings_json
from bridge.daemon.config_toml import settings_toml
from bridge.daemon.perception_process import PerceptionProcessError
from bridge.daemon.policy_setup import build_daemon
from bridge.record.live_view import DEFAULT_ENDPOINT as LIVE_VIEW_ENDPOINT
from bridge.runtime.log_lines import configure_logging
from bridge.runtime.periodic import prefer_timely_threads
from bridge.runtime.stop_signal import stop_event
from bridge.sim.demo import DEFAULT_POLICY, DEFAULT_ROUTE, DEFAULT_SEED, format_summary, run_demo
from control.policies.factory import PolicyError
from control.policies.interface import POLICY_NAMES
from perception.weight_files import WeightsError, verify
from vehicle.params import preset
from vehicle.sim.routes import route_names

log = logging.getLogger(__name__)


def _add_daemon_overrides(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", choices=POLICY_NAMES, default=None, help="driving policy (default lvd-nmpc)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any configuration key, e.g. --set mpc.horizon_steps=20 (repeatable)",
    )


def add_run_commands(subparsers: Any, add_can_arguments: Any) -> None:
    run = subparsers.add_parser(
        "run",
        help="the vehicle daemon: Zenoh in, vision + MPC, CAN out, everything logged",
        description="Configuration: --config FILE (TOML or JSON), then LVD_* environment variables "
        "(LVD_CAN__CHANNEL=vcan0), then the options below; see README 'Configuration'.",
    )
    run.add_argument("--config", type=Path, default=None, help="TOML or JSON configuration file")
    run.add_argument("--check-config", action="store_true", help="validate the configuration, print it, exit")
    run.add_argument(
        "--format",
        choices=["json", "toml"],
        default="json",
        help="--check-config's output: json (default) or toml (loads back with --config)",
    )
    add_preset(run, default=None, help="the vehicle preset (default: the configuration's, passenger-car)")
    run.add_argument("--vehicle", default=None, help="the <vehicle> chunk of the Zenoh keys (default sim)")
    add_zenoh_endpoints(
        run, listen_help="Zenoh endpoint to listen on (loopback)", connect_help="Zenoh endpoint to connect to"
    )
    run.add_argument("--log-dir", type=Path, default=None, help="log directory (default logs/)")
    run.add_argument("--no-log", action="store_true", help="do not write an MCAP log")
    run.add_argument("--engage", choices=["manual", "auto"], default=None, help="engage mode (default manual)")
    run.add_argument("--duration", type=float, default=None, help="s; default: until SIGINT/SIGTERM")
    _add_foxglove(run)
    _add_daemon_overrides(run)
    add_can_arguments(run, default_interface=None)

    demo = subparsers.add_parser(
        "demo", help="the closed-loop demo: simulator + daemon in one process, over loopback Zenoh and virtual CAN"
    )
    demo.add_argument("--route", choices=route_names(), default=DEFAULT_ROUTE)
    demo.add_argument(
        "--policy",
        choices=POLICY_NAMES,
        default=DEFAULT_POLICY,
        help=f"driving policy (default {DEFAULT_POLICY})",
    )
    demo.add_argument("--seed", type=int, default=DEFAULT_SEED, help="obstacle seed (default: an evaluation seed)")
    demo.add_argument("--duration", type=float, default=None, help="simulated s; default: until goal or crash")
    add_out(demo, type=Path, default=Path("logs"), help="log directory (default logs/)", old_output=False)
    add_zenoh_endpoints(
        demo,
        listen_help="the simulator's Zenoh endpoint (default tcp/127.0.0.1:<free port>)",
        connect_help=None,
        repeat=False,
    )
    _add_foxglove(demo)
    demo.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")


def _add_foxglove(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--foxglove",
        nargs="?",
        const=LIVE_VIEW_ENDPOINT,
        default=None,
        metavar="HOST:PORT",
        help=f"serve the logged channels live to Foxglove (Open connection > Foxglove WebSocket) on "
        f"HOST:PORT (default {LIVE_VIEW_ENDPOINT}; loopback only)",
    )


def _cli_values(args: argparse.Namespace) -> dict[str, Any]:
    values: dict[str, Any] = {
        "policy": args.policy,
        "vehicle_preset": args.preset,
        "vehicle": args.vehicle,
        "log.directory": None if args.log_dir is None else str(args.log_dir),
        "log.enabled": False if args.no_log else None,
        "foxglove.enabled": None if args.foxglove is None else True,
        "foxglove.endpoint": args.foxglove,
        "engage.mode": args.engage,
        "can.interface": args.interface,
        "can.channel": args.channel,
        "can.bitrate": args.bitrate,
        "can.config_context": args.can_config_context,
    }
    if args.zenoh_listen is not None or args.zenoh_connect is not None:
        values["zenoh.listen"] = args.zenoh_listen or []
        values["zenoh.connect"] = args.zenoh_connect or []
    return values


def run_run_command(args: argparse.Namespace) -> int:
    if args.command == "demo":
        return _demo(args)
    try:
        settings = load_settings(args.config, args.overrides, _cli_values(args))
    except ConfigError as exc:
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        if args.format == "toml":
            print(settings_toml(settings), end="")
        else:
            print(json.dumps(settings_json(settings), indent=2))
        return _check_weights(settings)
    return asyncio.run(_run(settings, args.duration))


def _check_weights(settings: DaemonSettings) -> int:
    """`--check-config`'s last step: the policy's weight file exists and matches its sidecar (and the
    configured digest); 0 when it does (or the policy has no network), 2 naming the file otherwise."""
    files = {
        "lvd-nmpc": (settings.models.lvd_weights, settings.models.lvd_weights_sha256),
        "pilotnet": (settings.models.pilotnet_weights, settings.models.pilotnet_weights_sha256),
    }
    if settings.policy not in files:
        print(f"lvd run: configuration OK ({settings.policy} loads no network)", file=sys.stderr)
        return 0
    path, expected = files[settings.policy]
    try:
        digest = verify(path, expected)
    except WeightsError as exc:
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    print(f"lvd run: configuration OK; {settings.policy} weights {path.resolve()} sha256 {digest}", file=sys.stderr)
    return 0


async def _run(settings: DaemonSettings, duration: float | None) -> int:
    prefer_timely_threads()
    params = preset(settings.vehicle_preset)
    try:
        daemon = build_daemon(settings, params)
    except PolicyError as exc:
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    stop = stop_event(duration)
    try:
        await daemon.start()
    except PerceptionProcessError as exc:
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    except CanSetupError as exc:
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the live view's port taken
        print(f"lvd run: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"lvd run: Zenoh: {exc} (endpoints {settings.zenoh.listen or settings.zenoh.connect})", file=sys.stderr)
        return 2
    endpoints = settings.zenoh.listen or settings.zenoh.connect
    log.info(
        "lvd run: %s, %s, Zenoh %s as lvd/%s/*, CAN %s, engage %s%s",
        settings.policy,
        params.name,
        endpoints,
        settings.vehicle,
        settings.can.describe(),
        settings.engage.mode,
        f", log {daemon.log.run_dir}" if daemon.log is not None else "",
    )
    if daemon.live_view is not None:
        print(f"lvd run: live view on {daemon.live_view.url} (Foxglove: Open connection > Foxglove WebSocket)")
    try:
        await stop.wait()
        # a car under control is stopped, not let go: Enable=0 would leave the ECUs holding its speed
        await daemon.stop_vehicle("shutdown requested", settings.engage.shutdown_stop_s)
    finally:
        await daemon.close()
    log.info("lvd run: stopped cleanly")
    return 0


def _demo(args: argparse.Namespace) -> int:
    async def main() -> int:
        prefer_timely_threads()
        stop = stop_event()
        try:
            result = await run_demo(
                route=args.route,
                policy=args.policy,
                seed=args.seed,
                duration=args.duration,
                out=args.out,
                endpoint=args.zenoh_listen,
                overrides=tuple(args.overrides),
                foxglove=args.foxglove,
                report=lambda line: print(line, flush=True),
                stop=stop,
            )
        except (PolicyError, ConfigError, OSError) as exc:
            print(f"lvd demo: {exc}", file=sys.stderr)
            return 2
        print(format_summary(result), flush=True)
        return 0

    return asyncio.run(main())


def configure(verbose: bool) -> None:
    configure_logging(verbose)
