"""`lvd train <stage>`: dataset generation, imitation, deep Q-learning and PilotNet, one stage a command.

`lvd train all` (every stage, DAgger, the ablation, the report, the shipped weights) is
`replay.train_cli`: its DAgger rounds drive the evaluation's closed loop, which lives above bridge.
The closed-loop parts need a tracker below the vision network; here it is the project's MPC
(`control.mpc.solver.Mpc`) following the desired path of the chosen (c, w), as the LVD-NMPC policy does.
Run as `python -m bridge.cli.train <stage> ...` or `lvd train <stage> ...`; DDP imitation with
`torchrun --nproc-per-node 2 -m bridge.cli.train imitation ...` or `--nproc 2`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bridge.cli.conventions import add_list, add_out, add_preset, add_verbosity, apply_verbosity
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.reference import Path as RefPath
from perception.candidates import CandidateSettings
from perception.lvd_net import LvdNetConfig
from perception.pilotnet import PilotNetConfig
from perception.train.candidate_scores import FREE_RANGE
from perception.train.dataset import TEACHERS, DatasetSettings, generate_dataset, vehicle_routes
from perception.train.free_head import FreeHeadSettings, free_head_meta, train_free_head
from perception.train.imitation import ImitationSettings, net_from_checkpoint, run_imitation
from perception.train.pilotnet import PilotNetSettings, train_pilotnet
from perception.train.q_learning import QSettings, Tracker, save_q_checkpoint, train_q
from perception.train.relabel import relabel_dataset
from perception.weights import save_model
from vehicle.params import PRESETS, VehicleParams, preset
from vehicle.progress import say as say_line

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


def add_stage_commands(sub: Any) -> None:
    """Add the single stages (dataset, imitation, qlearn, relabel, free-head, pilotnet) to `lvd train`'s
    subparsers (`all`, which needs the evaluation's closed loop for DAgger, is added by `replay.train_cli`)."""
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

    rl = sub.add_parser(
        "relabel", help="a dataset's candidate scores, level 1 and w again under other candidate settings"
    )
    rl.add_argument("--data", required=True, help="the dataset directory to relabel")
    add_out(rl, required=True, help="the relabelled dataset's directory", old_output=False)
    rl.add_argument(
        "--sight", type=float, default=None, help="m of road the teacher's scores see (default: the camera's)"
    )

    fh = sub.add_parser(
        "free-head", help="the free-distance head on a finished network (the rest of it frozen): LVD-NMPC's speed cap"
    )
    add_list(fh, "--data", required=True, help="comma-separated dataset directories the network was trained on")
    fh.add_argument("--init", required=True, help="the network's checkpoint (imitation, DAgger, sight)")
    add_out(fh, required=True, help="checkpoint file (its latents' cache beside it)", old_output=False)
    fh.add_argument(
        "--sight",
        type=float,
        default=FREE_RANGE,
        help=f"m the labels see ahead: the driven candidates' sight (default {FREE_RANGE:g})",
    )
    fh.add_argument("--epochs", type=int, default=40, help="passes over the cached latents (default 40)")
    fh.add_argument("--seed", type=int, default=0, help="seed of the split (imitation's) and the head's weights")
    fh.add_argument(
        "--weights", default=None, help="also write this weight file (the candidates of --sight in its metadata)"
    )

    pn = sub.add_parser(
        "pilotnet", help="PilotNet on the same frames (labels: the expert's steering and speed commands)"
    )
    pn.add_argument("--data", required=True, help="dataset directory")
    add_out(pn, required=True, help="checkpoint file", old_output=False)
    pn.add_argument("--epochs", type=int, default=4, help="passes over the data (default 4)")
    pn.add_argument("--seed", type=int, default=0, help="seed of the split, the shuffling and the initial weights")
    pn.add_argument("--max-steps", type=int, default=None, help="steps per epoch (smoke runs)")
    pn.add_argument("--resume", action="store_true", help="continue from --out")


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


def cmd_relabel(args: argparse.Namespace) -> int:
    meta = relabel_dataset(args.data, args.out, CandidateSettings(sight=args.sight))
    say(f"relabel: {len(meta['shards'])} shards -> {args.out}")  # type: ignore[arg-type]
    return 0


def cmd_free_head(args: argparse.Namespace) -> int:
    cands = CandidateSettings(sight=args.sight)
    net, result = train_free_head(
        args.data, args.init, args.out, cands, FreeHeadSettings(epochs=args.epochs, seed=args.seed)
    )
    if args.weights:
        meta = {
            "stage": "free-head",
            "source": str(args.init),
            "route_candidates": asdict(cands),
            **free_head_meta(result),
        }
        digest = save_model(net, args.weights, config=net.config, metadata=meta, int8=True)
        say(f"free-head: {args.weights} sha256 {digest}")
    return 0


STAGES = {
    "dataset": cmd_dataset,
    "free-head": cmd_free_head,
    "imitation": cmd_imitation,
    "qlearn": cmd_qlearn,
    "pilotnet": cmd_pilotnet,
    "relabel": cmd_relabel,
}


def guarded(name: str, run: Any) -> int:
    """`run()`'s exit status, a known failure as one line `lvd train <name>: error: ...` (2), ^C as 130."""
    try:
        status: int = run()
        return status
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"lvd train {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def run_stage_command(args: argparse.Namespace) -> int:
    """Run the parsed `lvd train <stage>`; returns the exit status."""
    return guarded(args.train_command, lambda: STAGES[args.train_command](args))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.cli.train", description="LVD-NMPC training stages")
    add_stage_commands(parser.add_subparsers(dest="train_command", required=True))
    add_verbosity(parser)
    args = parser.parse_args(argv)
    apply_verbosity(parser, args)
    return run_stage_command(args)


if __name__ == "__main__":
    sys.exit(main())
