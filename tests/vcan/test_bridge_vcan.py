"""The CAN bench over a real vcan0: separate processes, killed controllers, the kernel's
broadcast manager, interfaces that go down, and python-can's add_reader path.

The guest CPU in tests/vm/run_vcan.sh is emulated (about 16x slower than the host), so timing
tolerances here are wider than in the virtual-bus tests; the assertions on states and counters
are the same.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import AsyncIterator, Callable

import can
import numpy as np
import pytest

from bridge.can.bus import CanSettings, CanSetupError, open_bus
from bridge.can.can_bridge import CanBridge
from bridge.can.safety import ActuatorRequest
from bridge.sim.can_bench import run_bench
from bridge.sim.ecu_service import EcuService
from vehicle.can_db import (
    POWERTRAIN_STATUS,
    STEERING_COMMAND,
    STEERING_STATUS,
    EcuState,
    FaultCode,
    FrameEncoder,
    frame_spec,
)
from vehicle.e2e import COUNTER_MODULO, E2EStatus
from vehicle.params import PASSENGER_CAR

pytestmark = pytest.mark.vcan

CHANNEL = os.environ.get("LVD_VCAN_CHANNEL", "vcan0")
SETTINGS = CanSettings(interface="socketcan", channel=CHANNEL)
STARTUP_TIMEOUT = 60.0  # s: `import can` alone takes ~10 s in the emulated guest


async def _wait_for(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        assert loop.time() < end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def _reporting(bridge: CanBridge) -> bool:
    """The bridge hears both ECUs' status now (engage refuses otherwise): in the emulated guest the
    second ECU's first frames can come a while after the first's."""
    now = asyncio.get_running_loop().time()
    return bridge.status.alive(STEERING_STATUS, now) and bridge.status.alive(POWERTRAIN_STATUS, now)


def _armed(service: EcuService) -> bool:
    """Both ECUs saw a valid Enable=0 frame since they last engaged: an Enable=1 engages them."""
    return service.steering._armed and service.powertrain._armed


def _lvd(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


@pytest.fixture
async def ecus() -> AsyncIterator[EcuService]:
    service = EcuService(SETTINGS, PASSENGER_CAR)
    await service.start()
    try:
        yield service
    finally:
        await service.close()


# against the wall clock: the ECU simulator's process times its command stream (a gap past the
# powertrain's timeout puts it in its safe state); the VM's vCPUs stall now and then (once in ~6
# runs: SAFE_STATE/TIMEOUT after 0.7 s), so it is rerun like the host's real-time tests
@pytest.mark.realtime
async def test_bench_against_ecu_sim_in_another_process() -> None:
    proc = _lvd("ecu-sim", "--interface", "socketcan", "--channel", CHANNEL, "--duration", "120")
    try:
        # wait for the ECU process's status frames on the bus
        probe = can.Bus(interface="socketcan", channel=CHANNEL)
        try:
            deadline = asyncio.get_running_loop().time() + STARTUP_TIMEOUT
            while probe.recv(0.5) is None:
                assert proc.poll() is None, _stop(proc)[1]
                assert asyncio.get_running_loop().time() < deadline, "ecu-sim sent no status frames"
        finally:
            probe.shutdown()
        result = await run_bench(PASSENGER_CAR, SETTINGS, None, duration=6.0, report=None)
    finally:
        code, output = _stop(proc)
    assert code == 0, output
    assert result.engaged
    active = [s for s in result.samples if s.steering_ecu == "ACTIVE/NONE" and s.powertrain_ecu == "ACTIVE/NONE"]
    assert len(active) > 0.6 * len(result.samples), sorted({(s.steering_ecu, s.powertrain_ecu) for s in result.samples})
    p = PASSENGER_CAR
    assert max(abs(s.steer_meas - s.steer_cmd) for s in active) < 0.1 * p.max_steer + p.max_steer_rate * 0.25
    assert max(abs(s.steer_cmd) for s in active) > 0.15 * p.max_steer
    assert max(s.speed_meas for s in active) > 0.05 * p.max_speed
    assert result.rejected_status_frames == 0
    for name, counters in result.status_counters.items():
        steps = np.diff(counters) % COUNTER_MODULO
        assert np.all(steps >= 1) and float(np.mean(steps == 1)) > 0.8, name
    gaps = np.diff(result.send_times)
    assert abs(float(np.median(gaps)) - 0.01) < 0.003  # 100 Hz, even on the emulated CPU
    assert len(gaps) > 0.8 * (result.send_times[-1] - result.send_times[0]) / 0.01
    assert "EPS" in output and "ACTIVE" in output  # ecu-sim printed its decoded state


async def test_ecus_reach_their_safe_state_when_the_controller_process_is_killed(ecus: EcuService) -> None:
    proc = _lvd("bench", "--interface", "socketcan", "--channel", CHANNEL, "--external-ecus", "--duration", "120")
    try:
        try:
            await _wait_for(
                lambda: ecus.steering.state is EcuState.ACTIVE and ecus.powertrain.state is EcuState.ACTIVE,
                STARTUP_TIMEOUT,
                "the bench process to engage the ECUs",
            )
        except AssertionError as exc:  # say what the ECUs and the bench saw (an emulated-guest flake?)
            states = {
                name: (e.state.name, e.fault.name, e.transitions[-5:])
                for name, e in (("steering", ecus.steering), ("powertrain", ecus.powertrain))
            }
            raise AssertionError(f"{exc}; ECUs {states}; bench output:\n{_stop(proc)[1][-3000:]}") from None
        await asyncio.sleep(1.0)  # kept: a second of engaged driving before the kill
        proc.kill()  # SIGKILL: no shutdown path, the frames just stop
        proc.wait(timeout=10)
        killed_at = asyncio.get_running_loop().time()
        await _wait_for(lambda: ecus.steering.state is EcuState.SAFE_STATE, 2.0, "steering safe state")
        await _wait_for(lambda: ecus.powertrain.state is EcuState.SAFE_STATE, 2.0, "powertrain safe state")
    finally:
        _stop(proc)
    detected = ecus.steering.transitions[-1][0]
    assert ecus.steering.fault is FaultCode.TIMEOUT and ecus.powertrain.fault is FaultCode.TIMEOUT
    assert detected - killed_at < 0.5
    held = ecus.steering.angle
    speed = ecus.powertrain.speed
    await asyncio.sleep(0.3)  # kept: the safe state held over time
    assert ecus.steering.angle == pytest.approx(held, abs=1e-6)  # the wheel is held
    assert ecus.powertrain.speed <= speed  # braking, never accelerating


async def test_frozen_frame_from_the_kernel_broadcast_manager_is_rejected(ecus: EcuService) -> None:
    spec = frame_spec(STEERING_COMMAND)
    encoder = FrameEncoder(spec)
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        # a live sender: Enable=0 then Enable=1 with fresh counters engages the steering ECU
        for enable in [0] * 5 + [1] * 20:
            data = encoder.encode({"Enable": enable, "SteeringAngleCmd": 0.05})
            bus.send(can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False))
            await asyncio.sleep(0.01)  # kept: a live sender's 100 Hz
        await _wait_for(lambda: ecus.steering.state is EcuState.ACTIVE, 2.0, "steering engaged")
        # the sender hangs, but its last frame was handed to the kernel's cyclic sender
        frozen = can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)
        task = bus.send_periodic(frozen, 0.01)
        try:
            assert type(task).__module__.endswith("socketcan")  # the kernel BCM, not a Python thread
            await _wait_for(lambda: ecus.steering.state is EcuState.SAFE_STATE, 2.0, "steering safe state")
            repeated = ecus.steering.monitor.verdicts[E2EStatus.REPEATED]
            assert repeated >= 1
            await _wait_for(  # the kernel keeps repeating the frozen frame, each one rejected...
                lambda: ecus.steering.monitor.verdicts[E2EStatus.REPEATED] > repeated + 5, 2.0, "more repeats"
            )
            assert ecus.steering.state is EcuState.SAFE_STATE  # and it never re-activates the ECU
        finally:
            task.stop()
    finally:
        bus.shutdown()
    assert ecus.steering.fault in (FaultCode.WRONG_COUNTER, FaultCode.TIMEOUT)
    accepted = sum(n for status, n in ecus.steering.monitor.verdicts.items() if status.accepted)
    assert accepted <= 26  # only the live sender's frames (plus at most the first frozen copy)


def test_missing_interface_is_a_one_line_error() -> None:
    with pytest.raises(CanSetupError) as info:
        open_bus(CanSettings(interface="socketcan", channel="vcan9"))
    message = str(info.value)
    assert "'vcan9' does not exist" in message and "ip link add dev vcan9 type vcan" in message
    assert "\n" not in message
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli.main", "ecu-sim", "--interface", "socketcan", "--channel", "vcan9"],
        capture_output=True,
        text=True,
        timeout=STARTUP_TIMEOUT,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "does not exist" in proc.stderr


@pytest.mark.realtime  # the emulated guest once took over 5 s to bring the steering ECU back after re-engaging
@pytest.mark.skipif(shutil.which("ip") is None or os.geteuid() != 0, reason="needs root and iproute2")
async def test_interface_down_then_up_is_survived_and_reconnected(ecus: EcuService) -> None:
    bridge = CanBridge(SETTINGS, PASSENGER_CAR)
    await bridge.start()
    try:
        await _wait_for(lambda: bridge.status.steering is not None, 10.0, "ECU status")
        await _wait_for(lambda: _armed(ecus) and _reporting(bridge), 5.0, "the ECUs armed by Enable=0 frames")
        assert bridge.engage()
        bridge.request(ActuatorRequest(steer_angle=0.02, speed=2.0))
        await _wait_for(lambda: ecus.steering.state is EcuState.ACTIVE, 5.0, "steering engaged")
        subprocess.run(["ip", "link", "set", CHANNEL, "down"], check=True)
        try:
            await _wait_for(lambda: bridge.link.counters["bus_lost"] >= 1, 5.0, "the bridge to notice")
            # the receive side may notice first; the sends fail too (on the lost bus, or on the
            # reopened one while the interface is still down)
            await _wait_for(lambda: bridge.link.counters["tx_errors"] >= 1, 5.0, "a send to fail")
            await asyncio.sleep(0.3)  # kept: the interface stays down a while (the ECUs time out)
        finally:
            subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True)
        rx_before = bridge.link.counters["rx"]
        await _wait_for(lambda: bridge.link.connected, 10.0, "the bridge to reconnect")
        await _wait_for(lambda: bridge.link.counters["rx"] > rx_before + 20, 10.0, "status frames again")
        assert bridge.sender.stats.errors == 0
        # the ECUs timed out meanwhile; an explicit disengage + engage brings them back
        assert ecus.steering.state is EcuState.SAFE_STATE
        bridge.disengage("operator")
        await _wait_for(lambda: _armed(ecus) and _reporting(bridge), 5.0, "the ECUs re-armed by Enable=0 frames")
        assert bridge.engage()
        await _wait_for(lambda: ecus.steering.state is EcuState.ACTIVE, 5.0, "steering re-engaged")
    finally:
        await bridge.close()


async def test_can_link_receives_through_loop_add_reader() -> None:
    received: list[can.Message] = []
    threads_before = {t.ident for t in threading.enumerate()}
    from bridge.can.link import CanLink

    link = CanLink(SETTINGS, received.append)
    await link.start()
    sender = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        new_threads = [t for t in threading.enumerate() if t.ident not in threads_before]
        assert not [t for t in new_threads if "for bus" in t.name], new_threads  # no Notifier reader thread
        for k in range(50):
            sender.send(can.Message(arbitration_id=0x7A0, data=bytes([k]), is_extended_id=False))
        await _wait_for(lambda: len([m for m in received if m.arbitration_id == 0x7A0]) == 50, 10.0, "50 frames")
        assert [m.data[0] for m in received if m.arbitration_id == 0x7A0] == list(range(50))
    finally:
        sender.shutdown()
        await link.close()
