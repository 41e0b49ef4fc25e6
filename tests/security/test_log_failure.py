"""A log writer that fails (here: a real full disk, a 64 KiB tmpfs) is a fault: the daemon keeps
running, says why on its status and events, stops the car if it was moving, and refuses to engage
while nothing is recorded (`log.required`, default on); with `log.required=false` it drives on
unlogged. Needs `mount` (root); skipped where the machine does not allow it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from bridge.can.safety import EngagementState
from bridge.daemon.health import LOG_FAILED
from tests.bridge.daemon.harness import Drive, drive
from tests.security.hostile import at_standstill
from tests.tmpfs import small_tmpfs

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime]

DISK_BYTES = 64 * 1024  # a few camera frames: the writer fails within the first second


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    with small_tmpfs(tmp_path, f"{DISK_BYTES}") as mount_point:
        yield mount_point


def _failed(d: Drive) -> bool:
    return d.daemon.log is not None and d.daemon.log.error is not None


async def test_a_full_disk_stops_the_car_and_blocks_engage(full_disk: Path) -> None:
    async with drive(full_disk) as d:
        await d.wait_for(lambda: _failed(d), 20, "the log writer to fail on the full disk")
        await d.wait_for(lambda: d.daemon.bridge.state is not EngagementState.ENGAGED, 5, "no longer engaged")
        await d.wait_for(lambda: at_standstill(d), 10, "the standstill")
        assert d.daemon.request_engage(True, "operator") is False
        assert any(r.startswith(f"{LOG_FAILED}: still present") for r in d.daemon.reasons), d.daemon.reasons
        counters = d.daemon.status().counters
        assert counters[f"fault.{LOG_FAILED}.latched"] == 1 and counters[f"fault.{LOG_FAILED}"] == 1
        assert d.daemon.bridge.state is not EngagementState.ENGAGED


async def test_with_logging_not_required_the_car_drives_on_unlogged(full_disk: Path) -> None:
    async with drive(full_disk, overrides=("log.required=false",)) as d:
        await d.wait_for(lambda: _failed(d), 20, "the log writer to fail on the full disk")
        await d.wait_engaged()
        await d.wait_for(lambda: d.sim.ecu_service.powertrain.speed > 1.0, 30, "the car moving")
        assert d.daemon.bridge.state is EngagementState.ENGAGED
        assert f"fault.{LOG_FAILED}.latched" not in d.daemon.status().counters or (
            d.daemon.status().counters[f"fault.{LOG_FAILED}.latched"] == 0
        )
