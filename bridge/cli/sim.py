"""`lvd sim record` (training data in simulated time) and `lvd sim run` (the simulated vehicle in
real time on Zenoh and CAN). Wired into the `lvd` CLI by bridge/cli/main.py."""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Callable
from typing import Any

from bridge.can.bus import CanSettings
from bridge.cli.conventions import add_out, add_preset
from bridge.runtime.aio import wait_event
from bridge.runtime.stop_signal import stop_event
from bridge.sim.record import record
from bridge.sim.service import DEFAULT_VEHICLE, SimService
from bridge.zenoh.session import ZenohSettings
from vehicle.sim.routes import params_for, route_names

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"
REPORT_PERIOD = 1.0  # s between `sim run` status lines


def _routes(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in route_names()]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown route(s) {unknown}; choose from {', '.join(route_names())}")
    return names


def add_sim_commands(subparsers: Any, add_can_arguments: Callable[..., None]) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = subparsers.add_parser("sim", help="the simulated vehicle")
    sub = parser.add_subparsers(dest="sim_command", required=True)

    rec = sub.add_parser("record", help="record expert episodes in simulated time (training data)")
    rec.add_argument("--routes", type=_routes, default=None, help="comma-separated route names (default: all)")
    rec.add_argument("--episodes", type=int, required=True, help="episodes per route")
    rec.add_argument("--seed", type=int, default=0, help="first world seed (default 0)")
    add_out(rec, required=True, help="directory for the run directories")
    add_preset(rec, default="auto", auto=True, help="the vehicle preset (default: the route's own)")
    rec.add_argument("--camera-hz", type=float, default=30.0)
    rec.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")

    run = sub.add_parser("run", help="the simulated vehicle in real time: camera/odometry/route on Zenoh, ECUs on CAN")
    run.add_argument("--route", choices=route_names(), required=True)
    run.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    run.add_argument("--vehicle", default=DEFAULT_VEHICLE, help=f"Zenoh vehicle name (default {DEFAULT_VEHICLE})")
    add_preset(run, default="auto", auto=True, help="the vehicle preset (default: the route's own)")
    zenoh = run.add_argument_group("Zenoh (loopback only)")
    zenoh.add_argument("--zenoh-listen", action="append", default=None, help=f"default {DEFAULT_ZENOH_LISTEN}")
    zenoh.add_argument("--zenoh-connect", action="append", default=None)
    add_can_arguments(run, default_interface="virtual")
    run.add_argument("--camera-hz", type=float, default=30.0)
    run.add_argument("--odometry-hz", type=float, default=100.0)
    run.add_argument("--duration", type=float, default=None, help="s; default: until SIGINT/SIGTERM")
    return parser


def run_sim_command(args: argparse.Namespace, can_settings: CanSettings | None) -> int:
    if args.sim_command == "record":
        if args.episodes < 1:
            print("lvd sim record: error: --episodes must be at least 1", file=sys.stderr)
            return 2
        if args.seed < 0:
            print("lvd sim record: error: --seed must be non-negative", file=sys.stderr)
            return 2
        record(
            args.routes, args.episodes, args.seed, args.out, vehicle_preset=args.preset,
            camera_hz=args.camera_hz, jobs=args.jobs,
        )  # fmt: skip
        return 0
    assert can_settings is not None
    return asyncio.run(_run(args, can_settings))


async def _run(args: argparse.Namespace, can_settings: CanSettings) -> int:
    listen = args.zenoh_listen
    connect = args.zenoh_connect or []
    if listen is None:
        listen = [] if connect else [DEFAULT_ZENOH_LISTEN]
    try:
        zenoh_settings = ZenohSettings(listen=listen, connect=connect)
    except ValueError as exc:
        print(f"lvd sim run: error: {exc}", file=sys.stderr)
        return 2
    stop = stop_event(args.duration)
    service = SimService(
        zenoh_settings,
        can_settings,
        args.route,
        args.seed,
        vehicle=args.vehicle,
        params=params_for(args.route, args.preset),
        camera_hz=args.camera_hz,
        odometry_hz=args.odometry_hz,
    )
    async with service:
        print(
            f"lvd sim run: {args.route} seed {args.seed}, {service.params.name} as lvd/{args.vehicle}/*, "
            f"zenoh listen={listen} connect={connect}, ECUs on {can_settings.describe()}",
            flush=True,
        )
        while not stop.is_set():
            await wait_event(stop, REPORT_PERIOD)
            eps, pt = service.ecu_service.steering, service.ecu_service.powertrain
            c = service.counters
            print(
                f"t {service.sim_time:6.1f} s  s {service.s:7.1f}/{service.road.length:.1f} m  {service.outcome.name}  "
                f"EPS {eps.state.name} {eps.angle:+.3f} rad  PT {pt.state.name} {pt.speed:5.2f} m/s  "
                f"camera {c.camera} (skipped {c.camera_skipped}) odometry {c.odometry} route {c.route}",
                flush=True,
            )
    return 0
