"""Simulated actuator ECUs: a steering ECU and a powertrain ECU.

Pure behaviour (time comes in as an argument, frames as bytes); `bridge.sim.ecu_service` puts them on
a CAN bus. Each ECU checks every command frame as a production ECU would (AUTOSAR E2E profile 2:
CRC, alive counter), keeps a leaky bad-frame count, watches for a command timeout, and falls back
to its own safe state: the steering ECU holds its angle, the powertrain ECU brakes to a stop.
It re-engages only on a fresh enable edge (a valid Enable=0 frame, then Enable=1).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

from vehicle.can_db import (
    CONTROLLER_HEARTBEAT,
    LONGITUDINAL_COMMAND,
    POWERTRAIN_STATUS,
    STEERING_COMMAND,
    STEERING_STATUS,
    EcuState,
    FaultCode,
    FrameDecoder,
    FrameEncoder,
    FrameSpec,
    frame_spec,
)
from vehicle.e2e import E2EStatus
from vehicle.params import VehicleParams

MAX_STRIKES = 5  # leaky bad-frame count that trips the safe state (openpilot: MAX_WRONG_COUNTERS)
TIMEOUT_PERIODS = 10  # no valid command for this many command periods -> safe state


_FAULT_OF_STATUS = {
    E2EStatus.WRONG_CRC: FaultCode.WRONG_CRC,
    E2EStatus.REPEATED: FaultCode.WRONG_COUNTER,
    E2EStatus.WRONG_SEQUENCE: FaultCode.WRONG_COUNTER,
}


@dataclass
class CommandMonitor:
    """Receiver-side checks of one command stream: E2E, leaky strikes, timeout."""

    spec: FrameSpec
    timeout: float  # s
    strikes: int = 0
    last_fault: FaultCode = FaultCode.NONE
    last_valid_time: float | None = None
    verdicts: Counter[E2EStatus] = field(default_factory=Counter)
    decoder: FrameDecoder = field(init=False)

    def __post_init__(self) -> None:
        self.decoder = FrameDecoder(self.spec)

    def receive(self, payload: bytes, now: float) -> dict[str, float | int] | None:
        """The frame's signals if it passes the checks, else None (and a strike)."""
        decoded = self.decoder.decode(payload)
        self.verdicts[decoded.status] += 1
        if decoded.status is E2EStatus.SYNC:
            return None  # good, but resynchronising after an error: not applied, no strike taken off
        if not decoded.status.accepted:
            self.strikes = min(MAX_STRIKES, self.strikes + 1)
            self.last_fault = _FAULT_OF_STATUS[decoded.status]
            return None
        if decoded.status is not E2EStatus.OK_SOME_LOST:
            self.strikes = max(0, self.strikes - 1)
        self.last_valid_time = now
        return decoded.signals

    @property
    def rejected(self) -> int:
        """Frames that failed the E2E checks so far (SYNC frames passed them; they are not counted)."""
        return sum(n for status, n in self.verdicts.items() if status in _FAULT_OF_STATUS)

    @property
    def tripped(self) -> bool:
        return self.strikes >= MAX_STRIKES

    def timed_out(self, now: float) -> bool:
        return self.last_valid_time is None or now - self.last_valid_time > self.timeout


class SimulatedEcu:
    """Engagement logic shared by both ECUs; subclasses add the actuator."""

    command_name: str
    status_name: str

    def __init__(self, params: VehicleParams, now: float = 0.0) -> None:
        self.params = params
        command = frame_spec(self.command_name)
        self.status_spec = frame_spec(self.status_name)
        self.monitor = CommandMonitor(command, timeout=TIMEOUT_PERIODS * command.period)
        self.state = EcuState.STANDBY
        self.fault = FaultCode.NONE
        self.controller_state: int | None = None  # last heartbeat State, for display
        self._command_id = command.frame_id
        self._heartbeat_id = frame_spec(CONTROLLER_HEARTBEAT).frame_id
        self._heartbeat = FrameDecoder(frame_spec(CONTROLLER_HEARTBEAT))
        self._status = FrameEncoder(self.status_spec)
        self._armed = False  # a valid Enable=0 was seen since the last engagement
        self._time = now
        self.transitions: list[tuple[float, EcuState, FaultCode]] = []

    @property
    def period(self) -> float:
        """Status frame cycle time, s."""
        return self.status_spec.period

    def receive(self, frame_id: int, payload: bytes, now: float) -> None:
        """Handle one received frame (other IDs are ignored, as on a real bus)."""
        self.update(now)
        if frame_id == self._heartbeat_id:
            beat = self._heartbeat.decode(payload)
            if beat.status.accepted:
                self.controller_state = int(beat.signals["State"])
            return
        if frame_id != self._command_id:
            return
        signals = self.monitor.receive(payload, now)
        if signals is None:
            if self.state is EcuState.ACTIVE and self.monitor.tripped:
                self._enter_safe_state(self.monitor.last_fault)
            return
        enable = bool(signals["Enable"])
        if not enable:
            self._armed = True
            if self.state is EcuState.ACTIVE:
                self._set_state(EcuState.STANDBY, FaultCode.NONE)
            return
        if self.state is not EcuState.ACTIVE and self._armed and not self.monitor.tripped:
            self._armed = False
            self._set_state(EcuState.ACTIVE, FaultCode.NONE)
        if self.state is EcuState.ACTIVE:
            self._command(signals)

    def update(self, now: float) -> None:
        """Advance the actuator to `now` and run the timeout check."""
        if self.state is EcuState.ACTIVE and self.monitor.timed_out(now):
            last = self.monitor.last_valid_time
            self._advance_to(now if last is None else last + self.monitor.timeout)
            self._enter_safe_state(FaultCode.TIMEOUT)
        self._advance_to(now)

    def _advance_to(self, now: float) -> None:
        dt = now - self._time
        if dt > 0:
            self._advance(dt)
            self._time = now

    def status_frame(self, now: float) -> tuple[int, bytes]:
        """The status frame to send at `now` (fresh counter and CRC)."""
        self.update(now)
        signals = {"State": int(self.state), "FaultCode": int(self.fault), **self._measurement()}
        return self.status_spec.frame_id, self._status.encode(signals)

    def _enter_safe_state(self, fault: FaultCode) -> None:
        self._armed = False
        self._set_state(EcuState.SAFE_STATE, fault)
        self._on_safe_state()

    def _set_state(self, state: EcuState, fault: FaultCode) -> None:
        if state is not self.state or fault is not self.fault:
            self.transitions.append((self._time, state, fault))
        self.state, self.fault = state, fault

    # The actuator: overridden by each ECU.
    def _command(self, signals: dict[str, float | int]) -> None:
        raise NotImplementedError

    def _advance(self, dt: float) -> None:
        raise NotImplementedError

    def _measurement(self) -> dict[str, float]:
        raise NotImplementedError

    def _on_safe_state(self) -> None:
        raise NotImplementedError


def _lag(value: float, target: float, dt: float, time_constant: float, max_rate: float) -> float:
    """First-order lag towards `target` over `dt`, its rate clipped to `max_rate` per second."""
    change = (target - value) * (1.0 - math.exp(-dt / time_constant))
    limit = max_rate * dt
    return value + min(limit, max(-limit, change))


class SteeringEcu(SimulatedEcu):
    """Electric power steering: lagged, rate-limited front-wheel angle; holds it when faulted."""

    command_name = STEERING_COMMAND
    status_name = STEERING_STATUS

    def __init__(self, params: VehicleParams, now: float = 0.0, angle: float = 0.0) -> None:
        super().__init__(params, now)
        self.angle = angle  # rad, measured front-wheel angle
        self.target = angle  # rad

    def _command(self, signals: dict[str, float | int]) -> None:
        limit = self.params.max_steer
        self.target = min(limit, max(-limit, float(signals["SteeringAngleCmd"])))

    def _advance(self, dt: float) -> None:
        if self.state is EcuState.ACTIVE:
            p = self.params
            self.angle = _lag(self.angle, self.target, dt, p.steer_time_constant, p.max_steer_rate)

    def _measurement(self) -> dict[str, float]:
        return {"MeasuredAngle": self.angle}

    def _on_safe_state(self) -> None:
        self.target = self.angle  # hold the wheel where it is


class PowertrainEcu(SimulatedEcu):
    """Speed tracking within the acceleration limits; brakes to a stop when faulted."""

    command_name = LONGITUDINAL_COMMAND
    status_name = POWERTRAIN_STATUS

    def __init__(self, params: VehicleParams, now: float = 0.0, speed: float = 0.0) -> None:
        super().__init__(params, now)
        self.speed = speed  # m/s, measured
        self.target = speed  # m/s

    def _command(self, signals: dict[str, float | int]) -> None:
        self.target = min(self.params.max_speed, max(0.0, float(signals["TargetSpeed"])))

    def _advance(self, dt: float) -> None:
        p = self.params
        if self.state is EcuState.ACTIVE:
            change = (self.target - self.speed) * (1.0 - math.exp(-dt / p.speed_time_constant))
            self.speed += min(p.max_accel * dt, max(-p.max_decel * dt, change))
        elif self.state is EcuState.SAFE_STATE:
            self.speed = max(0.0, self.speed - p.stop_decel * dt)

    def _measurement(self) -> dict[str, float]:
        return {"VehicleSpeed": self.speed}

    def _on_safe_state(self) -> None:
        self.target = 0.0
