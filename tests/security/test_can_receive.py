"""Hostile CAN input at the controller's receiver, on python-can `virtual` buses with the real
CanBridge: status frames with valid CRCs but values outside the DBC, frames on our own command IDs
from another node, and a steering actuator that does not follow its command (checked against the
real simulated steering ECU)."""

from __future__ import annotations

import asyncio
import math
import uuid
from collections.abc import AsyncIterator, Callable

import can
import pytest

from bridge.can.bus import CanSettings
from bridge.can.can_bridge import CanBridge
from bridge.can.ecu_status import EcuStatusMonitor
from bridge.can.rx_checks import FOREIGN_QUIET_S, STEER_MISMATCH_WINDOW_S, ForeignFrames, SteeringTracking
from tests.security.hostile import Intruder
from vehicle.can_db import (
    CONTROLLER_HEARTBEAT,
    LONGITUDINAL_COMMAND,
    POWERTRAIN_STATUS,
    STEERING_COMMAND,
    STEERING_STATUS,
    EcuState,
    FaultCode,
    FrameEncoder,
    frame_spec,
)
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams
from vehicle.sim.ecu import SteeringEcu

pytestmark = pytest.mark.timeout(30)

PARAMS = PASSENGER_CAR


async def _until(cond: Callable[[], bool], what: str, timeout: float = 2.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not cond():
        assert loop.time() < deadline, f"not within {timeout} s: {what}"
        await asyncio.sleep(0.005)


@pytest.fixture
async def bridge_and_intruder() -> AsyncIterator[tuple[CanBridge, Intruder]]:
    channel = f"sec-rx-{uuid.uuid4().hex[:12]}"
    bridge = CanBridge(CanSettings(interface="virtual", channel=channel), PARAMS)
    intruder = Intruder(channel)
    await bridge.start()
    try:
        yield bridge, intruder
    finally:
        await bridge.close()
        intruder.close()


def _status(state: int, fault: int, value: float = 0.1) -> dict[str, float | int]:
    return {"State": state, "FaultCode": fault, "MeasuredAngle": value}


@pytest.mark.parametrize(
    ("state", "fault", "reason"),
    [(3, 0, "unknown_state"), (7, 0, "unknown_state"), (1, 4, "unknown_fault"), (1, 255, "unknown_fault")],
)
def test_a_valid_status_frame_with_an_unknown_enum_value_is_counted_not_raised(
    state: int, fault: int, reason: str
) -> None:
    monitor = EcuStatusMonitor()
    encoder = FrameEncoder(frame_spec(STEERING_STATUS))
    spec = frame_spec(STEERING_STATUS)
    good = monitor.on_frame(_msg(spec.frame_id, encoder.encode(_status(1, 0))), 0.0)
    assert good is not None and good.state is EcuState.ACTIVE
    assert monitor.on_frame(_msg(spec.frame_id, encoder.encode(_status(state, fault, 0.3))), 0.01) is None
    assert monitor.invalid == {f"{STEERING_STATUS}.{reason}": 1}
    assert monitor.rejected() == 1
    assert monitor.steering is good  # the bad frame changed nothing the daemon acts on


async def test_unknown_enum_values_on_the_bus_leave_the_bridge_receiving(
    bridge_and_intruder: tuple[CanBridge, Intruder],
) -> None:
    """Through the real receive path (python-can Notifier -> CanLink -> CanBridge): 50 such frames
    are counted by reason, the bus stays up (no receive error, no reconnect), and a good frame
    after them is still decoded."""
    bridge, intruder = bridge_and_intruder
    for k in range(50):
        intruder.send(STEERING_STATUS, _status(5 if k % 2 else 1, 0 if k % 2 else 9))
        intruder.send(POWERTRAIN_STATUS, {"State": 6, "FaultCode": 0, "VehicleSpeed": 30.0})
        await asyncio.sleep(0.001)
    await _until(lambda: bridge.status.invalid.total() >= 100, "100 invalid status frames counted")
    assert bridge.status.invalid == {
        f"{STEERING_STATUS}.unknown_state": 25,
        f"{STEERING_STATUS}.unknown_fault": 25,
        f"{POWERTRAIN_STATUS}.unknown_state": 50,
    }
    assert bridge.status.powertrain is None and bridge.status.steering is None
    assert bridge.link.connected
    assert bridge.link.counters["rx_errors"] == 0 and bridge.link.counters["bus_lost"] == 0
    intruder.send(STEERING_STATUS, _status(1, 0, 0.2))
    await _until(lambda: bridge.status.steering is not None, "a good status frame decoded after them")
    status = bridge.status.steering
    assert status is not None and status.state is EcuState.ACTIVE and status.fault is FaultCode.NONE


async def test_a_frame_on_our_command_ids_from_another_node_is_counted(
    bridge_and_intruder: tuple[CanBridge, Intruder],
) -> None:
    """Our own 100 Hz frames never come back to our socket; the intruder's do, by name. Foreign
    frames keep their cause present for FOREIGN_QUIET_S after the last one."""
    bridge, intruder = bridge_and_intruder
    await asyncio.sleep(0.1)  # our sender ticks ~10 times: none of its frames is foreign
    assert bridge.link.counters["tx"] >= 10
    assert bridge.foreign.counts.total() == 0
    intruder.send(STEERING_COMMAND, {"Enable": 1, "SteeringAngleCmd": 0.4})
    intruder.send(LONGITUDINAL_COMMAND, {"Enable": 1, "TargetSpeed": 20.0})
    intruder.send(CONTROLLER_HEARTBEAT, {"State": 1})
    await _until(lambda: bridge.foreign.counts.total() == 3, "three foreign frames counted")
    assert bridge.foreign.counts == {STEERING_COMMAND: 1, LONGITUDINAL_COMMAND: 1, CONTROLLER_HEARTBEAT: 1}
    now = asyncio.get_running_loop().time()
    assert bridge.foreign.present(now) is not None
    assert bridge.foreign.present(now + FOREIGN_QUIET_S) is None


def test_foreign_frame_check_ignores_other_ids_extended_ids_and_own_echoes() -> None:
    foreign = ForeignFrames()
    steering_id = frame_spec(STEERING_COMMAND).frame_id
    assert foreign.on_frame(_msg(frame_spec(STEERING_STATUS).frame_id, bytes(8)), 0.0) is None
    assert foreign.on_frame(_msg(steering_id, bytes(8), extended=True), 0.0) is None
    echo = _msg(steering_id, bytes(8))
    echo.is_rx = False  # SocketCAN marks our own frames so when they are looped back to us
    assert foreign.on_frame(echo, 0.0) is None
    assert foreign.present(0.0) is None and foreign.counts.total() == 0
    assert foreign.on_frame(_msg(steering_id, bytes(8)), 1.0) == STEERING_COMMAND


# -- steering tracking against the real simulated steering ECU --------------------------------


def _drive_ecu(
    params: VehicleParams, commands: Callable[[float], float], seconds: float, *, stuck: bool = False
) -> tuple[SteeringTracking, list[tuple[float, str]]]:
    """The steering ECU ACTIVE, following `commands(t)` (rad) sent every 10 ms; its status frames'
    angle judged by a SteeringTracking every 10 ms. `stuck`: the actuator does not move at all."""
    ecu = SteeringEcu(params)
    encoder = FrameEncoder(frame_spec(STEERING_COMMAND))
    command_id = frame_spec(STEERING_COMMAND).frame_id
    for k in range(3):  # arm, then the enable edge
        ecu.receive(command_id, encoder.encode({"Enable": int(k == 2), "SteeringAngleCmd": 0.0}), 0.01 * k)
    assert ecu.state is EcuState.ACTIVE
    if stuck:
        ecu.params = params.model_copy(update={"max_steer_rate": 1e-9})
    tracking = SteeringTracking(params)
    faults = []
    t = 0.03
    while t < seconds:
        command = max(-params.max_steer, min(params.max_steer, commands(t)))
        ecu.receive(command_id, encoder.encode({"Enable": 1, "SteeringAngleCmd": command}), t)
        ecu.status_frame(t + 0.005)  # the status frame 5 ms later (the ECU advanced to then) ...
        angle = round(ecu.angle, 4)  # ... its angle at the DBC's resolution
        detail = tracking.update(t + 0.005, command, angle, judged=ecu.state is EcuState.ACTIVE)
        if detail is not None:
            faults.append((t + 0.005, detail))
        t += 0.01
    return tracking, faults


@pytest.mark.parametrize("params", [MODEL_CAR, PASSENGER_CAR], ids=lambda p: p.name)
def test_a_healthy_actuator_at_full_steering_rate_never_disagrees(params: VehicleParams) -> None:
    """Steps and sweeps at the envelope's full steering rate (its output never moves faster)."""
    rate = params.max_steer_rate

    def sweep(t: float) -> float:  # a triangle between the end stops at the full rate
        period = 4 * params.max_steer / rate
        phase = (t % period) / period
        return params.max_steer * (4 * phase - 1 if phase < 0.5 else 3 - 4 * phase)

    tracking, faults = _drive_ecu(params, sweep, 6.0)
    assert faults == [] and tracking.faults == 0
    assert tracking.present() is None


def test_a_stuck_actuator_is_a_fault_after_the_window_and_not_before() -> None:
    params = PASSENGER_CAR

    def ramp(t: float) -> float:  # towards 0.3 rad at the full rate
        return min(0.3, params.max_steer_rate * t)

    tracking, faults = _drive_ecu(params, ramp, 1.5, stuck=True)
    assert faults, "a stuck steering actuator was not detected"
    first_time, first = faults[0]
    assert "rad off" in first
    # the expectation passes the threshold about threshold / rate (+ the lag) into the ramp; the
    # fault comes a window later, and on every frame after it while the disagreement lasts
    crossing = tracking.threshold / params.max_steer_rate
    assert crossing + STEER_MISMATCH_WINDOW_S <= first_time <= crossing + STEER_MISMATCH_WINDOW_S + 0.2
    assert len(faults) == tracking.faults
    assert tracking.present() is not None


def test_tracking_is_not_judged_while_disabled_and_restarts_from_the_measured_angle() -> None:
    tracking = SteeringTracking(PASSENGER_CAR)
    for k in range(100):  # our output disabled (or the ECU not ACTIVE): a far-off angle is no fault
        assert tracking.update(0.01 * k, 0.0, 0.5, judged=False) is None
    assert tracking.present() is None
    assert tracking.update(1.0, math.nan, 0.5, judged=True) is None  # a non-finite value is never judged
    for k in range(100):  # judged again: the expectation starts at the measured angle, and holds it
        assert tracking.update(1.01 + 0.01 * k, 0.5, 0.5, judged=True) is None
    assert tracking.faults == 0


def _msg(frame_id: int, data: bytes, *, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended)
