"""`lvd sim record`: training data from the expert driving the simulated vehicle, in simulated time.

Each episode is one world (`make_world(road, params, seed)`) driven by the privileged expert
through the real, pure ECU objects (`SteeringEcu` / `PowertrainEcu`, fed with E2E-protected
command frames exactly as on the bus) and the `Plant` with odometry noise. No transport and no
real-time waiting: the loop steps at the command period (10 ms) as fast as the CPU allows and
renders only at camera frames.

One LogWriter run directory per episode (`<DIR>/<UTC time>-<route>-<seed>/`), with:

- `/lvd/route` once at the start (waypoints from `Road.to_waypoints`),
- `/lvd/camera/front` (JPEG CameraFrame with intrinsics) at `camera_hz`,
- `/lvd/odometry` at 100 Hz of simulated time (noisy, as a real odometry),
- `/can/tx` the actuator command frames (SteeringCommand, LongitudinalCommand) at 100 Hz,
- `/labels` one per camera frame: {c, w, stamp} (the paper's labels from the driven path),
- `/episode` once at the end: {route, seed, outcome, duration, vehicle, frames}.

Stamps are the episode's wall-clock start plus the simulated time; log times equal the stamps.
"""

from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bridge.record.log_writer import LogWriter
from bridge.sim.vehicle import camera_frame, odometry_message, route_message, sigma_of
from perception.frames import encode_jpeg
from vehicle.params import VehicleParams
from vehicle.progress import Progress
from vehicle.sim.expert import Expert, ExpertConfig, default_max_time, path_labels
from vehicle.sim.routes import ROUTES, params_for, road, route_names
from vehicle.sim.step import CommandedEcus, SimDrive
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, Outcome, SeedSet, make_world, seed_split

LABELS_TOPIC = "/labels"
EPISODE_TOPIC = "/episode"
FLUSH_EVERY = 5.0  # s of simulated time between writer flushes (bounds the writer's queue)

LABELS_SCHEMA = {
    "type": "object",
    "title": "lvd.Labels",
    "description": "The paper's labels of the camera frame with the same stamp: c (1/m), w in [0, 1].",
    "properties": {"c": {"type": "number"}, "w": {"type": "number"}, "stamp": {"type": "number"}},
    "required": ["c", "w", "stamp"],
}
EPISODE_SCHEMA = {
    "type": "object",
    "title": "lvd.Episode",
    "description": "One recorded episode: route, world seed, outcome and simulated duration (s).",
    "properties": {
        "route": {"type": "string"},
        "seed": {"type": "integer"},
        "outcome": {"type": "string"},
        "duration": {"type": "number"},
        "vehicle": {"type": "string"},
        "frames": {"type": "integer"},
    },
    "required": ["route", "seed", "outcome", "duration"],
}


@dataclass(frozen=True)
class EpisodeResult:
    route: str
    seed: int
    outcome: Outcome
    duration: float  # s of simulated time
    wall_s: float
    frames: int
    run_dir: Path


def _ns(stamp: float) -> int:
    return round(stamp * 1e9)


def record_episode(
    route: str,
    seed: int,
    out_dir: str | Path,
    *,
    params: VehicleParams | None = None,
    camera_hz: float = 30.0,
    max_time: float | None = None,
    expert_config: ExpertConfig | None = None,
) -> EpisodeResult:
    """Drive one episode and log it into its own run directory under `out_dir`."""
    wall0 = time.perf_counter()
    rd = road(route)
    p = params or params_for(route)
    world = make_world(rd, p, seed)
    expert = Expert(world, expert_config or ExpertConfig())
    drive = SimDrive.create(world, seed)
    plant, camera = drive.plant, drive.camera
    sigma = sigma_of(drive.noise)
    ecus = CommandedEcus(p)
    powertrain = ecus.powertrain
    dt = ecus.period
    k_cam = camera.intrinsics
    if max_time is None:
        max_time = default_max_time(rd, p)
    stamp0 = time.time()
    writer = LogWriter(
        out_dir,
        f"{route}-{seed}",
        config={"route": route, "seed": seed, "camera_hz": camera_hz, "source": "lvd sim record"},
        vehicle=p,
    )
    rows: list[tuple[float, float, float, float, float]] = []
    frame_rows: list[tuple[int, float]] = []  # (row index, stamp) of each camera frame
    outcome = Outcome.TIMEOUT
    try:
        writer.write(route_message(rd, p, stamp0, 0), _ns(stamp0))
        writer.write(odometry_message(plant.odometry(), sigma, stamp0, 0), _ns(stamp0))
        s, still, odo_seq, next_flush = 0.0, 0.0, 1, FLUSH_EVERY
        n_steps = math.ceil(max_time / dt)
        t = 0.0
        for k in range(n_steps + 1):
            t = k * dt
            stamp = stamp0 + t
            pose = plant.pose
            s, judged = world.judge(*pose, t, s_hint=s)
            rows.append((t, *pose, powertrain.speed))
            if judged is not Outcome.RUNNING:
                outcome = judged
                break
            if k == n_steps:
                break
            if len(frame_rows) <= t * camera_hz + 1e-9:  # a camera frame is due
                jpeg = encode_jpeg(camera.render_world(world, pose, t, len(frame_rows)))
                writer.write(camera_frame(jpeg, k_cam, stamp, len(frame_rows)), _ns(stamp))
                frame_rows.append((len(rows) - 1, stamp))
            steer_cmd, speed_cmd = expert.act(pose, powertrain.speed, t, s)
            still = still + dt if (expert.blocked and powertrain.speed < 0.01 * p.max_speed) else 0.0
            if still >= 1.0:
                outcome = Outcome.STOPPED
                break
            sent, odo = ecus.step(plant, t, k > 0, steer_cmd, speed_cmd)  # Enable=0 first: the edge
            for frame_id, payload in sent:
                msg = can.Message(
                    timestamp=stamp, arbitration_id=frame_id, data=payload, is_extended_id=False, is_rx=False
                )
                writer.write_can(msg, _ns(stamp))
            writer.write(odometry_message(odo, sigma, stamp + dt, odo_seq), _ns(stamp + dt))
            odo_seq += 1
            if t >= next_flush:
                writer.flush()
                next_flush += FLUSH_EVERY
        duration = t
        arr = np.array(rows, dtype=float)
        c, w = path_labels(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4], p.max_speed, expert.config.horizon)
        for i, (row, stamp) in enumerate(frame_rows):
            writer.write_json(
                LABELS_TOPIC,
                "lvd.Labels",
                {"c": float(c[row]), "w": float(w[row]), "stamp": stamp},
                schema=LABELS_SCHEMA,
                publish_time_ns=_ns(stamp),
                log_time_ns=_ns(stamp),
            )
            if i % 256 == 255:
                writer.flush()
        end = stamp0 + duration
        episode = {
            "route": route,
            "seed": seed,
            "outcome": outcome.name,
            "duration": duration,
            "vehicle": p.name,
            "frames": len(frame_rows),
        }
        writer.write_json(
            EPISODE_TOPIC, "lvd.Episode", episode, schema=EPISODE_SCHEMA, publish_time_ns=_ns(end), log_time_ns=_ns(end)
        )
    finally:
        writer.close()
    stats = writer.stats
    if stats.total_dropped or stats.error:
        raise RuntimeError(f"{writer.run_dir}: the log writer dropped {stats.total_dropped} items ({stats.error})")
    return EpisodeResult(route, seed, outcome, duration, time.perf_counter() - wall0, len(frame_rows), writer.run_dir)


def held_out_seed_warning(seeds: Sequence[int]) -> str | None:
    """The warning for seeds of the validation or evaluation set (recorded data is for training), or None."""
    held = [s for s in seeds if seed_split(s) is not SeedSet.TRAINING]
    if not held:
        return None
    return (
        f"WARNING: {len(held)} of the seeds ({held[0]}..{held[-1]}) are held out: validation (>= "
        f"{VALIDATION_SEED_START}) or evaluation (>= {EVAL_SEED_START}) seeds; recorded data is for "
        "training and must not use them"
    )


def record(
    routes: Sequence[str] | None,
    episodes: int,
    seed: int,
    out_dir: str | Path,
    *,
    vehicle_preset: str = "auto",
    camera_hz: float = 30.0,
    jobs: int = 1,
    report: Callable[[str], None] | None = None,
) -> list[EpisodeResult]:
    """`episodes` episodes per route (all routes when None), world seeds seed .. seed + episodes - 1,
    in `jobs` worker processes (1: in this process). Progress lines go to `report` (stderr)."""
    names = list(routes) if routes else route_names()
    for name in names:
        if name not in ROUTES:
            raise KeyError(f"unknown route {name!r}; choose from {', '.join(route_names())}")
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    seeds = list(range(seed, seed + episodes))
    warning = held_out_seed_warning(seeds)
    total = len(names) * len(seeds)
    progress = Progress("episodes", total, report=report)
    if warning is not None:
        progress.say(warning)
    jobs_list = [(name, s, params_for(name, vehicle_preset)) for name in names for s in seeds]
    results: list[EpisodeResult] = []
    wall0 = time.perf_counter()

    def done(r: EpisodeResult) -> None:
        results.append(r)
        timing = f"{r.duration:.1f} s sim, {r.wall_s:.1f} s wall"
        progress.advance(line=f"[{len(results)}/{total}] {r.route} seed {r.seed}: {r.outcome.name} in {timing}")

    with progress:
        if jobs <= 1:
            for name, s, params in jobs_list:
                done(record_episode(name, s, out_dir, params=params, camera_hz=camera_hz))
        else:
            # spawn: a clean interpreter per worker (no inherited threads of Zenoh, python-can or a writer)
            context = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(min(jobs, total), mp_context=context) as pool:
                futures = [
                    pool.submit(record_episode, name, s, out_dir, params=params, camera_hz=camera_hz)
                    for name, s, params in jobs_list
                ]
                for future in concurrent.futures.as_completed(futures):
                    done(future.result())
            order = {(name, s): i for i, (name, s, _) in enumerate(jobs_list)}
            results.sort(key=lambda r: order[(r.route, r.seed)])
    wall = time.perf_counter() - wall0
    sim = sum(r.duration for r in results)
    outcomes: dict[str, int] = {}
    for r in results:
        outcomes[r.outcome.name] = outcomes.get(r.outcome.name, 0) + 1
    summary = ", ".join(f"{n} {o}" for o, n in sorted(outcomes.items()))
    progress.say(
        f"recorded {len(results)} episodes ({summary}): {sim:.1f} s sim in {wall:.1f} s wall "
        f"({sim / max(wall, 1e-9):.1f}x real time), {sum(r.frames for r in results)} frames -> {out_dir}"
    )
    return results
