"""Plausibility checks of what the controller receives on CAN: the steering actuator follows its
command, and nobody else sends our command frames.

- `SteeringTracking`: the measured front-wheel angle against what a healthy actuator would show for
  the angles we commanded (the preset's first-order lag and rate limit, as the steering ECU's own
  model): a stuck, runaway or hijacked actuator drifts away from it. Judged only while our output
  is enabled and the ECU reports ACTIVE (its safe state is a fault of its own); the expectation
  restarts from the measured angle otherwise.
- `ForeignFrames`: a frame on one of our own command IDs that this process did not send (panda's
  "relay malfunction"): another node, or a gateway or harness that still forwards the stock
  controller's traffic, competes with our commands. The receiving socket never gets its own
  frames back (python-can's `receive_own_messages=False`, the default); an echo marked
  `is_rx=False` is ours and ignored.

Pure: times are the caller's (the loop's, s).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import can

from vehicle.can_db import CONTROLLER_HEARTBEAT, LONGITUDINAL_COMMAND, STEERING_COMMAND, frame_spec
from vehicle.params import VehicleParams

# rad: the disagreement a healthy actuator never shows for this long: 20x the DBC's 1e-4 rad
# resolution and ~3 deg at the road wheel, well above the simulated ECU's tracking (< 1e-3 rad)
STEER_MISMATCH_RAD = 0.05
# s: the command-to-status delay the expectation cannot see (a 10 ms command tick, the 10 ms status
# period, reception); at full steering rate the measured angle lags by max_steer_rate * this
STATUS_DELAY_S = 0.03
# s: how long the disagreement must last: longer than a command ramp's start-up transient and
# twice the ECUs' 100 ms command timeout, short against the seconds of a drift off the lane
STEER_MISMATCH_WINDOW_S = 0.2
# s: a foreign frame keeps its fault's cause present this long after the last one (an engage is
# refused while another sender is still on the bus)
FOREIGN_QUIET_S = 1.0

OWN_COMMANDS = (STEERING_COMMAND, LONGITUDINAL_COMMAND, CONTROLLER_HEARTBEAT)


def _lag(value: float, target: float, dt: float, time_constant: float, max_rate: float) -> float:
    """First-order lag towards `target` over `dt` (s), its rate clipped to `max_rate` (rad/s)."""
    change = (target - value) * (1.0 - math.exp(-dt / time_constant))
    limit = max_rate * dt
    return value + min(limit, max(-limit, change))


@dataclass
class SteeringTracking:
    """Measured vs expected steering angle; `update` reports a disagreement that outlasted the window."""

    params: VehicleParams
    threshold: float = field(init=False)  # rad
    expected: float | None = None  # rad, what a healthy actuator would measure now
    disagree_since: float | None = None  # s, start of the current disagreement
    faults: int = 0  # disagreements that outlasted the window
    error: float = 0.0  # rad, |measured - expected| at the last judged frame
    _time: float | None = None

    def __post_init__(self) -> None:
        self.threshold = STEER_MISMATCH_RAD + self.params.max_steer_rate * STATUS_DELAY_S

    def reset(self) -> None:
        self.expected = self._time = self.disagree_since = None

    def update(self, now: float, commanded: float, measured: float, judged: bool) -> str | None:
        """One steering status frame at `now`: the angle we command (rad), the measured one (rad),
        whether to judge it (our output enabled, the ECU ACTIVE). A detail once the disagreement
        has lasted STEER_MISMATCH_WINDOW_S (every frame after that too), else None."""
        if not (judged and math.isfinite(commanded) and math.isfinite(measured)):
            self.reset()
            return None
        p = self.params
        if self.expected is None or self._time is None:
            self.expected = measured
        else:
            dt = max(0.0, now - self._time)
            self.expected = _lag(self.expected, commanded, dt, p.steer_time_constant, p.max_steer_rate)
        self._time = now
        self.error = abs(measured - self.expected)
        if self.error <= self.threshold:
            self.disagree_since = None
            return None
        if self.disagree_since is None:
            self.disagree_since = now
        if now - self.disagree_since < STEER_MISMATCH_WINDOW_S:
            return None
        self.faults += 1
        return (
            f"steering measured {measured:+.4f} rad, expected {self.expected:+.4f} rad for the commanded "
            f"{commanded:+.4f} rad: {self.error:.4f} rad off (limit {self.threshold:.4f}) for "
            f"{now - self.disagree_since:.2f} s"
        )

    def present(self) -> str | None:
        """The disagreement, while it lasts (the cause of the fault is still there)."""
        if self.disagree_since is None:
            return None
        return f"steering {self.error:.4f} rad off its expected angle (limit {self.threshold:.4f})"


@dataclass
class ForeignFrames:
    """Frames on our own command IDs that we did not send, by frame name."""

    counts: Counter[str] = field(default_factory=Counter)
    last_time: float | None = None  # s, the newest one

    def __post_init__(self) -> None:
        self._names = {frame_spec(name).frame_id: name for name in OWN_COMMANDS}

    def on_frame(self, msg: can.Message, now: float) -> str | None:
        """The frame's name when it is a foreign frame on one of our IDs, else None."""
        name = self._names.get(msg.arbitration_id)
        if name is None or msg.is_extended_id or msg.is_error_frame or not msg.is_rx:
            return None
        self.counts[name] += 1
        self.last_time = now
        return name

    def present(self, now: float) -> str | None:
        """Foreign frames seen within FOREIGN_QUIET_S of `now` (the cause still there)."""
        if self.last_time is None or now - self.last_time >= FOREIGN_QUIET_S:
            return None
        seen = ", ".join(f"{name} x{n}" for name, n in sorted(self.counts.items()))
        return f"foreign frames on our command IDs within {FOREIGN_QUIET_S:g} s ({seen})"
