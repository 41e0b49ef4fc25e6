"""The 100 Hz command sender: safety envelope -> E2E-stamped CAN frames, plus the heartbeat.

Every tick builds new frames (fresh alive counter and CRC) from the envelope's output, so a hung
controller shows up at the ECUs as a timeout, never as a frozen frame replayed by the kernel's
broadcast manager. The tick runs in its own thread (`PeriodicThread`), not on the event loop.
bench/can_cadence.py, p99 jitter idle / with a 3 ms step on the loop every 20 ms (and the 0.5 ms
GIL switch interval `lvd` sets): this thread 0.3 / 0.7 ms; an asyncio task 1.6 / 4.6 ms (epoll's
1 ms timer granularity, then the step itself); python-can's `send_periodic(modifier_callback=...)`
0.3 / 0.8 ms, but it blocks on a full transmit queue, logs a traceback per failed frame, sends
missed ticks in a burst and is bound to one bus object (it cannot follow a reconnect).

Thread safety: the envelope is only touched under `lock` (the tick thread steps it; the event
loop engages, disengages and degrades it); `request` is replaced atomically (latest wins), with
the time it was handed over (`time.monotonic()`, the tick's clock).

Liveness: with `max_request_age` set (the daemon: a few control periods), an ENGAGED tick whose
request is older than that degrades the envelope on that very tick (counted `stale_request`): a
hung or dead controller starts the minimum-risk stop here, in the sender thread, instead of its
last request being re-sent with fresh E2E counters forever.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from bridge.can.link import CanLink
from bridge.can.safety import ActuatorRequest, EngagementState, EnvelopeOutput, SafetyEnvelope
from bridge.runtime.periodic import PeriodicThread, TickStats
from vehicle.can_db import (
    CONTROLLER_HEARTBEAT,
    LONGITUDINAL_COMMAND,
    STEERING_COMMAND,
    FrameEncoder,
    frame_spec,
)

SEND_TIME_HISTORY = 6000  # last 60 s of tick times at 100 Hz, for cadence statistics
# s, the least time between a tick and an event-triggered send (AUTOSAR COM's minimum delay time):
# one tick's three frames take ~0.4 ms on a 500 kbit/s bus; 2 ms made one kick in five wait ~1 ms
MIN_SEND_GAP = 0.001


def _frame(encoder: FrameEncoder, signals: dict[str, float | int]) -> can.Message:
    return can.Message(
        arbitration_id=encoder.spec.frame_id,
        data=encoder.encode(signals),
        is_extended_id=False,
    )


@dataclass
class CommandSender:
    """Sends the envelope's output every command period and the heartbeat at its own period."""

    link: CanLink
    envelope: SafetyEnvelope
    send_times: deque[float] = field(default_factory=lambda: deque(maxlen=SEND_TIME_HISTORY))
    last_output: EnvelopeOutput | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    # observer called in the sender thread after each tick's frames: (request used, envelope output)
    on_tick: Callable[[ActuatorRequest | None, EnvelopeOutput], None] | None = None
    priority: int | None = None  # SCHED_FIFO priority of the sender thread where permitted
    # per entry of send_times: whether that send was event-triggered (`kick`), for cadence statistics
    send_kicked: deque[bool] = field(default_factory=lambda: deque(maxlen=SEND_TIME_HISTORY))
    max_request_age: float | None = None  # s; None: requests never age (a bench, the E2E rig)
    counters: Counter[str] = field(default_factory=Counter)  # "stale_request": degrades for an old request

    def __post_init__(self) -> None:
        self._steering = FrameEncoder(frame_spec(STEERING_COMMAND))
        self._longitudinal = FrameEncoder(frame_spec(LONGITUDINAL_COMMAND))
        self._heartbeat = FrameEncoder(frame_spec(CONTROLLER_HEARTBEAT))
        self.period = self._steering.spec.period  # s, from the DBC
        self._heartbeat_every = max(1, round(self._heartbeat.spec.period / self.period))
        self._count = 0
        self._thread: PeriodicThread | None = None
        # the latest controller request and when it was handed over (time.monotonic(), s), replaced whole
        self._latest: tuple[ActuatorRequest | None, float | None] = (None, None)

    @property
    def request(self) -> ActuatorRequest | None:
        """The latest controller request (latest wins)."""
        return self._latest[0]

    @request.setter
    def request(self, request: ActuatorRequest | None) -> None:
        self._latest = (request, time.monotonic())

    def hold(self) -> None:
        """Hold the output (request None) without making the request younger: a controller that
        only produces unusable outputs still ages out."""
        self._latest = (None, self._latest[1])

    def request_age(self, now: float) -> float | None:
        """s since the latest request was handed over (None: never)."""
        stamp = self._latest[1]
        return None if stamp is None else max(0.0, now - stamp)

    @property
    def stats(self) -> TickStats:
        return self._thread.stats if self._thread is not None else TickStats()

    def tick(self, now: float) -> EnvelopeOutput:
        """One command period, or an event-triggered send: run the envelope and send its output."""
        request, stamp = self._latest
        # an event-triggered send moves the actuators only as far as the time since the last frame
        # allows; a cyclic tick is one period (the schedule's, so a late tick's successor does not
        # lose the time the late one could not make up)
        kicked = self._thread is not None and self._thread.kicked
        elapsed = now - self.send_times[-1] if kicked and self.send_times else None
        with self.lock:
            limit = self.max_request_age
            if limit is not None and self.envelope.state is EngagementState.ENGAGED:
                age = None if stamp is None else now - stamp
                if age is None or age > limit:
                    self.counters["stale_request"] += 1
                    shown = "no request" if age is None else f"{1e3 * age:.0f} ms old"
                    self.envelope.degrade(f"stale control request ({shown}, limit {1e3 * limit:.0f} ms)")
            out = self.envelope.step(request, elapsed)
        enable = int(out.enable)
        self.link.send(_frame(self._steering, {"Enable": enable, "SteeringAngleCmd": out.steer_angle}))
        self.link.send(_frame(self._longitudinal, {"Enable": enable, "TargetSpeed": out.speed}))
        if self._count % self._heartbeat_every == 0:
            self.link.send(_frame(self._heartbeat, {"State": int(out.state)}))
        self._count += 1
        self.send_times.append(now)
        self.send_kicked.append(kicked)
        self.last_output = out
        if self.on_tick is not None:
            self.on_tick(request, out)
        return out

    def kick(self) -> None:
        """Send the current request now rather than at the next tick (a command that carries a new
        vision output); the cycle continues a period after it. No-op before start()."""
        if self._thread is not None:
            self._thread.kick()

    def start(self) -> None:
        """Start ticking in the sender thread."""
        if self._thread is None:
            self._thread = PeriodicThread(
                self.period, self.tick, name="can-commands", priority=self.priority, min_gap=MIN_SEND_GAP
            )
            self._thread.start()

    def stop(self) -> None:
        """Stop the sender thread (waits for the tick in progress)."""
        if self._thread is not None:
            self._thread.stop()
