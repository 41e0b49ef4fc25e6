"""A shutdown (SIGTERM/SIGINT to `lvd run`) while the car moves under control: the minimum-risk
stop runs to standstill first (Enable=0 at speed would leave the ECUs holding it), bounded by
`engage.shutdown_stop_s`; a car not under control is let go at once."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from bridge.can.safety import EngagementState
from tests.bridge.daemon.harness import drive

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]


async def test_a_shutdown_while_moving_stops_the_car_first(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await d.wait_engaged()
        await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.5, 30, "the car moving")
        since = asyncio.get_running_loop().time()
        stopping = asyncio.create_task(d.daemon.stop_vehicle("shutdown requested", 8.0))
        await d.wait_for(lambda: d.daemon.bridge.state is not EngagementState.ENGAGED, 1, "the stop started")
        assert await stopping is True
        # standing, as the ECU's status said it (10 ms and one 0.01 m/s step behind the car)
        assert d.daemon.bridge.state is EngagementState.SAFE_STOP and d.sim.ecu_service.powertrain.speed < 0.1
        late = [c for c in d.tap.longitudinal if c.time >= since + 0.1]
        assert late and all(c.enable for c in late)  # stopped under control, not let go
        assert late[-1].speed == 0.0


async def test_a_bounded_shutdown_stop_gives_up_and_a_car_not_under_control_is_let_go(tmp_path: Path) -> None:
    async with drive(tmp_path) as d:
        await d.wait_engaged()
        await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.5, 30, "the car moving")
        assert await d.daemon.stop_vehicle("shutdown requested", 0.0) is False  # no time to stand
        assert d.daemon.bridge.state is EngagementState.DEGRADED
    async with drive(tmp_path / "idle", overrides=("engage.mode=manual",)) as d:
        assert await d.daemon.stop_vehicle("shutdown requested", 8.0) is True
        assert d.daemon.bridge.state is EngagementState.DISENGAGED
