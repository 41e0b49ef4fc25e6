"""PilotNet training (the end-to-end baseline): one frame -> the expert's front-wheel angle and speed.

Same dataset as the LVD network (its `pilot` frames: `pilotnet_preprocess` output stored as uint8),
same split by episode. Labels: the expert's steering and speed commands (the speed as a fraction of
the top speed: the speed the expert wants where it is, which a frame shows, rather than the speed it
has reached, which a frame does not). Loss: per output the MSE over the training labels' variance
(1 for the mean predictor, so neither output drowns the other; a net without the speed output: the
steering term only); Adam, seeded; a checkpoint after every epoch and `resume=True` continues from
it. The network returned and checkpointed as `best` is that of the epoch with the lowest
validation loss.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from perception.lvd_net import LvdNetConfig
from perception.pilotnet import PilotNet, PilotNetConfig
from perception.train.checkpoint import write_checkpoint
from perception.train.dataset import LvdDataset
from vehicle.progress import Progress
from vehicle.progress import say as say_line

Report = Callable[[str], None]


@dataclass(frozen=True)
class PilotNetSettings:
    epochs: int = 4
    batch: int = 64
    lr: float = 1e-3
    val_fraction: float = 0.15
    seed: int = 0
    max_steps: int | None = None  # per epoch (tests)
    log_every: int = 50
    threads: int = 1


@dataclass
class PilotNetResult:
    train_loss: list[float] = field(default_factory=list)
    val_mae: list[float] = field(default_factory=list)  # rad
    mean_mae: float = 0.0  # rad, predicting the training mean
    val_speed_mae: list[float] = field(default_factory=list)  # fraction of the top speed
    mean_speed_mae: float = 0.0  # predicting the training mean
    val_loss: list[float] = field(default_factory=list)  # the training loss on the validation frames
    best_epoch: int = 0  # 1-based: the epoch whose network is returned
    step_losses: list[float] = field(default_factory=list)
    wall_s: float = 0.0


def train_pilotnet(
    data_dir: str | Path,
    out: str | Path,
    config: PilotNetConfig,
    settings: PilotNetSettings,
    *,
    lvd_config: LvdNetConfig | None = None,
    resume: bool = False,
    report: Report | None = None,
) -> tuple[PilotNet, PilotNetResult]:
    say = report or say_line
    torch.set_num_threads(settings.threads)
    wall0 = time.perf_counter()
    data = LvdDataset(data_dir, lvd_config or LvdNetConfig())
    train_eps, val_eps = data.split(settings.val_fraction, settings.seed)

    def gather(eps: list[int]) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
        """(frames, labels [N, 2]: steer, rad; speed, fraction of the top speed)."""
        labels = []
        for e in eps:
            ep = data.episodes[e]
            if ep.speed is None and config.speed:
                raise ValueError(f"{data_dir}: shard {ep.route}/{ep.seed} has no speed label (regenerate the dataset)")
            speed = ep.speed if ep.speed is not None else np.zeros_like(ep.steer)
            labels.append(np.stack((ep.steer, speed), axis=1))
        frames = [p for e in eps if (p := data.episodes[e].pilot) is not None]  # the dataset loads them all
        return np.concatenate(frames), np.concatenate(labels)

    x_train, y_train = gather(train_eps)
    x_val, y_val = gather(val_eps)
    torch.manual_seed(settings.seed)
    net = PilotNet(config)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr)
    outputs = 2 if config.speed else 1
    mean_err = np.abs(y_val - y_train.mean(axis=0)).mean(axis=0)
    result = PilotNetResult(mean_mae=float(mean_err[0]), mean_speed_mae=float(mean_err[1]))
    # each output's MSE over its label variance: 1 for the mean predictor
    unit = torch.from_numpy(np.maximum(y_train[:, :outputs].std(axis=0), 1e-6).astype(np.float32))
    best_state: dict[str, torch.Tensor] = net.state_dict()
    start = 0
    out_path = Path(out)
    if resume and out_path.exists():
        ckpt = torch.load(out_path, map_location="cpu", weights_only=False)
        if ckpt.get("config") != config.to_dict():  # e.g. a checkpoint from before the speed output
            raise ValueError(f"{out_path}: the checkpoint's network config differs from this run's")
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start = int(ckpt["epoch"])
        result.train_loss, result.val_mae, result.step_losses = ckpt["train_loss"], ckpt["val_mae"], ckpt["step_losses"]
        result.val_speed_mae = ckpt.get("val_speed_mae", [])
        result.val_loss, result.best_epoch = ckpt.get("val_loss", []), int(ckpt.get("best_epoch", 0))
        best_state = ckpt.get("best", ckpt["model"])
    n = len(y_train)
    steps = n // settings.batch if settings.max_steps is None else min(n // settings.batch, settings.max_steps)
    say(f"pilotnet: {n} train / {len(y_val)} val frames, {steps} steps/epoch x {settings.epochs} epochs")
    t_train, done, total = time.perf_counter(), 0, steps * (settings.epochs - start)
    with Progress("pilotnet", total, report=report) as progress:
        for epoch in range(start, settings.epochs):
            order = np.random.default_rng(settings.seed * 1000 + epoch).permutation(n)
            losses: list[float] = []
            net.train()
            for k in range(steps):
                idx = np.sort(order[k * settings.batch : (k + 1) * settings.batch])
                x = torch.from_numpy(x_train[idx]).float()
                y = torch.from_numpy(y_train[idx, :outputs])
                loss = F.mse_loss(net(x) / unit, y / unit) * outputs  # the sum of the outputs' terms
                opt.zero_grad(set_to_none=True)
                loss.backward()  # type: ignore[no-untyped-call]
                opt.step()
                losses.append(float(loss.detach()))
                result.step_losses.append(losses[-1])
                done += 1
                line = None
                if (k + 1) % settings.log_every == 0:
                    eta = (time.perf_counter() - t_train) / done * (total - done)
                    line = (
                        f"[pilotnet epoch {epoch + 1} step {k + 1}/{steps}] "
                        f"loss {np.mean(losses[-50:]):.4f}, ETA {eta:.0f} s"
                    )
                progress.advance(line=line)
            net.eval()
            with torch.inference_mode():
                pred = np.concatenate(
                    [net(torch.from_numpy(x_val[i : i + 256]).float()).numpy() for i in range(0, len(x_val), 256)]
                )
            err = np.abs(pred - y_val[:, :outputs]).mean(axis=0)
            val_loss = float((((pred - y_val[:, :outputs]) / unit.numpy()) ** 2).mean() * outputs)
            result.val_loss.append(val_loss)
            if result.best_epoch == 0 or val_loss < result.val_loss[result.best_epoch - 1]:
                result.best_epoch = epoch + 1
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            result.train_loss.append(float(np.mean(losses)) if losses else float("nan"))
            result.val_mae.append(float(err[0]))
            speed_note = ""
            if outputs > 1:
                result.val_speed_mae.append(float(err[1]))
                speed_note = f", speed MAE {err[1]:.4f} of top speed (mean {result.mean_speed_mae:.4f})"
            progress.say(
                f"pilotnet epoch {epoch + 1}: train {result.train_loss[-1]:.4f}, "
                f"val MAE {err[0]:.4f} rad (mean {result.mean_mae:.4f}){speed_note}, val loss {val_loss:.4f}"
            )
            write_checkpoint(
                out_path,
                {
                    "kind": "pilotnet",
                    "model": net.state_dict(),
                    "optimizer": opt.state_dict(),
                    "epoch": epoch + 1,
                    "config": config.to_dict(),
                    "settings": asdict(settings),
                    "train_loss": result.train_loss,
                    "val_mae": result.val_mae,
                    "val_speed_mae": result.val_speed_mae,
                    "val_loss": result.val_loss,
                    "best_epoch": result.best_epoch,
                    "best": best_state,
                    "step_losses": result.step_losses,
                },
            )
    result.wall_s = time.perf_counter() - wall0
    if result.best_epoch:
        net.load_state_dict(best_state)
    net.eval()
    return net, result
