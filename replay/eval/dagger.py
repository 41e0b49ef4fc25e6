"""DAgger for LVD-NMPC: the learner drives, the teacher labels what it sees.

Imitation alone trains on the teacher's states; the learner's own mistakes take it where the
teacher never went (next to a box it was late for, off the centreline after a wrong choice), and
there it has never been shown the way back. Each round:

1. Drive: every episode runs the deployed controller (`lvd-nmpc` from the given weights, built by
   the same factory as the daemon, in the evaluation's fast trial: the same envelope, ECUs and
   rates) on a training world, mixed with the camera-limited expert: who drives is drawn afresh
   every `segment_s` s, the teacher with probability beta (`beta0` in the first round, halved each
   round: the schedule moves towards the learner). Both see every frame, so the learner's memory
   and its candidate choice stay live while the teacher drives.
2. Label: the drive's poses at the dataset's camera rate are rendered again and labelled from the
   simulator's truth by the dataset's own code (`perception.train.dataset.label_frames`: the
   candidate scores, the traversable width). The curvature, steering and speed labels are the
   teacher's own drive's and do not exist here: they are NaN (the imitation loss skips them).
3. The shards go to their own directory (`meta.json` as the dataset's), which imitation trains on
   beside the teacher's dataset.
"""

from __future__ import annotations

import json
import math
import random
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from control.policies.factory import build_policy
from control.policies.interface import ControlOutput, DrivingPolicy, Image, PerceptionOutput, RouteView, VehicleState
from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNetConfig
from perception.train.dataset import (
    META_FILE,
    DatasetSettings,
    Drive,
    camera_rows,
    check_training_seed,
    label_frames,
)
from replay.eval.closed_loop import run_trial
from replay.eval.reference_drivers import CameraExpertPolicy
from vehicle.progress import Progress
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import make_world

Report = Callable[[str], None]


@dataclass(frozen=True)
class DaggerSettings:
    episodes: int = 48  # per round, round-robin over the routes
    beta0: float = 0.5  # the teacher's share of the driving in the first round
    segment_s: float = 2.0  # s: who drives is drawn per segment of this length
    seed: int = 500_000  # first world seed of round 1 (training seeds, apart from the dataset's)
    max_time: float | None = None  # s per episode; None: the evaluation's default

    def beta(self, round_index: int) -> float:
        """The teacher's share in round `round_index` (1-based): beta0, halved each round."""
        return self.beta0 * 0.5 ** (round_index - 1)


class MixedPolicy:
    """The learner and the teacher on one drive, either in control per segment (module docstring)."""

    name: ClassVar[str] = "lvd-nmpc"
    uses_camera_image: ClassVar[bool] = True

    def __init__(
        self, learner: DrivingPolicy, teacher: DrivingPolicy, beta: float, segment_s: float, rng: random.Random
    ) -> None:
        self.learner, self.teacher = learner, teacher
        self.params = learner.params
        self.beta, self.segment_s, self.rng = beta, segment_s, rng
        self._segment_end = -math.inf  # s, end of the current segment
        self.teacher_drives = False
        self.teacher_steps = 0
        self.steps = 0

    def reset(self) -> None:
        self.learner.reset()
        self.teacher.reset()
        self._segment_end = -math.inf

    def skip(self, frame_stamp: float) -> PerceptionOutput | None:
        return None  # the teacher looks at every frame; the learner skips inside `perceive`

    def decode_scale(self, width: int, height: int) -> int:
        return self.learner.decode_scale(width, height)

    def perceive(self, image: Image, frame_stamp: float, state: VehicleState, route: RouteView) -> PerceptionOutput:
        self.teacher.perceive(image, frame_stamp, state, route)
        out = self.learner.skip(frame_stamp)
        return out if out is not None else self.learner.perceive(image, frame_stamp, state, route)

    def control(self, state: VehicleState, route: RouteView, perception: PerceptionOutput | None) -> ControlOutput:
        if state.stamp >= self._segment_end:
            self.teacher_drives = self.rng.random() < self.beta
            self._segment_end = state.stamp + self.segment_s
        mine = self.learner.control(state, route, perception)
        theirs = self.teacher.control(state, route, perception)
        self.steps += 1
        self.teacher_steps += self.teacher_drives
        return theirs if self.teacher_drives else mine


def collect_round(
    weights: Path,
    out_dir: Path,
    round_index: int,
    routes: Sequence[str],
    settings: DaggerSettings,
    data_settings: DatasetSettings,
    config: LvdNetConfig,
    report: Report | None = None,
) -> dict[str, object]:
    """Drive and label one round (module docstring) into `out_dir`; shards already there are kept
    (an interrupted round resumes). Returns the round's meta (also written to out_dir/meta.json)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    beta = settings.beta(round_index)
    wall0 = time.perf_counter()
    shards: list[str] = []
    outcomes: dict[str, int] = {}
    total, teacher_share = 0, []
    first = settings.seed + 10_000 * (round_index - 1)
    learners: dict[str, DrivingPolicy] = {}  # per vehicle: the weights loaded once (the trial resets it)
    with Progress("dagger", settings.episodes, report=report) as progress:
        for k in range(settings.episodes):
            route, seed = routes[k % len(routes)], first + k  # a seed (world, lighting) per episode
            check_training_seed(seed)
            name = f"dagger-{round_index}-{k:04d}-{route}-{seed}.npz"
            shards.append(name)
            path = out_dir / name
            if path.exists():
                with np.load(path) as z:
                    total += len(z["w"])
                    outcomes[str(z["outcome"])] = outcomes.get(str(z["outcome"]), 0) + 1
                progress.advance()
                continue
            t0 = time.perf_counter()
            params = params_for(route)
            world = make_world(road(route), params, seed)
            if params.name not in learners:
                learners[params.name] = build_policy("lvd-nmpc", params, lvd_weights=weights).policy
            learner = learners[params.name]
            mixed = MixedPolicy(learner, CameraExpertPolicy(world), beta, settings.segment_s, random.Random(seed))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # training seeds on purpose
                rec = run_trial(
                    "lvd-nmpc", route, seed, policy=mixed, world=world, reference=False, max_time=settings.max_time
                )
            rows = camera_rows(rec.t, data_settings.camera_hz)
            drive = Drive(rec.t[rows], rec.x[rows], rec.y[rows], rec.heading[rows], rec.speed[rows], rec.steer[rows])
            shard = label_frames(world, seed, drive, data_settings, config)
            nan = np.full(len(rows), np.nan, np.float32)
            shard.update(c=nan, steer=nan, speed=nan, outcome=np.array(rec.outcome.name))
            tmp = path.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **shard)  # type: ignore[arg-type]
            tmp.replace(path)
            total += len(rows)
            outcomes[rec.outcome.name] = outcomes.get(rec.outcome.name, 0) + 1
            share = mixed.teacher_steps / max(mixed.steps, 1)
            teacher_share.append(share)
            eta = (time.perf_counter() - wall0) / (k + 1) * (settings.episodes - k - 1)
            progress.advance(
                line=f"[dagger round {round_index} {k + 1}/{settings.episodes}] {route} seed {seed}: "
                f"{rec.outcome.name} {len(rows)} frames, teacher {share:.0%} "
                f"({time.perf_counter() - t0:.1f} s), ETA {eta:.0f} s"
            )
    meta: dict[str, object] = {
        "episodes": settings.episodes,
        "samples": total,
        "round": round_index,
        "beta": beta,
        "weights": str(weights),
        "outcomes": outcomes,
        "teacher_share": float(np.mean(teacher_share)) if teacher_share else None,
        "routes": list(routes),
        "shards": shards,
        "settings": asdict(data_settings),
        "dagger": asdict(settings),
        "candidates": asdict(CandidateSettings()),
        "config": config.to_dict(),
        "wall_s": time.perf_counter() - wall0,
    }
    (out_dir / META_FILE).write_text(json.dumps(meta, indent=2))
    progress.say(f"dagger round {round_index}: {settings.episodes} episodes, {total} frames, outcomes {outcomes}")
    return meta


__all__ = ["DaggerSettings", "MixedPolicy", "collect_round"]
