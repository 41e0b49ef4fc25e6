"""`lvd train ...`: dataset generation, imitation, deep Q-learning, PilotNet, and `all` (+ ablation, report).

The closed-loop parts need a tracker below the vision network; here it is the project's MPC
(`control.mpc.solver.Mpc`) following the desired path of the chosen (c, w), as the LVD-NMPC policy does.
Run as `python -m bridge.cli.train <command> ...` or, wired into `bridge/cli/main.py`, `lvd train ...`;
DDP imitation with `torchrun --nproc-per-node 2 -m bridge.cli.train imitation ...` or `--nproc 2`.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge.cli.conventions import add_list, add_out, add_preset, add_verbosity, apply_verbosity
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.reference import Path as RefPath
from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.pilotnet import PilotNetConfig
from perception.train.dataset import TEACHERS, DatasetSettings, generate_dataset, label_means, vehicle_routes
from perception.train.imitation import ImitationSettings, net_from_checkpoint, run_imitation
from perception.train.pilotnet import PilotNetSettings, train_pilotnet
from perception.train.q_learning import EvalEpisode, QSettings, Tracker, run_policy, save_q_checkpoint, train_q
from perception.train.report import STANDARD_NOTES, TrainingSummary, write_report
from perception.weights import save_model
from vehicle.params import PRESETS, VehicleParams, preset
from vehicle.progress import Progress
from vehicle.progress import say as say_line
from vehicle.sim.world import evaluation_seeds

FloatArray = Any


def say(line: str) -> None:
    say_line(line)  # stderr, silent under -q


class MpcTracker:
    """`Tracker` of the desired path by the OSQP MPC: the path resampled to the MPC's N and dt at the
    target speed, body headings corrected for the slip (control.reference.Path.desired_trajectory)."""

    def __init__(self, params: VehicleParams, settings: MpcSettings | None = None) -> None:
        self.params = params
        self.mpc = Mpc(params, settings or MpcSettings())
        self.n = self.mpc.settings.horizon_steps
        self.dt = self.mpc.settings.dt

    def reset(self, speed: float) -> None:
        self.mpc.reset((speed, 0.0))

    def command(
        self, pose: tuple[float, float, float], speed: float, desired_world: FloatArray, target_speed: float
    ) -> tuple[float, float]:
        z = np.asarray(pose, dtype=float)
        pts = np.vstack((z[None, :2], np.asarray(desired_world, dtype=float)[:, :2]))
        if target_speed < 1e-3 or float(np.hypot(*(pts[-1] - pts[0]))) < 1e-3:
            zd = np.tile(z, (self.n, 1))  # stand still
        else:
            zd = RefPath(pts).desired_trajectory(z, target_speed, self.n, self.dt, cg_to_rear=self.params.cg_to_rear)
        r = self.mpc.step(z, zd, w=min(1.0, target_speed / self.params.max_speed))
        return float(r.steer), float(r.speed)


def mpc_tracker(params: VehicleParams) -> Tracker:
    return MpcTracker(params)


def network_config(vehicle: str) -> LvdNetConfig:
    """The LVD network's config for a vehicle: its scales, a 5 x 3 candidate grid (c step 2 % of c_scale)."""
    return LvdNetConfig.for_vehicle(preset(vehicle), cand_n_c=5, cand_n_w=3, cand_dc_frac=0.02)


def _dataset_config(data: str | Path) -> LvdNetConfig:
    import json

    meta = json.loads((Path(data) / "meta.json").read_text())
    return LvdNetConfig.from_dict(meta["config"])


def add_train_commands(subparsers: Any) -> None:
    """Add `train` with its subcommands to the `lvd` parser's subparsers."""
    train = subparsers.add_parser("train", help="train the LVD network and PilotNet (dataset, imitation, qlearn...)")
    _add_subcommands(train.add_subparsers(dest="train_command", required=True))


def _add_subcommands(sub: Any) -> None:
    ds = sub.add_parser("dataset", help="expert episodes rendered into npz shards")
    add_out(ds, required=True, help="dataset directory (npz shards)", old_output=False)
    ds.add_argument("--episodes", type=int, default=24, help="expert episodes (default 24)")
    ds.add_argument("--seed", type=int, default=0, help="first world seed (training seeds only)")
    add_preset(ds, default="passenger-car", old_vehicle=True)
    add_list(ds, "--routes", default=None, help="comma-separated routes (default: every route of the vehicle)")
    ds.add_argument("--camera-hz", type=float, default=10.0, help="frames a second of the dataset (default 10)")
    ds.add_argument("--max-time", type=float, default=None, help="s of simulated time per episode")
    ds.add_argument("--steer-noise", type=float, default=0.0, help="recovery data: steering pulses, x max_steer")
    ds.add_argument("--teacher", choices=TEACHERS, default="limited", help="who drives and labels the episodes")

    im = sub.add_parser("imitation", help="regression of (c, w) on the expert's labels")
    add_list(im, "--data", required=True, help="comma-separated dataset directories (the teacher's, DAgger rounds')")
    add_out(im, required=True, help="checkpoint file (written every epoch)", old_output=False)
    im.add_argument("--epochs", type=int, default=4, help="passes over the data (default 4)")
    im.add_argument("--seed", type=int, default=0, help="seed of the split, the shuffling and the initial weights")
    im.add_argument("--lr", type=float, default=5e-4, help="Adam's learning rate (default 5e-4)")
    im.add_argument("--score-weight", type=float, default=1.0, help="weight of the candidate ranking (0: none)")
    im.add_argument("--max-steps", type=int, default=None, help="steps per epoch (smoke runs)")
    im.add_argument("--resume", action="store_true", help="continue from --out")
    im.add_argument("--nproc", type=int, default=1, help="spawn this many DDP processes (gloo on CPU)")
    im.add_argument("--rank-dump", default=None, help="directory: each rank writes its final weights there")

    ql = sub.add_parser("qlearn", help="closed-loop deep Q-learning of the candidate choice")
    ql.add_argument("--init", required=True, help="imitation checkpoint")
    add_out(ql, required=True, help="checkpoint file", old_output=False)
    ql.add_argument("--steps", type=int, default=1500, help="closed-loop steps (default 1500)")
    ql.add_argument("--seed", type=int, default=0, help="seed of the exploration")
    ql.add_argument("--episode-seeds", type=int, default=2, help="world seeds (training) cycled with the routes")
    add_list(ql, "--routes", default=None, help="comma-separated routes (default: the vehicle's)")

    pn = sub.add_parser(
        "pilotnet", help="PilotNet on the same frames (labels: the expert's steering and speed commands)"
    )
    pn.add_argument("--data", required=True, help="dataset directory")
    add_out(pn, required=True, help="checkpoint file", old_output=False)
    pn.add_argument("--epochs", type=int, default=4, help="passes over the data (default 4)")
    pn.add_argument("--seed", type=int, default=0, help="seed of the split, the shuffling and the initial weights")
    pn.add_argument("--max-steps", type=int, default=None, help="steps per epoch (smoke runs)")
    pn.add_argument("--resume", action="store_true", help="continue from --out")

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


def _q_routes(vehicle: str, routes: Sequence[str] | None) -> list[str]:
    return list(routes) if routes else vehicle_routes(vehicle)


def cmd_dataset(args: argparse.Namespace) -> int:
    routes = args.routes or vehicle_routes(args.preset)
    generate_dataset(
        args.out,
        args.episodes,
        args.seed,
        routes=routes,
        settings=DatasetSettings(
            camera_hz=args.camera_hz, max_time=args.max_time, steer_noise=args.steer_noise, teacher=args.teacher
        ),
        config=network_config(args.preset),
    )
    return 0


def cmd_imitation(args: argparse.Namespace) -> int:
    settings = ImitationSettings(
        epochs=args.epochs,
        seed=args.seed,
        lr=args.lr,
        max_steps=args.max_steps,
        nproc=args.nproc,
        score_weight=args.score_weight,
    )
    run_imitation(
        args.data,
        args.out,
        _dataset_config(args.data[0]),
        settings,
        resume=args.resume,
        rank_dump=args.rank_dump,
    )
    return 0


def cmd_qlearn(args: argparse.Namespace) -> int:
    net, _ = net_from_checkpoint(args.init)
    vehicle = _vehicle_of(net.config)
    settings = QSettings(steps=args.steps, seed=args.seed)
    seeds = [args.seed + k for k in range(args.episode_seeds)]
    result = train_q(net, _q_routes(vehicle, args.routes), seeds, mpc_tracker, settings)
    save_q_checkpoint(args.out, net, result, settings, str(args.init))
    say(f"qlearn: {result.updates} updates, {result.target_syncs} target syncs -> {args.out}")
    return 0


def cmd_pilotnet(args: argparse.Namespace) -> int:
    cfg = _dataset_config(args.data)
    vehicle = _vehicle_of(cfg)
    settings = PilotNetSettings(epochs=args.epochs, seed=args.seed, max_steps=args.max_steps)
    train_pilotnet(
        args.data, args.out, PilotNetConfig(steer_scale=preset(vehicle).max_steer), settings, lvd_config=cfg,
        resume=args.resume,
    )  # fmt: skip
    return 0


def _vehicle_of(config: LvdNetConfig) -> str:
    """The preset whose scales the config carries."""
    for name in PRESETS:
        if network_config(name).speed_scale == config.speed_scale:
            return name
    return "passenger-car"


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
    t_all = time.perf_counter()
    out = Path(args.out)
    work = Path(args.work) if args.work else out.parent / "build" / "train"
    work.mkdir(parents=True, exist_ok=True)
    words = list(argv if argv is not None else sys.argv[1:])
    prefix = "lvd" if words[:1] == ["train"] else "python -m bridge.cli.train"  # wired into `lvd` or run alone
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

    net, _ = net_from_checkpoint(im_ckpt)
    if args.q_steps > 0:
        t0 = time.perf_counter()
        q_settings = QSettings(steps=args.q_steps, seed=args.seed, episode_time=args.q_episode_time)
        seeds = [args.seed, args.seed + 1]
        summary.qlearn = train_q(net, vehicle_routes(args.preset), seeds, mpc_tracker, q_settings)
        save_q_checkpoint(work / "qlearn.ckpt", net, summary.qlearn, q_settings, str(im_ckpt))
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

    meta: dict[str, Any] = {
        "command": command,
        "seed": args.seed,
        "vehicle": args.preset,
        "camera_hz": summary.dataset.get("settings", {}).get("camera_hz"),  # type: ignore[attr-defined]
        "dataset_samples": summary.dataset.get("samples"),
        "routes": vehicle_routes(args.preset),
    }
    meta["label_mean_c"], meta["label_mean_w"] = label_means(data_dir)
    if summary.imitation is not None and summary.imitation.history:
        last = summary.imitation.history[-1]
        meta.update(val_mae_c=last.val_mae_c, val_mae_w=last.val_mae_w, mean_mae_c=last.mean_mae_c)
    # the Q layers score the route-relative candidates (trained in imitation) unless the (c, w)
    # Q-learning retrained them: then the policy drives the curvature path
    stage = "imitation+qlearn" if args.q_steps > 0 else "imitation"
    meta["stage"] = stage
    if args.q_steps <= 0:
        meta["route_candidates"] = asdict(CandidateSettings())
    summary.weights["models/lvd.pt"] = save_model(net, out / "lvd.pt", config=config, metadata=meta, int8=True)
    summary.weights["models/pilotnet.pt"] = save_model(pilot, out / "pilotnet.pt", config=pilot_cfg, metadata=meta)
    summary.notes.append(f"total wall time {time.perf_counter() - t_all:.0f} s on this machine's 2 CPU cores")
    report = write_report(summary, Path(args.report) if args.report else out / "report.md")
    say(f"train all: done in {time.perf_counter() - t_all:.0f} s; weights in {out}, report {report}")
    for k, v in summary.weights.items():
        say(f"  {k}  sha256 {v}")
    return 0


def run_train_command(args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    """Run the parsed `lvd train <command>`; returns the exit status."""
    try:
        if args.train_command == "all":
            return cmd_all(args, argv)
        handler = {"dataset": cmd_dataset, "imitation": cmd_imitation, "qlearn": cmd_qlearn, "pilotnet": cmd_pilotnet}
        return handler[args.train_command](args)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"lvd train {args.train_command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.cli.train", description="LVD-NMPC training")
    _add_subcommands(parser.add_subparsers(dest="train_command", required=True))
    add_verbosity(parser)
    args = parser.parse_args(argv)
    apply_verbosity(parser, args)
    return run_train_command(args, argv)


if __name__ == "__main__":
    sys.exit(main())
