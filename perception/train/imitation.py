"""Imitation learning of the LVD network: regression of (c, w) on the expert's labels.

Loss: Huber on the curvature error in units of `c_unit(vehicle)` = 0.2 / vehicle length (1/m; so
a passenger car's and a model car's curves weigh alike) plus binary cross-entropy on w in [0, 1],
plus (`score_weight`, where the shards carry the teacher's `scores`) the cross-entropy of the Q
layers' scores of the route-relative candidates (`LvdNet.route_values`) against the teacher's soft
targets (`candidate_scores.soft_targets`): the network learns which candidate the teacher ranks
first; and, where the network has the free-distance head and the shards its `free` labels, the
free-distance loss (`chunk_model.imitation_loss`). The split into training and validation is by
episode (seeded). Adam with the learning rate
decayed per epoch, seeded. A checkpoint (model,
optimiser, epoch, history) after every epoch; `resume=True` continues from it and, the data order
being a function of (seed, epoch) alone, reaches the same weights as an uninterrupted run.

Batches are made of `chunks` runs of `chunk` consecutive samples of one episode: the chunk's
chunk + tau_i - 1 frames are encoded once and the windows are gathered from the features, which
saves most of the CNN work of re-encoding every window (tau_i = 5 -> about 4x). A `ChunkModel`
does encode + gather + heads in its forward, so DistributedDataParallel (`perception.train.distributed`)
averages the gradients of all of it; a DistributedSampler shards the chunks over the ranks.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import DataLoader, DistributedSampler

from perception.lvd_net import LvdNet, LvdNetConfig
from perception.train.checkpoint import write_checkpoint
from perception.train.chunk_model import ChunkModel, imitation_loss, jitter, regret
from perception.train.chunks import ChunkSet, collate, stack_scores
from perception.train.dataset import LvdDataset
from perception.train.distributed import DistInfo, all_mean, barrier, init_from_env, shutdown, spawn, wrap
from perception.train.free_head import load_without_head
from vehicle.progress import Progress, is_quiet, set_quiet
from vehicle.progress import say as say_line

Report = Callable[[str], None]


@dataclass(frozen=True)
class ImitationSettings:
    epochs: int = 4
    chunk: int = 12  # consecutive samples sharing their frames
    chunks: int = 6  # chunks per batch (batch = chunk * chunks samples)
    lr: float = 5e-4
    lr_decay: float = 0.6  # per epoch: lr * lr_decay ** (epoch - schedule_start) (a function of the epoch: resumable)
    # the epoch the decay counts from: a DAgger round's fine-tune restarts it, else its new data
    # would be learnt at lr * 0.6 ** 6 (2 % of lr) after the teacher's 6 epochs
    schedule_start: int = 0
    weight_decay: float = 1e-5
    val_fraction: float = 0.15
    seed: int = 0
    w_weight: float = 1.0  # weight of the BCE on w against the Huber on c
    score_weight: float = 1.0  # weight of the candidate ranking's cross-entropy (0: the Q layers stay untrained)
    # extra weight of the ranking on decision frames (`decision_weights`); 4 was tried: it shifts the
    # ranking towards decisions the network cannot yet see (regret above the peer's), so 0
    decision_boost: float = 0.0
    # weight of the free-distance loss (`free_head.free_loss`), where the network has the head and
    # every shard its `free` labels: the trunk then learns how far the obstacles are too
    free_weight: float = 1.0
    # colour jitter of the training frames (`jitter`): per channel gain 1 +- j and offset +- j (of
    # the [-1, 1] range): lightings the dataset's worlds did not have
    colour_jitter: float = 0.15
    # the training episodes of these routes are listed `focus_repeat` times an epoch (`ChunkSet`):
    # the tight curves, where the network read a box on the wrong side of the road
    focus_routes: tuple[str, ...] = ()
    focus_repeat: int = 1
    max_steps: int | None = None  # per epoch (tests, smoke runs); None: the whole epoch
    log_every: int = 20  # steps between progress lines
    threads: int = 1  # torch threads of a single process (1 measured 2x faster than 2 on the shared cores)
    nproc: int = 1  # >1: spawn that many DDP processes


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    val_loss: float
    val_mae_c: float
    val_mae_w: float
    mean_mae_c: float  # predicting the training mean
    mean_mae_w: float
    wall_s: float
    # the network's top-scored candidate against the teacher's scores on the validation samples
    # (`regret`; NaN: no scores): mean regret and the share that costs a hit
    val_regret: float = math.nan
    val_hit_share: float = math.nan
    prior_regret: float = math.nan  # ... always choosing the candidate the teacher ranks first most often
    prior_hit_share: float = math.nan
    # the free-distance head's MAE (m, over every offset), where it learns with the rest; NaN: no head
    val_mae_free: float = math.nan
    mean_mae_free: float = math.nan  # ... predicting each offset's training mean


@dataclass
class ImitationResult:
    history: list[EpochRecord] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    val_c_true: list[float] = field(default_factory=list)
    val_c_pred: list[float] = field(default_factory=list)
    val_routes: list[str] = field(default_factory=list)
    train_episodes: list[int] = field(default_factory=list)
    val_episodes: list[int] = field(default_factory=list)
    wall_s: float = 0.0


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))


@dataclass(frozen=True)
class Evaluation:
    loss: float  # mean over the samples
    pred: NDArray[np.float32]  # [N, 2 + K] (c, w, candidate scores)
    labels: NDArray[np.float32]  # [N, 2] (c, w)
    scores: NDArray[np.float32]  # [N, K] the teacher's scores ([N, 0] without them)
    routes: list[str]  # per sample
    free: NDArray[np.float32] | None = None  # [N, O] the free-distance labels (fractions of the range)


def evaluate(
    model: ChunkModel, data: LvdDataset, episodes: list[int], settings: ImitationSettings, lengths: dict[str, float]
) -> Evaluation:
    """The model's loss, outputs and labels over the episodes."""
    chunks = ChunkSet(data, episodes, settings.chunk * settings.chunks, lengths)
    preds, labels, scores, routes, losses, free = [], [], [], [], [], []
    model.eval()
    with torch.inference_mode():
        for i in range(len(chunks)):
            batch = collate([chunks[i]])
            pred = model(batch["frames"], batch["index"], batch["states"], batch["reference"])
            loss = imitation_loss(
                pred,
                batch,
                settings.w_weight,
                settings.score_weight,
                settings.decision_boost,
                settings.free_weight,
                model.n_free,
            )
            losses.append(float(loss) * len(pred))
            preds.append(pred.numpy())
            labels.append(torch.stack((batch["c"], batch["w"]), dim=-1).numpy())
            scores.append(batch["scores"].numpy())
            free.append(batch["free"].numpy())
            routes += [data.episodes[chunks.items[i][0]].route] * len(pred)
    model.train()
    p, y = np.concatenate(preds), np.concatenate(labels)
    return Evaluation(sum(losses) / max(len(p), 1), p, y, stack_scores(scores), routes, stack_scores(free))


def vehicle_lengths() -> dict[str, float]:
    from vehicle.params import PRESETS

    return {name: p.length for name, p in PRESETS.items()}


def load_checkpoint(path: Path) -> dict[str, Any]:
    ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    return ckpt


def net_from_checkpoint(path: str | Path) -> tuple[LvdNet, dict[str, Any]]:
    """The network of a training checkpoint (imitation or Q-learning) and the checkpoint itself."""
    ckpt = load_checkpoint(Path(path))
    net = LvdNet(LvdNetConfig.from_dict(ckpt["config"]))
    net.load_state_dict(ckpt["model"])
    return net, ckpt


def train_imitation(
    data_dir: str | Path | Sequence[str | Path],
    out: str | Path,
    config: LvdNetConfig,
    settings: ImitationSettings,
    *,
    resume: bool = False,
    report: Report | None = None,
    dist_info: DistInfo | None = None,
    rank_dump: str | Path | None = None,
    init: str | Path | None = None,
) -> ImitationResult:
    """Train (or resume) and write the checkpoint `out` after every epoch (rank 0). `init`: where `out`
    does not exist yet, start from that checkpoint's weights and epoch (a network that adds a head
    to it: the head's weights start fresh), with a fresh optimizer."""
    info = dist_info or DistInfo()
    if not info.is_main:
        report = _silent  # one process reports
    say = report or say_line
    if not info.distributed:
        torch.set_num_threads(settings.threads)
    wall0 = time.perf_counter()
    data = LvdDataset(data_dir, config, pilot=False)
    lengths = vehicle_lengths()
    train_eps, val_eps = data.split(settings.val_fraction, settings.seed)
    _seed_all(settings.seed)
    net = LvdNet(config)
    # the free-distance head learns with the rest where every shard has its labels; else it is left
    # to its own stage on the finished network (free_head.py)
    free = net.free_head is not None and settings.free_weight > 0.0 and all(e.free is not None for e in data.episodes)
    model = ChunkModel(net, free)
    # the Q layers learn the teacher's ranking where every shard has scores; else they are left to
    # Q-learning (and DDP wants every trained parameter used)
    rank = settings.score_weight > 0.0 and all(data.episodes[e].scores is not None for e in train_eps)
    for name, p in net.named_parameters():
        p.requires_grad_((rank or not name.startswith("q_")) and (free or not name.startswith("free_head")))
    trained = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trained, lr=settings.lr, weight_decay=settings.weight_decay)
    result = ImitationResult(train_episodes=train_eps, val_episodes=val_eps)
    start_epoch = 0
    out_path = Path(out)
    if resume and out_path.exists():
        ckpt = load_checkpoint(out_path)
        if LvdNetConfig.from_dict(ckpt["config"]) != config:
            raise ValueError(f"{out_path}: the checkpoint's network config differs from this run's")
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch = int(ckpt["epoch"])
        result.history = [EpochRecord(**r) for r in ckpt["history"]]
        result.step_losses = list(ckpt["step_losses"])
        say(f"imitation: resumed {out_path} at epoch {start_epoch}")
    elif init is not None:
        start_epoch = _start_from(net, Path(init), result)
        say(f"imitation: starting from the weights of {init} (epoch {start_epoch}), a fresh optimizer")
    ddp_model = wrap(model, info)
    repeat = dict.fromkeys(settings.focus_routes, settings.focus_repeat)
    chunks = ChunkSet(data, train_eps, settings.chunk, lengths, repeat)
    sampler: DistributedSampler[dict[str, NDArray[Any]]] = DistributedSampler(
        chunks, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=settings.seed, drop_last=True
    )
    loader = DataLoader(chunks, batch_size=settings.chunks, sampler=sampler, collate_fn=collate, drop_last=True)
    train_labels = np.concatenate([np.stack((data.episodes[e].c, data.episodes[e].w), -1) for e in train_eps])
    mean_label = np.nanmean(train_labels, axis=0)
    prior = _most_common_first(data, train_eps)
    free_mean = np.mean(np.concatenate([data.episodes[e].free for e in train_eps]), axis=0) if free else None
    steps_per_epoch = len(loader) if settings.max_steps is None else min(len(loader), settings.max_steps)
    total_steps = steps_per_epoch * (settings.epochs - start_epoch)
    say(
        f"imitation: {len(data)} samples, {len(train_eps)} train / {len(val_eps)} val episodes, "
        f"{steps_per_epoch} steps/epoch x {settings.epochs} epochs, {info.world_size} process(es)"
    )
    done = 0
    t_train = time.perf_counter()
    with Progress("imitation", total_steps, report=report) as progress:
        for epoch in range(start_epoch, settings.epochs):
            t_ep = time.perf_counter()
            _seed_all(settings.seed * 1000 + epoch)
            sampler.set_epoch(epoch)
            for group in opt.param_groups:
                group["lr"] = settings.lr * settings.lr_decay ** max(epoch - settings.schedule_start, 0)
            losses: list[float] = []
            for step, batch in enumerate(loader):
                if step >= steps_per_epoch:
                    break
                frames = jitter(batch["frames"], settings.colour_jitter)
                pred = ddp_model(frames, batch["index"], batch["states"], batch["reference"])
                loss = imitation_loss(
                    pred,
                    batch,
                    settings.w_weight,
                    settings.score_weight if rank else 0.0,
                    settings.decision_boost,
                    settings.free_weight,
                    model.n_free,
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()  # type: ignore[no-untyped-call]
                torch.nn.utils.clip_grad_norm_(trained, 5.0)
                opt.step()
                value = all_mean(info, float(loss.detach()))
                losses.append(value)
                result.step_losses.append(value)
                done += 1
                line = None
                if (step + 1) % settings.log_every == 0 or step + 1 == steps_per_epoch:
                    rate = (time.perf_counter() - t_train) / done
                    line = (
                        f"[imitation epoch {epoch + 1}/{settings.epochs} step {step + 1}/{steps_per_epoch}] "
                        f"loss {np.mean(losses[-settings.log_every :]):.4f}, ETA {rate * (total_steps - done):.0f} s"
                    )
                progress.advance(line=line)
            record: EpochRecord | None = None
            if info.is_main:
                ev = evaluate(model, data, val_eps, settings, lengths)
                y = ev.labels
                with warnings.catch_warnings():  # validation of DAgger episodes alone has no c label: NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mae = np.nanmean(np.abs(ev.pred[:, :2] - y), axis=0)
                    mean_mae = np.nanmean(np.abs(mean_label[None, :] - y), axis=0)
                n_k = ev.scores.shape[1]
                chosen = np.argmax(ev.pred[:, 2 : 2 + n_k], axis=1) if n_k else np.zeros(len(y), np.int64)
                net_regret = regret(chosen, ev.scores)
                prior_regret = regret(np.full(len(y), prior or 0), ev.scores)
                record = EpochRecord(
                    epoch + 1,
                    float(np.mean(losses)) if losses else math.nan,
                    ev.loss,
                    float(mae[0]),
                    float(mae[1]),
                    float(mean_mae[0]),
                    float(mean_mae[1]),
                    time.perf_counter() - t_ep,
                    *net_regret,
                    *prior_regret,
                    *_free_maes(model, ev, free_mean),
                )
                result.history.append(record)
                result.val_c_true, result.val_c_pred = y[:, 0].tolist(), ev.pred[:, 0].tolist()
                result.val_routes = ev.routes
                progress.say(
                    f"imitation epoch {epoch + 1}: train {record.train_loss:.4f} val {ev.loss:.4f}; "
                    f"val MAE c {mae[0]:.5f} 1/m (mean {mean_mae[0]:.5f}), w {mae[1]:.4f} (mean {mean_mae[1]:.4f}); "
                    f"candidate regret {record.val_regret:.3f}, hits {record.val_hit_share:.3f} "
                    f"(always the commonest: {record.prior_regret:.3f}, {record.prior_hit_share:.3f})"
                    + (
                        f"; free MAE {record.val_mae_free:.2f} m (mean {record.mean_mae_free:.2f})"
                        if math.isfinite(record.val_mae_free)
                        else ""
                    )
                )
                save_checkpoint(out_path, net, opt, epoch + 1, config, settings, result)
            barrier(info)
    for p in net.parameters():
        p.requires_grad_(True)
    if rank_dump is not None:
        torch.save(net.state_dict(), Path(rank_dump) / f"rank{info.rank}.pt")
    result.wall_s = time.perf_counter() - wall0
    return result


def _free_maes(model: ChunkModel, ev: Evaluation, mean: NDArray[Any] | None) -> tuple[float, float]:
    """(the free-distance head's validation MAE, the mean predictor's), m; NaN without the head."""
    if not model.n_free or mean is None or ev.free is None or ev.free.shape[1] == 0:
        return math.nan, math.nan
    scale = model.net.config.free_range
    label = ev.free * scale
    return float(np.abs(ev.pred[:, -model.n_free :] * scale - label).mean()), float(np.abs(mean - label).mean())


def _start_from(net: LvdNet, path: Path, result: ImitationResult) -> int:
    """Load checkpoint `path`'s weights into `net` (only the free-distance head may be missing from
    it) and its history into `result`; returns its epoch."""
    ckpt = load_checkpoint(path)
    load_without_head(net, ckpt["model"], str(path))
    result.history = [EpochRecord(**r) for r in ckpt.get("history", [])]
    result.step_losses = list(ckpt.get("step_losses", []))
    return int(ckpt.get("epoch", 0))


def _silent(_line: str) -> None:
    pass


def _most_common_first(data: LvdDataset, episodes: list[int]) -> int | None:
    """The candidate the teacher ranks first most often over the episodes (None: no scores)."""
    scored = [sc for e in episodes if (sc := data.episodes[e].scores) is not None]
    firsts = [np.argmax(sc, axis=1) for sc in scored]
    if not firsts:
        return None
    return int(np.bincount(np.concatenate(firsts)).argmax())


def save_checkpoint(
    path: Path,
    net: LvdNet,
    opt: torch.optim.Optimizer,
    epoch: int,
    config: LvdNetConfig,
    settings: ImitationSettings,
    result: ImitationResult,
) -> None:
    write_checkpoint(
        path,
        {
            "kind": "imitation",
            "model": net.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": epoch,
            "config": config.to_dict(),
            "settings": asdict(settings),
            "history": [asdict(r) for r in result.history],
            "step_losses": result.step_losses,
            "val_c_true": result.val_c_true,
            "val_c_pred": result.val_c_pred,
            "val_routes": result.val_routes,
        },
    )


def _worker(
    data_dir: str | list[str],
    out: str,
    config: dict[str, Any],
    settings: dict[str, Any],
    resume: bool,
    rank_dump: str | None,
    quiet: bool = False,
    init: str | None = None,
) -> None:
    set_quiet(quiet)  # the parent's -q (a spawned interpreter starts without it)
    info = init_from_env()
    try:
        train_imitation(
            data_dir,
            out,
            LvdNetConfig.from_dict(config),
            ImitationSettings(**settings),
            resume=resume,
            dist_info=info,
            rank_dump=rank_dump,
            init=init,
        )
    finally:
        shutdown(info)


def run_imitation(
    data_dir: str | Path | Sequence[str | Path],
    out: str | Path,
    config: LvdNetConfig,
    settings: ImitationSettings,
    *,
    resume: bool = False,
    report: Report | None = None,
    rank_dump: str | Path | None = None,
    init: str | Path | None = None,
) -> ImitationResult | None:
    """Train in this process, under torchrun (environment), or spawn `settings.nproc` DDP processes.

    Spawned runs return None (read the checkpoint `out`)."""
    if settings.nproc > 1:
        spawn(
            _worker,
            settings.nproc,
            str(data_dir) if isinstance(data_dir, (str, Path)) else [str(d) for d in data_dir],
            str(out),
            config.to_dict(),
            asdict(settings),
            resume,
            None if rank_dump is None else str(rank_dump),
            is_quiet(),
            None if init is None else str(init),
        )
        return None
    info = init_from_env()
    try:
        return train_imitation(
            data_dir,
            out,
            config,
            settings,
            resume=resume,
            report=report,
            dist_info=info,
            rank_dump=rank_dump,
            init=init,
        )
    finally:
        shutdown(info)
