"""DistributedDataParallel imitation: two CPU processes (gloo on loopback) on a tiny dataset."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from perception.lvd_net import LvdNet
from perception.train.dataset import LvdDataset
from perception.train.distributed import DistInfo, all_mean, free_port, init_from_env
from perception.train.imitation import ChunkModel, ImitationSettings, evaluate, run_imitation, vehicle_lengths
from tests.perception.train.tiny import make_tiny_dataset, tiny_config

SETTINGS = ImitationSettings(epochs=2, chunk=6, chunks=1, lr=2e-3, val_fraction=0.3, max_steps=3, nproc=2)


def _train_loss(net: LvdNet, data_dir: Path) -> float:
    data = LvdDataset(data_dir, net.config)
    train, _ = data.split(SETTINGS.val_fraction, SETTINGS.seed)
    loss = evaluate(ChunkModel(net), data, train, SETTINGS, vehicle_lengths()).loss
    return loss


@pytest.mark.timeout(400)
def test_two_ranks_end_with_identical_weights_and_the_loss_fell(tmp_path: Path) -> None:
    data = make_tiny_dataset(tmp_path / "ds")
    dump = tmp_path / "ranks"
    dump.mkdir()
    ckpt = tmp_path / "ddp.ckpt"
    assert run_imitation(data, ckpt, tiny_config(), SETTINGS, rank_dump=dump) is None  # spawned
    rank0 = torch.load(dump / "rank0.pt", weights_only=True)
    rank1 = torch.load(dump / "rank1.pt", weights_only=True)
    assert rank0.keys() == rank1.keys()
    for k in rank0:
        torch.testing.assert_close(rank0[k], rank1[k], rtol=0, atol=0, msg=k)
    raw = torch.load(ckpt, weights_only=False)  # rank 0 checkpointed every epoch
    assert raw["epoch"] == 2 and len(raw["step_losses"]) == 2 * 3
    torch.manual_seed(SETTINGS.seed)
    before = _train_loss(LvdNet(tiny_config()), data)
    trained = LvdNet(tiny_config())
    trained.load_state_dict(rank0)
    assert _train_loss(trained, data) < before


def test_single_process_needs_no_process_group(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    info = init_from_env()
    assert info == DistInfo() and info.is_main and not info.distributed
    assert all_mean(info, 2.5) == 2.5
    assert 0 < free_port() < 65536
