"""`lvd train`: the single stages (`bridge.cli.train`) and `all`, the whole pipeline of the shipped weights.

`lvd train all` runs, each stage resumable from its checkpoint: the teacher's dataset, imitation,
`--dagger-rounds` DAgger rounds (`replay.eval.dagger`: the learner drives training worlds mixed with
the camera-limited expert, the drive is labelled, and the network is fine-tuned on the dataset and
every round so far, the learning-rate schedule restarted), the fine-tuning with the free-distance
head and `--free-dagger-rounds` DAgger rounds driven with it (`replay.train_stages`), the (c, w)
Q-learning and its ablation (`--q-steps` > 0), PilotNet, the report and the weights. It lives here,
above bridge, because the DAgger rounds drive the evaluation's closed loop (`replay.eval.closed_loop`).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from bridge.cli.conventions import add_list, add_out, add_preset, add_verbosity, apply_verbosity
from bridge.cli.train import add_stage_commands, guarded, mpc_tracker, network_config, run_stage_command, say
from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNet
from perception.pilotnet import PilotNetConfig
from perception.train.candidate_scores import FREE_RANGE
from perception.train.dataset import TEACHERS, DatasetSettings, generate_dataset, vehicle_routes
from perception.train.free_head import FreeHeadSettings, free_head_meta, train_free_head
from perception.train.imitation import ImitationSettings, net_from_checkpoint, run_imitation
from perception.train.pilotnet import PilotNetSettings, train_pilotnet
from perception.train.q_learning import EvalEpisode, QSettings, run_policy, save_q_checkpoint, train_q
from perception.train.report import STANDARD_NOTES, TrainingSummary, write_report
from perception.weights import save_model
from replay.route_q_stage import (
    add_route_q_arguments,
    add_route_q_command,
    cmd_route_q,
    route_q,
    route_q_meta,
    settings_from,
)
from replay.train_stages import (
    CURVE_REPEAT,
    CURVE_ROUTES,
    FREE_DAGGER_SEED,
    FREE_DAGGER_WEIGHT,
    ROUTE_MAP_EPOCHS,
    dagger_stage,
    free_dagger_stage,
    free_tune_stage,
    route_map_stage,
    sight_stage,
    weights_meta,
)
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
    add_route_q_command(sub)
    _add_all(sub)


def run_train_command(args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    """Run the parsed `lvd train <command>`; returns the exit status."""
    if args.train_command == "all":
        return guarded("all", lambda: cmd_all(args, argv))
    if args.train_command == "route-q":
        return guarded("route-q", lambda: cmd_route_q(args))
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
    al.add_argument(
        "--free-dagger-rounds",
        type=int,
        default=4,
        help="DAgger rounds after the free-distance fine-tuning, the learner driving with its head (default 4)",
    )
    al.add_argument(
        "--final-epochs",
        type=int,
        default=3,
        help="fine-tuning epochs of the last free-distance DAgger round, the network shipped (default 3)",
    )
    al.add_argument(
        "--free-dagger-episodes", type=int, default=96, help="episodes per free-distance DAgger round (default 96)"
    )
    al.add_argument(
        "--free-dagger-beta",
        type=float,
        default=0.25,
        help="the teacher's share of the first free-distance DAgger round, halved each round (default 0.25)",
    )
    al.add_argument(
        "--free-dagger-seed",
        type=int,
        default=FREE_DAGGER_SEED,
        help=f"first training world of the first free-distance DAgger round (default {FREE_DAGGER_SEED})",
    )
    al.add_argument(
        "--free-dagger-weight",
        type=float,
        default=FREE_DAGGER_WEIGHT,
        help="weight of the free-distance loss in those rounds' fine-tuning (default "
        f"{FREE_DAGGER_WEIGHT:g}; the free-distance fine-tuning's is 1)",
    )
    al.add_argument(
        "--curve-rounds",
        type=int,
        default=0,
        help="of the free-distance DAgger rounds, the last N drive only the tight curves "
        f"({', '.join(CURVE_ROUTES)}) (default 0)",
    )
    al.add_argument(
        "--curve-repeat",
        type=int,
        default=CURVE_REPEAT,
        help=f"those rounds' fine-tuning lists the curves' training episodes N times an epoch (default {CURVE_REPEAT})",
    )
    al.add_argument(
        "--route-map-epochs",
        type=int,
        default=ROUTE_MAP_EPOCHS,
        help="after the free-distance DAgger rounds, give the network the route's offset map as a fourth input "
        f"channel and fine-tune it N epochs on all the data (default {ROUTE_MAP_EPOCHS}; 0: no map)",
    )
    al.add_argument("--dagger-lr", type=float, default=2.5e-4, help="Adam's learning rate of the fine-tuning")
    al.add_argument(
        "--dagger-seed", type=int, default=DAGGER_SEED, help=f"first training world of round 1 (default {DAGGER_SEED})"
    )
    al.add_argument(
        "--route-q-episodes",
        type=int,
        default=0,
        help="training worlds of the route candidates' closed-loop Q-learning on the last network (0: skipped)",
    )
    add_route_q_arguments(al, "route-q-")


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


def cmd_all(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    if args.free_tune_epochs > 0 and args.free_epochs > 0:  # before any stage runs
        raise ValueError("--free-tune-epochs and --free-epochs both train the free-distance head: give one of them")
    if args.route_map_epochs < 0:
        raise ValueError(f"--route-map-epochs must be >= 0, got {args.route_map_epochs}")
    if args.curve_rounds < 0 or args.curve_repeat < 1:
        got = f"{args.curve_rounds}, {args.curve_repeat}"
        raise ValueError(f"--curve-rounds must be >= 0 and --curve-repeat >= 1, got {got}")
    if args.free_dagger_rounds > 0 and args.free_tune_epochs <= 0:  # the rounds drive with the head
        say("train all: --free-tune-epochs 0 (no free-distance head): the free-distance DAgger rounds are skipped")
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
        final_ckpt, config, tuned_dirs = free_tune_stage(
            args, work, [data_dir, *dagger_dirs], final_ckpt, config, summary
        )
        summary.wall_s["free-tune"] = time.perf_counter() - t0
        if args.free_dagger_rounds > 0:
            t0 = time.perf_counter()
            final_ckpt, round_dirs = free_dagger_stage(args, work, summary, tuned_dirs, final_ckpt, config)
            tuned_dirs = [*tuned_dirs, *round_dirs]
            summary.wall_s["free-dagger"] = time.perf_counter() - t0
        if args.route_map_epochs > 0:
            t0 = time.perf_counter()
            final_ckpt, config = route_map_stage(args, work, tuned_dirs, final_ckpt, config, summary)
            summary.wall_s["route-map"] = time.perf_counter() - t0
    if args.free_epochs > 0:
        t0 = time.perf_counter()
        free_settings = FreeHeadSettings(epochs=args.free_epochs, seed=args.seed)
        net, summary.free_head = train_free_head(
            [data_dir, *dagger_dirs], final_ckpt, work / "free-head.ckpt", cands, free_settings
        )
        summary.wall_s["free-head"] = max(time.perf_counter() - t0, summary.free_head.wall_s)
    else:
        net, _ = net_from_checkpoint(final_ckpt)
    route_q_extra: dict[str, Any] = {}
    if args.route_q_episodes > 0:
        t0 = time.perf_counter()
        rq_work = work / "route-q"
        driver = rq_work / "driver.pt"  # the network as it would ship, for the daemon's factory to load
        if not driver.exists():
            rq_work.mkdir(parents=True, exist_ok=True)
            driver_meta = weights_meta(args, command, summary, data_dir, None, "route-q-driver", cands)
            save_model(net, driver, config=net.config, metadata=driver_meta, int8=True)
        collect, q = settings_from(args, args.route_q_episodes, "route-q-")
        routes = vehicle_routes(args.preset)
        summary.route_q = route_q(net, driver, rq_work, routes, collect, q, cands, say)
        route_q_extra = route_q_meta(summary.route_q, collect)
        summary.wall_s["route-q"] = time.perf_counter() - t0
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
    if summary.free_dagger:
        last, stage = summary.free_dagger[-1].result, f"{stage}+free-dagger"
    if summary.route_map is not None:
        last, stage = summary.route_map, f"{stage}+route-map"
    if summary.free_head is not None:
        stage = f"{stage}+free-head"
    if summary.route_q is not None:
        stage = f"{stage}+route-q"
    meta = weights_meta(args, command, summary, data_dir, last, stage, cands)
    if summary.free_head is not None:
        meta.update(free_head_meta(summary.free_head))
    meta.update(route_q_extra)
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
    add_route_q_command(sub)
    _add_all(sub)
    add_verbosity(parser)
    args = parser.parse_args(argv)
    apply_verbosity(parser, args)
    return run_train_command(args, argv)


if __name__ == "__main__":
    sys.exit(main())
