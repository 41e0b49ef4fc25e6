"""Input health and latched faults of the daemon: openpilot's `alive` / `freq_ok` idea.

An input is *alive* while its newest valid message is younger than `stale_periods` expected
periods (docs/architecture.md: about 10 for odometry, a few frames for the camera) and *freq_ok* while the
rate of valid messages measured over a sliding window is at least `min_rate_fraction` of the
expected rate. Faults (`mpc_failing`, `ecu_fault`, `can_lost`, ...) latch: once raised they stay
until cleared explicitly. Any stale, slow or never-seen input or any latched fault is a reason to
be degraded (the daemon then brings the vehicle to a minimum-risk stop).

Pure: no asyncio, no clock of its own. Every time is the caller's `time.monotonic()`, in seconds.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

from bridge.wire.messages import InputHealth

DEFAULT_STALE_PERIODS = 10.0  # expected periods without a valid message before an input is stale
CAMERA_STALE_PERIODS = 4.0  # camera: stale after a few frames
DEFAULT_MIN_RATE_FRACTION = 0.8  # freq_ok below 80 % of the expected rate (openpilot's 0.8)
MIN_WINDOW_S = 1.0  # s, the shortest rate window
MIN_WINDOW_MESSAGES = 5  # a slow input's window still spans this many expected periods
MAX_RATE_FACTOR = 4  # the window holds stamps for up to 4x the expected rate (bounded memory)
MIN_RATE_SAMPLES = 3  # messages needed before the rate is judged during warm-up

# Fault names the daemon raises (any other non-empty name works too).
MPC_FAILING = "mpc_failing"
ECU_FAULT = "ecu_fault"
CAN_LOST = "can_lost"
STEERING_MISMATCH = "ecu_steering_mismatch"  # measured steering off its command (bridge.can.rx_checks)
FOREIGN_FRAME = "can_foreign_frame"  # a frame on our command IDs that we did not send
CONTROL_STALE = "control_stale"  # the CAN sender's request outlived its maximum age
CONTROL_INVALID = "control_invalid"  # consecutive non-finite or failed control outputs
CONTROL_HUNG = "control_hung"  # a control step (or the control task) has not finished in time
LOG_FAILED = "log_failed"  # the log writer thread failed: nothing is recorded any more
SPEED_MISMATCH = "odometry_speed_mismatch"  # odometry's speed off the powertrain ECU's (odometry_checks)

# a fault's cause, checked at an engage: the present problem, or None once it is gone
FaultCause = Callable[[], str | None]


class SubscriberCounts(Protocol):
    """The cumulative counters of a subscriber (`bridge.zenoh.pubsub.LatestSubscriber` has them)."""

    @property
    def received(self) -> int: ...
    @property
    def last_receive_time(self) -> float | None: ...  # time.monotonic() of the newest accepted message
    @property
    def rejected(self) -> Mapping[str, int]: ...
    @property
    def dropped(self) -> int: ...


@dataclass(frozen=True)
class InputState:
    """One input at one instant. `age_s` is None before the first valid message."""

    name: str
    alive: bool
    freq_ok: bool
    rate_hz: float
    age_s: float | None
    received: int  # valid messages
    invalid: int  # rejected messages, all reasons
    dropped: int  # valid messages a slow consumer never used
    expected_hz: float | None
    stale_after_s: float | None
    warming_up: bool = False  # fewer than MIN_RATE_SAMPLES messages in the first window
    invalid_by_reason: dict[str, int] = field(default_factory=dict)

    @property
    def healthy(self) -> bool:
        return self.alive and self.freq_ok

    def problems(self) -> list[str]:
        """Why the input is not healthy, readable; empty when it is."""
        if self.age_s is None:
            return [f"{self.name}: no valid message yet"]
        problems = []
        if not self.alive:  # then its rate says nothing new
            assert self.stale_after_s is not None
            problems.append(
                f"{self.name}: stale ({self.age_s:.3f} s since the last valid, limit {self.stale_after_s:.3f} s)"
            )
        elif self.warming_up:
            problems.append(f"{self.name}: rate not measured yet ({self.received} message(s))")
        elif not self.freq_ok and self.expected_hz is not None:
            problems.append(f"{self.name}: rate {self.rate_hz:.1f} Hz, expected {self.expected_hz:g} Hz")
        return problems


class InputMonitor:
    """Freshness and rate of one input stream.

    Stale `stale_periods / expected_hz` s after the newest valid message, or `stale_after_s` when
    given. `expected_hz=None` is an on-change input (the route): no rate check, and never stale
    unless `stale_after_s` is given. `window_s` defaults to max(1 s, 5 expected periods). At most
    `MAX_RATE_FACTOR * expected_hz * window_s` stamps are kept; a faster flood is measured from
    the span of the kept stamps instead. After an outage, freq_ok returns once the window holds
    `min_rate_fraction` of its expected messages again (0.8 s of a steady stream in a 1 s window).
    """

    def __init__(
        self,
        name: str,
        expected_hz: float | None,
        *,
        stale_periods: float = DEFAULT_STALE_PERIODS,
        min_rate_fraction: float = DEFAULT_MIN_RATE_FRACTION,
        window_s: float | None = None,
        stale_after_s: float | None = None,
    ) -> None:
        if not name:
            raise ValueError("an input needs a name")
        if expected_hz is not None and not (math.isfinite(expected_hz) and expected_hz > 0):
            raise ValueError(f"{name}: expected_hz must be a positive number or None, got {expected_hz!r}")
        if stale_after_s is not None and not (math.isfinite(stale_after_s) and stale_after_s > 0):
            raise ValueError(f"{name}: stale_after_s must be positive or None, got {stale_after_s!r}")
        if not (math.isfinite(stale_periods) and stale_periods > 0):
            raise ValueError(f"{name}: stale_periods must be positive, got {stale_periods!r}")
        if not 0.0 <= min_rate_fraction <= 1.0:
            raise ValueError(f"{name}: min_rate_fraction must be within [0, 1], got {min_rate_fraction!r}")
        if window_s is None:
            window_s = MIN_WINDOW_S if expected_hz is None else max(MIN_WINDOW_S, MIN_WINDOW_MESSAGES / expected_hz)
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"{name}: window_s must be positive, got {window_s!r}")
        self.name = name
        self.expected_hz = expected_hz
        if stale_after_s is None and expected_hz is not None:
            stale_after_s = stale_periods / expected_hz
        self.stale_after_s = stale_after_s
        self.min_rate_hz = 0.0 if expected_hz is None else min_rate_fraction * expected_hz
        self.window_s = window_s
        capacity = (
            2 if expected_hz is None else max(MIN_RATE_SAMPLES, math.ceil(MAX_RATE_FACTOR * expected_hz * window_s))
        )
        self._stamps: deque[float] = deque(maxlen=capacity)
        self.first_stamp: float | None = None
        self.newest_stamp: float | None = None
        self.received = 0
        self.invalid: Counter[str] = Counter()
        self.dropped = 0
        self._synced_received = 0  # a subscriber's totals at the last `sync`
        self._synced_dropped = 0
        self._synced_rejected: dict[str, int] = {}

    def on_message(self, stamp_monotonic: float, valid: bool = True) -> None:
        """A message arrived at `stamp_monotonic` (s); an invalid one counts as reason "invalid".

        A stamp older than the newest one is taken as the newest (the caller's clock is monotonic)."""
        if not math.isfinite(stamp_monotonic):
            raise ValueError(f"{self.name}: stamp must be finite, got {stamp_monotonic!r}")
        if not valid:
            self.on_invalid("invalid")
            return
        if self.newest_stamp is not None and stamp_monotonic < self.newest_stamp:
            stamp_monotonic = self.newest_stamp
        if self.first_stamp is None:
            self.first_stamp = stamp_monotonic
        self.newest_stamp = stamp_monotonic
        self._stamps.append(stamp_monotonic)
        self.received += 1

    def on_invalid(self, reason: str, count: int = 1) -> None:
        """`count` messages rejected for `reason` (e.g. a DecodeError's reason)."""
        if count < 0:
            raise ValueError(f"{self.name}: count must not be negative, got {count}")
        self.invalid[reason or "unknown"] += count

    def on_dropped(self, count: int = 1) -> None:
        """`count` valid messages were never used (overwritten by a newer one)."""
        if count < 0:
            raise ValueError(f"{self.name}: count must not be negative, got {count}")
        self.dropped += count

    def sync(self, source: SubscriberCounts) -> None:
        """Take the news from a subscriber's cumulative counters (a `bridge.zenoh.pubsub.LatestSubscriber`):
        messages accepted since the last sync are recorded at its `last_receive_time`, so the rate
        counts every accepted message (also those a latest-wins consumer never saw) to within one
        sync period. Feed a monitor either through `sync` or through `on_message`, not both."""
        received, rejected, dropped = source.received, dict(source.rejected), source.dropped
        if received < self._synced_received or dropped < self._synced_dropped:  # a new subscriber
            self._synced_received, self._synced_dropped, self._synced_rejected = 0, 0, {}
        new = received - self._synced_received
        if new and source.last_receive_time is not None:
            for _ in range(min(new, self._stamps.maxlen or new)):  # more than fit would be pushed out anyway
                self.on_message(source.last_receive_time)
            self.received += new - min(new, self._stamps.maxlen or new)
        for reason, count in rejected.items():
            delta = count - self._synced_rejected.get(reason, 0)
            if delta > 0:
                self.on_invalid(reason, delta)
        self.on_dropped(max(0, dropped - self._synced_dropped))
        self._synced_received, self._synced_rejected, self._synced_dropped = received, rejected, dropped

    def rate_hz(self, now: float) -> float:
        """Valid messages per second over the window ending at `now`.

        During warm-up (first message less than a window ago) it is measured from the intervals
        between the messages so far; 0 with fewer than two."""
        stamps = self._stamps
        while stamps and stamps[0] <= now - self.window_s:
            stamps.popleft()
        if not stamps or self.first_stamp is None:
            return 0.0
        if len(stamps) == stamps.maxlen or now - self.first_stamp < self.window_s:
            # saturated by a flood, or still warming up: from the span of the stamps we have
            span = stamps[-1] - stamps[0]
            return (len(stamps) - 1) / span if span > 0 else 0.0
        return len(stamps) / self.window_s

    def check(self, now: float) -> InputState:
        """The input's state at `now` (s, the same clock as the stamps)."""
        age = None if self.newest_stamp is None else max(0.0, now - self.newest_stamp)
        rate = self.rate_hz(now)
        alive = age is not None and (self.stale_after_s is None or age < self.stale_after_s)
        warming_up = False
        if self.expected_hz is None:
            freq_ok = alive
        else:
            in_first_window = self.first_stamp is not None and now - self.first_stamp < self.window_s
            warming_up = in_first_window and len(self._stamps) < MIN_RATE_SAMPLES
            freq_ok = alive and not warming_up and rate >= self.min_rate_hz
        return InputState(
            name=self.name,
            alive=alive,
            freq_ok=freq_ok,
            rate_hz=rate,
            age_s=age,
            received=self.received,
            invalid=sum(self.invalid.values()),
            dropped=self.dropped,
            expected_hz=self.expected_hz,
            stale_after_s=self.stale_after_s,
            warming_up=warming_up,
            invalid_by_reason=dict(self.invalid),
        )

    def to_input_health(self, now: float) -> InputHealth:
        """The `InputHealth` message at `now`; `freq_ok` and `expected_hz` too once the model has them."""
        state = self.check(now)
        fields: dict[str, object] = {
            "alive": state.alive,
            "age_s": state.age_s,
            "rate_hz": state.rate_hz,
            "rejected": state.invalid,
            "dropped": state.dropped,
            "freq_ok": state.freq_ok,
            "expected_hz": state.expected_hz,
        }
        return InputHealth.model_validate({k: v for k, v in fields.items() if k in InputHealth.model_fields})


@dataclass
class Fault:
    """A latched fault: raised `count` times, first at `since`, last `detail`."""

    name: str
    detail: str
    since: float
    count: int = 1


class HealthMonitor:
    """The daemon's inputs and latched faults; degraded while any reason holds."""

    def __init__(self, inputs: Iterable[InputMonitor] = ()) -> None:
        self._inputs: dict[str, InputMonitor] = {}
        self._faults: dict[str, Fault] = {}
        self.fault_counts: Counter[str] = Counter()  # raised, over the whole run (cleared ones too)
        for monitor in inputs:
            self.add(monitor)

    def add(self, monitor: InputMonitor) -> InputMonitor:
        if monitor.name in self._inputs:
            raise ValueError(f"input {monitor.name!r} is monitored already")
        self._inputs[monitor.name] = monitor
        return monitor

    def __getitem__(self, name: str) -> InputMonitor:
        return self._inputs[name]

    def __iter__(self) -> Iterator[InputMonitor]:
        return iter(self._inputs.values())

    # -- latched faults ---------------------------------------------------------------------

    def raise_fault(self, name: str, now: float, detail: str = "") -> None:
        """Latch fault `name` (again, if it is latched: the detail is updated and counted)."""
        if not name:
            raise ValueError("a fault needs a name")
        self.fault_counts[name] += 1
        fault = self._faults.get(name)
        if fault is None:
            self._faults[name] = Fault(name, detail, now)
        else:
            fault.detail = detail or fault.detail
            fault.count += 1

    def clear_fault(self, name: str) -> bool:
        """Unlatch `name` (an explicit reset); whether it was latched."""
        return self._faults.pop(name, None) is not None

    def clear_faults(self) -> None:
        self._faults.clear()

    def clear_resolved(self, causes: Mapping[str, FaultCause]) -> dict[str, str]:
        """Unlatch every fault whose cause is gone; the remaining ones by name, with their present
        cause (also their detail now). A fault without an entry in `causes` has no cause to check
        and is cleared."""
        remaining: dict[str, str] = {}
        for name, fault in list(self._faults.items()):
            check = causes.get(name)
            cause = check() if check is not None else None
            if cause is None:
                del self._faults[name]
            else:
                fault.detail = f"still present: {cause}"
                remaining[name] = cause
        return remaining

    @property
    def faults(self) -> dict[str, Fault]:
        """The latched faults by name (a copy)."""
        return dict(self._faults)

    # -- the verdict ------------------------------------------------------------------------

    def check(self, now: float) -> dict[str, InputState]:
        return {name: monitor.check(now) for name, monitor in self._inputs.items()}

    def degraded_reasons(self, now: float) -> list[str]:
        """Every reason to be degraded at `now`, readable; empty when healthy."""
        reasons = [problem for state in self.check(now).values() for problem in state.problems()]
        for fault in self._faults.values():
            text = fault.name + (f": {fault.detail}" if fault.detail else "")
            reasons.append(text + (f" (x{fault.count})" if fault.count > 1 else ""))
        return reasons

    def healthy(self, now: float) -> bool:
        return not self.degraded_reasons(now)

    def to_status_inputs(self, now: float) -> dict[str, InputHealth]:
        """`Status.inputs` at `now`."""
        return {name: monitor.to_input_health(now) for name, monitor in self._inputs.items()}

    def status_counters(self) -> dict[str, int]:
        """Counters for `Status.counters`: `<input>.received`, `<input>.invalid.<reason>`,
        `<input>.dropped`, `fault.<name>` (times raised) and `fault.<name>.latched` (0/1)."""
        counters: dict[str, int] = {}
        for name, monitor in self._inputs.items():
            counters[f"{name}.received"] = monitor.received
            counters[f"{name}.dropped"] = monitor.dropped
            for reason, count in sorted(monitor.invalid.items()):
                counters[f"{name}.invalid.{reason}"] = count
        for name, count in sorted(self.fault_counts.items()):
            counters[f"fault.{name}"] = count
            counters[f"fault.{name}.latched"] = int(name in self._faults)
        return counters
