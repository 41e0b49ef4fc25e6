"""Bridge faults on real virtual buses: full transmit queue, bus errors, a bus that vanishes."""

from __future__ import annotations

import asyncio
import errno
import itertools
import uuid
from collections.abc import Callable

import can
import pytest

from bridge.can.bus import CanSettings
from bridge.can.can_bridge import CanBridge
from bridge.can.safety import ActuatorRequest, EngagementState
from bridge.sim.ecu_service import EcuService
from tests.bridge.can.faulty_bus import VanishingOpener
from tests.bridge.runtime.cadence import assert_cadence
from tests.waiting import wait_until_async
from vehicle.can_db import EcuState
from vehicle.params import PASSENGER_CAR

PERIOD = 0.01  # s, command period


def _channel() -> CanSettings:
    return CanSettings(interface="virtual", channel=f"test-{uuid.uuid4().hex[:8]}")


async def _wait_for(predicate: Callable[[], object], timeout: float = 2.0, what: str = "the condition") -> None:
    await wait_until_async(predicate, timeout, what, interval=0.005)


def _armed(service: EcuService) -> bool:
    """Both ECUs saw a valid Enable=0 frame since they last engaged: an Enable=1 engages them."""
    return service.steering._armed and service.powertrain._armed


def _frames(service: EcuService) -> int:
    """Steering command frames the steering ECU has checked so far."""
    return sum(service.steering.monitor.verdicts.values())


async def _engaged_pair(opener: VanishingOpener) -> tuple[CanBridge, EcuService]:
    settings = _channel()
    service = EcuService(settings, PASSENGER_CAR)
    await service.start()
    bridge = CanBridge(settings, PASSENGER_CAR, opener=opener)
    await bridge.start()
    await _wait_for(lambda: bridge.status.steering is not None and bridge.status.powertrain is not None)
    await _wait_for(lambda: _armed(service), what="the ECUs armed by Enable=0 frames")
    assert bridge.engage()
    bridge.request(ActuatorRequest(steer_angle=0.02, speed=2.0))
    await _wait_for(lambda: service.steering.state is EcuState.ACTIVE)
    return bridge, service


async def test_full_transmit_buffer_is_counted_and_cadence_holds() -> None:
    opener = VanishingOpener()
    bridge, service = await _engaged_pair(opener)
    try:
        first = len(bridge.sender.send_times)
        opener.current.fail_with = errno.ENOBUFS
        await asyncio.sleep(0.05)  # kept: the outage, 5 ticks of a full queue, below the ECUs' 0.1 s timeout
        opener.current.fail_with = None
        await _wait_for(lambda: len(bridge.sender.send_times) - first >= 35, what="30 ticks after the outage")
        counters = bridge.link.counters
        assert counters["tx_buffer_full"] >= 8  # two command frames per tick
        assert counters["bus_lost"] == 0  # a full queue is not a lost bus
        assert service.steering.state is EcuState.ACTIVE  # a short outage is tolerated
        assert service.steering.monitor.verdicts  # ECU kept receiving
        assert_cadence(list(bridge.sender.send_times)[first:], PERIOD)
    finally:
        await bridge.close()
        await service.close()


@pytest.mark.realtime  # its cadence check: the full suite on two shared cores once stalled the sender 0.4 s
async def test_bus_errors_are_counted_then_the_bus_is_reopened() -> None:
    opener = VanishingOpener()
    bridge, service = await _engaged_pair(opener)
    try:
        first = len(bridge.sender.send_times)
        opener.current.fail_with = errno.EIO  # persistent error: every send fails
        await _wait_for(lambda: bridge.link.counters["bus_lost"] >= 1, timeout=2.0)
        assert bridge.link.counters["tx_errors"] >= 50
        await _wait_for(lambda: bridge.link.counters["reconnects"] >= 1)
        assert opener.current.fail_with is None  # a fresh bus after the reopen
        tx_before = bridge.link.counters["tx"]
        await _wait_for(lambda: bridge.link.counters["tx"] - tx_before >= 30, what="30 frames sent on the new bus")
        # the ECU timed out during the outage and fell back to its safe state
        assert service.steering.state is EcuState.SAFE_STATE
        assert_cadence(list(bridge.sender.send_times)[first:], PERIOD)
    finally:
        await bridge.close()
        await service.close()


async def test_vanished_bus_reconnects_with_backoff_and_reengages() -> None:
    opener = VanishingOpener()
    bridge, service = await _engaged_pair(opener)
    try:
        first = len(bridge.sender.send_times)
        opener.unplugged = True
        opener.current.shutdown()  # the interface disappears under the bridge
        await _wait_for(lambda: bridge.link.counters["bus_lost"] == 1)
        assert not bridge.link.connected
        await _wait_for(
            lambda: (
                bridge.link.counters["reopen_failures"] >= 2  # kept trying, backing off
                and bridge.link.counters["tx_dropped_disconnected"] >= 60
                and service.steering.state is EcuState.SAFE_STATE
                and service.powertrain.state is EcuState.SAFE_STATE
            ),
            what="failed reopens, dropped sends and both ECUs in their safe state",
        )
        assert not bridge.link.connected
        opener.unplugged = False
        await _wait_for(lambda: bridge.link.connected, timeout=3.0)
        assert bridge.link.counters["reconnects"] == 1
        frames = _frames(service)
        await _wait_for(lambda: _frames(service) >= frames + 10, what="10 frames from the reopened bus")
        # back on the bus: the ECUs stay safe until an explicit disengage + engage
        assert service.steering.state is EcuState.SAFE_STATE
        bridge.envelope.disengage("operator")
        await _wait_for(lambda: _armed(service), what="the ECUs re-armed by Enable=0 frames")
        assert bridge.engage()
        assert bridge.state is EngagementState.ENGAGED
        await _wait_for(lambda: service.steering.state is EcuState.ACTIVE)
        await _wait_for(lambda: service.powertrain.state is EcuState.ACTIVE)
        assert_cadence(list(bridge.sender.send_times)[first:], PERIOD)
    finally:
        await bridge.close()
        await service.close()


async def test_close_sends_a_final_disengaged_tick() -> None:
    opener = VanishingOpener()
    bridge, service = await _engaged_pair(opener)
    try:
        await bridge.close()
        await _wait_for(
            lambda: service.steering.state is EcuState.STANDBY and service.powertrain.state is EcuState.STANDBY,
            what="both ECUs in standby",
        )
        assert service.steering.controller_state == int(EngagementState.DISENGAGED)
    finally:
        await service.close()


async def test_bus_off_error_frame_reopens_the_bus() -> None:
    opener = VanishingOpener()
    bridge, service = await _engaged_pair(opener)
    try:
        assert bridge.link.bus is not None
        injector = can.Bus(interface="virtual", channel=bridge.link.settings.channel)
        try:
            injector.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))  # controller error
            await _wait_for(lambda: bridge.link.counters["rx_error_frames"] == 1, what="the error frame")
            assert bridge.link.counters["bus_lost"] == 0  # counted in the same call as the error frame
            injector.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))  # bus-off
            await _wait_for(lambda: bridge.link.counters["reconnects"] == 1)
        finally:
            injector.shutdown()
        assert bridge.link.counters["bus_off"] == 1 and bridge.link.counters["bus_lost"] == 1
        assert len(opener.opened) == 2  # a fresh bus object after the bus-off
    finally:
        await bridge.close()
        await service.close()


@pytest.mark.realtime
async def test_an_event_triggered_send_is_rate_limited_by_its_elapsed_time() -> None:
    # engaged with the ECUs, a steering request far away: each cyclic tick moves a full step, an
    # event-triggered send (kick) right after a tick only as far as the time since that tick allows
    bridge, service = await _engaged_pair(VanishingOpener())
    outputs: list[tuple[float, bool, float]] = []  # (tick time, kicked, steer)

    def on_tick(request: object, out: object) -> None:
        sender = bridge.sender
        outputs.append((sender.send_times[-1], sender.send_kicked[-1], out.steer_angle))  # type: ignore[attr-defined]

    def early_kicks() -> list[tuple[float, float]]:
        """(time since the tick before, steering step) of the kicked sends that came within a period."""
        pairs = itertools.pairwise(outputs)
        return [(t1 - t0, s1 - s0) for (t0, _, s0), (t1, k, s1) in pairs if k and t1 - t0 < PERIOD]

    bridge.sender.on_tick = on_tick  # type: ignore[assignment]
    try:
        bridge.request(ActuatorRequest(steer_angle=PASSENGER_CAR.max_steer, speed=2.0))
        await _wait_for(lambda: len(outputs) >= 2 and outputs[-1][2] > 0, what="the steering to move")
        # a kick that a loaded machine delays to the deadline merges into that tick, and one delayed
        # past a period takes the tick's place with a full step: both are right, so try again
        for _ in range(10):
            seen = len(outputs)
            await _wait_for(lambda: len(outputs) > seen)  # just after a cyclic tick  # noqa: B023
            await asyncio.sleep(0.003)  # kept: the kick must come 3 ms after a cyclic tick
            ticked = len(outputs)
            bridge.sender.kick()
            # the kick's own send, or the deadline tick it merged into, then one more
            await _wait_for(lambda: len(outputs) >= ticked + 2)  # noqa: B023
            if early_kicks():
                break
        step = PASSENGER_CAR.max_steer_rate * PERIOD
        for (t0, _, s0), (t1, kicked, s1) in itertools.pairwise(outputs):
            allowed = PASSENGER_CAR.max_steer_rate * (t1 - t0) if kicked else step
            assert s1 - s0 <= allowed + 1e-9, (t1 - t0, kicked, s1 - s0)
        early = early_kicks()
        assert early and all(ds < step for _, ds in early), early
        assert bridge.sender.stats.kicks >= 1
    finally:
        await bridge.close()
        await service.close()
