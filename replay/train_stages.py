"""The fine-tuning stages of `lvd train all` after imitation (`replay.train_cli`): the DAgger rounds,
the relabelling for a sight, the free-distance head learnt with the network, and the DAgger rounds that
network drives with its head (`--free-dagger-rounds`).

A DAgger round before the head (`--dagger-rounds`) drives with a network that has no speed cap and no
avoidance: the policy it puts in the learner's seat is not the one shipped. `--free-dagger-rounds`
drives the shipped policy itself, its cap and avoidance reading the head: where the head reads an
obstacle late (a lead car 13 m away read as 20 m, a box 1 m ahead read as 8 m: the teacher never
drives that close, so the dataset has few such labels) the learner brakes late or sidesteps late,
and the round's frames are labelled with the truth of exactly those states.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNetConfig
from perception.train.dataset import META_FILE, DatasetSettings, label_means, vehicle_routes
from perception.train.imitation import ImitationResult, ImitationSettings, net_from_checkpoint, run_imitation
from perception.train.relabel import relabel_dataset
from perception.train.report import DaggerRound, TrainingSummary
from perception.weights import save_model
from replay.eval.dagger import DaggerSettings, collect_round
from vehicle.camera import sight_range
from vehicle.params import preset

# the worlds of the free-distance DAgger round: training seeds apart from the dataset's (0 ..
# episodes) and the DAgger rounds' before the head (600000 ..); round r from + 10000 (r - 1)
FREE_DAGGER_SEED = 510_000
# the free-distance loss's weight in their fine-tuning (1 in the free-distance fine-tuning before):
# the near labels are what the rounds add, and at 1 the head's near-range error moved little
FREE_DAGGER_WEIGHT = 4.0
# the routes of the curve rounds (`--curve-rounds`): where the network read a box at a bend's start on
# the wrong side of the road (its free-distance head and scores both mirrored: docs/training/report.md)
CURVE_ROUTES = ("arc-left-r30", "arc-right-r30", "circle", "s-bend")
CURVE_REPEAT = 2  # their training episodes listed this many times an epoch in the curve rounds' fine-tuning
# epochs of the fine-tuning with the route's offset map after the rounds (`--route-map-epochs`; 0: no map)
ROUTE_MAP_EPOCHS = 0


def checkpoint_epoch(path: Path) -> int:
    """The epochs a training checkpoint has trained (mmap: its tensors are not read)."""
    return int(torch.load(path, map_location="cpu", weights_only=False, mmap=True)["epoch"])


def weights_meta(
    args: argparse.Namespace,
    command: str,
    summary: TrainingSummary,
    data_dir: Path,
    last: ImitationResult | None,
    stage: str,
    candidates: CandidateSettings | None = None,
) -> dict[str, Any]:
    """The metadata of a weight file: how it was made, its validation figures (`last`'s final epoch)
    and, unless the (c, w) Q-learning retrained the Q layers (the policy then drives the curvature
    path), the route-relative candidates its scores are for."""
    meta: dict[str, Any] = {
        "command": command,
        "seed": args.seed,
        "vehicle": args.preset,
        "camera_hz": summary.dataset.get("settings", {}).get("camera_hz"),  # type: ignore[attr-defined]
        "dataset_samples": summary.dataset.get("samples"),
        "routes": vehicle_routes(args.preset),
        "stage": stage,
    }
    meta["label_mean_c"], meta["label_mean_w"] = label_means(data_dir)
    if last is not None and last.history:
        end = last.history[-1]
        meta.update(val_mae_c=end.val_mae_c, val_mae_w=end.val_mae_w, mean_mae_c=end.mean_mae_c)
    if stage != "imitation+qlearn":
        meta["route_candidates"] = asdict(candidates or CandidateSettings())
    return meta


def dagger_stage(
    args: argparse.Namespace,
    work: Path,
    data_dir: Path,
    im_ckpt: Path,
    config: LvdNetConfig,
    summary: TrainingSummary,
) -> tuple[Path, list[Path], int]:
    """`--dagger-rounds` rounds after imitation (module docstring); returns the last round's checkpoint,
    the rounds' shard directories and the epochs trained so far (`run_rounds`: `dagger-<r>/`)."""
    settings = DaggerSettings(
        episodes=args.dagger_episodes, beta0=args.dagger_beta0, seed=args.dagger_seed, max_time=args.max_time
    )
    rounds = Rounds("dagger", args.dagger_rounds, settings, ("imitation", "imitation+dagger"))
    run = run_rounds(rounds, args, work, summary, [data_dir], im_ckpt, args.epochs, config)
    summary.dagger.extend(run.rounds)
    return run.last, run.dirs, run.epochs


@dataclass(frozen=True)
class Rounds:
    """A run of DAgger rounds: their directories' prefix, how many, who drives, and the `stage` the
    learner of round 1 and of the later ones has in its metadata."""

    name: str
    count: int
    settings: DaggerSettings
    stages: tuple[str, str]
    free_weight: float | None = None  # the fine-tuning's free-distance loss weight (None: the default)
    # epochs of the last round's fine-tuning (the network the rounds end with); None: `--dagger-epochs`
    last_epochs: int | None = None
    # the last `focus_rounds` rounds drive only `focus` (routes), and their fine-tuning lists those
    # routes' training episodes `focus_repeat` times an epoch (ImitationSettings.focus_routes)
    focus_rounds: int = 0
    focus: tuple[str, ...] = ()
    focus_repeat: int = 1

    def focused(self, r: int) -> bool:
        """Round `r` (1-based) is one of the focus rounds."""
        return r > self.count - self.focus_rounds


@dataclass(frozen=True)
class RoundsRun:
    """What `run_rounds` did: the last checkpoint, the rounds' shard directories, the epochs
    trained so far and each round's summary (for the stage to file in the report)."""

    last: Path
    dirs: list[Path]
    epochs: int
    rounds: list[DaggerRound]


def run_rounds(
    rounds: Rounds,
    args: argparse.Namespace,
    work: Path,
    summary: TrainingSummary,
    data_dirs: list[Path],
    before: Path,
    epochs: int,
    config: LvdNetConfig,
) -> RoundsRun:
    """Each round drives with the network of the checkpoint before it (written as
    `<name>-<r>/learner.pt`, the int8 file the daemon loads), collects into `<name>-<r>/` and
    fine-tunes a copy of that checkpoint as `<name>-<r>.ckpt` on `data_dirs` and every round so far;
    a round whose shards or epochs exist is resumed, not redone. Returns the last checkpoint, the
    rounds' directories, the epochs trained and the rounds' summaries (`RoundsRun`)."""
    dirs: list[Path] = []
    done: list[DaggerRound] = []
    for r in range(1, rounds.count + 1):
        focus = rounds.focus if rounds.focused(r) else ()
        routes = list(focus) or vehicle_routes(args.preset)
        rdir = work / f"{rounds.name}-{r}"
        rdir.mkdir(parents=True, exist_ok=True)
        learner = rdir / "learner.pt"
        if not learner.exists():  # the shards already driven were driven by this file: keep it
            net, _ = net_from_checkpoint(before)
            candidates = CandidateSettings(sight=args.sight or None)  # it drives as the shipped weights will
            stage = rounds.stages[0 if r == 1 else 1]
            meta = weights_meta(args, summary.command, summary, data_dirs[0], None, stage, candidates)
            save_model(net, learner, config=net.config, metadata=meta, int8=True)
        collected = collect_round(learner, rdir, r, routes, rounds.settings, DatasetSettings(), config)
        dirs.append(rdir)
        ckpt = work / f"{rounds.name}-{r}.ckpt"
        more = rounds.last_epochs if r == rounds.count and rounds.last_epochs is not None else args.dagger_epochs
        repeat = rounds.focus_repeat if focus else 1  # recorded in the checkpoint's settings as used
        result = fine_tune(
            args, before, ckpt, [*data_dirs, *dirs], epochs, config, rounds.free_weight, more, focus, repeat
        )
        done.append(DaggerRound(r, rounds.settings.beta(r), collected, result))
        before, epochs = ckpt, epochs + more
    return RoundsRun(before, dirs, epochs, done)


def sight_stage(
    args: argparse.Namespace,
    work: Path,
    data_dirs: list[Path],
    before: Path,
    epochs: int,
    config: LvdNetConfig,
    summary: TrainingSummary,
) -> Path:
    """`--sight-tune`: the dataset and every DAgger round relabelled for candidates that trust the camera
    `args.sight` m (`perception.train.relabel`; level 1 then drives slower where the road beyond is
    unseen), and a copy of the last checkpoint fine-tuned `--dagger-epochs` on them; returns it."""
    cands = CandidateSettings(sight=args.sight)
    root = work / f"sight-{args.sight:g}"
    relabelled = []
    for d in data_dirs:
        relabel_dataset(d, root / d.name, cands)
        relabelled.append(root / d.name)
    ckpt = work / f"sight-{args.sight:g}.ckpt"
    summary.sight = args.sight
    summary.sight_tuning = fine_tune(args, before, ckpt, relabelled, epochs, config)
    return ckpt


def free_tune_stage(
    args: argparse.Namespace,
    work: Path,
    data_dirs: list[Path],
    before: Path,
    config: LvdNetConfig,
    summary: TrainingSummary,
) -> tuple[Path, LvdNetConfig, list[Path]]:
    """`--free-tune-epochs`: the network of `before` with a free-distance head (one output per
    candidate offset, its range the candidates' sight), fine-tuned with it on every dataset
    (`perception.train.free_head`'s labels; a dataset made before them relabelled into
    `free-labels/`, its other labels as they were) at `--dagger-lr`, the schedule restarted at the
    epochs `before` has trained; returns its checkpoint, config and the datasets it trained on."""
    sight = args.sight or sight_range(preset(args.preset))
    dirs = []
    for d in data_dirs:
        if _has_free_labels(d):
            dirs.append(d)
            continue
        meta = json.loads((d / META_FILE).read_text())
        relabel_dataset(d, work / "free-labels" / d.name, CandidateSettings(**meta["candidates"]), free_range=sight)
        dirs.append(work / "free-labels" / d.name)
    epochs = checkpoint_epoch(before)
    offsets = len(CandidateSettings().offsets)
    tuned_config = dataclasses.replace(config, free_outputs=offsets, free_range=sight)
    ckpt = work / "free-tune.ckpt"
    settings = tune_settings(args, epochs, args.free_tune_epochs)
    summary.free_tuning = run_imitation(dirs, ckpt, tuned_config, settings, resume=True, init=before)
    return ckpt, tuned_config, dirs


def _has_free_labels(directory: Path) -> bool:
    """Whether a dataset's shards carry the free distances (its first shard's arrays say)."""
    shards = json.loads((directory / META_FILE).read_text())["shards"]
    with np.load(directory / shards[0]) as z:
        return "free" in z.files


def fine_tune(
    args: argparse.Namespace,
    before: Path,
    ckpt: Path,
    data: list[Path],
    epochs: int,
    config: LvdNetConfig,
    free_weight: float | None = None,
    more: int | None = None,
    focus_routes: tuple[str, ...] = (),
    focus_repeat: int = 1,
) -> ImitationResult | None:
    """`more` (default `--dagger-epochs`) more epochs on `data` into `ckpt`, a copy of the checkpoint
    `before` made once (a resumed run continues it), at `--dagger-lr` with the schedule restarted at
    `epochs`; `free_weight`: the free-distance loss's weight (default ImitationSettings');
    `focus_routes`' training episodes listed `focus_repeat` times an epoch."""
    if not ckpt.exists():
        shutil.copyfile(before, ckpt)
    settings = tune_settings(args, epochs, args.dagger_epochs if more is None else more)
    settings = dataclasses.replace(settings, focus_routes=focus_routes, focus_repeat=focus_repeat)
    if free_weight is not None:
        settings = dataclasses.replace(settings, free_weight=free_weight)
    return run_imitation(data, ckpt, config, settings, resume=True)


def tune_settings(args: argparse.Namespace, epochs: int, more: int) -> ImitationSettings:
    """`more` epochs after the `epochs` trained, at `--dagger-lr`, the schedule restarted there."""
    return ImitationSettings(
        epochs=epochs + more, seed=args.seed, lr=args.dagger_lr, schedule_start=epochs, max_steps=args.max_steps
    )


def route_map_stage(
    args: argparse.Namespace,
    work: Path,
    data_dirs: list[Path],
    before: Path,
    config: LvdNetConfig,
    summary: TrainingSummary,
) -> tuple[Path, LvdNetConfig]:
    """`--route-map-epochs`: the network of `before` given the route's offset map as a fourth input
    channel (`perception.route_map`; its first-layer weights start at zero, so it starts as
    `before`'s network), fine-tuned that many epochs on `data_dirs` at `--dagger-lr`, the
    free-distance loss weighted `--free-dagger-weight`, the schedule restarted at the epochs
    `before` has trained, a fresh optimizer; returns its checkpoint and config."""
    epochs = checkpoint_epoch(before)
    mapped = dataclasses.replace(config, route_map=True)
    settings = dataclasses.replace(
        tune_settings(args, epochs, args.route_map_epochs), free_weight=args.free_dagger_weight
    )
    ckpt = work / "route-map.ckpt"
    summary.route_map = run_imitation(data_dirs, ckpt, mapped, settings, resume=True, init=before)
    return ckpt, mapped


def free_dagger_stage(
    args: argparse.Namespace,
    work: Path,
    summary: TrainingSummary,
    data_dirs: list[Path],
    before: Path,
    config: LvdNetConfig,
) -> tuple[Path, list[Path]]:
    """`--free-dagger-rounds` rounds after the free-distance fine-tuning (module docstring,
    `run_rounds`: `free-dagger-<r>/`): the learner drives with its head live, on
    `--free-dagger-episodes` training worlds from `--free-dagger-seed` with the teacher's share
    `--free-dagger-beta` (halved each round); each fine-tuning `--dagger-epochs` with the head on
    `data_dirs` and every round so far, the free-distance loss weighted `--free-dagger-weight`, the
    last round's `--final-epochs` (the network shipped: its schedule's low-rate end measured fewer
    crashes). The last `--curve-rounds` of them drive only `CURVE_ROUTES`, their fine-tuning listing
    those routes' episodes `--curve-repeat` times an epoch. Returns the last checkpoint and the
    rounds' shard directories."""
    settings = DaggerSettings(
        episodes=args.free_dagger_episodes,
        beta0=args.free_dagger_beta,
        seed=args.free_dagger_seed,
        max_time=args.max_time,
    )
    stages = ("free-tune", "free-tune+free-dagger")
    rounds = Rounds(
        "free-dagger",
        args.free_dagger_rounds,
        settings,
        stages,
        args.free_dagger_weight,
        args.final_epochs,
        focus_rounds=args.curve_rounds,
        focus=CURVE_ROUTES,
        focus_repeat=args.curve_repeat,
    )
    run = run_rounds(rounds, args, work, summary, data_dirs, before, checkpoint_epoch(before), config)
    summary.free_dagger.extend(run.rounds)
    return run.last, run.dirs


__all__ = [
    "CURVE_REPEAT",
    "CURVE_ROUTES",
    "FREE_DAGGER_SEED",
    "FREE_DAGGER_WEIGHT",
    "ROUTE_MAP_EPOCHS",
    "Rounds",
    "RoundsRun",
    "checkpoint_epoch",
    "dagger_stage",
    "fine_tune",
    "free_dagger_stage",
    "free_tune_stage",
    "route_map_stage",
    "run_rounds",
    "sight_stage",
    "tune_settings",
    "weights_meta",
]
