"""The controller side of the CAN bus: safety envelope, 100 Hz command sender, ECU status, and the
receive-side plausibility checks (steering tracking, foreign frames on our command IDs)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import can

from bridge.can.bus import CanSettings, open_bus
from bridge.can.ecu_status import EcuStatusMonitor
from bridge.can.link import BusOpener, CanLink
from bridge.can.rx_checks import ForeignFrames, SteeringTracking
from bridge.can.safety import ActuatorRequest, EngagementState, SafetyEnvelope
from bridge.can.sender import CommandSender
from bridge.runtime.service import AsyncService
from vehicle.can_db import POWERTRAIN_STATUS, STEERING_COMMAND, STEERING_STATUS, EcuState, frame_spec
from vehicle.params import VehicleParams


class CanBridge(AsyncService):
    """Sends actuator requests through the envelope and tracks the ECUs' status frames."""

    def __init__(self, settings: CanSettings, params: VehicleParams, *, opener: BusOpener = open_bus) -> None:
        self.params = params
        self.link = CanLink(settings, self._on_frame, opener=opener)
        self.status = EcuStatusMonitor()
        self.envelope = SafetyEnvelope(params, frame_spec(STEERING_COMMAND).period)
        self.sender = CommandSender(self.link, self.envelope, priority=settings.sender_priority)
        self.on_frame: Callable[[can.Message], None] | None = None  # observer of every frame received (loop)
        self.tracking = SteeringTracking(params)
        self.foreign = ForeignFrames()
        # the latest steering-mismatch detail (loop); the supervisor raises it as a fault while engaged
        self.steering_fault: str | None = None

    async def start(self) -> None:
        await self.link.start()
        self.sender.start()

    async def close(self) -> None:
        """Disengage, stop the sender, send a last disengaged tick (Enable=0, heartbeat), close."""
        self.disengage("shutdown", force=True)
        await asyncio.to_thread(self.sender.stop)
        if self.link.connected:
            self.sender.request = None
            self.sender.tick(asyncio.get_running_loop().time())
        await self.link.close()

    def request(self, request: ActuatorRequest | None) -> None:
        """The latest controller request (latest wins; sent at the next 100 Hz tick)."""
        self.sender.request = request

    def hold(self) -> None:
        """No usable request this step: hold the output, without refreshing the request's age."""
        self.sender.hold()

    def engage(self, now: float | None = None) -> bool:
        """Explicit engage from the measured actuator state; False if the ECUs are not reporting at
        `now` (loop time; None: the loop's clock now)."""
        now = asyncio.get_running_loop().time() if now is None else now
        steering, powertrain = self.status.steering, self.status.powertrain
        if steering is None or powertrain is None:
            return False
        if not (self.status.alive(STEERING_STATUS, now) and self.status.alive(POWERTRAIN_STATUS, now)):
            return False
        with self.sender.lock:
            return self.envelope.engage(steering.value, powertrain.value)

    def disengage(self, reason: str, *, force: bool = False) -> bool:
        """Disengage; refused (False) during the minimum-risk stop unless `force` (the shutdown)."""
        with self.sender.lock:
            return self.envelope.disengage(reason, force=force)

    def degrade(self, reason: str) -> None:
        """Start the minimum-risk stop."""
        with self.sender.lock:
            self.envelope.degrade(reason)

    def steer_stop(self, angle: float | None) -> None:
        """The minimum-risk stop's steering target (rad; None: hold), used while it runs."""
        with self.sender.lock:
            self.envelope.steer_stop(angle)

    @property
    def state(self) -> EngagementState:
        return self.envelope.state

    def _on_frame(self, msg: can.Message) -> None:
        now = asyncio.get_running_loop().time()
        status = self.status.on_frame(msg, now)
        if status is not None and status is self.status.steering:
            out = self.sender.last_output  # replaced whole by the sender thread
            judged = out is not None and out.enable and status.state is EcuState.ACTIVE
            commanded = out.steer_angle if out is not None else math.nan
            detail = self.tracking.update(now, commanded, status.value, judged)
            if detail is not None:
                self.steering_fault = detail
        self.foreign.on_frame(msg, now)
        if self.on_frame is not None:
            self.on_frame(msg)
