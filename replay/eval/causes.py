"""Why a transport trial ended (`lvd eval` without `--fast`): its outcome refined into a
`vehicle.sim.world.Cause` and, for a collision, the obstacle hit, from the demo's true-pose samples.

The fast trial knows both from its own loop (`replay.eval.fast_trial`); the real-time simulator
reports only the outcome, so the cause is read back from the drive: the obstacle whose box the
footprint overlaps in the last samples, and for a timeout whether the car stood still at the end
(a stall, or a minimum-risk stop the envelope made).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vehicle.sim.standstill import STALL_S, STILL_FRACTION
from vehicle.sim.world import Cause, Collision, Outcome, World, default_cause

SEARCH_S = 1.0  # s of samples before the end searched for the overlap (the sample rate is 20 Hz)


def transport_cause(
    world: World, outcome: Outcome, samples: ArrayLike, stops: int = 0
) -> tuple[Cause, Collision | None]:
    """(cause, obstacle hit) of a drive through `world` ending in `outcome`; samples: [n, 5] rows
    (t s on the world's clock, x, y, heading, speed); stops: the minimum-risk stops it made."""
    rows = np.asarray(samples, dtype=float).reshape(-1, 5)
    if outcome is Outcome.COLLISION:
        t_end = float(rows[-1, 0]) if len(rows) else 0.0
        for t, x, y, heading, _ in rows[::-1]:
            if t < t_end - SEARCH_S:
                break
            hit = world.collision(float(x), float(y), float(heading), float(t))
            if hit is not None:
                return hit.cause, hit
        return Cause.COLLISION, None
    if outcome is Outcome.TIMEOUT and len(rows) > 1:
        t = rows[:, 0]
        tail = rows[t >= t[-1] - STALL_S]
        standing = bool(np.all(tail[:, 4] < STILL_FRACTION * world.params.max_speed)) and t[-1] - t[0] >= STALL_S
        if standing:
            return (Cause.SAFE_STOP if stops else Cause.STALL), None
    return default_cause(outcome), None
