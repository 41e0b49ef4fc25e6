"""Total-size retention of a log directory, on real run directories written by the log writer."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest

from bridge.record.log_writer import LogWriter
from bridge.record.retention import prune_runs, run_dirs
from tests.samples import camera


def _run(log_dir: Path, name: str, frames: int) -> Path:
    """A real run: `frames` camera frames of ~20 kB each."""
    with LogWriter(log_dir, name, compression="none") as writer:
        for i in range(frames):
            writer.write(camera(i, 20_000))
        return writer.run_dir


def _total(paths: list[Path]) -> int:
    return sum(p.stat().st_size for run in paths for p in run.rglob("*") if p.is_file())


def test_the_oldest_runs_go_first_until_the_rest_fit_and_the_running_one_never(tmp_path: Path) -> None:
    runs = [_run(tmp_path, f"r{i}", 20) for i in range(4)]  # ~400 kB each, oldest first by name
    os.rename(runs[0], tmp_path / ("20000101-000000-" + runs[0].name[16:]))  # an old run from another day
    runs[0] = tmp_path / ("20000101-000000-" + runs[0].name[16:])
    foreign = tmp_path / "notes"  # not a run: never touched
    foreign.mkdir()
    (foreign / "big.bin").write_bytes(b"\0" * 2_000_000)
    each = _total([runs[1]])
    keep = runs[0]  # pretend the oldest is the one being written: it must survive
    before = _total(runs)
    result = prune_runs(tmp_path, int(2.5 * each), keep=keep)
    assert result.total_bytes == before
    assert result.deleted == [runs[1], runs[2]]  # the oldest two besides the kept one
    assert sorted(run_dirs(tmp_path)) == sorted([runs[0], runs[3]])
    assert (foreign / "big.bin").exists()
    assert result.kept_bytes == _total([runs[0], runs[3]]) and not result.over_limit


def test_a_running_run_alone_over_the_limit_is_kept_and_reported(tmp_path: Path) -> None:
    running = _run(tmp_path, "big", 20)
    result = prune_runs(tmp_path, 1000, keep=running)
    assert result.deleted == [] and result.over_limit and running.exists()


def test_a_negative_limit_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="negative"):
        prune_runs(tmp_path, -1)


@pytest.mark.timeout(120)
async def test_the_daemon_keeps_its_log_directory_within_the_limit(tmp_path: Path) -> None:
    from tests.bridge.daemon.harness import drive

    old = [_run(tmp_path, f"old{i}", 20) for i in range(3)]  # the drive logs into tmp_path too
    limit = _total(old[:1]) + 1
    async with drive(tmp_path, overrides=(f"log.retain_bytes={limit}",)) as d:
        await d.wait_for(lambda: not any(p.exists() for p in old), 10, "the old runs deleted")
        assert d.daemon.core.log is not None and d.daemon.core.log.run_dir.exists()
        await asyncio.sleep(0.2)
        assert d.daemon.status().counters["log.retention_deleted"] == 3
