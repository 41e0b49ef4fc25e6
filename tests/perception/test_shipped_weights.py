"""The shipped weights (models/lvd.pt, models/pilotnet.pt from `lvd train all --seed 0 --out models`):
they load with their hash check and predict the curvature of held-out constant-curvature roads.

Held-out: the arc routes on evaluation seeds (>= 1_000_000, never trained on), expert-driven,
rendered with the seed's lighting. Samples whose 3 s label path lies on the constant-radius arc
(label within 10 % of +-1/R) are scored. Measured with the shipped file (docs/training/report.md):
MAE 0.0016 1/m over the three arcs (R 30: 0.0069, R 100: 0.0012, R 300: 0.0004) against 0.0105 for
predicting the training mean; the bounds below leave about 2.5x and 3x of head room.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from perception.lvd_net import LvdNet
from perception.train.dataset import DatasetSettings, render_episode, to_input, window_indices, window_states
from perception.weights import WeightsError, load_lvd, load_pilotnet

MODELS = Path(__file__).resolve().parents[2] / "models"
ARCS = {"arc-left-r30": 1 / 30, "arc-right-r100": -1 / 100, "arc-left-r300": 1 / 300}
# MAE bound on the arc samples, 1/m, and the factor by which it must beat predicting the training mean
C_MAE_BOUND = 0.004
MARGIN = 2.0
RELATIVE_BOUND = 0.4  # per arc: the median prediction within 40 % of 1/R (measured: 18 %, 4 %, 49 %) ...
# 1/m: ... or within this of it, on the same side: 1/300 is below the network's validation MAE of c
# (0.005-0.006 1/m), so 40 % of it asks for more than the network resolves; a network blind to the
# curve (0 predicted) still fails (0.0033 off)
ABSOLUTE_BOUND = 0.002


def _predict(net: LvdNet, ep: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
    cfg = net.config
    ends = np.arange(len(ep["c"]), dtype=np.int64)
    idx = window_indices(ends, cfg.tau_i)
    states = np.stack([window_states(ep["states"], int(i), cfg.tau_i, cfg.state_dim) for i in ends])
    with torch.inference_mode():
        feats = net.encode_frames(to_input(ep["frames"]))
        out = net.forward_features(
            feats[torch.from_numpy(idx)], torch.from_numpy(states), torch.from_numpy(ep["reference"])
        )
    result: NDArray[np.float32] = out.numpy()
    return result


@pytest.fixture(scope="module")
def lvd() -> tuple[LvdNet, dict[str, object]]:
    if not (MODELS / "lvd.pt").exists():
        pytest.fail("models/lvd.pt is missing: run `lvd train all --seed 0 --out models`")
    return load_lvd(MODELS / "lvd.pt")


def test_lvd_weights_load_with_the_hash_check(lvd: tuple[LvdNet, dict[str, object]]) -> None:
    _, meta = lvd
    assert meta["vehicle"] == "passenger-car" and meta["seed"] == 0
    digest = (MODELS / "lvd.pt.sha256").read_text().split()[0]
    load_lvd(MODELS / "lvd.pt", expected_sha256=digest)
    with pytest.raises(WeightsError, match="not the expected one"):
        load_lvd(MODELS / "lvd.pt", expected_sha256="0" * 64)


def test_pilotnet_weights_load_steer_within_range_and_give_a_speed() -> None:
    net, meta = load_pilotnet(MODELS / "pilotnet.pt")
    assert meta["vehicle"] == "passenger-car" and net.config.speed
    with torch.inference_mode():
        out = net(torch.full((2, 3, 66, 200), 128.0))
    assert out.shape == (2, 2) and torch.all(torch.isfinite(out))
    assert torch.all(out[:, 0].abs() <= net.config.steer_scale) and torch.all((out[:, 1] >= 0) & (out[:, 1] <= 1))


@pytest.mark.timeout(300)
def test_curvature_of_held_out_arcs(lvd: tuple[LvdNet, dict[str, object]]) -> None:
    net, meta = lvd
    mean_c = float(meta["label_mean_c"])  # type: ignore[arg-type]
    errors, mean_errors = [], []
    for route, k in ARCS.items():
        hz = float(meta["camera_hz"])  # type: ignore[arg-type]
        ep: dict[str, NDArray[Any]] = render_episode(route, 1_000_000, DatasetSettings(camera_hz=hz), net.config)
        on_arc = np.abs(ep["c"] - k) < 0.1 * abs(k)
        assert on_arc.sum() >= 10, route
        pred = _predict(net, ep)[on_arc, 0]
        errors.append(np.abs(pred - ep["c"][on_arc]))
        mean_errors.append(np.abs(mean_c - ep["c"][on_arc]))
        median = float(np.median(pred))
        assert median * k > 0.0 and abs(median - k) < max(RELATIVE_BOUND * abs(k), ABSOLUTE_BOUND), (route, median)
    mae, mean_mae = float(np.concatenate(errors).mean()), float(np.concatenate(mean_errors).mean())
    assert mae < C_MAE_BOUND, (mae, mean_mae)
    assert mae * MARGIN < mean_mae, (mae, mean_mae)
