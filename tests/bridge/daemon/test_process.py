"""`lvd run` as a process: SIGTERM -> clean shutdown with exit 0 and a complete log; SIGKILL -> a
log that reads back (and that `lvd log recover` rebuilds). The simulated vehicle publishes on a
real loopback Zenoh endpoint from the test process; the daemon's CAN bus is python-can's virtual
bus inside its own process (nobody answers, so it stays disengaged, which is all this needs)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.can.bus import CanSettings
from bridge.sim.service import SimService
from bridge.zenoh.session import ZenohSettings, free_loopback_port
from replay.log.reader import read_log
from replay.log.tools import log_info, recover_log

pytestmark = [pytest.mark.timeout(150), pytest.mark.realtime]

LVD = [sys.executable, "-m", "bridge.cli.main"]


def _sim(endpoint: str, channel: str) -> SimService:
    """The vehicle the daemon process listens to (its ECUs on a bus the daemon cannot reach)."""
    return SimService(
        ZenohSettings(listen=[endpoint]), CanSettings(interface="virtual", channel=channel), "straight", 1_000_003,
        camera_hz=10.0,
    )  # fmt: skip


def _start_daemon(endpoint: str, log_dir: Path) -> subprocess.Popen[str]:
    cmd = [
        *LVD,
        "run",
        "--policy",
        "dwa-nmpc",  # no weight file needed: the lifecycle is the point
        "--zenoh-connect",
        endpoint,
        "--interface",
        "virtual",
        "--channel",
        f"lvd-proc-{os.getpid()}",
        "--log-dir",
        str(log_dir),
        "--set",
        "log.run_name=proc",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def _topics_on_disk(log_dir: Path) -> set[str]:
    """The topics of the records already in complete chunks of the log being written."""
    run_dirs = list(log_dir.iterdir())
    if not run_dirs:
        return set()
    try:
        return {r.topic for r in read_log(run_dirs[0])}
    except Exception:  # a part that is still being created (no header yet)
        return set()


async def _drive_until_logged(proc: subprocess.Popen[str], log_dir: Path, topics: set[str]) -> None:
    """Wait until the daemon's log holds driving data (its start-up, with the perception process
    loading torch, takes seconds) and complete chunks on disk hold records of `topics`."""
    deadline = time.monotonic() + 90
    while True:
        size = sum(p.stat().st_size for p in log_dir.glob("*/part-*.mcap"))
        if size >= 100_000 and topics <= _topics_on_disk(log_dir):  # a few camera frames, in flushed chunks
            return
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        assert time.monotonic() < deadline, f"the daemon did not log {topics}: {_topics_on_disk(log_dir)}"
        await asyncio.sleep(0.2)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
async def test_sigterm_and_sigint_shut_down_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    sim = _sim(endpoint, f"sim-{os.getpid()}")
    async with sim:
        proc = _start_daemon(endpoint, tmp_path)
        try:
            await _drive_until_logged(proc, tmp_path, {"/lvd/odometry", "/lvd/route", "/lvd/camera/front"})
            proc.send_signal(sig)
            out, _ = await asyncio.to_thread(proc.communicate, timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, out
    assert "stopped cleanly" in out
    run_dir = next(tmp_path.iterdir())
    info = log_info(run_dir)
    assert not info.truncated
    topics = {r.topic for r in read_log(run_dir)}
    assert {"/lvd/odometry", "/lvd/route", "/lvd/camera/front", "/events"} <= topics, topics
    events = [r.value for r in read_log(run_dir) if r.topic == "/events"]
    assert any("shutting down" in str(e["text"]) for e in events)


async def test_sigkill_leaves_a_recoverable_log(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    sim = _sim(endpoint, f"sim-kill-{os.getpid()}")
    async with sim:
        proc = _start_daemon(endpoint, tmp_path)
        try:
            await _drive_until_logged(proc, tmp_path, {"/lvd/odometry"})  # complete chunks on disk
            proc.kill()
            await asyncio.to_thread(proc.wait, 10)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == -signal.SIGKILL
    run_dir = next(tmp_path.iterdir())
    reader = read_log(run_dir)
    records = list(reader)
    assert reader.truncated
    assert any(r.topic == "/lvd/odometry" for r in records)
    part = next(run_dir.glob("part-*.mcap"))
    report = recover_log(part, tmp_path / "recovered.mcap")
    assert report is not None
    assert any(r.topic == "/lvd/odometry" for r in read_log(tmp_path / "recovered.mcap"))
