"""The simulated ECUs' behaviour, driven frame by frame with explicit time."""

from __future__ import annotations

import itertools

import pytest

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
    frame_spec,
)
from vehicle.e2e import DEFAULT_SYNC_FRAMES, E2EStatus
from vehicle.params import PASSENGER_CAR as CAR
from vehicle.sim.ecu import MAX_STRIKES, PowertrainEcu, SteeringEcu

DT = 0.01  # s, command period
STEER_ID = frame_spec(STEERING_COMMAND).frame_id
LONG_ID = frame_spec(LONGITUDINAL_COMMAND).frame_id


class Sender:
    """Drives one ECU with well-formed command frames."""

    def __init__(self, ecu: SteeringEcu | PowertrainEcu, name: str) -> None:
        self.ecu, self.enc = ecu, FrameEncoder(frame_spec(name))
        self.frame_id = frame_spec(name).frame_id
        self.t = 0.0
        self.signal = "SteeringAngleCmd" if name == STEERING_COMMAND else "TargetSpeed"

    def send(self, enable: int, value: float, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT
            self.ecu.receive(self.frame_id, self.enc.encode({"Enable": enable, self.signal: value}), self.t)

    def engage(self, value: float = 0.0) -> None:
        self.send(0, value, 2)
        self.send(1, value)
        assert self.ecu.state is EcuState.ACTIVE


def test_enable_needs_an_edge() -> None:
    ecu = SteeringEcu(CAR)
    s = Sender(ecu, STEERING_COMMAND)
    s.send(1, 0.1, 5)  # enable from the first frame: no edge seen
    assert ecu.state is EcuState.STANDBY and ecu.angle == 0.0
    s.send(0, 0.0)
    s.send(1, 0.1)
    assert ecu.state is EcuState.ACTIVE
    s.send(0, 0.1)
    assert ecu.state is EcuState.STANDBY and ecu.fault is FaultCode.NONE


def test_steering_lags_and_is_rate_limited() -> None:
    ecu = SteeringEcu(CAR)
    s = Sender(ecu, STEERING_COMMAND)
    s.engage()
    angles = []
    for _ in range(100):
        s.send(1, 0.3)
        angles.append(ecu.angle)
    rates = [(b - a) / DT for a, b in itertools.pairwise(angles)]
    assert max(rates) <= CAR.max_steer_rate + 1e-9
    assert max(rates) == pytest.approx(CAR.max_steer_rate)  # a big step saturates the rate
    assert angles[-1] == pytest.approx(0.3, abs=1e-3)
    s.send(1, 3.0, 300)  # beyond the lock: clamped
    assert ecu.angle == pytest.approx(CAR.max_steer, abs=1e-3)


def test_powertrain_respects_acceleration_limits_and_brakes_in_safe_state() -> None:
    ecu = PowertrainEcu(CAR)
    s = Sender(ecu, LONGITUDINAL_COMMAND)
    s.engage()
    speeds = []
    for _ in range(300):
        s.send(1, 20.0)
        speeds.append(ecu.speed)
    accel = [(b - a) / DT for a, b in itertools.pairwise(speeds)]
    assert max(accel) <= CAR.max_accel + 1e-9
    v0 = ecu.speed
    ecu.update(s.t + 1.1)  # no commands: timeout after 0.1 s, then 1 s of braking
    assert ecu.state is EcuState.SAFE_STATE and ecu.fault is FaultCode.TIMEOUT
    # still accelerating (saturated) until the 0.1 s deadline, then braking for 1 s
    assert ecu.speed == pytest.approx(v0 + CAR.max_accel * 0.1 - CAR.stop_decel * 1.0, abs=0.03)
    ecu.update(s.t + 60.0)
    assert ecu.speed == 0.0


def test_timeout_starts_the_safe_state_at_the_deadline() -> None:
    ecu = SteeringEcu(CAR)
    s = Sender(ecu, STEERING_COMMAND)
    s.engage(0.1)
    s.send(1, 0.1, 50)
    held = ecu.angle
    ecu.update(s.t + 0.099)
    assert ecu.state is EcuState.ACTIVE
    ecu.update(s.t + 0.5)
    assert ecu.state is EcuState.SAFE_STATE and ecu.fault is FaultCode.TIMEOUT
    assert ecu.transitions[-1][0] == pytest.approx(s.t + 0.1)
    assert ecu.angle == pytest.approx(held, abs=1e-3)
    s.send(1, -0.3, 20)  # commands resume with Enable=1 all along: no re-engagement
    assert ecu.state is EcuState.SAFE_STATE and ecu.angle == pytest.approx(held, abs=1e-3)
    s.send(0, 0.0)
    s.send(1, -0.3)
    assert ecu.state is EcuState.ACTIVE and ecu.fault is FaultCode.NONE


def test_strikes_leak_and_trip_at_the_threshold() -> None:
    ecu = SteeringEcu(CAR)
    s = Sender(ecu, STEERING_COMMAND)
    s.engage()
    good = FrameEncoder(frame_spec(STEERING_COMMAND)).encode({"Enable": 1, "SteeringAngleCmd": 0.0})
    corrupt = bytearray(good)
    corrupt[2] ^= 0x01
    for _ in range(MAX_STRIKES - 1):
        s.t += DT
        ecu.receive(STEER_ID, bytes(corrupt), s.t)
    assert ecu.monitor.strikes == MAX_STRIKES - 1 and ecu.state is EcuState.ACTIVE
    s.send(1, 0.1, DEFAULT_SYNC_FRAMES)  # resynchronising after the errors: not applied, no strike off
    assert ecu.monitor.strikes == MAX_STRIKES - 1 and ecu.target == 0.0
    assert ecu.monitor.verdicts[E2EStatus.SYNC] == DEFAULT_SYNC_FRAMES
    s.send(1, 0.0, 2)  # two good frames leak two strikes away
    assert ecu.monitor.strikes == MAX_STRIKES - 3
    for _ in range(3):
        s.t += DT
        ecu.receive(STEER_ID, bytes(corrupt), s.t)
    assert ecu.state is EcuState.SAFE_STATE and ecu.fault is FaultCode.WRONG_CRC
    assert ecu.monitor.verdicts[E2EStatus.WRONG_CRC] == MAX_STRIKES + 2
    assert ecu.monitor.rejected == MAX_STRIKES + 2  # SYNC frames are not rejected ones
    s.send(0, 0.0, DEFAULT_SYNC_FRAMES + 1)  # the SYNC frames, then a good one leaks a strike: 4 left
    s.send(1, 0.0)
    assert ecu.state is EcuState.ACTIVE and ecu.monitor.strikes == MAX_STRIKES - 2


def test_repeated_frames_trip_a_counter_fault() -> None:
    ecu = PowertrainEcu(CAR)
    s = Sender(ecu, LONGITUDINAL_COMMAND)
    s.engage()
    frozen = s.enc.encode({"Enable": 1, "TargetSpeed": 3.0})
    for _ in range(MAX_STRIKES + 1):
        s.t += DT
        ecu.receive(LONG_ID, frozen, s.t)
    assert ecu.monitor.verdicts[E2EStatus.REPEATED] == MAX_STRIKES
    assert ecu.state is EcuState.SAFE_STATE and ecu.fault is FaultCode.WRONG_COUNTER
    assert ecu.target == 0.0


def test_other_frames_are_ignored_and_heartbeat_is_read() -> None:
    ecu = SteeringEcu(CAR)
    ecu.receive(LONG_ID, FrameEncoder(frame_spec(LONGITUDINAL_COMMAND)).encode({"Enable": 1, "TargetSpeed": 1}), 0.01)
    assert ecu.monitor.verdicts.total() == 0
    hb = FrameEncoder(frame_spec(CONTROLLER_HEARTBEAT))
    ecu.receive(frame_spec(CONTROLLER_HEARTBEAT).frame_id, hb.encode({"State": 1}), 0.02)
    assert ecu.controller_state == 1


def test_status_frames_carry_state_fault_measurement_and_fresh_counters() -> None:
    ecu = SteeringEcu(CAR, angle=0.05)
    dec = FrameDecoder(frame_spec(STEERING_STATUS))
    frames = [ecu.status_frame(0.01 * k) for k in range(20)]
    assert all(fid == frame_spec(STEERING_STATUS).frame_id for fid, _ in frames)
    decoded = [dec.decode(p) for _, p in frames]
    assert [d.status for d in decoded[1:]] == [E2EStatus.OK] * 19
    assert decoded[3].signals["MeasuredAngle"] == pytest.approx(0.05)
    assert decoded[3].signals["State"] == EcuState.STANDBY
    assert ecu.period == pytest.approx(0.01)
    pt = PowertrainEcu(CAR, speed=2.5)
    _, payload = pt.status_frame(0.0)
    assert FrameDecoder(frame_spec(POWERTRAIN_STATUS)).decode(payload).signals["VehicleSpeed"] == pytest.approx(2.5)
