"""Hostile input while the real daemon drives the simulated vehicle (tests/bridge/daemon/harness.py:
loopback Zenoh, a python-can virtual bus, the simulated ECUs and plant, the real policy): a foreign
node on our command IDs, a stuck steering actuator, ECU status values outside the DBC, a controller
that produces NaN, and one that hangs. Each checks that nothing raises out of the daemon, that the
commands on the wire stay within the envelope, that the reason is counted on the status, and that
the car reaches a standstill, and that what the daemon holds grows by less than a bound across the
hostile input (tests/security/heap.py); and the latches: the stop cannot be disengaged or
re-engaged midway, and an engage after it clears only the faults whose cause is gone."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest

from bridge.can.rx_checks import FOREIGN_QUIET_S
from bridge.can.safety import EngagementState
from bridge.daemon.health import (
    CONTROL_HUNG,
    CONTROL_INVALID,
    CONTROL_STALE,
    ECU_FAULT,
    FOREIGN_FRAME,
    STEERING_MISMATCH,
)
from bridge.sim.demo import demo_settings
from tests.bridge.daemon.harness import TEST_OVERRIDES, Drive, check_envelope, drive, random_lvd_policy
from tests.security.heap import bounded_growth
from tests.security.hostile import FaultyPolicy, Intruder, at_standstill, enabled_since
from vehicle.can_db import CONTROLLER_HEARTBEAT, STEERING_STATUS
from vehicle.sim.routes import params_for

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]

CONTROL_HZ = 50  # the demo's control rate
STOP_S = 8.0  # s, bound on the minimum-risk stop and the powertrain's lag to standstill
FOREIGN_FLOOD = 5000  # foreign frames while the intruder goes on (a few hundred bytes each, kept, is MiBs)


async def _engaged_moving(d: Drive) -> None:
    """Engaged and moving fast enough that the stop takes a while (> 1.5 m/s: > 0.35 s at 4 m/s^2)."""
    await d.wait_engaged()
    await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.5, 30, "the car moving")


async def _standstill(d: Drive) -> None:
    await d.wait_for(lambda: at_standstill(d), STOP_S, "the standstill")


def _check_stop_on_the_wire(d: Drive, since: float) -> None:
    """From `since` the longitudinal commands only fall, by at most stop_decel, to 0 (with Enable=1)."""
    cmds = [c for c in d.tap.longitudinal if c.time >= since]
    assert cmds and cmds[-1].speed == 0.0
    assert all(c.enable for c in cmds)
    for a, b in itertools.pairwise(cmds):
        assert b.speed <= a.speed + 1e-9
        assert a.speed - b.speed <= d.params.stop_decel * max(b.time - a.time, 0.01) + 0.02, (a, b)


async def _stops_for(d: Drive, reason: str) -> None:
    """The minimum-risk stop starts, names `reason`, and runs to standstill under control."""
    await d.wait_stopping(timeout=3)
    since = asyncio.get_running_loop().time()
    await d.wait_for(lambda: any(reason in r for r in d.daemon.reasons), 2, f"the reason {reason}")
    await _standstill(d)
    _check_stop_on_the_wire(d, since)


def _counters(d: Drive) -> dict[str, int]:
    return d.daemon.status().counters


@asynccontextmanager
async def _faulty_drive(tmp_path: Path) -> AsyncIterator[tuple[Drive, FaultyPolicy]]:
    params = params_for("straight")
    mpc = demo_settings("lvd-nmpc", "straight", "tcp/127.0.0.1:1", "unused", tmp_path, TEST_OVERRIDES).mpc
    policy = FaultyPolicy(random_lvd_policy(params, mpc))
    try:
        async with drive(tmp_path, policy=policy) as d:  # type: ignore[arg-type]
            yield d, policy
    finally:
        policy.release()


async def test_a_foreign_node_on_our_ids_stops_the_car_and_the_stop_latches(tmp_path: Path) -> None:
    """A second controller's heartbeat on our ID (a relay malfunction) while driving: the
    minimum-risk stop. During it neither a disengage (Enable=0 would leave the ECUs holding their
    speed) nor an engage is taken; it reaches standstill. While the intruder goes on, an engage
    is refused with the fault still present; once it has been quiet for FOREIGN_QUIET_S, the engage
    clears the fault and drives again."""
    async with drive(tmp_path) as d:
        await _engaged_moving(d)
        intruder = Intruder(d.channel)
        try:
            async with bounded_growth(d.daemon, f"a foreign node's {FOREIGN_FLOOD} frames on our command IDs"):
                await _foreign_node(d, intruder)
        finally:
            intruder.close()
        await asyncio.sleep(FOREIGN_QUIET_S)
        await d.wait_for(lambda: d.daemon.request_engage(True, "operator"), 10, "the engage once the bus is quiet")
        assert _counters(d)[f"fault.{FOREIGN_FRAME}.latched"] == 0
        check_envelope(d.tap, d.params)


async def _foreign_node(d: Drive, intruder: Intruder) -> None:
    """The intruder's first frame, the stop, its latches; then its flood."""
    intruder.send(CONTROLLER_HEARTBEAT, {"State": 1})
    await d.wait_stopping(timeout=2)
    since = asyncio.get_running_loop().time()
    assert d.daemon.bridge.state is EngagementState.DEGRADED
    assert d.daemon.request_engage(False, "operator") is False  # the stop goes on
    assert d.daemon.request_engage(True, "operator") is False
    assert any("minimum-risk stop in progress" in r for r in d.daemon.reasons), d.daemon.reasons
    await _standstill(d)
    assert all(enabled_since(d, since)), "Enable=0 went out during the stop"
    _check_stop_on_the_wire(d, since)
    counters = _counters(d)
    assert counters[f"can.foreign.{CONTROLLER_HEARTBEAT}"] >= 1
    assert counters[f"fault.{FOREIGN_FRAME}.latched"] == 1
    assert counters["disengage.refused"] >= 1 and counters["safety.disengage_refused"] >= 1
    assert counters["engage.refused"] >= 1
    # the intruder goes on (a flood): the cause is present, the engage refused and the fault kept
    for i in range(FOREIGN_FLOOD):
        intruder.send(CONTROLLER_HEARTBEAT, {"State": 1})
        if i % 100 == 0:
            await asyncio.sleep(0.01)
    await d.wait_for(
        lambda: _counters(d)[f"can.foreign.{CONTROLLER_HEARTBEAT}"] > FOREIGN_FLOOD, 10, "the flood received"
    )
    assert d.daemon.request_engage(True, "operator") is False
    status = d.daemon.status()
    assert any(r.startswith(f"{FOREIGN_FRAME}: still present") for r in status.reasons), status.reasons
    assert status.counters[f"fault.{FOREIGN_FRAME}.latched"] == 1
    assert d.daemon.bridge.state is EngagementState.SAFE_STOP


async def test_a_stuck_steering_actuator_is_an_ecu_fault_and_the_car_stops(tmp_path: Path) -> None:
    """The steering rack seizes at 0.2 rad (or a hijacked EPS holds it there): it reports ACTIVE,
    but its angle no longer follows the commands."""
    async with drive(tmp_path) as d:
        await _engaged_moving(d)
        async with bounded_growth(d.daemon, "a steering actuator that does not follow"):
            steering = d.sim.ecu_service.steering
            steering.angle = 0.2
            steering.params = steering.params.model_copy(update={"max_steer_rate": 1e-9})
            await _stops_for(d, STEERING_MISMATCH)
        counters = _counters(d)
        assert counters["can.steering_mismatch"] >= 1
        assert counters[f"fault.{STEERING_MISMATCH}.latched"] == 1
        check_envelope(d.tap, d.params)


async def test_ecu_status_values_outside_the_dbc_are_counted_and_the_car_stops(tmp_path: Path) -> None:
    """The steering ECU (say, newer firmware) reports a FaultCode the DBC does not define, in
    validly protected frames. Each is counted and dropped, never raised (the bus stays up); with
    no usable status the ECU counts as not reporting and the car stops."""
    async with drive(tmp_path) as d:
        await _engaged_moving(d)
        async with bounded_growth(d.daemon, "ECU status frames outside the DBC"):
            d.sim.ecu_service.steering.fault = 200  # type: ignore[assignment]
            await _stops_for(d, ECU_FAULT)
        counters = _counters(d)
        assert counters[f"can.ecu_status_invalid.{STEERING_STATUS}.unknown_fault"] >= 10
        assert counters.get("can.bus_lost", 0) == 0
        assert d.daemon.bridge.link.connected and d.daemon.bridge.link.counters["rx_errors"] == 0
        check_envelope(d.tap, d.params)


async def test_nan_control_outputs_degrade_after_k_in_a_row_and_never_reach_can(tmp_path: Path) -> None:
    async with _faulty_drive(tmp_path) as (d, policy):
        await _engaged_moving(d)
        async with bounded_growth(d.daemon, "non-finite control outputs"):
            limit = d.daemon.settings.health.control_invalid_steps
            before = d.daemon.counters["control.non_finite"]
            policy.nan = True
            await d.wait_stopping(timeout=3)
            since = asyncio.get_running_loop().time()
            assert d.daemon.counters["control.non_finite"] - before >= limit
            await d.wait_for(lambda: any(CONTROL_INVALID in r for r in d.daemon.reasons), 2, "the reason")
            await _standstill(d)
            _check_stop_on_the_wire(d, since)
        # still failing: the engage is refused and says why
        assert d.daemon.request_engage(True, "operator") is False
        assert any(r.startswith(f"{CONTROL_INVALID}: still present") for r in d.daemon.reasons), d.daemon.reasons
        counters = _counters(d)
        assert counters[f"fault.{CONTROL_INVALID}.latched"] == 1 and counters["control.invalid_in_row"] >= 1
        policy.nan = False
        await d.wait_for(lambda: d.daemon.request_engage(True, "operator"), 10, "the engage once outputs are good")
        check_envelope(d.tap, d.params)  # no NaN went out


async def test_a_hung_control_step_is_noticed_outside_it_and_the_car_stops(tmp_path: Path) -> None:
    """policy.control never returns: no control step runs supervision any more, but the
    supervision task and the sender's request age do; the watchdog's alive signal drops."""
    async with _faulty_drive(tmp_path) as (d, policy):
        await _engaged_moving(d)
        async with bounded_growth(d.daemon, "a hung control step"):
            policy.hang = True
            await asyncio.to_thread(policy.hung.wait, 5.0)
            assert policy.hung.is_set()
            hung_at = asyncio.get_running_loop().time()
            await d.wait_stopping(timeout=2)
            stopped = asyncio.get_running_loop().time()
            timeout = d.daemon.liveness.timeout_s
            assert stopped - hung_at <= timeout + 0.5
            assert not d.daemon.liveness.alive()
            await _standstill(d)
            assert policy.hung.is_set(), "the step returned: this was not a hang"
            _check_stop_on_the_wire(d, stopped)
        status = d.daemon.status()
        latched = {name for name in (CONTROL_HUNG, CONTROL_STALE) if status.counters.get(f"fault.{name}.latched")}
        assert latched, status.reasons
        assert any(name in r for r in status.reasons for name in latched)
        policy.release()
        await d.wait_for(lambda: d.daemon.liveness.alive(), 5, "the control path alive again")
        check_envelope(d.tap, d.params)
