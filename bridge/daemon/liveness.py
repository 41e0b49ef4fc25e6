"""Liveness of control: is the control path still producing usable commands?

Execution context: the event loop (the control task marks its iterations, the loop's bookkeeping
counts each step's outcome, the supervision asks). The one value from another thread is when the
control thread's running step began (`ControlStep.busy_since`, `Shared`).

Three problems, each a fault the supervisor raises (bridge/daemon/health.py):

- `CONTROL_HUNG`: a control step has been running for longer than the control timeout, or the
  control task has not come round for that long (a hang, where a slow solve meets the MPC's
  deadline and falls back);
- `CONTROL_INVALID`: `invalid_steps` non-finite or failed control outputs in a row (one is held:
  the request is not refreshed, so it ages);
- `CONTROL_STALE`: the CAN sender's request is older than the control timeout (the sender degrades
  on its own tick; this reports it and is its cause check).

The timeout is `health.control_timeout_periods` control periods (10: 0.2 s at 50 Hz), well above
the MPC's 2-period deadline and a vision step's jitter, and short against a drift off the lane.
"""

from __future__ import annotations

import time

from bridge.can.sender import CommandSender
from bridge.runtime.handoff import Shared


class ControlLiveness:
    """The control path's liveness, from the loop's and the control thread's marks."""

    def __init__(
        self, timeout_s: float, invalid_steps: int, busy_since: Shared[float | None], sender: CommandSender
    ) -> None:
        self.timeout_s = timeout_s  # s
        self.invalid_steps = invalid_steps
        self._busy_since = busy_since  # control thread -> here: when the running step began
        self._sender = sender
        self.task_alive_at: float | None = None  # time.monotonic() of the control task's last round
        self.bad_in_row = 0  # consecutive non-finite or failed control outputs
        self.last_bad = ""  # what the last one was

    def task_round(self) -> None:
        """The control task came round (each iteration of its loop)."""
        self.task_alive_at = time.monotonic()

    def on_step(self, ok: bool, what: str = "") -> bool:
        """A control step's outcome; True when it makes `invalid_steps` bad ones in a row."""
        if ok:
            self.bad_in_row = 0
            return False
        self.bad_in_row += 1
        self.last_bad = what
        return self.bad_in_row >= self.invalid_steps

    def invalid(self) -> str | None:
        """The bad outputs in a row, while the last step was bad (a cause of CONTROL_INVALID)."""
        if self.bad_in_row == 0:
            return None
        return f"{self.bad_in_row} bad control output(s) in a row (limit {self.invalid_steps}): {self.last_bad}"

    def hung(self, now: float | None = None) -> str | None:
        """A step running, or the control task silent, for longer than the timeout (CONTROL_HUNG)."""
        now = time.monotonic() if now is None else now
        busy = self._busy_since.get()
        if busy is not None and now - busy > self.timeout_s:
            return f"control step running for {1e3 * (now - busy):.0f} ms (limit {1e3 * self.timeout_s:.0f} ms)"
        seen = self.task_alive_at
        if seen is not None and now - seen > self.timeout_s:
            return f"control task silent for {1e3 * (now - seen):.0f} ms (limit {1e3 * self.timeout_s:.0f} ms)"
        return None

    def stale(self, now: float | None = None) -> str | None:
        """The CAN sender's request older than the timeout (CONTROL_STALE's cause)."""
        age = self._sender.request_age(time.monotonic() if now is None else now)
        if age is None:
            return "no control request yet"
        if age > self.timeout_s:
            return f"control request {1e3 * age:.0f} ms old (limit {1e3 * self.timeout_s:.0f} ms)"
        return None

    def alive(self, now: float | None = None) -> bool:
        """For the watchdog: the control path is not hung (a daemon waiting for inputs is alive)."""
        return self.hung(now) is None
