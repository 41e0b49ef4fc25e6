"""Odometry plausibility beyond the wire's checks: no reverse, no teleport, and its speed against
the powertrain ECU's.

- A speed below `-MAX_REVERSE` m/s: the car has no reverse under control (the envelope never
  commands one) and odometry noise is a few tenths of a m/s at most ("reverse").
- A position farther from the last accepted one than the speeds allow over the stamps' interval
  plus `JUMP_MARGIN` ("teleport"). A localization that really re-anchored (a relocalization) sends
  positions that agree with each other: after `REBASE_AFTER` such rejected samples in a row the
  stream follows them (`rebased`); a real sample in between ends the run, so a forger interleaved
  with the localization never moves it.
- Its speed against the powertrain ECU's measured speed: off by more than `SPEED_TOLERANCE`
  (m/s, or that share of the speed) for `MISMATCH_S` while both report is a latched fault
  (`SPEED_MISMATCH`): one of them is wrong, and the controller would plan from it.
"""

from __future__ import annotations

import math

from bridge.runtime.sustained import Sustained
from bridge.wire.agreeing_run import AgreeingRun
from bridge.wire.messages import Odometry

MAX_REVERSE = 1.0  # m/s: the passenger car's odometry noise is 0.15 m/s (sigma)
JUMP_MARGIN = 2.0  # m beyond what the speeds cover: 20 sigma of the passenger car's position noise
REBASE_AFTER = 10  # rejected samples in a row that agree: 0.1 s at 100 Hz
SPEED_TOLERANCE = 2.0  # m/s (or SPEED_SHARE of the speed, the larger): the powertrain lags its command
SPEED_SHARE = 0.2
MISMATCH_S = 1.0  # s the speeds must disagree before it is a fault


class OdometryChecks:
    """Reverse and teleport checks of one odometry stream (loop only)."""

    def __init__(self) -> None:
        self._last: Odometry | None = None  # the last accepted sample
        self._run: AgreeingRun[Odometry] = AgreeingRun(REBASE_AFTER, lambda a, b: not _jumped(a, b))

    @property
    def rebased(self) -> int:
        """Relocalizations followed."""
        return self._run.completed

    @property
    def run_length(self) -> int:
        """Rejected teleports in the current run (1: the first of a jump)."""
        return len(self._run)

    def check(self, msg: Odometry) -> str | None:
        """None when `msg` is plausible (then it is the new reference), else the reason."""
        if msg.speed < -MAX_REVERSE:
            return "reverse"
        last = self._last
        if last is not None and _jumped(last, msg) and not self._run.add(msg):
            return "teleport"
        self._run.clear()
        self._last = msg
        return None


def _jumped(a: Odometry, b: Odometry) -> bool:
    dt = max(0.0, b.stamp - a.stamp)
    reach = (max(abs(a.speed), abs(b.speed)) + 1.0) * dt + JUMP_MARGIN  # m
    return math.hypot(b.x - a.x, b.y - a.y) > reach


class SpeedCrossCheck:
    """Odometry's speed against the powertrain's measured speed, over time (loop only)."""

    def __init__(self) -> None:
        self._apart = Sustained(MISMATCH_S)

    def update(self, now: float, odometry_speed: float, ecu_speed: float | None) -> str | None:
        """The fault's detail once they have disagreed for MISMATCH_S, else None."""
        if ecu_speed is None or not math.isfinite(ecu_speed):
            self._apart.reset()
            return None
        tolerance = max(SPEED_TOLERANCE, SPEED_SHARE * max(abs(odometry_speed), abs(ecu_speed)))
        held = self._apart.update(now, abs(odometry_speed - ecu_speed) > tolerance)
        if held is None:
            return None
        return f"odometry {odometry_speed:.2f} m/s, powertrain {ecu_speed:.2f} m/s for {held:.1f} s"
