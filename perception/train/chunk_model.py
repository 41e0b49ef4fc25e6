"""The LVD network as imitation trains it, and its loss.

`ChunkModel` encodes a chunk's frames once and runs the heads on every sample's window
(`chunks.ChunkSet`); `imitation_loss` is the Huber on c, the BCE on w, the cross-entropy of the
candidates' ranking against the teacher's soft targets and, where the network has the
free-distance head and the shards its labels, the free-distance loss; `regret` scores the ranking
against the teacher's scores.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from perception.candidates import CandidateSettings, candidate_descriptors
from perception.lvd_net import LvdNet
from perception.train.candidate_scores import TEMPERATURE, decision_weights, soft_target_loss
from perception.train.free_head import FreeHeadSettings, free_loss

FREE_NEAR_WEIGHT = FreeHeadSettings().near_weight  # the free head's stage's weighting of the near samples
# the candidate that drives on as if nothing were there: the lane centre at full speed
DEFAULT_CANDIDATE = CandidateSettings().offsets.index(0.0) * len(CandidateSettings().levels)


class ChunkModel(nn.Module):
    """Encode a chunk's frames once, gather the windows, run the heads: [F, 3, h, w] -> [B, 2 + K]
    ((c, w), then the scores of the K route-relative candidates, `perception.candidates` order)."""

    def __init__(self, net: LvdNet, free: bool = False) -> None:
        super().__init__()
        self.net = net
        self.free = free  # append the free-distance head's fractions of its range ([B, O] after the scores)
        self.n_free = net.config.free_outputs if free else 0
        self.register_buffer("descriptors", torch.from_numpy(candidate_descriptors()).float(), persistent=False)

    def forward(self, frames: Tensor, index: Tensor, states: Tensor, reference: Tensor) -> Tensor:
        feats = self.net.encode_frames(frames)
        latent = self.net.latent(feats[index], states, reference)
        scores = self.net.route_values(latent, self.descriptors)  # type: ignore[arg-type]
        parts = [self.net.heads(latent), scores]
        if self.free:
            parts.append(self.net.free_distance(latent) / self.net.config.free_range)
        return torch.cat(parts, dim=-1)


def jitter(frames: Tensor, strength: float) -> Tensor:
    """Frames [F, C, h, w] in [-1, 1] with one random gain and offset per colour channel (torch's
    seeded generator: the same for a seed and epoch), clamped to the range; a fourth channel (the
    route's offset map) is drawn, not seen, and stays as it is."""
    if strength <= 0.0:
        return frames
    gain = 1.0 + strength * (2.0 * torch.rand(1, 3, 1, 1) - 1.0)
    offset = strength * (2.0 * torch.rand(1, 3, 1, 1) - 1.0)
    colour = (frames[:, :3] * gain + offset).clamp(-1.0, 1.0)
    return colour if frames.shape[1] == 3 else torch.cat((colour, frames[:, 3:]), dim=1)


def imitation_loss(
    pred: Tensor,
    batch: dict[str, Tensor],
    w_weight: float,
    score_weight: float = 1.0,
    decision_boost: float = 0.0,
    free_weight: float = 0.0,
    n_free: int = 0,
) -> Tensor:
    """Huber on c + w_weight BCE on w + score_weight ranking (+ free_weight the free-distance loss
    on `pred`'s last `n_free` columns, the free head's, against `batch["free"]`)."""
    end = pred.shape[1] - n_free
    labelled = torch.isfinite(batch["c"])  # DAgger's frames carry no curvature label (NaN)
    c_err = torch.where(labelled, (pred[:, 0] - torch.nan_to_num(batch["c"])) / batch["c_unit"], 0.0)
    huber = F.huber_loss(c_err, torch.zeros_like(c_err), delta=1.0, reduction="sum") / labelled.sum().clamp(min=1)
    bce = F.binary_cross_entropy(pred[:, 1].clamp(1e-4, 1 - 1e-4), batch["w"].clamp(0.0, 1.0))
    loss = huber + w_weight * bce
    scores = batch["scores"]
    if score_weight > 0.0 and scores.shape[1] > 0:
        weights = decision_weights(scores, DEFAULT_CANDIDATE, decision_boost) if decision_boost > 0.0 else None
        targets = torch.softmax(scores / TEMPERATURE, dim=-1)
        loss = loss + score_weight * soft_target_loss(pred[:, 2:end], targets, weights)
    if n_free:
        loss = loss + free_weight * free_loss(pred[:, end:], batch["free"], FREE_NEAR_WEIGHT)
    return loss


def regret(chosen: NDArray[np.int64], scores: NDArray[np.float32]) -> tuple[float, float]:
    """(mean regret, share of hits) of choosing candidate `chosen` [N] against the teacher's
    scores [N, K]: the teacher's best score less that of the chosen one, and the share of samples
    where the chosen one costs a hit's worth (>= 1) more than the best. NaN without scores."""
    if scores.shape[1] == 0 or len(scores) == 0:
        return math.nan, math.nan
    gap = scores.max(axis=1) - scores[np.arange(len(scores)), chosen]
    return float(gap.mean()), float(np.mean(gap >= 1.0))


__all__ = ["DEFAULT_CANDIDATE", "ChunkModel", "imitation_loss", "jitter", "regret"]
