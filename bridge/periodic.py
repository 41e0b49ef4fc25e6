"""Drift-free periodic ticks with missed-tick accounting: on the asyncio loop or in a thread.

Deadlines are absolute (start + k * period), so no drift accumulates. When a tick comes so late
that the next deadline has passed too, the late deadlines are skipped and counted instead of
being caught up in a burst (a burst of stale commands looks like a "delay" fault to an ECU).
Both clocks are `time.monotonic`, the asyncio loop's clock, so timestamps compare across them.
"""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

# s: how soon a thread that is busy in Python hands the GIL to a due tick thread (CPython's
# default, 5 ms, let a 3 ms step on the loop push the 100 Hz tick's p99 jitter to ~3 ms;
# 0.5 ms brought it to ~0.7 ms in bench/can_cadence.py)
GIL_SWITCH_INTERVAL = 0.0005


def prefer_timely_threads() -> None:
    """Process-wide: shorten the GIL switch interval. Called by the process entry points only."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)


@dataclass
class TickStats:
    ticks: int = 0
    missed: int = 0  # deadlines skipped because the tick ran a whole period or more late
    errors: int = 0  # exceptions raised by a thread tick callback


def _check_period(period: float) -> None:
    if not (period > 0 and math.isfinite(period)):
        raise ValueError(f"period must be a positive number of seconds, got {period}")


def _next_index(k: int, start: float, now: float, period: float, stats: TickStats) -> int:
    """Index of the next deadline after tick k, skipping (and counting) those already overdue."""
    late = int((now - start) / period) - k
    if late > 1:
        stats.missed += late - 1
        return k + late
    return k + 1


async def ticks(period: float, stats: TickStats | None = None) -> AsyncIterator[float]:
    """Yield the loop time at each deadline, on the event loop."""
    _check_period(period)
    loop = asyncio.get_running_loop()
    stats = stats if stats is not None else TickStats()
    start = loop.time()
    k = 0
    while True:
        delay = start + k * period - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        stats.ticks += 1
        yield loop.time()
        k = _next_index(k, start, loop.time(), period, stats)


class PeriodicThread:
    """Calls `callback(now)` at each deadline from a dedicated thread, independent of the
    event loop's load (epoll's 1 ms timer granularity alone costs the loop ~1.5 ms p99 jitter)."""

    def __init__(self, period: float, callback: Callable[[float], object], name: str) -> None:
        _check_period(period)
        self.period = period
        self.stats = TickStats()
        self._callback = callback
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self._stop.is_set():
            delay = start + k * self.period - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            self.stats.ticks += 1
            try:
                self._callback(time.monotonic())
            except Exception:  # a tick must never kill the sender; counted and logged once a second
                self.stats.errors += 1
                if self.stats.errors == 1 or self.stats.errors % round(1 / self.period) == 0:
                    log.exception("tick callback failed (%d failures)", self.stats.errors)
            k = _next_index(k, start, time.monotonic(), self.period, self.stats)
