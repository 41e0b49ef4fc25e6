"""The daemon's `Status`: health, counters, stage latencies and live values, at 1 Hz.

Execution context: the event loop (the task `daemon:status`, and `status()` for any caller on the
loop). It owns the status sequence number; it reads the loop's state (health, counters, the
latest vision and control outputs, the supervisor's reasons) and the thread-safe parts (latency
samples, the latest odometry under the inputs' lock, the subscribers' and the camera worker's
counts, which their own threads write as whole ints).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from bridge.daemon.control_loop import ControlLoop
from bridge.daemon.core import Core
from bridge.daemon.inputs import Inputs
from bridge.daemon.supervisor import Supervisor
from bridge.runtime.gc_pauses import GcPauseMonitor
from bridge.runtime.systemd_notify import notify_status
from bridge.wire.messages import CameraFrame, Odometry, Route, Status
from bridge.zenoh.pubsub import LatestSubscriber, Publisher


class StatusReport:
    """Builds the `Status` and publishes it every `rates.status_hz`."""

    def __init__(
        self,
        core: Core,
        inputs: Inputs,
        control: ControlLoop,
        supervisor: Supervisor,
        gc_monitor: GcPauseMonitor,
        camera_overwritten: Callable[[], int],
    ) -> None:
        self._core = core
        self._inputs = inputs
        self._control = control
        self._supervisor = supervisor
        self._gc = gc_monitor
        self._camera_overwritten = camera_overwritten  # frames the perception worker replaced unread
        self._seq = 0
        # set at start-up
        self.pub: Publisher[Status] | None = None
        self.camera_sub: LatestSubscriber[CameraFrame] | None = None
        self.odometry_sub: LatestSubscriber[Odometry] | None = None
        self.route_sub: LatestSubscriber[Route] | None = None

    async def run(self) -> None:
        """Loop task `daemon:status`: on Zenoh, in the log and to systemd."""
        core = self._core
        period = 1.0 / core.settings.rates.status_hz
        while True:
            await asyncio.sleep(period)
            self.publish()

    def publish(self) -> None:
        """One status now: on Zenoh, in the log and to systemd (also right after an engage-key
        command, so that `lvd engage` has its answer without waiting for the next period)."""
        status = self.status()
        if self.pub is not None:
            self.pub.publish(status)
        if self._core.log is not None:
            self._core.log.write(status)
        notify_status(status_line(status))

    def status(self) -> Status:
        core = self._core
        mono = time.monotonic()
        self._sync_rejections()
        counters = dict(core.health.status_counters())
        counters.update({k: int(v) for k, v in core.counters.items()})
        counters.update({f"can.{k}": int(v) for k, v in core.bridge.link.counters.items()})
        counters["can.ecu_status_rejected"] = core.bridge.status.rejected()
        counters["engage.dropped"] = self._supervisor.commands_dropped  # a flood on the engage key
        bridge = core.bridge
        counters.update({f"can.ecu_status_invalid.{k}": int(v) for k, v in bridge.status.invalid.items()})
        counters.update({f"can.foreign.{k}": int(v) for k, v in bridge.foreign.counts.items()})
        counters["can.steering_mismatch"] = bridge.tracking.faults
        counters.update({f"can.sender.{k}": int(v) for k, v in bridge.sender.counters.items()})
        counters.update({f"safety.{k}": int(v) for k, v in bridge.envelope.counters.items() if v and "refused" in k})
        ticks = core.bridge.sender.stats
        counters["can.missed_ticks"] = int(getattr(ticks, "missed", 0))
        counters.update(self._gc.counters())
        if core.log is not None:
            stats = core.log.stats
            counters["log.written"] = int(stats.total_written)
            counters["log.dropped"] = int(stats.total_dropped)
        values: dict[str, float] = {}
        odo, ctl, per = self._inputs.odometry, self._control.last_control, self._control.perception
        if odo is not None:
            values["speed"] = odo.speed
        if ctl is not None:  # the c, w the controller used (DWA-NMPC's and PilotNet's come from their plan)
            values["c"], values["w"] = ctl.c, ctl.w
        elif per is not None:
            values["c"], values["w"] = per.c, per.w
        if ctl is not None and math.isfinite(ctl.steer):
            values["steer_cmd"], values["speed_cmd"] = ctl.steer, ctl.speed
        seq = self._seq
        self._seq += 1
        return Status(
            stamp=time.time(),
            seq=seq,
            state=core.bridge.state.name.lower(),
            inputs=core.health.to_status_inputs(mono),
            counters=counters,
            latencies_ms={**core.latency.summary(), **self._gc.percentiles_ms()},
            policy=core.policy.name,
            reasons=tuple(self._supervisor.reasons),
            values={k: v for k, v in values.items() if math.isfinite(v)},
            commands=tuple(self._supervisor.commands),
        )

    def _sync_rejections(self) -> None:
        """Copy the subscribers' rejected-payload and dropped counts into the input monitors."""
        subs = (("camera", self.camera_sub), ("odometry", self.odometry_sub), ("route", self.route_sub))
        for name, sub in subs:
            if sub is None:
                continue
            monitor = self._core.health[name]
            for reason, count in sub.rejected.items():
                new = count - monitor.invalid.get(f"wire.{reason}", 0)
                if new > 0:
                    monitor.on_invalid(f"wire.{reason}", new)
            dropped = sub.dropped + (self._camera_overwritten() if name == "camera" else 0) - monitor.dropped
            if dropped > 0:
                monitor.on_dropped(dropped)


def status_line(status: Status) -> str:
    """One line for a terminal or `systemctl status`."""
    v = status.values
    lat = status.latencies_ms
    parts = [status.state]
    if "speed" in v:
        parts.append(f"v {v['speed']:5.2f} m/s")
    if "c" in v:
        parts.append(f"c {v['c']:+.4f} 1/m  w {v.get('w', 0.0):.2f}")
    if "camera_to_can_p50" in lat:
        parts.append(f"camera->CAN {lat['camera_to_can_p50']:.1f}/{lat.get('camera_to_can_p99', 0.0):.1f} ms")
    if status.reasons:
        parts.append("degraded: " + status.reasons[0])
    return "  ".join(parts)
