"""Fault injection while driving: the daemon keeps running, performs the minimum-risk stop where it
should, never emits an out-of-envelope or non-finite command, and logs the events.

Real parts throughout: the simulator and the daemon over loopback Zenoh, python-can's virtual bus,
the simulated ECUs with their E2E checks, the real MPC and network, real MCAP logs."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import struct
import time
from pathlib import Path

import psutil
import pytest

from bridge.can.safety import EngagementState
from bridge.daemon.supervisor import ECU_ENGAGE_GRACE_S
from bridge.wire.messages import Odometry
from replay.log.reader import read_log
from tests.bridge.daemon.harness import Drive, check_envelope, drive
from vehicle.can_db import EcuState, FaultCode

pytestmark = [pytest.mark.timeout(180), pytest.mark.realtime]


def _events(log_dir: Path) -> list[dict[str, object]]:
    return [record.value for record in read_log(log_dir) if record.topic == "/events"]


def _check_stop(d: Drive, since: float) -> None:
    """During the stop the target speed falls at no more than the preset's stop deceleration."""
    cmds = [c for c in d.tap.longitudinal if c.time >= since]
    assert cmds, "no longitudinal commands during the stop"
    for a, b in itertools.pairwise(cmds):
        dt = max(b.time - a.time, 0.01)
        assert a.speed - b.speed <= d.params.stop_decel * dt + 0.02, (a, b)


CONTROL_HZ = 50  # the demo's control rate: steps per second of driving


async def _engaged_then(d: Drive, seconds: float = 1.0) -> float:
    """Engaged, then `seconds` worth of control steps driven (counted, not slept: a starved machine
    runs fewer per second); the loop time then (time.monotonic(), the tap's clock)."""
    await d.wait_engaged()
    await _steps(d, round(CONTROL_HZ * seconds), "driving engaged")
    return asyncio.get_running_loop().time()


async def _steps(d: Drive, n: int, what: str, timeout: float = 30.0) -> None:
    """Wait for `n` more control steps (each one supervised: the daemon had its chance to react)."""
    target = d.daemon.counters["control.steps"] + n
    await d.wait_for(lambda: d.daemon.counters["control.steps"] >= target, timeout, what)


def _counted(d: Drive, prefix: str) -> int:
    return sum(v for k, v in d.daemon.status().counters.items() if k.startswith(prefix))


async def test_camera_stops_then_minimum_risk_stop(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        since = await _engaged_then(d)
        d.sim.publish_camera = False
        await d.wait_stopping(timeout=10)
        await d.wait_for(lambda: any("camera" in r for r in d.daemon.reasons), 5, "the camera reason")
        stopping = len(d.tap.longitudinal)
        await d.wait_for(lambda: len(d.tap.longitudinal) >= stopping + 100, 10, "1 s of stop commands")
        # no re-engagement by itself when the camera comes back
        d.sim.publish_camera = True
        await d.wait_for(lambda: not any("camera" in r for r in d.daemon.reasons), 10, "the camera back")
        await _steps(d, 25, "control steps with the camera back")
        assert d.daemon.bridge.state in (EngagementState.DEGRADED, EngagementState.SAFE_STOP)
        check_envelope(d.tap, d.params)
        _check_stop(d, since)
        # an explicit engage works again once healthy
        await d.wait_for(lambda: d.daemon.request_engage(True, "test"), 10, "re-engagement")
    events = _events(next(tmp_path.iterdir()))
    assert any("minimum-risk stop" in str(e["text"]) and "camera" in str(e["text"]) for e in events)


async def test_odometry_stops_then_minimum_risk_stop(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await _engaged_then(d)
        d.sim.publish_odometry = False
        await d.wait_stopping(timeout=5)
        await d.wait_for(lambda: any("odometry" in r for r in d.daemon.reasons), 5, "the odometry reason")
        check_envelope(d.tap, d.params)


async def test_route_disappears_then_minimum_risk_stop(tmp_path: Path) -> None:
    async with drive(tmp_path, overrides=("health.route_stale_s=2.0",)) as d:
        await _engaged_then(d)
        d.sim.publish_route = False
        await d.wait_stopping(timeout=6)
        await d.wait_for(lambda: any("route" in r for r in d.daemon.reasons), 5, "the route reason")
        check_envelope(d.tap, d.params)


async def test_garbage_and_nan_payloads_are_rejected_and_counted(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await _engaged_then(d, 0.5)
        key = f"lvd/{d.daemon.settings.vehicle}"
        good_odo = d.daemon.inputs.odometry
        assert good_odo is not None
        header = json.dumps({**good_odo.model_dump(mode="json"), "x": math.nan}).encode()
        nan_odometry = struct.pack("<2sBBI", b"LV", 1, Odometry.kind, len(header)) + header
        assert b"NaN" in nan_odometry
        session = d.sim.session  # the vehicle side publishes garbage, like a faulty sensor driver
        assert session is not None
        for _ in range(20):
            for topic in ("camera/front", "odometry", "route", "engage"):
                session.put(f"{key}/{topic}", b"\x00garbage\xff" * 7)
            session.put(f"{key}/odometry", nan_odometry)
            session.put(f"{key}/camera/front", b"LVD1" + b"\x00" * 40)
            await asyncio.sleep(0.02)  # pacing the burst, as a sensor would
        await d.wait_for(lambda: _counted(d, "odometry.invalid") >= 40, 10, "the invalid odometry counted")
        await d.wait_for(lambda: _counted(d, "engage.refused.unsigned") >= 20, 10, "the unsigned commands counted")
        await d.wait_for(lambda: _counted(d, "route.invalid") >= 20, 10, "the invalid routes counted")
        await d.wait_for(
            lambda: _counted(d, "camera.invalid") + _counted(d, "camera.dropped") >= 20, 10, "the camera garbage"
        )
        status = d.daemon.status()
        assert sum(v for k, v in status.counters.items() if k.startswith("odometry.invalid")) >= 40
        camera_invalid = sum(v for k, v in status.counters.items() if k.startswith("camera.invalid"))
        # the camera subscriber keeps at most 2 payloads in flight: the rest of a burst is dropped unread
        assert camera_invalid >= 1
        assert camera_invalid + status.counters["camera.dropped"] >= 20
        assert sum(v for k, v in status.counters.items() if k.startswith("route.invalid")) >= 20
        assert status.counters.get("engage.refused.unsigned", 0) >= 20
        # valid traffic goes on: still engaged, no non-finite command went out
        assert d.daemon.bridge.state is EngagementState.ENGAGED
        check_envelope(d.tap, d.params)


async def test_ecus_stop_answering_then_stop(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await _engaged_then(d)
        await d.sim.ecu_service.close()
        await d.wait_stopping(timeout=5)
        await d.wait_for(lambda: any("ecu" in r.lower() for r in d.daemon.reasons), 5, "the ECU reason")
        check_envelope(d.tap, d.params)


async def test_ecu_timeout_then_stop_then_one_engage_rearms_and_engages(tmp_path: Path) -> None:
    """A command stall longer than the ECUs' timeout: they fall into SAFE_STATE/TIMEOUT and the
    daemon stops. An ECU leaves its safe state only on an enable edge, so one engage request from
    the standstill sends Enable=0 frames first (re-arming them), then engages by itself."""
    async with drive(tmp_path) as d:
        await _engaged_then(d, 0.5)
        ecus = (d.sim.ecu_service.steering, d.sim.ecu_service.powertrain)
        assert all(e.state is EcuState.ACTIVE for e in ecus)

        def stall() -> None:  # the sender cannot tick while the envelope's lock is held
            with d.daemon.bridge.sender.lock:
                time.sleep(0.3)

        await asyncio.to_thread(stall)
        await d.wait_for(lambda: all(e.fault is FaultCode.TIMEOUT for e in ecus), 5, "ECU timeouts")
        await d.wait_for(lambda: d.daemon.bridge.state is EngagementState.SAFE_STOP, 10, "the standstill")
        assert all(e.state is EcuState.SAFE_STATE for e in ecus)
        assert d.daemon.request_engage(True, "test") is False  # re-arming first
        rearm_from = time.monotonic()
        assert d.daemon.bridge.state is EngagementState.DISENGAGED
        await d.wait_engaged(timeout=2)
        await d.wait_for(lambda: all(e.state is EcuState.ACTIVE for e in ecus), 2, "ACTIVE ECUs")
        off = [c for c in d.tap.steering if c.time >= rearm_from and not c.enable]
        assert len(off) >= 5  # the Enable=0 frames of the re-arm reached the bus
        # past the engage grace (ECU_ENGAGE_GRACE_S) and supervised since: the daemon drives on, no new stop
        loop = asyncio.get_running_loop()
        engaged_at = d.daemon.supervisor.engaged_at
        assert engaged_at is not None
        await d.wait_for(lambda: loop.time() - engaged_at > 2 * ECU_ENGAGE_GRACE_S, 5, "the engage grace")
        await _steps(d, 10, "control steps after the grace")
        assert d.daemon.status().state == "engaged", d.daemon.reasons
        assert d.daemon.request_engage(True, "test again") is True  # engaged already: nothing changes
        check_envelope(d.tap, d.params)
    events = [str(e["text"]) for e in _events(next(tmp_path.iterdir()))]
    assert any("minimum-risk stop" in e and "safe state (TIMEOUT)" in e for e in events), events
    assert any("re-arming with Enable=0" in e for e in events), events
    assert any("ECUs re-armed" in e and e.startswith("engaged") for e in events), events


async def test_can_bus_error_then_stop_and_reconnect(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await _engaged_then(d)
        bus = d.daemon.bridge.link.bus
        assert bus is not None
        bus.shutdown()  # the daemon's bus dies under it: sends fail, the link reconnects
        await d.wait_stopping(timeout=5)
        await d.wait_for(lambda: any("can" in r.lower() for r in d.daemon.reasons), 5, "the CAN reason")
        await d.wait_for(lambda: d.daemon.bridge.link.counters["reconnects"] >= 1, 10, "the CAN reconnect")
        check_envelope(d.tap, d.params)


async def test_mpc_failure_falls_back_then_stops(tmp_path: Path) -> None:
    # an MPC slower than its deadline on every tick (a 1 us deadline): fallback, then the stop
    async with drive(tmp_path, overrides=("mpc.deadline_s=0.000001", "mpc.failure_limit=3")) as d:
        await d.wait_for(lambda: d.daemon.counters["mpc.fallback"] >= 3, 30, "MPC fallbacks")
        await d.wait_for(
            lambda: d.daemon.last_control is not None and d.daemon.last_control.stop_requested, 5, "the stop request"
        )
        await _steps(d, 25, "control steps after the stop request")  # each supervised: a stop would latch
        assert d.daemon.bridge.state is not EngagementState.ENGAGED  # never engaged, or stopped at once
        assert d.daemon.counters["control.non_finite"] == 0
        check_envelope(d.tap, d.params)


async def test_nothing_listens_beyond_loopback(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await d.wait_for(lambda: d.daemon.counters["control.steps"] > 0, 30, "control steps")
        # a command carrying a new vision output went on CAN at once (can.event_send)
        await d.wait_for(lambda: d.daemon.bridge.sender.stats.kicks > 0, 30, "an event-triggered send")
        conns = psutil.Process().net_connections(kind="inet")
        assert conns
        for conn in conns:
            assert conn.laddr.ip in ("127.0.0.1", "::1"), conn
            if conn.raddr:
                assert conn.raddr.ip in ("127.0.0.1", "::1"), conn
        assert all(c.type != 2 or c.laddr.ip.startswith("127.") for c in conns)  # no UDP scouting socket
