"""n-step returns for Q-learning over an episode's transitions (issue 19's horizon).

With gamma 0.9 at 10 Hz a one-step TD target sees about 1 s ahead, too short for a sidestep round a
box (2-3 s). The n-step target sums n rewards before it bootstraps, so one update carries the
reward of a collision n steps back at once (Sutton & Barto, ch. 7):

    G_t = sum_{k=0..m-1} gamma^k r_{t+k} + gamma^m (1 - done_{t+m-1}) V(s_{t+m}),   m = min(n, T - t)

where the episode's transitions t = 0..T-1 end at a terminal step (done) or where the record stops
(truncated: the last bootstrap value stands for the rest).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def n_step_targets(rewards: ArrayLike, dones: ArrayLike, next_values: ArrayLike, gamma: float, n: int) -> FloatArray:
    """The n-step targets G_t of one episode's T transitions.

    rewards[T]: r_t; dones[T]: 1 where transition t ended the episode (no bootstrap after it);
    next_values[T]: V(s_{t+1}) (e.g. the target network's max over the candidates at the next
    state); gamma in [0, 1]; n >= 1 (n = 1: the one-step TD target)."""
    r = np.asarray(rewards, dtype=float).reshape(-1)
    d = np.asarray(dones, dtype=float).reshape(-1)
    v = np.asarray(next_values, dtype=float).reshape(-1)
    if not (r.shape == d.shape == v.shape):
        raise ValueError(f"rewards, dones and next_values need one length, got {r.shape}, {d.shape}, {v.shape}")
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if np.any(d[:-1] > 0):
        raise ValueError("only the last transition of an episode may be terminal")
    t_len = r.size
    out = np.empty(t_len)
    for t in range(t_len):
        m = min(n, t_len - t)
        discounts = gamma ** np.arange(m)
        last = t + m - 1
        out[t] = float(discounts @ r[t : t + m]) + gamma**m * (1.0 - d[last]) * v[last]
    return out
