"""`lvd train`: the single stages (`bridge.cli.train`) and `all`, the whole pipeline of the shipped weights.

`lvd train all` runs, each stage resumable from its checkpoint: the teacher's dataset, imitation,
`--dagger-rounds` DAgger rounds (`replay.eval.dagger`: the learner drives training worlds mixed with
the camera-limited expert, the drive is labelled, and the network is fine-tuned on the dataset and
every round so far, the learning-rate schedule restarted), the (c, w) Q-learning and its ablation
(`--q-steps` > 0), PilotNet, the report and the weights. It lives here, above bridge, because the
DAgger rounds drive the evaluation's closed loop (`replay.eval.closed_loop`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge.cli.conventions import add_list, add_out, add_preset, add_verbosity, apply_verbosity
from bridge.cli.train import add_stage_commands, guarded, mpc_tracker, network_config, run_stage_command, say
from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.pilotnet import PilotNetConfig
from perception.train.candidate_scores import FREE_RANGE
from perception.train.dataset import META_FILE, TEACHERS, DatasetSettings, generate_dataset, label_means, vehicle_routes
from perception.train.free_head import FreeHeadSettings, free_head_meta, train_free_head
from perception.train.imitation import ImitationResult, ImitationSettings, net_from_checkpoint, run_imitation
from perception.train.pilotnet import PilotNetSettings, train_pilotnet
from perception.train.q_learning import EvalEpisode, QSettings, run_policy, save_q_checkpoint, train_q
from perception.train.relabel import relabel_dataset
from perception.train.report import STANDARD_NOTES, DaggerRound, TrainingSummary, write_report
from perception.weights import save_model
from replay.eval.dagger import DaggerSettings, collect_round
from vehicle.camera import sight_range
from vehicle.params import preset
from vehicle.progress import Progress
from vehicle.sim.world import evaluation_seeds

# m: the road the shipped network's candidates trust the camera to show (the weights' metadata; the
# policy's level 1 stops within it). The camera's 60 m is the classical detector's range; the network
# ranks far obstacles late, and with level 1 from 60 m it drove 18 m/s into boxes it ranked only
# 15 m ahead. docs/training/report.md has the ablation (relabelling and fine-tuning for the sight,
# `--sight-tune`, did worse than the sight alone)
SIGHT = FREE_RANGE  # 35 m; the free-distance labels' default range is this sight
DAGGER_SEED = 600_000  # first training world of DAgger round 1 (apart from the dataset's 0 .. episodes)


def add_train_commands(subparsers: Any) -> None:
    """Add `train` with its stages and `all` to the `lvd` parser's subparsers."""
    train = subparsers.add_parser("train", help="train the LVD network and PilotNet (dataset, imitation, qlearn...)")
    sub = train.add_subparsers(dest="train_command", required=True)
    add_stage_commands(sub)
    _add_all(sub)


def run_train_command(args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    """Run the parsed `lvd train <command>`; returns the exit status."""
    if args.train_command == "all":
        return guarded("all", lambda: cmd_all(args, argv))
    return run_stage_command(args)


def _add_all(sub: Any) -> None:
    al = sub.add_parser("all", help="everything in sequence, the ablation, the report and the shipped weights")
    al.add_argument("--seed", type=int, default=0, help="seed of every stage (default 0)")
    add_out(al, default="models", help="directory of the shipped weights (default models)", old_output=False)
    al.add_argument("--work", default=None, help="dataset and checkpoints (default: <out>/../build/train)")
    al.add_argument("--report", default=None, help="the training report (default: <out>/report.md, plots beside it)")
    add_preset(al, default="passenger-car", old_vehicle=True)
    al.add_argument("--episodes", type=int, default=180, help="expert episodes of the dataset (default 180)")
    al.add_argument("--epochs", type=int, default=6, help="imitation epochs (default 6)")
    al.add_argument("--pilot-epochs", type=int, default=3, help="PilotNet epochs (default 3)")
    al.add_argument(
        "--q-steps",
        type=int,
        default=0,
        help="closed-loop steps of the (c, w)-candidate Q-learning and its ablation (0: skipped; it would retrain "
        "the Q layers that score the route-relative candidates)",
    )
    al.add_argument("--teacher", choices=TEACHERS, default="limited", help="who drives and labels the episodes")
    add_list(al, "--eval-routes", default=None, help="comma-separated ablation routes (default: six of the vehicle's)")
    al.add_argument("--eval-seeds", type=int, default=1, help="evaluation seeds per ablation route")
    al.add_argument("--eval-time", type=float, default=None, help="s per ablation episode (default: expert's + 10)")
    al.add_argument("--q-episode-time", type=float, default=25.0, help="s of simulated time per Q-learning episode")
    al.add_argument("--max-steps", type=int, default=None, help="steps per epoch (smoke runs)")
    al.add_argument("--max-time", type=float, default=None, help="s of simulated time per dataset episode (smoke runs)")
    al.add_argument(
        "--steer-noise", type=float, default=0.3, help="recovery data: steering pulses, x max_steer (0: none)"
    )
    al.add_argument("--c-horizon", type=float, default=3.0, help="s of path the curvature label is fit over")

    al.add_argument("--dagger-rounds", type=int, default=0, help="DAgger rounds after imitation (default 0)")
    al.add_argument("--dagger-episodes", type=int, default=48, help="episodes per DAgger round (default 48)")
    al.add_argument("--dagger-epochs", type=int, default=2, help="fine-tuning epochs per DAgger round (default 2)")
    al.add_argument(
        "--dagger-beta0",
        type=float,
        default=0.5,
        help="the teacher's share of round 1, halved each round (default 0.5)",
    )
    al.add_argument(
        "--sight",
        type=float,
        default=SIGHT,
        help=f"m of road the driven candidates trust the camera to show (default {SIGHT:g}; 0: the camera's "
        "detector range)",
    )
    al.add_argument(
        "--sight-tune",
        action="store_true",
        help="also relabel the dataset and the DAgger rounds for --sight and fine-tune on them",
    )
    al.add_argument(
        "--free-tune-epochs",
        type=int,
        default=2,
        help="epochs of the network fine-tuned with a free-distance head learnt with it (LVD-NMPC's speed cap and "
        "avoidance; the data relabelled with the free distances where it has none; default 2, 0: no head)",
    )
    al.add_argument(
        "--free-epochs",
        type=int,
        default=0,
        help="instead: epochs of a free-distance head on the finished network, the rest frozen (measured no gain)",
    )
    al.add_argument("--dagger-lr", type=float, default=2.5e-4, help="Adam's learning rate of the fine-tuning")
    al.add_argument(
        "--dagger-seed", type=int, default=DAGGER_SEED, help=f"first training world of round 1 (default {DAGGER_SEED})"
    )


def default_eval_routes(vehicle: str) -> list[str]:
    wanted = ["straight", "arc-left-r30", "arc-right-r100", "s-bend", "sinusoid", "narrowing"]
    own = vehicle_routes(vehicle)
    picked = [r for r in wanted if r in own]
    return picked or own


def ablation(
    net: LvdNet, routes: Sequence[str], seeds: Sequence[int], settings: QSettings, max_time: float | None = None
) -> list[EvalEpisode]:
    torch.set_num_threads(settings.threads)
    out: list[EvalEpisode] = []
    total = 2 * len(routes) * len(seeds)
    t0 = time.perf_counter()
    with Progress("ablation", total) as progress:
        for use_q in (False, True):
            for route in routes:
                for seed in seeds:
                    ep = run_policy(net, route, seed, mpc_tracker, settings, use_q, max_time)
                    out.append(ep)
                    eta = (time.perf_counter() - t0) / len(out) * (total - len(out))
                    progress.advance(
                        line=f"[ablation {len(out)}/{total}] {ep.policy} {route} seed {seed}: {ep.outcome} "
                        f"progress {ep.progress:.2f}, ETA {eta:.0f} s"
                    )
    return out


def _weights_meta(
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
    the rounds' shard directories and the epochs trained so far.

    Each round drives with the network of the checkpoint before it (written as `dagger-<r>/learner.pt`,
    the int8 file the daemon loads), collects into `dagger-<r>/` and fine-tunes a copy of that
    checkpoint as `dagger-<r>.ckpt` on the dataset and every round so far; a round whose shards or
    epochs exist is resumed, not redone."""
    settings = DaggerSettings(
        episodes=args.dagger_episodes, beta0=args.dagger_beta0, seed=args.dagger_seed, max_time=args.max_time
    )
    routes = vehicle_routes(args.preset)
    before, epochs, dirs = im_ckpt, args.epochs, []
    for r in range(1, args.dagger_rounds + 1):
        rdir = work / f"dagger-{r}"
        rdir.mkdir(parents=True, exist_ok=True)
        learner = rdir / "learner.pt"
        if not learner.exists():  # the shards already driven were driven by this file: keep it
            net, _ = net_from_checkpoint(before)
            save_model(
                net,
                learner,
                config=config,
                metadata=_weights_meta(
                    args,
                    summary.command,
                    summary,
                    data_dir,
                    None,
                    "imitation" if r == 1 else "imitation+dagger",
                    CandidateSettings(sight=args.sight or None),  # it drives as the shipped weights will
                ),
                int8=True,
            )
        collected = collect_round(learner, rdir, r, routes, settings, DatasetSettings(), config)
        dirs.append(rdir)
        ckpt = work / f"dagger-{r}.ckpt"
        result = fine_tune(args, before, ckpt, [data_dir, *dirs], epochs, config)
        summary.dagger.append(DaggerRound(r, settings.beta(r), collected, result))
        before, epochs = ckpt, epochs + args.dagger_epochs
    return before, dirs, epochs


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
) -> tuple[Path, LvdNetConfig]:
    """`--free-tune-epochs`: the network of `before` with a free-distance head (one output per
    candidate offset, its range the candidates' sight), fine-tuned with it on every dataset
    (`perception.train.free_head`'s labels; a dataset made before them relabelled into
    `free-labels/`, its other labels as they were) at `--dagger-lr`, the schedule restarted at the
    epochs `before` has trained; returns its checkpoint and config."""
    sight = args.sight or sight_range(preset(args.preset))
    dirs = []
    for d in data_dirs:
        if _has_free_labels(d):
            dirs.append(d)
            continue
        meta = json.loads((d / META_FILE).read_text())
        relabel_dataset(d, work / "free-labels" / d.name, CandidateSettings(**meta["candidates"]), free_range=sight)
        dirs.append(work / "free-labels" / d.name)
    # the stage before's own epoch count (mmap: its tensors are not read; `init` loads them)
    epochs = int(torch.load(before, map_location="cpu", weights_only=False, mmap=True)["epoch"])
    offsets = len(CandidateSettings().offsets)
    tuned_config = dataclasses.replace(config, free_outputs=offsets, free_range=sight)
    ckpt = work / "free-tune.ckpt"
    settings = tune_settings(args, epochs, args.free_tune_epochs)
    summary.free_tuning = run_imitation(dirs, ckpt, tuned_config, settings, resume=True, init=before)
    return ckpt, tuned_config


def _has_free_labels(directory: Path) -> bool:
    """Whether a dataset's shards carry the free distances (its first shard's arrays say)."""
    shards = json.loads((directory / META_FILE).read_text())["shards"]
    with np.load(directory / shards[0]) as z:
        return "free" in z.files


def fine_tune(
    args: argparse.Namespace, before: Path, ckpt: Path, data: list[Path], epochs: int, config: LvdNetConfig
) -> ImitationResult | None:
    """`--dagger-epochs` more epochs on `data` into `ckpt`, a copy of the checkpoint `before` made
    once (a resumed run continues it), at `--dagger-lr` with the schedule restarted at `epochs`."""
    if not ckpt.exists():
        shutil.copyfile(before, ckpt)
    return run_imitation(data, ckpt, config, tune_settings(args, epochs, args.dagger_epochs), resume=True)


def tune_settings(args: argparse.Namespace, epochs: int, more: int) -> ImitationSettings:
    """`more` epochs after the `epochs` trained, at `--dagger-lr`, the schedule restarted there."""
    return ImitationSettings(
        epochs=epochs + more, seed=args.seed, lr=args.dagger_lr, schedule_start=epochs, max_steps=args.max_steps
    )


def cmd_all(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    if args.free_tune_epochs > 0 and args.free_epochs > 0:  # before any stage runs
        raise ValueError("--free-tune-epochs and --free-epochs both train the free-distance head: give one of them")
    t_all = time.perf_counter()
    out = Path(args.out)
    work = Path(args.work) if args.work else out.parent / "build" / "train"
    work.mkdir(parents=True, exist_ok=True)
    words = list(argv if argv is not None else sys.argv[1:])
    prefix = "lvd" if words[:1] == ["train"] else "python -m replay.train_cli"  # wired into `lvd` or run alone
    command = " ".join([prefix, *(shlex.quote(a) for a in words)])
    summary = TrainingSummary(command=command, seed=args.seed, notes=list(STANDARD_NOTES))
    config = network_config(args.preset)
    params = preset(args.preset)

    t0 = time.perf_counter()
    data_dir = work / "dataset"
    summary.dataset = generate_dataset(
        data_dir,
        args.episodes,
        args.seed,
        routes=vehicle_routes(args.preset),
        settings=DatasetSettings(
            max_time=args.max_time, steer_noise=args.steer_noise, c_horizon=args.c_horizon, teacher=args.teacher
        ),
        config=config,
    )
    summary.wall_s["dataset"] = float(summary.dataset.get("wall_s", time.perf_counter() - t0))  # type: ignore[arg-type]

    t0 = time.perf_counter()
    im_ckpt = work / "imitation.ckpt"
    im_settings = ImitationSettings(epochs=args.epochs, seed=args.seed, max_steps=args.max_steps)
    summary.imitation = run_imitation(data_dir, im_ckpt, config, im_settings, resume=True)
    if summary.imitation is not None and not summary.imitation.history:
        summary.notes.append("imitation resumed from a finished checkpoint (history in the checkpoint)")
    # resumed: the epochs' own times (the checkpoint's history) count, not this call's
    epochs_s = sum(r.wall_s for r in summary.imitation.history) if summary.imitation is not None else 0.0
    summary.wall_s["imitation"] = max(time.perf_counter() - t0, epochs_s)

    t0 = time.perf_counter()
    final_ckpt, epochs = im_ckpt, args.epochs
    dagger_dirs: list[Path] = []
    if args.dagger_rounds > 0:
        final_ckpt, dagger_dirs, epochs = dagger_stage(args, work, data_dir, im_ckpt, config, summary)
        summary.wall_s["dagger"] = time.perf_counter() - t0
    if args.sight and args.sight_tune:
        t0 = time.perf_counter()
        final_ckpt = sight_stage(args, work, [data_dir, *dagger_dirs], final_ckpt, epochs, config, summary)
        summary.wall_s["sight"] = time.perf_counter() - t0
    cands = CandidateSettings(sight=args.sight) if args.sight else CandidateSettings()
    if args.free_tune_epochs > 0:
        t0 = time.perf_counter()
        final_ckpt, config = free_tune_stage(args, work, [data_dir, *dagger_dirs], final_ckpt, config, summary)
        summary.wall_s["free-tune"] = time.perf_counter() - t0
    if args.free_epochs > 0:
        t0 = time.perf_counter()
        free_settings = FreeHeadSettings(epochs=args.free_epochs, seed=args.seed)
        net, summary.free_head = train_free_head(
            [data_dir, *dagger_dirs], final_ckpt, work / "free-head.ckpt", cands, free_settings
        )
        summary.wall_s["free-head"] = max(time.perf_counter() - t0, summary.free_head.wall_s)
    else:
        net, _ = net_from_checkpoint(final_ckpt)
    if args.q_steps > 0:
        t0 = time.perf_counter()
        q_settings = QSettings(steps=args.q_steps, seed=args.seed, episode_time=args.q_episode_time)
        seeds = [args.seed, args.seed + 1]
        summary.qlearn = train_q(net, vehicle_routes(args.preset), seeds, mpc_tracker, q_settings)
        save_q_checkpoint(work / "qlearn.ckpt", net, summary.qlearn, q_settings, str(final_ckpt))
        summary.wall_s["qlearn"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    pilot_cfg = PilotNetConfig(steer_scale=params.max_steer)
    pilot_settings = PilotNetSettings(epochs=args.pilot_epochs, seed=args.seed, max_steps=args.max_steps)
    pilot, summary.pilotnet = train_pilotnet(
        data_dir, work / "pilotnet.ckpt", pilot_cfg, pilot_settings, lvd_config=config, resume=True
    )
    summary.wall_s["pilotnet"] = max(time.perf_counter() - t0, summary.pilotnet.wall_s)

    if args.q_steps > 0:
        t0 = time.perf_counter()
        routes = args.eval_routes or default_eval_routes(args.preset)
        eval_settings = QSettings(seed=args.seed)
        summary.ablation = ablation(net, routes, evaluation_seeds(args.eval_seeds), eval_settings, args.eval_time)
        summary.wall_s["ablation"] = time.perf_counter() - t0

    last = summary.dagger[-1].result if summary.dagger else summary.imitation
    stage = "imitation+qlearn" if args.q_steps > 0 else "imitation+dagger" if summary.dagger else "imitation"
    if summary.sight_tuning is not None:
        last, stage = summary.sight_tuning, f"{stage}+sight"
    if summary.free_tuning is not None:
        last, stage = summary.free_tuning, f"{stage}+free-tune"
    if summary.free_head is not None:
        stage = f"{stage}+free-head"
    meta = _weights_meta(args, command, summary, data_dir, last, stage, cands)
    if summary.free_head is not None:
        meta.update(free_head_meta(summary.free_head))
    summary.weights["models/lvd.pt"] = save_model(net, out / "lvd.pt", config=net.config, metadata=meta, int8=True)
    summary.weights["models/pilotnet.pt"] = save_model(pilot, out / "pilotnet.pt", config=pilot_cfg, metadata=meta)
    summary.notes.append(
        f"this call ran {time.perf_counter() - t_all:.0f} s on this machine's 2 CPU cores (a resumed stage counts "
        "the time it took when it ran in the table above)"
    )
    report = write_report(summary, Path(args.report) if args.report else out / "report.md")
    say(f"train all: done in {time.perf_counter() - t_all:.0f} s; weights in {out}, report {report}")
    for k, v in summary.weights.items():
        say(f"  {k}  sha256 {v}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m replay.train_cli", description="LVD-NMPC training")
    sub = parser.add_subparsers(dest="train_command", required=True)
    add_stage_commands(sub)
    _add_all(sub)
    add_verbosity(parser)
    args = parser.parse_args(argv)
    apply_verbosity(parser, args)
    return run_train_command(args, argv)


if __name__ == "__main__":
    sys.exit(main())
