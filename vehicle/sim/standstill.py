"""When a trial that stands still ends, and why: one rule for the fast trial
(`replay.eval.fast_trial`) and the real-time simulator (`bridge.sim.service`, the transport trial and
`lvd demo`), so that both modes give a drive the same outcome.

- Standing `STILL_S` before a blocking obstacle (its near face within `BLOCK_REACH` vehicle lengths
  ahead of the centre of mass): STOPPED, the right answer where the road is blocked.
- Standing `STALL_S` with nothing blocking: a stall (the trial ends as a TIMEOUT, cause STALL).
Standing means below `STILL_FRACTION` of the vehicle's top speed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vehicle.sim.world import Cause, StaticObstacle, World

STILL_S = 3.0  # s standing before a blocking obstacle: STOPPED
STALL_S = 10.0  # s standing with nothing blocking: stalled
STILL_FRACTION = 0.01  # of the top speed (0.3 m/s on the passenger car): standing
BLOCK_REACH = 5.0  # vehicle lengths ahead in which a blocking obstacle explains a stop


def near_end(world: World, ob: StaticObstacle) -> float:
    """Arc length of the obstacle's near face, m: the nearest of its box's corners projected onto
    the road (a wall across the road is as deep as its box's length, not its width)."""
    corners = ob.box.corners()
    proj = world.road.project(corners[:, 0], corners[:, 1], s_hint=ob.s, window=4.0 * world.params.length)
    return float(np.min(proj.s))


def blocked_ahead(world: World, s: float, near_ends: Sequence[float] | None = None) -> bool:
    """A blocking obstacle's near face lies within `BLOCK_REACH` vehicle lengths ahead of arc length
    s (`near_ends`: those of the blocking obstacles, if known)."""
    reach = BLOCK_REACH * world.params.length
    ends = near_ends if near_ends is not None else [near_end(world, ob) for ob in world.static if ob.blocking]
    return any(0.0 <= end - s <= reach for end in ends)


class StandstillJudge:
    """Accumulates standing time, tick by tick; `update` names the cause when the trial ends."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.still_s = 0.0  # s standing so far, without a break
        self._ends: list[float] | None = None  # m, the blocking obstacles' near faces, at the first tick

    def update(self, speed: float, s: float, dt: float) -> Cause | None:
        """After a tick of `dt` s at `speed` (m/s) and arc length `s` (m): STOPPED_BEFORE_BLOCK,
        STALL, or None while the trial goes on."""
        standing = speed < STILL_FRACTION * self.world.params.max_speed
        self.still_s = self.still_s + dt if standing else 0.0
        if self._ends is None:  # static obstacles do not move: projected once
            self._ends = [near_end(self.world, ob) for ob in self.world.static if ob.blocking]
        if self.still_s >= STILL_S and blocked_ahead(self.world, s, self._ends):
            return Cause.STOPPED_BEFORE_BLOCK
        if self.still_s >= STALL_S:
            return Cause.STALL
        return None


__all__ = ["BLOCK_REACH", "STALL_S", "STILL_FRACTION", "STILL_S", "StandstillJudge", "blocked_ahead", "near_end"]
