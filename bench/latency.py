"""Benchmark: end-to-end latency of the daemon, camera publish -> the CAN frame that reflects it.

The simulated vehicle (world, camera at 20 Hz, plant, ECUs) and the daemon run in this process and
talk over real loopback Zenoh and a python-can virtual bus, with the MCAP log on, exactly as
`lvd demo` does. Peers in the same run (the default for `--minutes`, the others for half of it,
at most 2 min):
  default         - a new vision output pulls the next MPC step forward, and its command goes on
                    CAN at once (`can.event_send`, the cycle restarting from it)
  cyclic CAN only - the same, but the command waits for the next 10 ms tick
  fixed 50 Hz MPC - neither: the vision output waits for the next MPC tick, its command for the
                    next CAN tick
Measured per drive: camera publish -> first CAN command frame carrying the control step that used
that frame (p50/p99), the per-stage latencies (frame stamp -> vision out -> MPC out -> CAN), the
100 Hz CAN tick jitter (p99 of |interval - 10 ms| over the intervals that end in a cyclic tick)
and missed ticks, the event-triggered sends, the process CPU %, the host's steal time (CPU the
hypervisor gave to other guests: a slow spell that is not ours), and RSS growth after a warm-up
(a soak: the route is driven again from the start whenever it ends).
With `--foxglove`, the peers are the default with the live view off and the same with the live
view on (`foxglove.enabled`, a loopback port) and a Foxglove client connected and subscribed to
every channel (`bench/live_view_client.py`, in a process of its own, at niceness +19 and in the
SCHED_IDLE class unless `--viewer-nice` / `--viewer-class` say otherwise: Foxglove normally runs
on the engineer's computer through an SSH tunnel, not on the vehicle's), each for `--minutes`: the
issue's target is camera -> CAN p99 with the view on within 1 ms of off. `--rounds N` splits
each peer's drive into N parts driven in turn (off, on, on, off, ...): a shared machine's load
drifts over minutes, and interleaving gives both peers the same share of it; the parts are pooled,
and the mean of the rounds' p99 differences is given with its 95 % interval. The CPU of the
view's process and of the client are printed.
Targets (docs/architecture.md, "Timing budget"): camera -> CAN p99 <= 15 ms, tick jitter p99 <= 2 ms with no
missed ticks, RSS growth < 20 MB over a 10-minute soak.

Usage: .venv/bin/python bench/latency.py [--minutes 10] [--policy lvd-nmpc] [--route straight] [--foxglove]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import resource
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil

from bridge.can.bus import CanSettings
from bridge.can.safety import ActuatorRequest, EnvelopeOutput
from bridge.daemon.latency import Pending
from bridge.daemon.policy_setup import build_daemon
from bridge.runtime.periodic import prefer_timely_threads
from bridge.sim.demo import demo_settings
from bridge.sim.service import SimService
from bridge.zenoh.session import ZenohSettings, free_loopback_port
from vehicle.sim.routes import params_for
from vehicle.sim.world import Outcome

WARMUP_S = 20.0  # s before the RSS baseline (allocator, torch and Zenoh pools settle)
PERIOD = 0.01  # s, the CAN command period


@dataclass
class Row:
    name: str
    camera_to_can: np.ndarray  # ms, camera publish -> CAN
    stages: dict[str, tuple[float, float]]  # stage -> (p50, p99) ms
    jitter_p99_ms: float
    missed: int
    cpu_pct: float
    rss_growth_mb: float
    frames: int
    steps: int
    event_sends: int  # commands sent at once (can.event_send) rather than at the next tick
    missed_total: int  # missed ticks including the warm-up
    stops: int  # minimum-risk stops the daemon made (a stop during the soak is a finding, not noise)
    fallbacks: int  # MPC ticks that fell back (a failed or late solve: 5 in a row stop the car)
    steal_pct: float  # % of the host's CPU time its hypervisor gave to others during the drive (/proc/stat)
    viewer: str = ""  # the live view's client: its last `received MESSAGES BYTES` line
    view_cpu_pct: float = 0.0  # the live view's own process (its server), % of one core
    viewer_cpu_pct: float = 0.0  # the client process, % of one core
    stop_after_lap_s: tuple[
        tuple[float, float], ...
    ] = ()  # s from the drive's start and from the last restart of the route to each stop


def pooled(parts: list[Row]) -> Row:
    """One peer's row from the parts of an interleaved run: the latencies pooled (their percentiles
    are of every sample), the stage percentiles the worst part's p99 and the parts' mean p50, the
    counts summed, CPU and steal averaged, the RSS growth the largest."""
    if len(parts) == 1:
        return parts[0]
    keys = set().union(*(p.stages for p in parts))
    stages = {
        k: (
            float(np.mean([p.stages[k][0] for p in parts if k in p.stages])),
            max(p.stages[k][1] for p in parts if k in p.stages),
        )
        for k in keys
    }
    return Row(
        name=parts[0].name,
        camera_to_can=np.concatenate([p.camera_to_can for p in parts]),
        stages=stages,
        jitter_p99_ms=max(p.jitter_p99_ms for p in parts),
        missed=sum(p.missed for p in parts),
        cpu_pct=float(np.mean([p.cpu_pct for p in parts])),
        rss_growth_mb=max(p.rss_growth_mb for p in parts),
        frames=sum(p.frames for p in parts),
        steps=sum(p.steps for p in parts),
        event_sends=sum(p.event_sends for p in parts),
        missed_total=sum(p.missed_total for p in parts),
        stops=sum(p.stops for p in parts),
        fallbacks=sum(p.fallbacks for p in parts),
        stop_after_lap_s=sum((p.stop_after_lap_s for p in parts), ()),
        steal_pct=float(np.mean([p.steal_pct for p in parts])),
        viewer=parts[-1].viewer,
        view_cpu_pct=float(np.mean([p.view_cpu_pct for p in parts])),
        viewer_cpu_pct=float(np.mean([p.viewer_cpu_pct for p in parts])),
    )


def paired_difference(on: list[Row], off: list[Row]) -> tuple[float, float, float]:
    """The mean over rounds of p99(on part) - p99(off part), its 95 % half-width (Student t) and the
    median (one round with a stall moves the mean, not the median): the parts of a round were
    driven back to back, so the load they shared cancels."""
    diffs = np.array([_pct(a.camera_to_can, 99) - _pct(b.camera_to_can, 99) for a, b in zip(on, off, strict=True)])
    if diffs.size < 2:
        return float(diffs.mean()), float("nan"), float(diffs.mean())
    from scipy import stats

    half = float(stats.t.ppf(0.975, diffs.size - 1) * diffs.std(ddof=1) / math.sqrt(diffs.size))
    return float(diffs.mean()), half, float(np.median(diffs))


def interleaved(names: list[str], rounds: int) -> list[str]:
    """The order of `rounds` parts of each of two peers: A B, B A, A B, ... (ABBA: a linear drift
    of the machine's load falls on both alike)."""
    order: list[str] = []
    for k in range(rounds):
        order += names if k % 2 == 0 else names[::-1]
    return order


def _cpu_counters() -> tuple[float, float]:
    """(steal, total) jiffies of all CPUs from /proc/stat; (nan, nan) where there is none (not Linux)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return math.nan, math.nan
    values = [float(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return values[7], sum(values)


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


async def _drive(
    name: str,
    policy: str,
    route: str,
    seconds: float,
    overrides: tuple[str, ...],
    out: Path,
    view: bool = False,
    viewer_nice: int = 0,
    viewer_idle: bool = False,
) -> Row:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    view_port = free_loopback_port()
    if view:
        overrides = (*overrides, "foxglove.enabled=true", f'foxglove.endpoint="127.0.0.1:{view_port}"')
    channel = f"lvd-bench-latency-{os.getpid()}-{name.replace(' ', '-')}"
    settings = demo_settings(policy, route, endpoint, channel, out, overrides)
    params = params_for(route)
    proc = psutil.Process()
    rss_base: float | None = None
    missed_warmup = 0
    warm = [False]  # set after the warm-up: from then on every tick is recorded
    ticks_seen: list[tuple[float, bool]] = []  # (s monotonic, event-triggered) of each tick after the warm-up
    publish_to_can: list[float] = []
    laps = 0
    lap_at = 0.0  # s monotonic of the last restart of the route (the drive's start first)
    stop_after_lap: list[tuple[float, float]] = []
    sim = SimService(
        ZenohSettings(listen=[endpoint]),
        CanSettings(interface="virtual", channel=channel),
        route,
        1_000_001,
        vehicle=settings.vehicle,
        params=params,
        camera_hz=20.0,
    )
    daemon = build_daemon(settings, params)
    # camera publish -> CAN: the daemon records frame stamp -> CAN; the simulator knows the publish time
    original = daemon.can_ticks.on_tick

    def on_sent(pending: Pending) -> None:  # CAN sender thread: a new vision output's first frame went out
        published = sim.publish_times.get(pending.frame_stamp)
        if published is not None:
            publish_to_can.append(1e3 * (time.time() - published))

    def on_tick(request: ActuatorRequest | None, output: EnvelopeOutput) -> None:
        original(request, output)
        if warm[0]:
            sender = daemon.bridge.sender
            ticks_seen.append((sender.send_times[-1], sender.send_kicked[-1]))  # one append: no torn pair

    daemon.can_ticks.on_sent = on_sent

    async with sim, daemon, _viewer(view_port if view else None, viewer_nice, viewer_idle) as viewer:
        daemon.bridge.sender.on_tick = on_tick  # after start(), which installs the daemon's own
        t0 = time.monotonic()
        cpu0 = proc.cpu_times()
        others = [psutil.Process(daemon.live_view.pid)] if daemon.live_view is not None else []
        others += [psutil.Process(viewer.process.pid)] if viewer.process is not None else []
        others_cpu0 = [sum(p.cpu_times()[:2]) for p in others]
        steal0 = _cpu_counters()
        last_report = lap_at = t0
        degrades = int(daemon.bridge.envelope.counters["degrades"])
        while (now := time.monotonic()) - t0 < seconds:
            await asyncio.sleep(0.5)
            if rss_base is None and now - t0 >= min(WARMUP_S, 0.3 * seconds):
                rss_base = proc.memory_info().rss
                publish_to_can.clear()  # latencies after the warm-up only
                missed_warmup = daemon.bridge.sender.stats.missed
                warm[0] = True
            if sim.outcome is not Outcome.RUNNING or sim.s >= sim.road.length - 2.0:
                sim.plant.state = np.array(sim.road.pose_at(0.0)[:3], dtype=float)  # drive it again (soak)
                sim.s = 0.0
                sim.outcome = Outcome.RUNNING
                laps += 1
                lap_at = now
            if int(daemon.bridge.envelope.counters["degrades"]) > degrades:  # a minimum-risk stop (0.5 s resolution)
                degrades = int(daemon.bridge.envelope.counters["degrades"])
                stop_after_lap.append((now - t0, now - lap_at))
            if now - last_report >= 30.0:
                last_report = now
                lat = daemon.latency.summary()
                print(
                    f"  {name}: {now - t0:5.0f}/{seconds:.0f} s  "
                    f"camera_to_can p99 {lat.get('camera_to_can_p99', float('nan')):.1f} ms"
                    f"  RSS {proc.memory_info().rss / 2**20:.0f} MB",
                    flush=True,
                )
        wall = time.monotonic() - t0
        cpu1 = proc.cpu_times()
        others_pct = [100.0 * (sum(p.cpu_times()[:2]) - c) / wall for p, c in zip(others, others_cpu0, strict=True)]
        steal1 = _cpu_counters()
        rss_end = proc.memory_info().rss
        # the cadence after the warm-up (start-up: the child's torch import, first inferences)
        seen = list(ticks_seen)
        times = np.array([t for t, _ in seen])
        kicked = np.array([k for _, k in seen], dtype=bool)
        missed_total = daemon.bridge.sender.stats.missed
        missed = missed_total - missed_warmup
        event_sends = daemon.bridge.sender.stats.kicks
        frames = sim.counters.camera
        steps = daemon.counters["control.steps"]
        stops = int(daemon.bridge.envelope.counters["degrades"])  # minimum-risk stops during the drive
        stages = {k: (p50, daemon.latency.percentiles(99)[k]) for k, p50 in daemon.latency.percentiles(50).items()}
    # the cycle's jitter: intervals that end in a cyclic tick (an event-triggered send restarts the
    # cycle, so the tick after it is a period after it; the send itself is not a late tick)
    intervals = np.diff(times)[~kicked[1:]] if times.size > 1 else np.zeros(0)
    jitter = np.abs(intervals - PERIOD) * 1e3
    cpu = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall * 100.0
    return Row(
        name=name,
        camera_to_can=np.array(publish_to_can),
        stages=stages,
        jitter_p99_ms=_pct(jitter, 99),
        missed=int(missed),
        cpu_pct=cpu,
        rss_growth_mb=(rss_end - (rss_base or rss_end)) / 2**20,
        frames=frames,
        steps=steps,
        event_sends=event_sends,
        missed_total=int(missed_total),
        stops=stops,
        fallbacks=int(daemon.counters["mpc.fallback"]),
        stop_after_lap_s=tuple(stop_after_lap),
        steal_pct=100.0 * (steal1[0] - steal0[0]) / max(steal1[1] - steal0[1], 1.0),
        viewer=viewer.last,
        view_cpu_pct=others_pct[0] if others_pct else 0.0,
        viewer_cpu_pct=others_pct[1] if len(others_pct) > 1 else 0.0,
    )


@dataclass
class _Viewer:
    process: asyncio.subprocess.Process | None = None
    last: str = ""  # its last line

    async def _read(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        async for line in self.process.stdout:
            self.last = line.decode().strip()


@contextlib.asynccontextmanager
async def _viewer(port: int | None, nice: int = 0, idle: bool = False) -> AsyncIterator[_Viewer]:
    """A Foxglove client process subscribed to everything on the live view at `port` (None: none),
    at niceness `nice` above ours, in the SCHED_IDLE class with `idle`."""
    viewer = _Viewer()
    if port is None:
        yield viewer
        return
    client = Path(__file__).with_name("live_view_client.py")
    command = [sys.executable, str(client), f"ws://127.0.0.1:{port}", *(["--idle"] if idle else [])]
    viewer.process = await asyncio.create_subprocess_exec(
        *(["nice", "-n", str(nice)] if nice else []), *command, stdout=asyncio.subprocess.PIPE
    )
    reader = asyncio.ensure_future(viewer._read())
    try:
        while not viewer.last.startswith("subscribed"):  # connected and subscribed before the clock starts
            if viewer.process.returncode is not None:
                raise RuntimeError("the live view's client exited")
            await asyncio.sleep(0.1)
        yield viewer
    finally:
        viewer.process.terminate()  # ours, by its handle
        await viewer.process.wait()
        reader.cancel()


async def _main(args: argparse.Namespace) -> int:
    prefer_timely_threads()
    seconds = args.minutes * 60.0
    with tempfile.TemporaryDirectory(prefix="lvd-latency-") as tmp:
        peer_s = min(120.0, 0.5 * seconds)
        peers: tuple[tuple[str, tuple[str, ...], float, bool], ...] = (
            ("default", (), seconds, False),
            ("cyclic CAN only", ("can.event_send=false",), peer_s, False),
            ("fixed 50 Hz MPC", ("rates.control_on_vision=false", "can.event_send=false"), peer_s, False),
        )
        order = [p[0] for p in peers]
        if args.foxglove:  # view off vs on, the same length each, interleaved in `--rounds` parts
            part = seconds / args.rounds
            peers = (("view off", (), part, False), ("view on + client", (), part, True))
            order = interleaved([p[0] for p in peers], args.rounds)
        by_name = {p[0]: p for p in peers}
        parts: dict[str, list[Row]] = {}
        for name in order:
            _, overrides, length, view = by_name[name]
            print(f"driving {name} for {length:.0f} s ...", flush=True)
            r = await _drive(
                name,
                args.policy,
                args.route,
                length,
                overrides,
                Path(tmp),
                view,
                args.viewer_nice,
                args.viewer_class == "idle",
            )
            parts.setdefault(name, []).append(r)
            print(
                f"  {name}: camera_to_can p50/p99 {_pct(r.camera_to_can, 50):.2f}/{_pct(r.camera_to_can, 99):.2f} ms, "
                f"jitter p99 "
                f"{r.jitter_p99_ms:.3f} ms, missed {r.missed} ({r.missed_total} with the warm-up), "
                f"MPC fallbacks {r.fallbacks}, minimum-risk stops {r.stops}"
                + (
                    " (at " + ", ".join(f"{t:.1f} s, {a:.1f} s after a restart" for t, a in r.stop_after_lap_s) + ")"
                    if r.stop_after_lap_s
                    else ""
                )
                + (
                    f"; view CPU {r.view_cpu_pct:.1f} %, viewer CPU {r.viewer_cpu_pct:.1f} %, {r.viewer}"
                    if view
                    else ""
                ),
                flush=True,
            )
        rows = [pooled(parts[p[0]]) for p in peers]
    print()
    print(f"policy {args.policy}, route {args.route}, camera 20 Hz, logging on, {os.cpu_count()} CPUs")
    head = f"{'peer':18s} {'cam->CAN p50':>12s} {'cam->CAN p99':>12s} {'vision p99':>10s} {'MPC cpu p99':>11s} "
    head += f"{'jitter p99':>10s} {'missed':>6s} {'events':>6s} {'CPU %':>6s} {'steal %':>7s} "
    head += f"{'RSS +MB':>8s} {'frames':>6s}"
    print(head)
    for r in rows:
        print(
            f"{r.name:18s} {_pct(r.camera_to_can, 50):12.2f} {_pct(r.camera_to_can, 99):12.2f} "
            f"{r.stages.get('vision', (0, float('nan')))[1]:10.2f} "
            f"{r.stages.get('control_compute', (0, float('nan')))[1]:11.2f} "
            f"{r.jitter_p99_ms:10.3f} {r.missed:6d} {r.event_sends:6d} {r.cpu_pct:6.0f} {r.steal_pct:7.2f} "
            f"{r.rss_growth_mb:8.1f} "
            f"{r.frames:6d}"
        )
    print()
    print(
        "stages of the default (ms, p50 / p99): "
        + ", ".join(f"{k} {v[0]:.2f}/{v[1]:.2f}" for k, v in sorted(rows[0].stages.items()))
    )
    print("missed ticks including the warm-up: " + ", ".join(f"{r.name} {r.missed_total}" for r in rows))
    print(f"max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    best = rows[0]
    extra = ""
    if args.foxglove:  # the figure: p99 with the view on less p99 with it off
        paired, half, median = paired_difference(parts["view on + client"], parts["view off"])
        pooled_cost = _pct(rows[1].camera_to_can, 99) - _pct(best.camera_to_can, 99)
        print(
            f"view on - off, p99 of the pooled parts {pooled_cost:.2f} ms; "
            f"mean over the {args.rounds} rounds of the p99 difference {paired:.2f} +- {half:.2f} ms (95 %), "
            f"median {median:.2f} ms; "
            f"the view's process {rows[1].view_cpu_pct:.1f} % CPU, the client (nice +{args.viewer_nice}, "
            f"{args.viewer_class} class) "
            f"{rows[1].viewer_cpu_pct:.1f} %"
        )
        extra = (
            f" view_on_p99_ms={_pct(rows[1].camera_to_can, 99):.2f} view_cost_p99_ms={pooled_cost:.2f}"
            f" view_cost_paired_ms={paired:.2f} view_cost_median_ms={median:.2f}"
        )
    print(
        f"camera_to_can_p99_ms={_pct(best.camera_to_can, 99):.2f} tick_jitter_p99_ms={best.jitter_p99_ms:.3f} "
        f"missed_ticks={best.missed} rss_growth_mb={best.rss_growth_mb:.1f}{extra}"
    )
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="soak of the default peer, min (default 10)")
    parser.add_argument("--policy", default="lvd-nmpc")
    parser.add_argument("--route", default="straight")
    parser.add_argument(
        "--foxglove", action="store_true", help="peers: the live view off, then on with a client subscribed to all"
    )
    parser.add_argument(
        "--rounds", type=int, default=1, help="with --foxglove: drive each peer in this many interleaved parts"
    )
    parser.add_argument(
        "--viewer-nice", type=int, default=19, metavar="N",
        help="with --foxglove: the client's niceness above the bench's (default 19: a viewer is a guest on a "
        "vehicle computer; it normally runs on another host through an SSH tunnel; 0: an equal share)",
    )  # fmt: skip
    parser.add_argument(
        "--viewer-class", choices=("idle", "normal"), default="idle",
        help="with --foxglove: the client's scheduling class (default idle: SCHED_IDLE, as the view's own "
        "process runs by default, foxglove.idle; normal: the niceness alone)",
    )  # fmt: skip
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    return asyncio.run(_main(args))


if __name__ == "__main__":
    sys.exit(main())
