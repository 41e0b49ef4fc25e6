"""Imitation and PilotNet training on a tiny generated dataset: the loss falls, resume continues."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.lvd_net import LvdNet
from perception.pilotnet import PilotNetConfig
from perception.train.dataset import LvdDataset
from perception.train.imitation import (
    ChunkModel,
    ImitationSettings,
    evaluate,
    net_from_checkpoint,
    train_imitation,
    vehicle_lengths,
)
from perception.train.pilotnet import PilotNetSettings, train_pilotnet
from tests.perception.train.tiny import make_tiny_dataset, tiny_config

SETTINGS = ImitationSettings(epochs=2, chunk=6, chunks=2, lr=2e-3, val_fraction=0.3, max_steps=4, log_every=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("ds"))


def _train_loss(net: LvdNet, data_dir: Path) -> float:
    data = LvdDataset(data_dir, net.config)
    train, _ = data.split(SETTINGS.val_fraction, SETTINGS.seed)
    loss = evaluate(ChunkModel(net), data, train, SETTINGS, vehicle_lengths()).loss
    return loss


def test_imitation_reduces_the_loss_and_checkpoints(tiny: Path, tmp_path: Path) -> None:
    torch.manual_seed(SETTINGS.seed)
    before = _train_loss(LvdNet(tiny_config()), tiny)  # train_imitation builds the same initial net
    ckpt = tmp_path / "im.ckpt"
    result = train_imitation(tiny, ckpt, tiny_config(), SETTINGS)
    assert [r.epoch for r in result.history] == [1, 2]
    assert len(result.step_losses) == 2 * 4
    net, raw = net_from_checkpoint(ckpt)
    assert raw["epoch"] == 2 and raw["kind"] == "imitation"
    after = _train_loss(net, tiny)
    assert after < before
    last = result.history[-1]
    assert last.val_mae_c >= 0 and last.mean_mae_w >= 0 and len(result.val_c_pred) == len(result.val_c_true) > 0


def test_resume_continues_to_the_uninterrupted_result(tiny: Path, tmp_path: Path) -> None:
    whole = tmp_path / "whole.ckpt"
    train_imitation(tiny, whole, tiny_config(), SETTINGS)
    part = tmp_path / "part.ckpt"
    first = train_imitation(tiny, part, tiny_config(), ImitationSettings(**{**SETTINGS.__dict__, "epochs": 1}))
    assert [r.epoch for r in first.history] == [1]
    resumed = train_imitation(tiny, part, tiny_config(), SETTINGS, resume=True)
    assert [r.epoch for r in resumed.history] == [1, 2]  # the first epoch's record came from the checkpoint
    a, _ = net_from_checkpoint(whole)
    b, raw = net_from_checkpoint(part)
    assert raw["epoch"] == 2
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=name)


def test_resume_refuses_another_network(tiny: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "im.ckpt"
    train_imitation(tiny, ckpt, tiny_config(), ImitationSettings(**{**SETTINGS.__dict__, "epochs": 1}))
    other = tiny_config().__class__(**{**tiny_config().__dict__, "head_hidden": 8})
    with pytest.raises(ValueError, match="network config differs"):
        train_imitation(tiny, ckpt, other, SETTINGS, resume=True)


def test_pilotnet_trains_and_resumes(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "pilot.ckpt"
    settings = PilotNetSettings(epochs=1, batch=8, lr=1e-3, val_fraction=0.3, max_steps=5)
    cfg = PilotNetConfig(steer_scale=0.55)
    _, first = train_pilotnet(tiny, out, cfg, settings, lvd_config=tiny_config())
    assert len(first.val_mae) == 1 and first.mean_mae >= 0
    assert len(first.val_speed_mae) == 1 and 0.0 <= first.val_speed_mae[0] <= 1.0 and first.mean_speed_mae > 0
    _, second = train_pilotnet(
        tiny, out, cfg, PilotNetSettings(**{**settings.__dict__, "epochs": 2}), lvd_config=tiny_config(), resume=True
    )
    assert len(second.val_mae) == 2 and len(second.val_speed_mae) == 2 and len(second.step_losses) == 10
    assert second.best_epoch == 1 + int(np.argmin(second.val_loss)) and len(second.val_loss) == 2
    raw = torch.load(out, weights_only=False)
    assert raw["epoch"] == 2
    with pytest.raises(ValueError, match="network config differs"):  # a steering-only checkpoint
        train_pilotnet(
            tiny, out, PilotNetConfig(steer_scale=0.55, speed=False), settings, lvd_config=tiny_config(), resume=True
        )


def test_lvd_train_subcommands_parse_and_run(tmp_path: Path) -> None:
    import argparse

    from replay.train_cli import add_train_commands, run_train_command

    parser = argparse.ArgumentParser(prog="lvd")
    add_train_commands(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "ds"
    args = parser.parse_args(["train", "dataset", "--out", str(out), "--episodes", "1", "--max-time", "0.5"])
    assert run_train_command(args) == 0
    assert (out / "meta.json").exists()
    bad = parser.parse_args(["train", "dataset", "--out", str(out), "--routes", "nowhere"])
    assert run_train_command(bad) == 2  # a clear error, no traceback
    bad_seed = parser.parse_args(["train", "dataset", "--out", str(out), "--seed", "1000000"])
    assert run_train_command(bad_seed) == 2


def test_frames_without_a_curvature_label_train_only_the_others(tiny: Path) -> None:
    """DAgger's frames carry NaN for c: the loss is the labelled samples' c term plus every sample's w
    and ranking terms, finite, and the same as without those samples' c."""
    from perception.train.chunks import ChunkSet, collate
    from perception.train.imitation import imitation_loss

    torch.manual_seed(0)
    net = LvdNet(tiny_config())
    data = LvdDataset(tiny, net.config)
    batch = collate([ChunkSet(data, [0], 6, vehicle_lengths())[0]])
    model = ChunkModel(net)
    with torch.no_grad():
        pred = model(batch["frames"], batch["index"], batch["states"], batch["reference"])
    masked = dict(batch)
    masked["c"] = batch["c"].clone()
    masked["c"][3:] = float("nan")
    loss = imitation_loss(pred, masked, 1.0)
    assert torch.isfinite(loss)
    head = {k: v[:3] if k in ("c", "w", "c_unit", "scores") else v for k, v in batch.items()}
    c_only = imitation_loss(pred[:3], head, 0.0, 0.0)  # the labelled samples' c term
    rest = imitation_loss(pred, batch, 1.0) - imitation_loss(pred, batch, 0.0, 0.0)  # w + ranking, all samples
    assert float(loss) == pytest.approx(float(c_only + rest), rel=1e-5)


def test_the_q_layers_learn_the_candidate_ranking_in_imitation(tiny: Path, tmp_path: Path) -> None:
    """With scores in the shards the Q layers are trained (they move); with score_weight 0 they are not."""
    torch.manual_seed(SETTINGS.seed)
    init = {k: v.clone() for k, v in LvdNet(tiny_config()).state_dict().items() if k.startswith("q_")}
    ranked = train_imitation(tiny, tmp_path / "a.ckpt", tiny_config(), SETTINGS)
    net, _ = net_from_checkpoint(tmp_path / "a.ckpt")
    moved = any(not torch.equal(v, net.state_dict()[k]) for k, v in init.items())
    assert moved and np.isfinite(ranked.history[-1].val_regret) and np.isfinite(ranked.history[-1].prior_regret)
    from dataclasses import replace

    train_imitation(tiny, tmp_path / "b.ckpt", tiny_config(), replace(SETTINGS, score_weight=0.0))
    still, _ = net_from_checkpoint(tmp_path / "b.ckpt")
    assert all(torch.equal(v, still.state_dict()[k]) for k, v in init.items())


def test_chunk_set_lists_the_focus_routes_episodes_repeat_times(tiny: Path) -> None:
    """The over-sampled routes' chunks appear `repeat` times an epoch, every other episode's once;
    a repeat below 1 is refused."""
    from perception.train.chunks import ChunkSet

    data = LvdDataset(tiny, tiny_config())
    episodes = list(range(len(data.episodes)))
    routes = [data.episodes[e].route for e in episodes]
    focus = routes[0]
    plain = ChunkSet(data, episodes, 6, vehicle_lengths())
    over = ChunkSet(data, episodes, 6, vehicle_lengths(), {focus: 3})
    for e in episodes:
        once = plain.items.count((e, 0))
        assert once == 1
        assert over.items.count((e, 0)) == (3 if routes[e] == focus else 1)
    extra = sum(len(range(0, len(data.episodes[e]), 6)) for e in episodes if routes[e] == focus)
    assert len(over) == len(plain) + 2 * extra > len(plain)
    assert over[len(over) - 1]["frames"].shape[1:] == plain[len(plain) - 1]["frames"].shape[1:]
    with pytest.raises(ValueError, match=">= 1"):
        ChunkSet(data, episodes, 6, vehicle_lengths(), {focus: 0})
