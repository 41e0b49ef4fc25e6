"""Training data for the LVD network and PilotNet, generated straight from the simulator.

Each episode is one world (`make_world(road, params, seed)`, training seeds only) driven by the
teacher (`DatasetSettings.teacher`: the camera-limited expert by default, or the privileged one;
`vehicle.sim.expert.run_episode`, the paper's "human driver"), with a camera of seeded random
lighting rendering a frame every 1 / camera_hz s of simulated time. One npz shard per episode
holds, per camera frame:

- `frames`  uint8 [N, h, w, 3]: the frame as the camera sends it (a JPEG at the simulated camera's
  quality, decoded) resized to the LVD network's input (`perception.frames.network_frame`, the
  config's layout, as `perception.frames.preprocess` does before normalising),
- `pilot`   uint8 [N, 66, 200, 3]: the PilotNet crop (sky removed) resized to its input,
- `states`  float32 [N, 5]: world-frame (x, y, heading, speed, steer) of the vehicle (m, rad, m/s),
- `reference` float32 [N, ref_points, 2]: the route window in the vehicle frame, built with the
  same `perception.memory.reference_window` call as the live path,
- `c`, `w`, `steer`, `speed` float32 [N]: the paper's labels: the curvature (1/m) and the
  traversable width (`candidate_scores.traversable_width` over the next `horizon` s at the
  current speed, the obstacles within the camera's sight; 0: the way is closed); the expert's
  front-wheel angle (rad) and speed command (fraction of max speed): PilotNet's labels,
- `w_speed` float32 [N]: the earlier w label, the mean speed of the next `horizon` s over max speed,
- `allowed` float32 [N] m/s: the candidates' level 1 (`perception.candidates.allowed_speed`),
- `scores` float32 [N, K]: the teacher's score of each route-relative candidate trajectory from
  that frame's pose and speed (`perception.candidates`, default `CandidateSettings`;
  `perception.train.candidate_scores`, from the simulator's truth of the obstacles within the
  camera's sight): what the network's candidate head learns to rank,
- `t` float32 [N] s, plus scalars `route`, `seed`, `vehicle`, `outcome`.

`meta.json` beside the shards records the generation settings. `LvdDataset` loads every shard into
memory and hands out training windows of `tau_i` consecutive frames ending at each sample (padded by
repeating the oldest frame at the start of an episode, as the augmented memory pads).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from perception.candidates import CandidateSettings
from perception.frames import INPUT_HEIGHT, INPUT_WIDTH, Fovea, decode_jpeg, encode_jpeg, network_frame
from perception.lvd_net import LvdNetConfig
from perception.memory import history_indices, reference_extent, reference_window, states_in_frame
from perception.pilotnet import PILOTNET_HEIGHT, PILOTNET_WIDTH, pilotnet_preprocess
from perception.route_map import offset_maps
from perception.train.candidate_scores import route_waypoints, truth_labels
from vehicle.camera import CameraGeometry
from vehicle.progress import Progress
from vehicle.sim.expert import Episode as DrivenEpisode
from vehicle.sim.expert import Expert, ExpertConfig, run_episode
from vehicle.sim.limited_expert import LimitedExpert
from vehicle.sim.render import make_camera
from vehicle.sim.routes import ROUTES, params_for, road, route_names
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, SeedSet, World, make_world, seed_split

FloatArray = NDArray[np.float64]
U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

META_FILE = "meta.json"
TEACHERS = ("limited", "privileged")


@dataclass(frozen=True)
class DatasetSettings:
    camera_hz: float = 10.0  # frames per s of simulated time (the live memory must see this rate)
    horizon: float = 3.0  # s, label horizon of w (tau_o: the desired path's duration)
    # s, label horizon of c (default: the 3 s of the desired path, as the shipped weights). Over 3 s the expert's
    # sidestep round an obstacle (left, then back right) fits to a curvature near zero, so the
    # labels say little about avoiding it; `--c-horizon 1.5` carries the turn away and back (tried:
    # no closed-loop gain with this data, see the issue note).
    c_horizon: float = 3.0
    # Recovery data (DART-style noise injection): steering pulses of +-steer_noise (fraction of
    # max_steer) for pulse_s, at random intervals of mean pulse_every s, that push the car off the
    # expert's line; the expert then steers back, and the frames of the way back teach recovery.
    steer_noise: float = 0.0
    pulse_s: float = 0.4
    pulse_every: float = 5.0
    max_time: float | None = None  # s per episode; None: the expert's default
    # who drives and labels: "limited" the camera-limited expert (vehicle.sim.limited_expert: it
    # plans round what the camera has shown it, the bar for a camera-only learner), "privileged"
    # the expert that knows every obstacle
    teacher: str = "limited"

    def __post_init__(self) -> None:
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")


def resize_frame(rgb: U8, fovea: Fovea | None = None) -> U8:
    """The frame at the LVD network's input size, uint8: `frames.preprocess` before its scaling."""
    return network_frame(rgb, INPUT_WIDTH, INPUT_HEIGHT, fovea)


def as_sent(rgb: U8) -> U8:
    """The rendered frame as the network gets it live: through the camera's JPEG (its artefacts
    matter at the fovea's full resolution)."""
    return decode_jpeg(encode_jpeg(rgb))


def to_input(frames: U8) -> torch.Tensor:
    """uint8 [..., h, w, 3] network-size frames -> float32 [..., 3, h, w] in [-1, 1] (`frames.preprocess`)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).movedim(-1, -3).float()
    return x / 127.5 - 1.0


def future_speed_fraction(
    t: FloatArray, x: FloatArray, y: FloatArray, w_now: FloatArray, max_speed: float, horizon: float = 3.0
) -> FloatArray:
    """The w label: the mean speed of the driven path over the next `horizon` s over max_speed (the
    inverse of `geometry.desired_path`'s w, as `geometry.path_speed_fraction` measures it). The
    current-speed fraction (`vehicle.sim.expert.path_labels`' w) only holds the speed: from standstill
    it says 0 even when the expert is about to pull away. Where less than 0.5 s of log is left,
    the current speed fraction `w_now`."""
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))))
    ends = np.clip(np.searchsorted(t, t + horizon, side="right") - 1, 0, len(t) - 1)
    span = t[ends] - t
    with np.errstate(invalid="ignore", divide="ignore"):
        w = (arc[ends] - arc) / (np.maximum(span, 1e-9) * max_speed)
    out: FloatArray = np.clip(np.where(span >= 0.5, w, w_now), 0.0, 1.0)
    return out


def make_teacher(world: World, settings: DatasetSettings) -> Expert:
    """The driver of `settings.teacher` built for `world`."""
    return LimitedExpert(world) if settings.teacher == "limited" else Expert(world, ExpertConfig())


def noisy_episode(
    world: World, settings: DatasetSettings, rng: np.random.Generator, dt: float = 0.02
) -> tuple[DrivenEpisode, FloatArray]:
    """`vehicle.sim.expert.run_episode` with random steering pulses added to the expert's command; also
    the expert's own (noise-free) steering command per sample, PilotNet's label (DART)."""
    p = world.params
    commands: list[float] = []  # the expert's command (clipped to the steering range) at each step
    next_pulse = float(rng.exponential(settings.pulse_every)) + 2.0  # s: first pulse after the start
    pulse_end, pulse = -1.0, 0.0

    def add_pulse(t: float, steer_cmd: float) -> float:
        nonlocal next_pulse, pulse_end, pulse
        commands.append(min(p.max_steer, max(-p.max_steer, steer_cmd)))
        if t >= next_pulse:
            pulse = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)) * settings.steer_noise * p.max_steer
            pulse_end = t + settings.pulse_s
            next_pulse = pulse_end + float(rng.exponential(settings.pulse_every)) + 1.0
        return steer_cmd + pulse if t < pulse_end else steer_cmd

    driven = run_episode(
        world, dt, settings.max_time or None, steer_hook=add_pulse, expert=make_teacher(world, settings)
    )
    # a drive ended by the world (goal, crash) has no command at its last sample: the actuated angle there
    n = len(driven.t)
    labels = commands + [float(driven.steer[-1])] * (n - len(commands))
    return driven, np.array(labels, dtype=float)


def check_training_seed(seed: int) -> None:
    if seed < 0 or seed_split(seed) is not SeedSet.TRAINING:
        raise ValueError(
            f"seed {seed} is not a training seed (0 .. {VALIDATION_SEED_START - 1}); the validation "
            f"({VALIDATION_SEED_START} ..) and evaluation ({EVAL_SEED_START} ..) seeds are held out"
        )


def generate_episode(
    route: str, seed: int, settings: DatasetSettings, config: LvdNetConfig
) -> dict[str, NDArray[np.generic]]:
    """Drive the expert on one world (a training seed) and sample its camera frames and labels."""
    check_training_seed(seed)
    return render_episode(route, seed, settings, config)


def render_episode(
    route: str, seed: int, settings: DatasetSettings, config: LvdNetConfig
) -> dict[str, NDArray[np.generic]]:
    """`generate_episode` without the seed check: evaluation episodes (held-out seeds, never trained on)."""
    rd = road(route)
    params = params_for(route)
    world = make_world(rd, params, seed)
    if settings.steer_noise <= 0.0:
        ep = run_episode(world, max_time=settings.max_time, expert=make_teacher(world, settings))
        steer_label = ep.steer  # the actuated front-wheel angle
    else:
        ep, steer_label = noisy_episode(world, settings, np.random.default_rng([seed, 0xDA27]))
    c_all, w_now = ep.labels(params.max_speed, settings.c_horizon)
    w_speed = future_speed_fraction(ep.t, ep.x, ep.y, w_now, params.max_speed, settings.horizon)
    rows = camera_rows(ep.t, settings.camera_hz)
    drive = Drive(ep.t[rows], ep.x[rows], ep.y[rows], ep.heading[rows], ep.speed[rows], ep.steer[rows])
    shard = label_frames(world, seed, drive, settings, config)
    shard.update(
        c=c_all[rows].astype(np.float32),
        w_speed=w_speed[rows].astype(np.float32),
        w_now=w_now[rows].astype(np.float32),
        steer=steer_label[rows].astype(np.float32),
        speed=(ep.speed_cmd[rows] / params.max_speed).astype(np.float32),
        outcome=np.array(ep.outcome.name),
    )
    return shard


def camera_rows(t: FloatArray, camera_hz: float) -> NDArray[np.int64]:
    """Indices into a drive sampled at times t (s, increasing) of its samples at each camera frame."""
    period = 1.0 / camera_hz
    n = math.floor(float(t[-1]) / period + 1e-9) + 1
    rows: NDArray[np.int64] = np.clip(np.searchsorted(t, np.arange(n) * period - 1e-9), 0, len(t) - 1)
    return rows


@dataclass(frozen=True)
class Drive:
    """The vehicle at each camera frame of a drive: time (s), world-frame pose (m, rad), speed
    (m/s), front-wheel angle (rad), [N] each."""

    t: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    speed: FloatArray
    steer: FloatArray


def label_frames(
    world: World,
    seed: int,
    drive: Drive,
    settings: DatasetSettings,
    config: LvdNetConfig,
    candidates: CandidateSettings | None = None,
) -> dict[str, NDArray[np.generic]]:
    """The camera frames (seeded lighting of `seed`) at the drive's poses and the labels that need
    no teacher's drive: frames, pilot, states, reference, the traversable width `w`, `allowed`,
    `scores`, `t`, route, seed, vehicle (the module docstring). The caller adds `c`, `steer`,
    `speed` and `outcome`: the teacher's episodes from its own drive, DAgger's from the teacher's
    view of the learner's."""
    rd, params = world.road, world.params
    n_frames = len(drive.t)
    camera = make_camera(params, seed)
    route_xy = route_waypoints(rd, params)
    back, ahead = reference_extent(config, params.max_speed)
    frames = np.empty((n_frames, INPUT_HEIGHT, INPUT_WIDTH, 3), np.uint8)
    pilot = np.empty((n_frames, 3, PILOTNET_HEIGHT, PILOTNET_WIDTH), np.uint8)
    reference = np.empty((n_frames, config.ref_points, 2), np.float32)
    for k in range(n_frames):
        t = float(drive.t[k])
        pose = (float(drive.x[k]), float(drive.y[k]), float(drive.heading[k]))
        rgb = as_sent(camera.render_world(world, pose, t, k))
        frames[k] = resize_frame(rgb, config.fovea)
        pilot[k] = pilotnet_preprocess(rgb)  # integral values 0..255: exact in uint8
        reference[k] = reference_window(route_xy, pose, back, ahead, config.ref_points)
    states = np.stack((drive.x, drive.y, drive.heading, drive.speed, drive.steer), axis=-1)
    return {
        "frames": frames,
        "pilot": pilot,
        "states": states.astype(np.float32),
        "reference": reference,
        **truth_labels(
            world,
            drive.t,
            np.column_stack((drive.x, drive.y, drive.heading)),
            drive.speed,
            settings.horizon,
            candidates,
        ),
        "t": drive.t.astype(np.float32),
        "route": np.array(rd.name),
        "seed": np.array(seed),
        "vehicle": np.array(params.name),
    }


def episode_plan(routes: Sequence[str], episodes: int, seed: int) -> list[tuple[str, int]]:
    """(route, world seed) of each episode: round-robin over the routes, each episode its own seed
    (seed, seed + 1, ...): the seed sets the world and the camera's lighting, so a seed shared by
    every route's episode would give the whole dataset as few lightings as it has rounds."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    for name in routes:
        if name not in ROUTES:
            raise KeyError(f"unknown route {name!r}; choose from {', '.join(route_names())}")
    plan = [(routes[k % len(routes)], seed + k) for k in range(episodes)]
    for _, s in plan:
        check_training_seed(s)
    return plan


def generate_dataset(
    out_dir: str | Path,
    episodes: int,
    seed: int,
    *,
    routes: Sequence[str] | None = None,
    settings: DatasetSettings | None = None,
    config: LvdNetConfig | None = None,
    report: Callable[[str], None] | None = None,
) -> dict[str, object]:
    """Write `episodes` shards (round-robin over `routes`, all when None) and meta.json; returns the meta.

    Shards already present are kept (a resumed generation skips them)."""
    cfg = settings or DatasetSettings()
    net_cfg = config or LvdNetConfig()
    names = list(routes) if routes else route_names()
    plan = episode_plan(names, episodes, seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    total = 0
    shards: list[str] = []
    progress = Progress("dataset", len(plan), report=report)
    with progress:
        for k, (route, s) in enumerate(plan):
            name = f"episode-{k:04d}-{route}-{s}.npz"
            path = out / name
            shards.append(name)
            if path.exists():
                with np.load(path) as z:
                    total += len(z["c"])
                progress.advance()
                continue
            t0 = time.perf_counter()
            data = generate_episode(route, s, cfg, net_cfg)
            tmp = path.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **data)  # type: ignore[arg-type]
            tmp.replace(path)
            n = len(data["c"])
            total += n
            elapsed = time.perf_counter() - wall0
            eta = elapsed / (k + 1) * (len(plan) - k - 1)
            progress.advance(
                line=f"[dataset {k + 1}/{len(plan)}] {route} seed {s}: {data['outcome']} {n} frames "
                f"({time.perf_counter() - t0:.1f} s) total {total}, ETA {eta:.0f} s"
            )
    previous = 0.0  # wall time of earlier (interrupted or resumed) generations of the same shards
    if (out / META_FILE).exists():
        old = json.loads((out / META_FILE).read_text())
        if old.get("shards") == shards:
            previous = float(old.get("wall_s", 0.0))
    meta: dict[str, object] = {
        "episodes": len(plan),
        "samples": total,
        "seed": seed,
        "routes": names,
        "shards": shards,
        "settings": asdict(cfg),
        "candidates": asdict(CandidateSettings()),  # the `scores` columns: offset-major
        "config": net_cfg.to_dict(),
        "input": [INPUT_HEIGHT, INPUT_WIDTH],
        "wall_s": previous + time.perf_counter() - wall0,
    }
    (out / META_FILE).write_text(json.dumps(meta, indent=2))
    progress.say(f"dataset: {len(plan)} episodes, {total} samples -> {out} in {meta['wall_s']:.1f} s")
    return meta


@dataclass
class Episode:
    """One loaded shard."""

    route: str
    seed: int
    vehicle: str
    frames: U8
    pilot: U8 | None  # None: not loaded (LvdDataset's pilot=False)
    states: F32
    reference: F32
    c: F32
    w: F32
    steer: F32
    speed: F32 | None = None  # the expert's speed command / top speed; None in shards made before it
    scores: F32 | None = None  # [N, K] the teacher's candidate scores; None in shards made before them
    free: F32 | None = None  # [N, O] m, the free distance of each candidate offset; None in shards made before it

    def __len__(self) -> int:
        return len(self.c)


def window_indices(ends: NDArray[np.int64], tau: int) -> NDArray[np.int64]:
    """[len(ends), tau] frame indices of the memory windows ending at `ends` (memory.history_indices)."""
    return np.stack([history_indices(int(i), tau) for i in ends]).astype(np.int64)


def window_states(states_world: F32, end: int, tau: int, state_dim: int) -> F32:
    """[tau, state_dim] states of the window ending at `end` in its vehicle frame (memory.states_in_frame)."""
    idx = history_indices(end, tau)
    st = states_world[idx].astype(float)
    return states_in_frame(st, st[-1, :3], state_dim).astype(np.float32)


class LvdDataset:
    """Every shard of one or more dataset directories in memory (the teacher's dataset, then the
    DAgger rounds' shards: `replay.eval.dagger`)."""

    def __init__(
        self, directory: str | Path | Sequence[str | Path], config: LvdNetConfig, *, pilot: bool = True
    ) -> None:
        """`pilot` False: PilotNet's frames are left on disk (`Episode.pilot` None), half the memory
        an LVD training needs."""
        roots = [Path(directory)] if isinstance(directory, (str, Path)) else [Path(d) for d in directory]
        if not roots:
            raise ValueError("LvdDataset needs at least one dataset directory")
        metas = []
        for root in roots:
            meta_path = root / META_FILE
            if not meta_path.exists():
                raise FileNotFoundError(f"{root}: no {META_FILE} (generate it with `lvd train dataset`)")
            metas.append(json.loads(meta_path.read_text()))
        self.meta = metas[0]
        self.config = config
        self.episodes: list[Episode] = []
        for root, meta in zip(roots, metas, strict=True):
            made = meta.get("config", {}).get("fovea_horizon")
            if made != config.fovea_horizon:  # frames of another layout would train on the wrong pixels
                raise ValueError(
                    f"{root}: frames made with fovea_horizon {made}, the network's is {config.fovea_horizon}"
                )
            for name in meta["shards"]:
                self.episodes.append(self._load(root, name, config, pilot))

    @staticmethod
    def _load(root: Path, name: str, config: LvdNetConfig, pilot: bool) -> Episode:
        with np.load(root / name) as z:
            ep = Episode(
                str(z["route"]),
                int(z["seed"]),
                str(z["vehicle"]),
                z["frames"],
                z["pilot"] if pilot else None,
                z["states"],
                z["reference"],
                z["c"],
                z["w"],
                z["steer"],
                z["speed"] if "speed" in z.files else None,
                z["scores"] if "scores" in z.files else None,
                z["free"] if "free" in z.files else None,
            )
        if ep.reference.shape[1] != config.ref_points:
            raise ValueError(f"{name}: {ep.reference.shape[1]} reference points, the network wants {config.ref_points}")
        if ep.frames.shape[1:3] != (config.image_height, config.image_width):
            raise ValueError(
                f"{name}: frames {ep.frames.shape[1:3]}, the network wants {config.image_height}x{config.image_width}"
            )
        if config.route_map:  # the offset map from each frame's pose: a fourth channel of the frames
            ep.frames = with_route_map(ep.frames, ep.states, ep.route, config)
        return ep

    def __len__(self) -> int:
        return sum(len(e) for e in self.episodes)

    def split(self, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
        """(train, validation) episode indices: a seeded split by episode, at least one of each."""
        n = len(self.episodes)
        if n < 2:
            raise ValueError("a train/validation split by episode needs at least two episodes")
        order = np.random.default_rng(seed).permutation(n)
        n_val = min(n - 1, max(1, round(val_fraction * n)))
        return sorted(int(i) for i in order[n_val:]), sorted(int(i) for i in order[:n_val])

    def sample_window(self, episode: int, end: int) -> tuple[U8, F32, F32, float, float]:
        """(frames [T, h, w, 3], states [T, 5] in the current vehicle frame, reference [R, 2], c, w)."""
        ep = self.episodes[episode]
        idx = history_indices(end, self.config.tau_i)
        states = window_states(ep.states, end, self.config.tau_i, self.config.state_dim)
        return ep.frames[idx], states, ep.reference[end], float(ep.c[end]), float(ep.w[end])


def with_route_map(frames: U8, states: F32, route: str, config: LvdNetConfig) -> U8:
    """[N, h, w, 4]: the frames and, as the fourth channel, the route's offset map from each frame's
    world pose (`states`' x, y, heading), as the live path draws it (`perception.route_map`)."""
    params = params_for(route)
    geometry = CameraGeometry.for_vehicle(params)
    route_xy = route_waypoints(road(route), params)
    maps = offset_maps(geometry, route_xy, states, config.fovea, config.image_width, config.image_height)
    return np.concatenate((frames, maps[..., None]), axis=-1)


def vehicle_routes(vehicle: str) -> list[str]:
    """The routes sized for the named vehicle preset."""
    return [name for name in route_names() if ROUTES[name].preset == vehicle]


def label_means(directory: str | Path) -> tuple[float, float]:
    """(mean c, mean w) over every sample of a dataset (the mean predictor of the reports and tests)."""
    root = Path(directory)
    meta = json.loads((root / META_FILE).read_text())
    cs, ws = [], []
    for name in meta["shards"]:
        with np.load(root / name) as z:
            cs.append(z["c"])
            ws.append(z["w"])
    return float(np.concatenate(cs).mean()), float(np.concatenate(ws).mean())
