"""The free-distance head's stage: trained on the finished network, the rest of it frozen.

The head (`LvdNet.free_distance`) says, per candidate offset, how far the car can travel on it
before an obstacle (`candidate_scores.free_distances`: the teacher's truth within the candidates'
sight, the other cars frozen where they are, so a lead car's gap). LVD-NMPC caps the driven
candidate's speed with it (`perception.candidates.free_speed_cap`): a stop short of what the
chosen offset runs into, and car following.

The rest of the network is frozen, so the candidates' ranking and (c, w) stay exactly those of the
network it starts from; the head then reads the same last-step latent the Q layers read. That
latent of every sample is computed once (one pass without gradients) and cached with the labels
in `<out>.cache.npz`, so the head's epochs take seconds and a rerun resumes from the cache. The
split is imitation's (the same seed and fraction): the validation episodes are unseen by the trunk
too.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from perception.candidates import CandidateSettings, sight_of
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.train.candidate_scores import free_labels
from perception.train.checkpoint import read_checkpoint, write_checkpoint
from perception.train.chunks import ChunkSet, collate
from perception.train.dataset import META_FILE, LvdDataset
from vehicle.params import VehicleParams, preset
from vehicle.progress import Progress
from vehicle.progress import say as say_line
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import make_world

Report = Callable[[str], None]
F32 = NDArray[np.float32]
NEAR = 0.99  # of the range: a label below this has an obstacle within sight (a "near" sample)


@dataclass(frozen=True)
class FreeHeadSettings:
    epochs: int = 40
    batch: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-5
    near_weight: float = 3.0  # extra loss weight of the near samples (a minority of any drive)
    val_fraction: float = 0.15  # imitation's: the same episodes held out
    seed: int = 0
    chunk: int = 48  # consecutive samples encoded together for the cache
    threads: int = 1


@dataclass
class FreeEpoch:
    epoch: int
    train_loss: float
    val_mae: float  # m over every validation sample and offset
    val_mae_near: float  # m over those with an obstacle within sight
    mean_mae: float  # m: the mean predictor's (each offset's training mean)
    mean_mae_near: float
    wall_s: float


@dataclass
class FreeHeadResult:
    samples: int = 0
    near_share: float = 0.0  # of the training labels
    cache_s: float = 0.0  # s: the latents' pass and the labels
    history: list[FreeEpoch] = field(default_factory=list)
    wall_s: float = 0.0


def with_free_head(net: LvdNet, candidates: CandidateSettings, params: VehicleParams) -> LvdNet:
    """A copy of `net` with a free-distance head for `candidates`' offsets (their sight as its
    range, the vehicle's camera range where the settings give none), every other weight kept."""
    config = replace(net.config, free_outputs=len(candidates.offsets), free_range=sight_of(candidates, params))
    out = LvdNet(config)
    load_without_head(out, net.state_dict(), "the network")
    return out


FIRST_CONV = "encoder.layers.0.weight"  # [64, C, 7, 7]: the input channels are its second axis


def load_without_head(net: LvdNet, state: dict[str, torch.Tensor], source: str) -> None:
    """Load `state` into `net`, which may have a free-distance head that `state` lacks (it starts
    fresh) or the route map's input channel (`LvdNetConfig.route_map`: its first-layer weights
    start at zero, so the network computes what `state`'s did until it learns to use the map);
    ValueError (naming `source`) for any other key missing or left over."""
    conv = state.get(FIRST_CONV)
    want = net.config.input_channels
    if conv is not None and conv.shape[1] == 3 and want == 4:
        state = {**state, FIRST_CONV: torch.cat((conv, torch.zeros_like(conv[:, :1])), dim=1)}
    missing, unexpected = net.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("free_head.") for k in missing):
        raise ValueError(f"{source}: its weights do not fit this network: missing {missing}, unexpected {unexpected}")


def _shard_paths(directories: Sequence[Path]) -> list[Path]:
    """Every shard in LvdDataset's order (directory by directory, each in its meta's order)."""
    out = []
    for root in directories:
        meta = json.loads((root / META_FILE).read_text())
        out += [root / name for name in meta["shards"]]
    return out


def episode_labels(shard: Path, candidates: CandidateSettings) -> F32:
    """[N, O] the free distances (m) of a shard's frames, from its world rebuilt and its drive's states."""
    with np.load(shard) as z:
        route, seed, t, states = str(z["route"]), int(z["seed"]), z["t"].astype(float), z["states"].astype(float)
    world = make_world(road(route), params_for(route), seed)
    return free_labels(world, t, states[:, :3], states[:, 3], candidates)


def cache_latents(
    net: LvdNet, data: LvdDataset, shards: list[Path], candidates: CandidateSettings, chunk: int, report: Report
) -> tuple[list[F32], list[F32], float]:
    """Per episode, the last-step latents [N, reduced] (float32) and the labels [N, O]; and the wall s."""
    t0 = time.perf_counter()
    lengths = {e.vehicle: 1.0 for e in data.episodes}  # c_unit is not used here
    latents: list[F32] = []
    labels: list[F32] = []
    net.eval()
    with Progress("free-head cache", len(data.episodes), report=report) as progress, torch.inference_mode():
        for e, shard in enumerate(shards):
            chunks = ChunkSet(data, [e], chunk, lengths)
            parts = []
            for i in range(len(chunks)):
                batch = collate([chunks[i]])
                feats = net.encode_frames(batch["frames"])
                parts.append(net.latent(feats[batch["index"]], batch["states"], batch["reference"])[:, -1].numpy())
            latents.append(np.concatenate(parts).astype(np.float32))
            labels.append(episode_labels(shard, candidates))
            if len(labels[-1]) != len(latents[-1]):
                raise ValueError(f"{shard}: {len(labels[-1])} labels for {len(latents[-1])} samples")
            progress.advance(line=f"[free-head cache {e + 1}/{len(shards)}] {shard.name}")
    return latents, labels, time.perf_counter() - t0


def free_loss(pred: torch.Tensor, label: torch.Tensor, near_weight: float) -> torch.Tensor:
    """The free-distance loss: a smooth L1 (beta 0.05) between predicted and labelled fractions of
    the range [B, O], the near samples (an obstacle within sight) weighted 1 + `near_weight`."""
    weight = 1.0 + near_weight * (label < NEAR).to(pred.dtype)
    return (weight * F.smooth_l1_loss(pred, label, beta=0.05, reduction="none")).mean()


def _maes(pred: F32, label: F32, near: NDArray[np.bool_]) -> tuple[float, float]:
    err = np.abs(pred - label)
    return float(err.mean()), float(err[near].mean()) if near.any() else math.nan


def train_free_head(
    data_dir: str | Path | Sequence[str | Path],
    source: str | Path,
    out: str | Path,
    candidates: CandidateSettings,
    settings: FreeHeadSettings | None = None,
    *,
    report: Report | None = None,
) -> tuple[LvdNet, FreeHeadResult]:
    """The network of checkpoint `source` with a free-distance head trained on the datasets'
    samples, written to checkpoint `out` (the imitation checkpoints' keys: `net_from_checkpoint`
    reads it). A finished `out` is loaded, not trained again; its cache is reused."""
    cfg = settings or FreeHeadSettings()
    say = report or say_line
    out_path = Path(out)
    if out_path.exists():
        ckpt = read_checkpoint(out_path)
        if ckpt.get("kind") == "free_head" and int(ckpt.get("epoch", 0)) >= cfg.epochs:
            net = LvdNet(LvdNetConfig.from_dict(ckpt["config"]))
            net.load_state_dict(ckpt["model"])
            say(f"free head: {out_path} is finished; loaded")
            return net, _result(ckpt)
    torch.set_num_threads(cfg.threads)
    wall0 = time.perf_counter()
    src = read_checkpoint(Path(source))
    base = LvdNet(LvdNetConfig.from_dict(src["config"]))
    base.load_state_dict(src["model"])
    dirs = [Path(data_dir)] if isinstance(data_dir, (str, Path)) else [Path(d) for d in data_dir]
    data = LvdDataset(dirs, base.config, pilot=False)
    net = with_free_head(base, candidates, preset(data.episodes[0].vehicle))
    train_eps, val_eps = data.split(cfg.val_fraction, cfg.seed)
    cache = out_path.with_name(out_path.name + ".cache.npz")
    result = FreeHeadResult()
    if cache.exists():
        with np.load(cache) as z:
            latents = [z[f"latent{e}"] for e in range(len(data.episodes))]
            labels = [z[f"label{e}"] for e in range(len(data.episodes))]
            result.cache_s = float(z["wall_s"])
        say(f"free head: latents and labels from {cache}")
    else:
        latents, labels, result.cache_s = cache_latents(net, data, _shard_paths(dirs), candidates, cfg.chunk, say)
        arrays: dict[str, NDArray[Any]] = {f"latent{e}": v.astype(np.float16) for e, v in enumerate(latents)}
        arrays |= {f"label{e}": v for e, v in enumerate(labels)}
        tmp = cache.with_name(cache.name + ".tmp.npz")
        np.savez(tmp, wall_s=np.float64(result.cache_s), **arrays)  # type: ignore[arg-type]
        tmp.replace(cache)
    rng = float(net.config.free_range)
    x_tr = torch.from_numpy(np.concatenate([latents[e] for e in train_eps]).astype(np.float32))
    y_tr = torch.from_numpy(np.concatenate([labels[e] for e in train_eps]) / rng)
    x_va = torch.from_numpy(np.concatenate([latents[e] for e in val_eps]).astype(np.float32))
    y_va = np.concatenate([labels[e] for e in val_eps])
    result.samples, result.near_share = len(x_tr) + len(x_va), float((y_tr < NEAR).float().mean())
    mean = y_tr.mean(dim=0).numpy() * rng
    near_va = y_va < NEAR * rng
    mean_mae, mean_near = _maes(np.broadcast_to(mean, y_va.shape).astype(np.float32), y_va, near_va)
    head = net.free_head
    assert head is not None
    for p in net.parameters():
        p.requires_grad_(False)
    for p in head.parameters():
        p.requires_grad_(True)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        head.train()
        order = torch.randperm(len(x_tr), generator=gen)
        losses = []
        for i in range(0, len(order), cfg.batch):
            idx = order[i : i + cfg.batch]
            loss = free_loss(torch.sigmoid(head(x_tr[idx])), y_tr[idx], cfg.near_weight)
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            losses.append(float(loss.detach()))
        head.eval()
        with torch.no_grad():
            pred_va = net.free_distance(x_va).numpy()
        mae, mae_near = _maes(pred_va, y_va, near_va)
        record = FreeEpoch(
            epoch + 1, float(np.mean(losses)), mae, mae_near, mean_mae, mean_near, time.perf_counter() - t0
        )
        result.history.append(record)
        if (epoch + 1) % 10 == 0 or epoch + 1 == cfg.epochs:
            say(
                f"free head epoch {epoch + 1}/{cfg.epochs}: loss {record.train_loss:.4f}; validation MAE {mae:.2f} m "
                f"(near {mae_near:.2f}) against the mean's {mean_mae:.2f} (near {mean_near:.2f})"
            )
    result.wall_s = time.perf_counter() - wall0
    write_checkpoint(
        out_path,
        {
            "kind": "free_head",
            "model": net.state_dict(),
            "config": net.config.to_dict(),
            "epoch": cfg.epochs,
            "settings": asdict(cfg),
            "candidates": asdict(candidates),
            "source": str(source),
            "result": asdict(result),
        },
    )
    return net, result


def free_head_meta(result: FreeHeadResult) -> dict[str, Any]:
    """The head's figures for a weight file's metadata (`free_head`): samples, near share, and the
    last epoch's validation MAE (m) against the mean predictor's, over all and the near samples."""
    end = result.history[-1] if result.history else None
    figures = {} if end is None else {k: v for k, v in asdict(end).items() if k.startswith(("val_", "mean_"))}
    return {"free_head": {"samples": result.samples, "near_share": result.near_share, **figures}}


def _result(ckpt: dict[str, Any]) -> FreeHeadResult:
    raw = dict(ckpt.get("result") or {})
    history = [FreeEpoch(**r) for r in raw.pop("history", [])]
    return FreeHeadResult(**raw, history=history)


__all__ = [
    "FreeEpoch",
    "FreeHeadResult",
    "FreeHeadSettings",
    "free_head_meta",
    "free_loss",
    "load_without_head",
    "train_free_head",
    "with_free_head",
]
