"""When a trial that stands still ends, and why: one rule for the fast trial
(`replay.eval.fast_trial`) and the real-time simulator (`bridge.sim.service`, the transport trial and
`lvd demo`), so that both modes give a drive the same outcome.

- Standing `STILL_S` before a blocking obstacle (its near end within `BLOCK_REACH` vehicle lengths
  ahead): STOPPED, the right answer where the road is blocked.
- Standing `STALL_S` with nothing blocking: a stall (the trial ends as a TIMEOUT, cause STALL).
Standing means below `STILL_FRACTION` of the vehicle's top speed.
"""

from __future__ import annotations

from vehicle.sim.world import Cause, StaticObstacle, World

STILL_S = 3.0  # s standing before a blocking obstacle: STOPPED
STALL_S = 10.0  # s standing with nothing blocking: stalled
STILL_FRACTION = 0.01  # of the top speed (0.3 m/s on the passenger car): standing
BLOCK_REACH = 5.0  # vehicle lengths ahead in which a blocking obstacle explains a stop


def near_end(ob: StaticObstacle) -> float:
    """Arc length of the obstacle's near end, m (its box's larger side taken either way)."""
    return ob.s - 0.5 * max(ob.box.length, ob.box.width)


def blocked_ahead(world: World, s: float) -> bool:
    """A blocking obstacle's near end lies within `BLOCK_REACH` vehicle lengths ahead of arc length s."""
    reach = BLOCK_REACH * world.params.length
    return any(ob.blocking and 0.0 <= near_end(ob) - s <= reach for ob in world.static)


class StandstillJudge:
    """Accumulates standing time, tick by tick; `update` names the cause when the trial ends."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.still_s = 0.0  # s standing so far, without a break

    def update(self, speed: float, s: float, dt: float) -> Cause | None:
        """After a tick of `dt` s at `speed` (m/s) and arc length `s` (m): STOPPED_BEFORE_BLOCK,
        STALL, or None while the trial goes on."""
        standing = speed < STILL_FRACTION * self.world.params.max_speed
        self.still_s = self.still_s + dt if standing else 0.0
        if self.still_s >= STILL_S and blocked_ahead(self.world, s):
            return Cause.STOPPED_BEFORE_BLOCK
        if self.still_s >= STALL_S:
            return Cause.STALL
        return None


__all__ = ["BLOCK_REACH", "STALL_S", "STILL_FRACTION", "STILL_S", "StandstillJudge", "blocked_ahead", "near_end"]
