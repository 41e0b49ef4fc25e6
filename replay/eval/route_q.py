"""Closed-loop experience for the route candidates' Q-learning (`perception.train.route_q`).

The deployed controller (`lvd-nmpc` from a weight file, built by the daemon's factory, in the
evaluation's fast trial: the same envelope, ECUs, rates and candidate code) drives training
worlds. It explores: at the start of each `segment_s` segment, with probability `epsilon_near`
where the free-distance head sees something in the way (the frames where the choice matters)
and `epsilon` elsewhere, a candidate other than the one driven is drawn (a softmax over the
network's scores at `explore_temperature`, so near ties are tried most) and held for the segment
by raising its score above every other by `FORCE`; the chooser's hysteresis, the avoidance, the
stops and the speed caps act on it as on any choice, and what is recorded is what was driven.

Each fresh frame the network saw is a transition: its latent (`LvdPerception.last_latent`), the
candidate driven at the control step after it, and from the simulator's truth the arc length
gained until the next one and the car's clearance to the nearest obstacle then, and the driven
candidate's offset (`perception.train.route_q.step_rewards` turns them into rewards). One shard per episode in
`out_dir`; an interrupted collection resumes at the first missing shard.
"""

from __future__ import annotations

import json
import math
import random
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from control.policies.factory import build_policy
from control.policies.interface import ControlOutput, Image, PerceptionOutput, RouteView, VehicleState
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import candidate_grid
from perception.inference import LvdPerception
from perception.train.dataset import check_training_seed
from perception.train.route_q import Experience, save_experience
from replay.eval.closed_loop import run_trial
from vehicle.progress import Progress
from vehicle.sim.routes import params_for, road
from vehicle.sim.trial_record import TrialRecord
from vehicle.sim.world import World, boxes_overlap, make_world

FloatArray = NDArray[np.float64]
Report = Callable[[str], None]
FORCE = 1.0  # score units above the best: beats the chooser's side margin (0.3), short of a hit's cost
NEAR_GAP = 3.0  # m: obstacles further than this from the footprint cost no clearance (exp(-6) of it)
META_FILE = "meta.json"


@dataclass(frozen=True)
class CollectSettings:
    episodes: int = 96  # round-robin over the routes
    seed: int = 700_000  # first training world (apart from the dataset's and the DAgger rounds')
    epsilon: float = 0.05  # chance a segment explores, nothing in the head's sight
    epsilon_near: float = 0.3  # ... and with something in the way of a candidate offset
    explore_temperature: float = 0.5  # score units of the softmax the explored candidate is drawn from
    segment_s: float = 2.0  # s a choice is held (a sidestep's length)
    max_time: float | None = None  # s per episode; None: the evaluation's default


class ExploringPolicy:
    """The deployed LVD-NMPC policy, exploring and recording (module docstring)."""

    name: ClassVar[str] = "lvd-nmpc"
    uses_camera_image: ClassVar[bool] = True

    def __init__(self, learner: LvdNmpcPolicy, settings: CollectSettings, rng: random.Random) -> None:
        if not isinstance(learner.perception, LvdPerception) or learner.candidates is None:
            raise ValueError("the Q-learning needs LVD weights that drive the route candidates")
        self.learner, self.settings, self.rng = learner, settings, rng
        self.params = learner.params
        self.perception: LvdPerception = learner.perception
        offsets = np.abs(candidate_grid(learner.candidates)[0])
        self.deviation = offsets / max(float(offsets.max()), 1e-9)  # [K] each candidate's |offset| over the widest
        self.reset()

    def reset(self) -> None:
        self.learner.reset()
        self._segment_end = -math.inf
        self._forced: int | None = None
        self._recorded_stamp = -math.inf
        self.latents: list[NDArray[np.float32]] = []
        self.actions: list[int] = []
        self.stamps: list[float] = []  # s, the control step after each transition's frame
        self.explored = 0  # transitions driven on a forced candidate

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        return None  # the learner skips inside `perceive`

    def decode_scale(self, width: int, height: int) -> int:
        return self.learner.decode_scale(width, height)

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        return self.learner.perceive(image, frame_stamp, state, route)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        if perception is not None and perception.scores is not None and np.all(np.isfinite(perception.scores)):
            if state.stamp >= self._segment_end:
                self._segment_end = state.stamp + self.settings.segment_s
                self._forced = self._draw(perception)
            if self._forced is not None:
                scores = perception.scores.copy()
                scores[self._forced] = float(np.max(scores)) + FORCE
                perception = replace(perception, scores=scores)
        out = self.learner.control(state, route, perception)
        fresh = perception is not None and perception.fresh and perception.frame_stamp > self._recorded_stamp
        latent = self.perception.last_latent
        if fresh and self.learner.chosen is not None and latent is not None and perception is not None:
            self._recorded_stamp = perception.frame_stamp
            self.latents.append(latent)
            self.actions.append(int(self.learner.chosen))
            self.stamps.append(state.stamp)
            self.explored += self._forced is not None
        return out

    def _draw(self, perception: PerceptionOutput) -> int | None:
        s = self.settings
        near = perception.free is not None and bool(np.any(np.isfinite(perception.free)))
        if self.rng.random() >= (s.epsilon_near if near else s.epsilon):
            return None
        scores = np.asarray(perception.scores, dtype=float)
        weights = np.exp((scores - scores.max()) / s.explore_temperature)
        if self.learner.chosen is not None:
            weights[self.learner.chosen] = 0.0  # another than the one driven
        if weights.sum() <= 0.0:
            return None
        return int(self.rng.choices(range(scores.size), weights=weights.tolist())[0])


def clearance(world: World, x: float, y: float, heading: float, t: float) -> float:
    """m between the car's footprint and the nearest obstacle box at time t (inf: none within
    NEAR_GAP of its centre plus their sizes; 0 where they overlap)."""
    me = world.footprint(x, y, heading)
    reach = 0.5 * math.hypot(world.params.length, world.params.width)
    best = math.inf
    for box in world.boxes(t):
        if math.hypot(box.x - x, box.y - y) > reach + 0.5 * math.hypot(box.length, box.width) + NEAR_GAP:
            continue
        other = box.corners()
        best = min(best, _polygon_gap(me, other))
    return best


def _polygon_gap(a: FloatArray, b: FloatArray) -> float:
    """m between two convex quadrilaterals ([4, 2] corners in order): the least distance from a
    corner of either to an edge of the other (0 where one holds a corner of the other)."""
    if boxes_overlap(a, b):
        return 0.0
    return min(_corner_edge(a, b), _corner_edge(b, a))


def _corner_edge(points: FloatArray, poly: FloatArray) -> float:
    p0, p1 = poly, np.roll(poly, -1, axis=0)  # [4, 2] edges
    d = p1 - p0
    rel = points[:, None, :] - p0[None, :, :]  # [4 points, 4 edges, 2]
    u = np.clip(np.einsum("pei,ei->pe", rel, d) / np.einsum("ei,ei->e", d, d), 0.0, 1.0)
    foot = p0[None] + u[..., None] * d[None]
    return float(np.min(np.linalg.norm(points[:, None, :] - foot, axis=-1)))


def episode_experience(policy: ExploringPolicy, world: World, rec: TrialRecord) -> Experience | None:
    """The recorded drive as transitions (module docstring), their progress and clearance from the
    trial's true poses (`rec`) at the frames' control steps; None where fewer than two frames were recorded."""
    if len(policy.stamps) < 2:
        return None
    p = world.params
    stamps = np.asarray(policy.stamps)
    rows = np.clip(np.searchsorted(rec.t, stamps - 1e-9), 0, len(rec.t) - 1)
    x, y, heading = rec.x[rows], rec.y[rows], rec.heading[rows]
    frame_period = policy.learner.frame_period or float(np.median(np.diff(stamps)))
    s, hint = [], None
    for k in range(rows.size):
        hint = world.locate(float(x[k]), float(y[k]), float(heading[k]), hint)[0]
        s.append(hint)
    progress = np.diff(s, append=s[-1]) / (p.max_speed * frame_period)
    pose = [(float(x[k]), float(y[k]), float(heading[k]), float(stamps[k])) for k in range(1, rows.size)]
    gaps = [clearance(world, *q) for q in pose]
    actions = np.array(policy.actions, np.int64)
    gap = np.array([*gaps, math.inf])
    return Experience(np.stack(policy.latents), actions, progress, gap, policy.deviation[actions], rec.outcome.name)


def collect_experience(
    weights: Path,
    out_dir: Path,
    routes: Sequence[str],
    settings: CollectSettings,
    report: Report | None = None,
) -> dict[str, object]:
    """Drive `settings.episodes` training worlds from `weights` into shards in `out_dir` (module
    docstring); shards already there are kept. Returns the collection's meta (also in meta.json)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    outcomes: dict[str, int] = {}
    total = explored = 0
    learners: dict[str, LvdNmpcPolicy] = {}  # per vehicle: the weights loaded once (the trial resets it)
    with Progress("route-q experience", settings.episodes, report=report) as progress:
        for k in range(settings.episodes):
            route, seed = routes[k % len(routes)], settings.seed + k
            check_training_seed(seed)
            path = out_dir / f"route-q-{k:04d}-{route}-{seed}.npz"
            if path.exists():
                with np.load(path) as z:
                    total += len(z["action"])
                    explored += int(z["explored"])
                    outcomes[str(z["outcome"])] = outcomes.get(str(z["outcome"]), 0) + 1
                progress.advance()
                continue
            t0 = time.perf_counter()
            params = params_for(route)
            world = make_world(road(route), params, seed)
            if params.name not in learners:
                built = build_policy("lvd-nmpc", params, lvd_weights=weights).policy
                assert isinstance(built, LvdNmpcPolicy)
                learners[params.name] = built
            policy = ExploringPolicy(learners[params.name], settings, random.Random(seed))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # training seeds on purpose
                rec = run_trial(
                    "lvd-nmpc", route, seed, policy=policy, world=world, reference=False, max_time=settings.max_time
                )
            exp = episode_experience(policy, world, rec)
            name = rec.outcome.name
            outcomes[name] = outcomes.get(name, 0) + 1
            if exp is not None:
                save_experience(path, exp, explored=policy.explored, route=route, seed=seed)
                total += exp.action.size
                explored += policy.explored
            eta = (time.perf_counter() - wall0) / (k + 1) * (settings.episodes - k - 1)
            progress.advance(
                line=f"[route-q {k + 1}/{settings.episodes}] {route} seed {seed}: {name}, "
                f"{len(policy.actions)} frames, {policy.explored} explored ({time.perf_counter() - t0:.1f} s), "
                f"ETA {eta:.0f} s"
            )
    meta: dict[str, object] = {
        "episodes": settings.episodes,
        "transitions": total,
        "explored": explored,
        "weights": str(weights),
        "outcomes": outcomes,
        "routes": list(routes),
        "settings": asdict(settings),
        "wall_s": time.perf_counter() - wall0,
    }
    (out_dir / META_FILE).write_text(json.dumps(meta, indent=2))
    progress.say(f"route-q experience: {settings.episodes} episodes, {total} transitions ({explored} explored)")
    return meta


__all__ = ["FORCE", "CollectSettings", "ExploringPolicy", "clearance", "collect_experience", "episode_experience"]
