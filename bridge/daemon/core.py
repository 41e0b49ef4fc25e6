"""What the daemon's components share: settings, the policy, the CAN bridge, health, counters, the log.

Execution context: the event loop owns everything here that changes (`health`, `counters`,
`loop`, `log` once set at start-up); other threads only use the thread-safe parts: `latency`
(its samples under a lock), `log` (`LogWriter.write_*` only enqueue, under the writer's lock),
`bridge.request` / `bridge.sender.kick` (the request replaced whole) and `bridge.status`'s frozen
`EcuStatus` values (replaced whole by the loop). `event` may be called from the loop only
(it writes to the log, which is thread-safe, but the daemon's events are the loop's).
"""

from __future__ import annotations

import asyncio
import collections
import logging
from dataclasses import dataclass, field
from typing import Any

from bridge.can.can_bridge import CanBridge
from bridge.daemon.config import DaemonSettings
from bridge.daemon.health import HealthMonitor, InputMonitor
from bridge.daemon.latency import LatencyStats
from bridge.record.log_writer import LogWriter
from control.policies.interface import DrivingPolicy
from vehicle.params import VehicleParams

log = logging.getLogger("bridge.daemon.daemon")  # one logger name for the daemon's messages, as before


def input_monitors(settings: DaemonSettings) -> HealthMonitor:
    """The health monitor of the three inputs and the vision output, from the settings."""
    h, r = settings.health, settings.rates
    return HealthMonitor(
        [
            InputMonitor(
                "camera", r.camera_hz, stale_periods=h.camera_stale_frames, min_rate_fraction=h.min_rate_fraction
            ),
            InputMonitor(
                "odometry", r.odometry_hz, stale_periods=h.stale_periods, min_rate_fraction=h.min_rate_fraction
            ),
            InputMonitor("route", None, stale_after_s=h.route_stale_s),
            # the perception's output, fed by every frame perceived (fresh or skipped by the
            # network's rate): garbage frames keep the camera arriving, not the vision
            InputMonitor("vision", None, stale_after_s=h.vision_stale_s),
        ]
    )


@dataclass
class Core:
    """The parts every component of the daemon uses."""

    settings: DaemonSettings
    policy: DrivingPolicy
    params: VehicleParams
    bridge: CanBridge
    health: HealthMonitor
    latency: LatencyStats = field(default_factory=LatencyStats)
    counters: collections.Counter[str] = field(default_factory=collections.Counter)  # loop only
    log: LogWriter | None = None  # set at start-up when logging is on
    loop: asyncio.AbstractEventLoop | None = None  # set at start-up

    def event(self, level: str, source: str, text: str, **data: Any) -> None:
        """An operator-facing event: the Python log and `/events` in the MCAP log."""
        getattr(log, "warning" if level == "warning" else level if level in ("info", "error", "debug") else "info")(
            "%s: %s", source, text
        )
        if self.log is not None:
            self.log.write_event(level, source, text, data=data or None)
