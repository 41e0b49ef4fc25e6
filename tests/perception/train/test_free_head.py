"""The free-distance head's stage on a tiny dataset: the rest of the network stays as it was, the
head learns its labels, a finished stage is loaded not retrained, and the weight file carries it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.candidates import CandidateSettings
from perception.inference import CLEAR_FRACTION, LvdPerception
from perception.lvd_net import LvdNet
from perception.train.dataset import META_FILE
from perception.train.free_head import FreeHeadSettings, episode_labels, train_free_head, with_free_head
from perception.train.imitation import ImitationSettings, net_from_checkpoint, train_imitation
from perception.weights import load_lvd, save_model
from tests.perception.train.tiny import make_tiny_dataset, tiny_config
from vehicle.params import PASSENGER_CAR

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CANDS = CandidateSettings(sight=35.0)
SETTINGS = FreeHeadSettings(epochs=6, batch=16, lr=3e-3, val_fraction=0.3, chunk=8)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("free")
    data = make_tiny_dataset(root / "ds")
    ckpt = root / "imitation.ckpt"
    settings = ImitationSettings(epochs=1, chunk=6, chunks=2, val_fraction=0.3, max_steps=2, log_every=1)
    train_imitation(data, ckpt, tiny_config(), settings)
    return data, ckpt


def test_the_head_learns_its_labels_and_leaves_the_rest_of_the_network_alone(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    data, source = trained
    base, _ = net_from_checkpoint(source)
    net, result = train_free_head(data, source, tmp_path / "free.ckpt", CANDS, SETTINGS)
    assert net.config.free_outputs == len(CANDS.offsets) and net.config.free_range == 35.0
    after = net.state_dict()
    for k, v in base.state_dict().items():
        torch.testing.assert_close(after[k], v, rtol=0, atol=0)  # the trunk, the heads, the Q layers
    first, last = result.history[0], result.history[-1]
    assert len(result.history) == SETTINGS.epochs and last.train_loss < first.train_loss
    assert result.samples == json.loads((data / META_FILE).read_text())["samples"]
    assert np.isfinite(last.val_mae) and np.isfinite(last.mean_mae)
    # a finished stage is loaded, not trained again (its cache beside it)
    assert (tmp_path / "free.ckpt.cache.npz").exists()
    again, resumed = train_free_head(data, source, tmp_path / "free.ckpt", CANDS, SETTINGS)
    assert [r.train_loss for r in resumed.history] == [r.train_loss for r in result.history]
    for k, v in again.state_dict().items():
        torch.testing.assert_close(v, after[k], rtol=0, atol=0)


def test_the_labels_are_the_free_distances_of_the_shards_frames(trained: tuple[Path, Path]) -> None:
    data, _ = trained
    shard = data / json.loads((data / META_FILE).read_text())["shards"][0]
    labels = episode_labels(shard, CANDS)
    with np.load(shard) as z:
        assert labels.shape == (len(z["t"]), len(CANDS.offsets))
    assert np.all((labels >= 0.0) & (labels <= 35.0))


def test_a_weight_file_carries_the_head_and_the_live_path_reads_it(trained: tuple[Path, Path], tmp_path: Path) -> None:
    _, source = trained
    base, _ = net_from_checkpoint(source)
    net = with_free_head(base, CANDS, PASSENGER_CAR)
    save_model(net, tmp_path / "lvd.pt", config=net.config)
    loaded, _ = load_lvd(tmp_path / "lvd.pt")
    assert loaded.free_head is not None and loaded.config == net.config
    with pytest.raises(ValueError, match="no free-distance head"):
        LvdNet(tiny_config()).free_distance(torch.zeros(1, tiny_config().reduced))
    live = LvdPerception(loaded, None, PASSENGER_CAR, num_threads=1, candidates=CANDS)
    frame = np.zeros((64, 160, 3), np.uint8)
    route = np.stack((np.linspace(0.0, 100.0, 50), np.zeros(50)), axis=1)
    out = live.on_frame(frame, 1.0, (0.0, 0.0, 0.0, 5.0, 0.0), route)
    assert out.free is not None and out.free.shape == (len(CANDS.offsets),)
    with torch.no_grad():
        raw = loaded.free_distance(torch.zeros(1, tiny_config().reduced))  # in metres, within the range
    assert float(raw.min()) >= 0.0 and float(raw.max()) <= 35.0
    # what reads as clear is inf, the rest a distance below CLEAR_FRACTION of the range
    assert np.all(np.isinf(out.free) | (out.free < CLEAR_FRACTION * 35.0))
    # a network without the head gives no free distances
    plain = LvdPerception(base, None, PASSENGER_CAR, num_threads=1, candidates=CANDS)
    assert plain.on_frame(frame, 1.0, (0.0, 0.0, 0.0, 5.0, 0.0), route).free is None


def test_lvd_train_free_head_writes_the_checkpoint_and_a_weight_file(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    from bridge.cli.main import main

    data, source = trained
    weights = tmp_path / "lvd.pt"
    argv = ["train", "free-head", "--data", str(data), "--init", str(source), "-o", str(tmp_path / "f.ckpt")]
    assert main([*argv, "--epochs", "2", "--sight", "30", "--weights", str(weights)]) == 0
    net, meta = load_lvd(weights)
    assert net.free_head is not None and net.config.free_range == 30.0
    assert meta["route_candidates"]["sight"] == 30.0 and meta["free_head"]["samples"] > 0
    # a source that is not a checkpoint: one line, exit status 2
    assert main(["train", "free-head", "--data", str(data), "--init", str(tmp_path / "none.ckpt"), "-o", "x"]) == 2
