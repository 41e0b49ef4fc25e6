"""The colour jitter of imitation's training frames."""

from __future__ import annotations

import numpy as np
import torch

from perception.train.chunk_model import jitter


def _frames() -> torch.Tensor:
    torch.manual_seed(3)
    return torch.rand(4, 3, 8, 16) * 1.6 - 0.8  # [-0.8, 0.8]: inside the input range


def test_jitter_stays_in_the_input_range_and_moves_each_channel() -> None:
    frames = _frames()
    torch.manual_seed(1)
    out = jitter(frames, 0.9)
    assert float(out.min()) >= -1.0 and float(out.max()) <= 1.0
    moved = (out - frames).abs().mean(dim=(0, 2, 3))
    assert bool((moved > 1e-3).all())
    assert jitter(frames, 0.0) is frames


def test_jitter_leaves_the_route_map_channel_as_drawn() -> None:
    frames = torch.cat((_frames(), _frames()[:, :1]), dim=1)  # a fourth channel: the offset map
    torch.manual_seed(1)
    out = jitter(frames, 0.9)
    torch.manual_seed(1)
    np.testing.assert_array_equal(out[:, :3].numpy(), jitter(frames[:, :3], 0.9).numpy())
    assert torch.equal(out[:, 3], frames[:, 3])
