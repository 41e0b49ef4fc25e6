"""Training batches of the LVD network: chunks of consecutive samples that share their frames.

A chunk is `chunk` consecutive targets of one episode; its frames are stored once and every
sample's memory window indexes into them (`index`), so a batch of chunks renders the network's
tau_i-frame windows without copying each frame tau_i times. `collate` stacks chunks into a batch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import Dataset

from perception.train.dataset import LvdDataset, to_input, window_indices, window_states


def c_unit(length: float) -> float:
    """Curvature error unit of the loss, 1/m: 0.2 / vehicle length."""
    return 0.2 / length


class ChunkSet(Dataset[dict[str, NDArray[Any]]]):
    """Chunks (episode, start) of `chunk` consecutive targets over the chosen episodes; an episode
    whose route `repeat` names is listed that many times (over-sampled within an epoch)."""

    def __init__(
        self,
        data: LvdDataset,
        episodes: list[int],
        chunk: int,
        lengths: dict[str, float],
        repeat: Mapping[str, int] | None = None,
    ) -> None:
        times = repeat or {}
        if any(n < 1 for n in times.values()):
            raise ValueError(f"ChunkSet repeats must be >= 1, got {dict(times)}")
        self.data = data
        self.chunk = chunk
        self.lengths = lengths
        self.items = [
            (e, s)
            for e in episodes
            for _ in range(times.get(data.episodes[e].route, 1))
            for s in range(0, len(data.episodes[e]), chunk)
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, NDArray[Any]]:
        e, start = self.items[i]
        ep = self.data.episodes[e]
        tau = self.data.config.tau_i
        ends = np.arange(start, min(start + self.chunk, len(ep)), dtype=np.int64)
        lo = max(0, int(ends[0]) - tau + 1)
        idx = window_indices(ends, tau)
        states = np.stack([window_states(ep.states, int(end), tau, self.data.config.state_dim) for end in ends])
        return {
            "frames": ep.frames[lo : int(ends[-1]) + 1],
            "index": idx - lo,
            "states": states,
            "reference": ep.reference[ends],
            "c": ep.c[ends],
            "w": ep.w[ends],
            "c_unit": np.full(len(ends), c_unit(self.lengths[ep.vehicle]), np.float32),
            "scores": np.zeros((len(ends), 0), np.float32) if ep.scores is None else ep.scores[ends],
            # the free distances as fractions of the head's range (its sigmoid's scale)
            "free": np.zeros((len(ends), 0), np.float32)
            if ep.free is None
            else np.clip(ep.free[ends] / self.data.config.free_range, 0.0, 1.0).astype(np.float32),
        }


def collate(items: list[dict[str, NDArray[Any]]]) -> dict[str, Tensor]:
    """Concatenate chunks: frames stacked, window indices shifted into the stacked frames."""
    offsets = np.cumsum([0] + [len(it["frames"]) for it in items[:-1]])
    return {
        "frames": to_input(np.concatenate([it["frames"] for it in items])),
        "index": torch.from_numpy(np.concatenate([it["index"] + off for it, off in zip(items, offsets, strict=True)])),
        "states": torch.from_numpy(np.concatenate([it["states"] for it in items])),
        "reference": torch.from_numpy(np.concatenate([it["reference"] for it in items])),
        "c": torch.from_numpy(np.concatenate([it["c"] for it in items])),
        "w": torch.from_numpy(np.concatenate([it["w"] for it in items])),
        "c_unit": torch.from_numpy(np.concatenate([it["c_unit"] for it in items])),
        "scores": torch.from_numpy(stack_scores([it["scores"] for it in items])),
        "free": torch.from_numpy(stack_scores([it["free"] for it in items])),
    }


def stack_scores(parts: list[NDArray[np.float32]]) -> NDArray[np.float32]:
    """The chunks' teacher scores (or free distances) stacked; [B, 0] unless every chunk has them."""
    if any(p.shape[1] == 0 for p in parts):
        return np.zeros((sum(len(p) for p in parts), 0), np.float32)
    return np.concatenate(parts)
