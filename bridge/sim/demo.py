"""`lvd demo`: the simulated vehicle and the daemon in one process, over real loopback Zenoh and a
python-can virtual bus, driving one route to its goal with the shipped weights.

The simulator (`SimService`: world, camera, plant, simulated ECUs) listens on a loopback Zenoh
endpoint; the daemon connects to it as it would to the car's router, and the two share a python-can
virtual bus the way a controller and its ECUs share a CAN bus. Nothing but the bus object and the
process is shared: every message crosses Zenoh, every command crosses CAN with its E2E protection.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.can.bus import CanSettings
from bridge.can.safety import EngagementState
from bridge.daemon.config import DaemonSettings, load_settings
from bridge.daemon.daemon import Daemon
from bridge.daemon.policy_setup import build_daemon
from bridge.daemon.status import status_line
from bridge.record.log_writer import LogWriter
from bridge.runtime.aio import wait_event
from bridge.sim.service import SimService
from bridge.zenoh.session import ZenohSettings, free_loopback_port
from perception.frames import JPEG_QUALITY
from vehicle.sim.metrics import demo_errors
from vehicle.sim.routes import params_for
from vehicle.sim.world import Outcome

DEFAULT_ROUTE = "straight"
DEFAULT_SEED = 1_000_002  # an evaluation seed (obstacles the networks never saw): two to go round
# The demo's default policy: the paper's method with the shipped weights (on the ten demo worlds,
# seeds 1,000,000-009, it ends at the goal or stopped before a wall in each in simulated time, `lvd
# eval --fast --routes straight --trials 10`; in real time that holds only where the host keeps the
# daemon's latency low: docs/evaluation.md)
DEFAULT_POLICY = "lvd-nmpc"
REPORT_PERIOD = 1.0  # s between status lines
SAMPLE_PERIOD = 0.05  # s between trajectory samples for the summary
TRUTH_EVERY = 4  # samples between the simulator's obstacles in the log (5 Hz: they move slowly)
SETTLE_S = 0.5  # s the demo runs on after the goal or a crash, so the log shows the stop
MAX_REENGAGEMENTS = 2  # the demo's operator engages again after a minimum-risk stop at most this often
REENGAGE_PERIOD_S = 1.0  # s between its tries while the daemon refuses (an input still unhealthy)


@dataclass
class DemoResult:
    route: str
    policy: str
    seed: int
    outcome: Outcome
    duration_s: float  # simulated time driven, s
    distance_m: float  # arc length reached along the route, m
    route_length_m: float
    avg_speed: float  # m/s
    e_xy: float | None  # speed-weighted position error against the expert, m
    e_c: float | None  # curvature error, 1/m
    latency_ms: dict[str, float]
    log_dir: Path | None
    endpoint: str
    counters: dict[str, int] = field(default_factory=dict)
    stops: tuple[str, ...] = ()  # the reasons of the minimum-risk stops, in order
    reengaged: int = 0  # how often the demo's operator engaged again after one
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # t, x, y, heading, speed
    curvature: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # t, c predicted

    @property
    def goal_reached(self) -> bool:
        return self.outcome is Outcome.GOAL

    @property
    def crashed(self) -> bool:
        return self.outcome in (Outcome.COLLISION, Outcome.OFF_ROAD)


# The demo runs the simulator and the daemon in one process: the simulator's 100 Hz odometry
# thread shares the GIL with its renderer and the daemon, and with the other core busy its rate
# falls to ~50 Hz and single gaps reach ~110 ms (measured on two cores), which trips a vehicle's
# limits (80 % of the rate, 10 periods) while nothing is wrong with the drive. On a vehicle the
# odometry comes from its own node; the demo's limits are looser (`--set` still overrides them).
DEMO_HEALTH = {"health.min_rate_fraction": 0.25, "health.stale_periods": 20.0}


def demo_settings(
    policy: str,
    route: str,
    endpoint: str,
    can_channel: str,
    out: Path,
    overrides: tuple[str, ...] = (),
    foxglove: str | None = None,
) -> DaemonSettings:
    """The daemon's configuration for the demo: the embedded defaults plus the demo's wiring
    (`foxglove`: HOST:PORT of the live view, None: off)."""
    preset = params_for(route).name
    live = {} if foxglove is None else {"foxglove.enabled": True, "foxglove.endpoint": foxglove}
    return load_settings(
        overrides=overrides,
        cli={
            **live,
            "policy": policy,
            "vehicle_preset": preset,
            "zenoh": {"listen": [], "connect": [endpoint]},
            "can.interface": "virtual",
            "can.channel": can_channel,
            "engage.mode": "auto",
            "log.directory": str(out),
            "log.run_name": f"demo-{policy}-{route}",
            **DEMO_HEALTH,
        },
    )


@dataclass
class _Operator:
    """The demo's safety driver. The daemon never re-engages by itself after a minimum-risk stop;
    on a vehicle a person does. The demo does it for them once the car stands still and the daemon
    accepts (its inputs healthy again), at most MAX_REENGAGEMENTS times, so that one starved moment
    of a loaded machine does not end the drive; every stop and its reason is in the summary."""

    say: Callable[[str], None]
    stops: list[str] = field(default_factory=list)
    reengaged: int = 0
    _state: EngagementState = EngagementState.DISENGAGED
    _next_try: float = 0.0

    def step(self, daemon: Daemon) -> None:
        state = daemon.bridge.state
        if state is EngagementState.DEGRADED and self._state is not EngagementState.DEGRADED:
            reason = "; ".join(daemon.status().reasons) or "unknown"
            self.stops.append(reason)
            self.say(f"lvd demo: minimum-risk stop: {reason}")
        if state is EngagementState.ENGAGED and self._state in (EngagementState.DEGRADED, EngagementState.SAFE_STOP):
            self.reengaged += 1
            self.say(f"lvd demo: engaged again after the stop ({self.reengaged} of at most {MAX_REENGAGEMENTS})")
        self._state = state
        now = time.monotonic()
        if state is not EngagementState.SAFE_STOP or len(self.stops) > MAX_REENGAGEMENTS or now < self._next_try:
            return
        self._next_try = now + REENGAGE_PERIOD_S
        daemon.request_engage(True, "demo operator, after a minimum-risk stop")  # refused while unhealthy


def demo_sim(
    settings: DaemonSettings,
    route: str,
    seed: int,
    endpoint: str,
    channel: str,
    camera_hz: float = 20.0,
    jpeg_quality: int = JPEG_QUALITY,
) -> SimService:
    """The simulated vehicle of the demo: listening on `endpoint`, its ECUs on virtual `channel`."""
    return SimService(
        ZenohSettings(listen=[endpoint]),
        CanSettings(interface="virtual", channel=channel),
        route,
        seed,
        vehicle=settings.vehicle,
        params=params_for(route),
        camera_hz=camera_hz,
        jpeg_quality=jpeg_quality,
    )


async def run_demo(
    *,
    route: str = DEFAULT_ROUTE,
    policy: str = DEFAULT_POLICY,
    seed: int = DEFAULT_SEED,
    duration: float | None = None,
    out: Path = Path("logs"),
    endpoint: str | None = None,
    overrides: tuple[str, ...] = (),
    report: Callable[[str], None] | None = None,
    stop: asyncio.Event | None = None,
    camera_hz: float = 20.0,
    foxglove: str | None = None,
    jpeg_quality: int = JPEG_QUALITY,
) -> DemoResult:
    """Drive `route` until the goal, a crash, `duration` s or `stop`; the summary. `foxglove`:
    HOST:PORT of a live view of the daemon's log (None: none); `jpeg_quality`: the simulated
    camera's (lower: a smaller log, as `examples/make_example_log.py` uses)."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_loopback_port()}"
    channel = f"lvd-demo-{os.getpid()}-{time.monotonic_ns()}"
    settings = demo_settings(policy, route, endpoint, channel, out, overrides, foxglove)
    params = params_for(route)
    sim = demo_sim(settings, route, seed, endpoint, channel, camera_hz, jpeg_quality)
    say = report or (lambda _line: None)
    samples: list[tuple[float, float, float, float, float]] = []
    curv: list[tuple[float, float]] = []
    daemon = build_daemon(settings, params)
    async with sim:
        say(f"lvd demo: {policy} on {route} (seed {seed}), {params.name}; simulator listens on {endpoint}")
        async with daemon:
            if daemon.log is not None:
                say(f"lvd demo: logging to {daemon.log.run_dir}")
            if daemon.live_view is not None:
                say(f"lvd demo: live view on {daemon.live_view.url} (Foxglove: Open connection > Foxglove WebSocket)")
            t_end: float | None = None
            t_start = sim.sim_time  # the daemon took this long to start (the perception process loads torch)
            operator = _Operator(say)
            next_report = time.monotonic() + REPORT_PERIOD
            while True:
                await wait_event(stop or asyncio.Event(), SAMPLE_PERIOD)
                pose, v = sim.plant.pose, sim.plant.speed
                samples.append((sim.sim_time, *pose, v))
                if daemon.log is not None and len(samples) % TRUTH_EVERY == 0:
                    _log_truth(daemon.log, sim)
                if daemon.perception is not None:
                    curv.append((sim.sim_time, daemon.perception.c))
                if time.monotonic() >= next_report:
                    next_report += REPORT_PERIOD
                    say(
                        f"t {sim.sim_time:6.1f} s  s {sim.s:7.1f}/{sim.road.length:.0f} m  "
                        + status_line(daemon.status())
                    )
                if sim.outcome is Outcome.RUNNING:
                    operator.step(daemon)
                if (stop is not None and stop.is_set()) or (
                    duration is not None and sim.sim_time - t_start >= duration
                ):
                    break
                if sim.outcome is not Outcome.RUNNING:
                    t_end = t_end or sim.sim_time + SETTLE_S
                    if sim.sim_time >= t_end:
                        break
            counters = dict(daemon.status().counters)  # the daemon's, its inputs', CAN's and the GC's
        log_dir = daemon.log.run_dir if daemon.log is not None else None
    traj = np.array(samples) if samples else np.zeros((0, 5))
    outcome = sim.outcome if sim.outcome is not Outcome.RUNNING else Outcome.TIMEOUT
    driven = float(traj[-1, 0] - traj[0, 0]) if len(traj) > 1 else 0.0
    e_xy, e_c = _errors(sim, traj, np.array(curv) if curv else np.zeros((0, 2)))
    return DemoResult(
        route=route,
        policy=policy,
        seed=seed,
        outcome=outcome,
        duration_s=driven,
        distance_m=sim.s if sim.outcome_s is None else sim.outcome_s,  # where it ended, not after the settling
        route_length_m=sim.road.length,
        avg_speed=sim.s / driven if driven > 0 else 0.0,
        e_xy=e_xy,
        e_c=e_c,
        latency_ms=daemon.latency.summary(),
        log_dir=log_dir,
        endpoint=endpoint,
        counters=counters,
        stops=tuple(operator.stops),
        reengaged=operator.reengaged,
        trajectory=traj,
        curvature=np.array(curv) if curv else np.zeros((0, 2)),
    )


def _log_truth(writer: LogWriter, sim: SimService) -> None:
    """The simulator's obstacles now, in the daemon's log (the scene's truth beside its detections)."""
    boxes = [(b.x, b.y, b.heading, b.length, b.width, b.height) for b in sim.world.boxes(sim.sim_time)]
    writer.write_scene_truth(boxes, stamp=time.time())


def _errors(sim: SimService, traj: np.ndarray, curv: np.ndarray) -> tuple[float | None, float | None]:
    """e_xy and e_c against the expert's drive of the same world (None when unavailable)."""
    if len(traj) < 3:
        return None, None
    return demo_errors(sim.world, traj, curv)


def format_summary(result: DemoResult) -> str:
    lat = result.latency_ms

    def ms(key: str) -> str:
        value = lat.get(key)
        return "-" if value is None or not math.isfinite(value) else f"{value:.1f}"

    lines = [
        "",
        f"lvd demo summary: {result.policy} on {result.route} (seed {result.seed})",
        f"  outcome        {result.outcome.name.lower()}"
        + ("  (goal reached)" if result.goal_reached else "")
        + ("  (CRASH)" if result.crashed else ""),
        f"  crashes        {int(result.crashed)}",
        f"  stops          {len(result.stops)}"
        + (f" (engaged again {result.reengaged}x)" if result.reengaged else "")
        + "".join(f"\n                 {reason}" for reason in result.stops),
        f"  distance       {result.distance_m:.1f} of {result.route_length_m:.1f} m in {result.duration_s:.1f} s",
        f"  average speed  {result.avg_speed:.2f} m/s",
        f"  e_xy           {'-' if result.e_xy is None else f'{result.e_xy:.3f} m'}",
        f"  e_c            {'-' if result.e_c is None else f'{result.e_c:.4f} 1/m'}",
        f"  latency        camera->CAN p50 {ms('camera_to_can_p50')} ms, p99 {ms('camera_to_can_p99')} ms; "
        f"vision p50 {ms('vision_p50')} ms; MPC compute p99 {ms('control_compute_p99')} ms",
    ]
    if result.log_dir is not None:
        lines += [
            f"  log            {result.log_dir}",
            "",
            "Open the log in Foxglove: File > Open local file... and pick the .mcap files in that folder",
            "(camera, poses, paths, the scene and the log panel use Foxglove's own schemas; "
            "the rest is JSON with its schema).",
            f"Inspect it:  lvd log info {result.log_dir}",
            f"Replay it:   lvd replay play {result.log_dir}   (to a daemon started with `lvd run`)",
        ]
    return "\n".join(lines)
