"""Hostile conditions on the command path, end to end on python-can `virtual` buses with the real
CanBridge, sender, envelope and simulated ECUs (the E2E rig, tests/bridge/can/e2e_rig.py): a
controller whose requests stop coming, and an injector alternating its frames with ours."""

from __future__ import annotations

import asyncio
import itertools

import pytest

from bridge.can.safety import ActuatorRequest, EngagementState
from tests.bridge.can.can_gateway import InjectAfter
from tests.bridge.can.e2e_rig import (
    LONGITUDINAL,
    PARAMS,
    SPEED,
    STEER,
    STEERING,
    TIMEOUT,
    Rig,
    assert_safe_reaction,
    assert_safe_states,
    assert_tripped_before_timeout,
    bad_verdicts,
    both,
    hostile,
    wait_safe,
)
from tests.security.hostile import STANDSTILL_MPS
from vehicle.e2e import E2EStatus, counter_of
from vehicle.sim.ecu import MAX_STRIKES, EcuState, FaultCode, SimulatedEcu

pytestmark = pytest.mark.timeout(30)

MAX_AGE = 0.1  # s, the sender's maximum request age in these tests (the daemon: 10 control periods)


async def test_a_request_that_stops_coming_degrades_in_the_sender_and_the_car_stops(rig: Rig) -> None:
    """The controller hands one request and dies. Without a maximum age the sender would re-send it
    with fresh E2E counters forever; with one, the first tick past it starts the minimum-risk stop
    (in the sender thread: nothing else need be alive), and the ECUs, still ACTIVE, follow the ramp
    to a standstill, steering held."""
    await rig.engage_steady()
    sender = rig.bridge.sender
    rig.bridge.request(ActuatorRequest(STEER, SPEED))  # the last request the controller makes
    handed = rig.now()  # the loop's clock is time.monotonic(), the sender's
    sender.max_request_age = MAX_AGE
    stopped = await rig.wait_for(lambda: rig.bridge.state is not EngagementState.ENGAGED, "the stop", timeout=1.0)
    assert MAX_AGE <= stopped - handed <= MAX_AGE + 0.1
    assert sender.counters["stale_request"] == 1
    assert "stale control request" in rig.bridge.envelope.reason
    await rig.wait_for(lambda: rig.bridge.state is EngagementState.SAFE_STOP, "standstill", timeout=2.0)
    await rig.wait_for(lambda: rig.powertrain.speed <= STANDSTILL_MPS, "the car standing", timeout=5.0)
    samples = rig.samples_since(stopped)
    assert len(samples) > 50
    assert all(s.steer_state is EcuState.ACTIVE and s.pt_state is EcuState.ACTIVE for s in samples)
    assert all(abs(s.steer_target - STEER) <= 1e-4 for s in samples), "steering not held during the stop"
    assert all(b.speed <= a.speed + 1e-9 for a, b in itertools.pairwise(samples)), "the car sped up"
    assert sender.counters["stale_request"] == 1  # counted once: outside ENGAGED nothing ages


async def test_held_outputs_do_not_refresh_the_request_and_fresh_ones_keep_it_engaged(rig: Rig) -> None:
    """A controller producing only unusable outputs (each one held) ages out like a dead one; one
    that keeps handing requests stays engaged."""
    await rig.engage_steady()
    sender = rig.bridge.sender
    sender.max_request_age = MAX_AGE
    deadline = rig.now() + 3 * MAX_AGE
    while rig.now() < deadline:  # fresh requests every 10 ms: never stale
        rig.bridge.request(ActuatorRequest(STEER, SPEED))
        start = rig.now()  # the last fresh request
        await asyncio.sleep(0.01)
    assert rig.bridge.state is EngagementState.ENGAGED and sender.counters["stale_request"] == 0
    while rig.bridge.state is EngagementState.ENGAGED:  # now only held outputs
        assert rig.now() - start < 1.0, "held outputs kept the request fresh"
        rig.bridge.hold()
        await asyncio.sleep(0.01)
    assert MAX_AGE <= rig.now() - start <= MAX_AGE + 0.1
    assert sender.counters["stale_request"] == 1 and sender.request is None


async def test_an_injector_alternating_with_the_sender_trips_the_ecus(rig: Rig) -> None:
    """After each genuine frame the injector sends the next counter with a valid CRC and a hostile
    command (0.3 rad, 10 m/s), ahead of the genuine frame with that counter. Before the E2E
    resynchronisation phase every injected frame was OK (applied) and the genuine one REPEATED: the
    leaky strikes stayed at 0 or 1 forever, the injector steering every other frame. Now only the
    first injected frame passes; the rest are SYNC and every genuine frame REPEATED, so the ECUs
    trip WRONG_COUNTER on the 5th strike, before the timeout, and hold/brake. What the one accepted
    frame could do is bounded by the actuators' rates over that time."""
    await rig.engage_steady()
    ecus: tuple[SimulatedEcu, ...] = (rig.steering, rig.powertrain)
    injector = both(lambda spec: InjectAfter(lambda data: hostile(spec, counter_of(data) + 1)))
    start = rig.install(injector)
    await wait_safe(rig, *ecus)
    entered = await assert_safe_states(rig, ecus, FaultCode.WRONG_COUNTER)
    for ecu in ecus:
        assert_tripped_before_timeout(ecu)
        got = rig.new_verdicts(ecu)
        assert bad_verdicts(got).keys() == {E2EStatus.REPEATED}, got
        assert got[E2EStatus.REPEATED] >= MAX_STRIKES
        assert got[E2EStatus.OK] <= 2, got  # the genuine frame the fault began with, the first injected one
        assert got[E2EStatus.SYNC] >= MAX_STRIKES - 1, got
    await assert_safe_reaction(rig, entered)
    samples = rig.samples_since(start)
    assert max(abs(s.angle - STEER) for s in samples) <= PARAMS.max_steer_rate * TIMEOUT
    assert max(s.speed for s in samples) <= SPEED + PARAMS.max_accel * TIMEOUT
    # the frames the injector put on the wire were validly protected: only the sequence betrayed them
    for spec in (STEERING, LONGITUDINAL):
        fault = injector[spec.frame_id]
        assert isinstance(fault, InjectAfter) and len(fault.injected) >= MAX_STRIKES
