"""The photometric augmentations of imitation's training frames: the colour jitter and the contrast fade."""

from __future__ import annotations

import torch

from perception.train.chunk_model import fade, jitter


def _frames() -> torch.Tensor:
    torch.manual_seed(3)
    return torch.rand(4, 3, 8, 16) * 1.6 - 0.8  # [-0.8, 0.8]: inside the input range


def test_fade_pulls_every_frame_towards_its_own_mean_by_one_share() -> None:
    frames = _frames()
    torch.manual_seed(0)
    out = fade(frames, 0.5)
    mean = frames.mean(dim=(1, 2, 3), keepdim=True)
    assert torch.allclose(out.mean(dim=(1, 2, 3), keepdim=True), mean, atol=1e-6)  # each frame's mean kept
    share = (out - mean) / (frames - mean)
    assert torch.allclose(share, share.flatten()[0].expand_as(share), atol=1e-4)  # one share for the batch
    keep = float(share.flatten()[0])
    assert 0.5 < keep <= 1.0
    assert float(out.std()) < float(frames.std())  # the contrast fell


def test_fade_is_seeded_and_off_at_zero() -> None:
    frames = _frames()
    torch.manual_seed(7)
    a = fade(frames, 0.5)
    torch.manual_seed(7)
    b = fade(frames, 0.5)
    assert torch.equal(a, b)
    assert fade(frames, 0.0) is frames


def test_jitter_stays_in_the_input_range_and_moves_each_channel() -> None:
    frames = _frames()
    torch.manual_seed(1)
    out = jitter(frames, 0.9)
    assert float(out.min()) >= -1.0 and float(out.max()) <= 1.0
    moved = (out - frames).abs().mean(dim=(0, 2, 3))
    assert bool((moved > 1e-3).all())
    assert jitter(frames, 0.0) is frames
