"""A short memory of what the free-distance head saw, so that a box it loses for a few frames
still brakes the car.

The network's free-distance head reads, per candidate offset, how far the car can go before an
obstacle (inf: nothing within its range). On the evaluation's collision trials it often saw the
box 20-30 m ahead and then read "clear" for several frames while the box came closer (a dark box
on a dark road, a box leaving the view at a few metres): misses, not a bias in its readings.

Each offset's latest finite reading is kept as the route arc length where the obstacle begins
(the car's arc length plus the reading), for `hold` seconds. Where the head now reads clear on an
offset, that remembered obstacle is used instead while it is still ahead of the car. A finite
reading now always wins, and the latest one is kept, not the nearest: a lead car seen moving away
must not be replaced by where it was (its remembered start would close in at the car's own
speed). A reading is forgotten once the car has moved `max_shift` sideways from where it was read:
every candidate's path starts at the car, so after a sidestep an offset's path runs elsewhere.
LVD-NMPC caps its speed with these distances and swaps candidates on the head's readings now
(`control.policies.lvd_nmpc`)."""

from __future__ import annotations

import numpy as np

from control.policies.interface import FloatArray

# m: the car's arc length falling by more than this is a loop's wrap or a pose jump (the smoothed
# pose does not run back); the remembered starts were measured on the old arc lengths
RUN_BACK = 5.0
HOLD = 1.0  # s: a remembered reading is used this long (10 frames at 10 Hz; a miss run is 2-8 frames)
# m: a remembered reading counts only while the car is this close to the lateral offset it was
# read from: each offset's path starts at the car, so a sidestep moves where it runs
MAX_SHIFT = 0.5


class FreeMemory:
    """Free distances with the head's recent misses filled from its earlier readings."""

    def __init__(self, hold: float = HOLD, max_shift: float = MAX_SHIFT) -> None:
        if not (hold >= 0.0 and max_shift >= 0.0):
            raise ValueError(f"FreeMemory needs hold >= 0 s and max_shift >= 0 m, got {hold}, {max_shift}")
        self.hold = hold
        self.max_shift = max_shift
        self._d: FloatArray | None = None  # [J] m, the car's lateral offset at each remembered reading
        self._start: FloatArray | None = None  # [J] arc length m where each offset's last seen obstacle begins
        self._seen: FloatArray | None = None  # [J] frame stamp s of that reading (-inf: none)
        self._last: tuple[float, FloatArray] | None = None  # (frame stamp, the answer for it)
        self._s0 = -np.inf  # m: the car's arc length at the last frame
        self.filled = 0  # frames where a remembered reading replaced a clear one (how often the head misses)

    def reset(self) -> None:
        self._start = self._seen = self._d = None
        self._last = None
        self._s0 = -np.inf

    def update(self, stamp: float, s0: float, free: FloatArray, d0: float = 0.0) -> FloatArray:
        """[J] free distances (m) for the frame at `stamp` s, the car at arc length `s0` m on the
        route, `d0` m to the left of it: the head's `free` where finite, else its last finite
        reading of that offset within `hold` s, less the distance driven since, while still ahead
        and the car within `max_shift` of where it was then (inf where none). A frame given
        again (the policy ticks faster than the camera) gets the same answer; an earlier stamp (a
        replay's restart), an arc length run back (a loop's wrap, a pose jump) or another number
        of offsets clears the memory."""
        if self._last is not None and self._last[0] == stamp:
            return self._last[1]
        now = np.asarray(free, dtype=float)
        start, seen_at, d = self._start, self._seen, self._d
        if (
            start is None
            or seen_at is None
            or d is None
            or start.shape != now.shape
            or stamp < np.max(seen_at)
            or s0 < self._s0 - RUN_BACK
        ):
            start, seen_at, d = np.full(now.shape, np.inf), np.full(now.shape, -np.inf), np.zeros(now.shape)
        self._s0 = s0
        seen = np.isfinite(now)
        ahead = start - s0  # m from the car to each remembered obstacle
        recall = ~seen & (stamp - seen_at <= self.hold) & (ahead > 0.0)  # passed (or reached): forgotten
        recall &= np.abs(d0 - d) <= self.max_shift
        out: FloatArray = np.where(recall, ahead, now)
        self.filled += int(recall.any())
        self._start = np.where(seen, now + s0, start)
        self._seen = np.where(seen, stamp, seen_at)
        self._d = np.where(seen, d0, d)
        self._last = (stamp, out)
        return out


__all__ = ["HOLD", "FreeMemory"]
