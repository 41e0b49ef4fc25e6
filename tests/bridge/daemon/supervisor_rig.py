"""The supervisor on its own, with the real parts it drives and reads: a `Core` whose `CanBridge`
talks to the simulated ECUs (`EcuService`) over a python-can virtual bus, the CAN sender's
`CanTicks`, a `ControlLiveness` fed like the control loop feeds it, a health monitor with one
input, and (for the engage topic) a real Zenoh session on loopback.

The rig's `control` task does what the daemon's control loop does for the supervisor every
period: the control task's round, a fresh request to the sender, the input's message, one
`supervise()`; each can be switched off to make that part of the control path fail.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

from bridge.can.bus import CanSettings
from bridge.can.can_bridge import CanBridge
from bridge.can.safety import ActuatorRequest, EngagementState
from bridge.daemon.config import DaemonSettings, load_settings
from bridge.daemon.core import Core
from bridge.daemon.health import HealthMonitor, InputMonitor
from bridge.daemon.latency import CanTicks
from bridge.daemon.liveness import ControlLiveness
from bridge.daemon.supervisor import Supervisor
from bridge.runtime.handoff import Shared
from bridge.sim.ecu_service import EcuService
from control.policies.interface import DrivingPolicy
from vehicle.can_db import POWERTRAIN_STATUS, STEERING_STATUS
from vehicle.params import PASSENGER_CAR

PARAMS = PASSENGER_CAR
INPUT_STALE_S = 0.3  # s, the rig's one input goes stale after this
PERIOD = 0.02  # s, the rig's control period (the daemon's 50 Hz)

_channels = itertools.count()


def rig_settings(tmp_path: Path, *overrides: str) -> DaemonSettings:
    channel = f"sup-{os.getpid()}-{next(_channels)}"
    cli = {"can.interface": "virtual", "can.channel": channel, "log.directory": str(tmp_path)}
    return load_settings(overrides=overrides, cli=cli)


@dataclass
class Rig:
    core: Core
    supervisor: Supervisor
    liveness: ControlLiveness
    busy_since: Shared[float | None]  # the control thread's mark: when its running step began
    ecus: EcuService
    vision: bool = True  # a vision output exists
    control_alive: bool = True  # the control task comes round and refreshes its request
    input_alive: bool = True  # the input's messages arrive
    auto_engage: bool = True  # the control steps' supervision (the daemon's) may auto-engage
    request: ActuatorRequest = field(default_factory=lambda: ActuatorRequest(steer_angle=0.0, speed=0.0))

    @property
    def bridge(self) -> CanBridge:
        return self.core.bridge

    @property
    def state(self) -> EngagementState:
        return self.core.bridge.state

    def ecus_reporting(self) -> bool:
        now = asyncio.get_running_loop().time()
        status = self.bridge.status
        return status.alive(STEERING_STATUS, now) and status.alive(POWERTRAIN_STATUS, now)

    async def wait_for(self, predicate: Callable[[], bool], what: str, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"not within {timeout} s: {what}; state {self.state.name}, reasons {self.supervisor.reasons}, "
                    f"counters {dict(self.core.counters)}, ECUs {self.bridge.status.latest}"
                )
            await asyncio.sleep(0.01)

    async def moving(self, speed: float = 0.5) -> None:
        """Engaged, driving at more than `speed` m/s (as the powertrain ECU reports it)."""
        self.request = ActuatorRequest(steer_angle=0.0, speed=3.0)
        await self.wait_for(
            lambda: (p := self.bridge.status.powertrain) is not None and p.value > speed, "the car moving"
        )

    async def run_control(self) -> None:
        while True:
            now = time.monotonic()
            if self.control_alive:
                self.liveness.task_round()
                self.bridge.request(self.request)
            if self.input_alive:
                self.core.health["odometry"].on_message(now)
            self.supervisor.supervise(auto_engage=self.auto_engage)
            await asyncio.sleep(PERIOD)


@contextlib.asynccontextmanager
async def supervisor_rig(
    settings: DaemonSettings, policy: DrivingPolicy, *, start_ecus: bool = True, control: bool = True
) -> AsyncIterator[Rig]:
    """The rig, running: the bridge and its sender, the ECUs (unless `start_ecus`: `rig.ecus.start()`
    later), the control task (unless `control`)."""
    bridge = CanBridge(settings.can, PARAMS)
    health = HealthMonitor([InputMonitor("odometry", None, stale_after_s=INPUT_STALE_S)])
    core = Core(settings, policy, PARAMS, bridge, health)
    core.loop = asyncio.get_running_loop()
    ticks = CanTicks(core.latency)
    bridge.sender.on_tick = ticks.on_tick
    timeout = settings.health.control_timeout_periods / settings.rates.control_hz
    bridge.sender.max_request_age = timeout
    busy_since: Shared[float | None] = Shared("busy since", None)
    liveness = ControlLiveness(timeout, settings.health.control_invalid_steps, busy_since, bridge.sender)
    rig: Rig | None = None
    supervisor = Supervisor(core, ticks, has_vision=lambda: rig is not None and rig.vision, liveness=liveness)
    ecus = EcuService(CanSettings(interface="virtual", channel=settings.can.channel), PARAMS)
    rig = Rig(core, supervisor, liveness, busy_since, ecus)
    task: asyncio.Task[None] | None = None
    await bridge.start()
    try:
        if start_ecus:
            await ecus.start()
            await rig.wait_for(rig.ecus_reporting, "the ECUs reporting")
        if control:
            task = asyncio.get_running_loop().create_task(rig.run_control(), name="rig:control")
            await rig.wait_for(lambda: rig.core.health["odometry"].received >= 2, "the control task running")
        yield rig
    finally:
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        supervisor.close()
        await bridge.close()
        await ecus.close()
