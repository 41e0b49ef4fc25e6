"""Which candidate trajectory to drive, given the learned scores (the paper's Q(s, z_d)) of the
route-relative candidates (`perception.candidates`): the best, with hysteresis, so that a pair of
near-equal scores on either side of an obstacle does not flip the car from one side to the other.

The candidate kept from the last choice stays chosen unless another scores `switch_margin` more;
a candidate on the other side of the centreline from the kept one must beat it by
`side_margin` (a side change mid-manoeuvre is what puts the car into the obstacle). Scores are
compared by difference only (the network learns them through a softmax, which fixes no offset),
in the teacher's score units (`perception.candidates.SCORE_TEMPERATURE`): a candidate that
hits costs at least 1 more than one that does not, so a kept one that now predicts a hit is
dropped at once. A kept candidate whose score is not finite is dropped too.

`avoid`: where the network's free-distance head says the chosen candidate's offset runs into
something the car can no longer stop short of at its speed, the best-scored candidate of an
offset that is free that far is driven instead, if its score is within `avoid_margin` of the
chosen one's (the network's ranking at such frames is often a near tie between the candidate that
hits and the one that passes); else the chosen one stays, and the speed cap brakes for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class ChoiceSettings:
    switch_margin: float = 0.05  # score units: a new candidate must beat the kept one by this much
    side_margin: float = 0.3  # ... and by this much if it lies on the other side of the centreline
    avoid_margin: float = 0.5  # score units: a free candidate this much worse may replace a blocked one


class CandidateChooser:
    """The choice among K candidates with fixed meanings (offset, speed level), tick by tick."""

    def __init__(self, offsets: ArrayLike, settings: ChoiceSettings | None = None) -> None:
        self.offsets = np.asarray(offsets, dtype=float)
        self.settings = settings or ChoiceSettings()
        self.kept: int | None = None

    def reset(self) -> None:
        self.kept = None

    def choose(self, scores: ArrayLike) -> int:
        """The index to drive now; ValueError for scores of the wrong length or none finite."""
        q = np.asarray(scores, dtype=float)
        if q.shape != self.offsets.shape:
            raise ValueError(f"{q.size} scores for {self.offsets.size} candidates")
        finite = np.isfinite(q)
        if not finite.any():
            raise ValueError("no finite candidate score")
        q = np.where(finite, q, -math.inf)
        best = int(np.argmax(q))
        kept = self.kept
        cfg = self.settings
        if kept is None or not finite[kept] or best == kept:
            self.kept = best
            return best
        other_side = self.offsets[best] * self.offsets[kept] < 0.0
        margin = cfg.side_margin if other_side else cfg.switch_margin
        if q[best] > q[kept] + margin:
            kept = self.kept = best
        return kept

    def avoid(self, chosen: int, scores: ArrayLike, blocked: ArrayLike) -> int:
        """The candidate to drive instead of `chosen` where it is `blocked` ([K] bool: its offset runs
        into something within the stopping distance): the best-scored unblocked one within
        `avoid_margin` of it, kept from now on; `chosen` where it is free or no such one exists."""
        q = np.asarray(scores, dtype=float)
        stuck = np.asarray(blocked, dtype=bool)
        if q.shape != self.offsets.shape or stuck.shape != self.offsets.shape:
            raise ValueError(f"{q.size} scores and {stuck.size} flags for {self.offsets.size} candidates")
        if not stuck[chosen]:
            return chosen
        ok = ~stuck & np.isfinite(q) & (q >= q[chosen] - self.settings.avoid_margin)
        if not ok.any():
            return chosen
        self.kept = int(np.argmax(np.where(ok, q, -math.inf)))
        return self.kept


__all__ = ["CandidateChooser", "ChoiceSettings"]
