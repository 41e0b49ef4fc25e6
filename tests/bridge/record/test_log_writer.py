"""The writer: parts split by size and time, a bounded queue that drops instead of blocking,
chunks that reach the disk within their interval, and the lifecycle."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from bridge.record.log_format import EVENTS_TOPIC, FORMAT_METADATA, IMAGE_TOPIC, POSE_TOPIC, TF_TOPIC, static_channels
from bridge.record.log_writer import LogWriter
from replay.log.reader import read_log
from replay.log.scanner import McapScanner
from replay.log.tools import log_info
from tests import samples
from tests.tmpfs import small_tmpfs
from tests.waiting import wait_until

pytestmark = pytest.mark.timeout(30)


def test_split_by_size_gives_complete_parts(tmp_path: Path) -> None:
    frames = [samples.camera(i, 3000) for i in range(120)]  # ~360 kB of incompressible images
    with LogWriter(tmp_path, "split", chunk_size=16 * 1024, max_part_bytes=64 * 1024, vehicle=None) as writer:
        for frame in frames:
            assert writer.write(frame)
    parts = writer.parts
    assert len(parts) >= 4
    assert writer.stats.parts == len(parts)
    assert [p.name for p in parts] == [f"part-{i:04d}.mcap" for i in range(len(parts))]
    for index, part in enumerate(parts):
        assert part.stat().st_size < 64 * 1024 + 2 * 16 * 1024 + 16 * 1024  # limit + a chunk + schemas/summary
        with part.open("rb") as f:
            reader = make_reader(f)  # seeking: footer and index are there
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes
            assert {c.topic for c in summary.channels.values()} >= set(static_channels())
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            assert metadata[FORMAT_METADATA]["part"] == str(index)
            assert len(list(reader.iter_messages())) > 0
        assert not read_log(part).truncated
    # the run directory reads as one log; sequence numbers run on across parts
    got = list(read_log(writer.run_dir, topics=["/lvd/camera/front"]))
    assert [r.value for r in got] == frames
    assert [r.sequence for r in got] == list(range(1, len(frames) + 1))
    info = log_info(writer.run_dir)
    assert info.missing == 0 and len(info.parts) == len(parts)
    assert writer.stats.bytes_written == sum(p.stat().st_size for p in parts)


def test_split_by_duration(tmp_path: Path) -> None:
    with LogWriter(tmp_path, "minutes", max_part_duration_s=0.15, chunk_interval_s=None) as writer:
        for i in range(8):
            writer.write(samples.odometry(i))
            time.sleep(0.05)  # kept: the writes span 0.4 s, so the parts split by time
        wait_until(lambda: len(writer.parts) >= 3)
    assert len(writer.parts) >= 3
    odometry = [r.value for r in read_log(writer.run_dir, topics=["/lvd/odometry"])]
    assert odometry == [samples.odometry(i) for i in range(8)]
    for part in writer.parts:
        assert not read_log(part).truncated


def test_a_full_queue_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path, "stall", queue_items=4)
    release = threading.Event()
    stalled = threading.Event()
    process = writer._process

    def stalled_process(item: Any) -> None:
        stalled.set()
        assert release.wait(10)
        process(item)

    writer._process = stalled_process  # type: ignore[method-assign]
    assert writer.write(samples.odometry(0))
    assert stalled.wait(5)  # the writer thread is stuck in the first item's write
    start = time.perf_counter()
    accepted = [writer.write(samples.odometry(i)) for i in range(1, 51)]
    burst_s = time.perf_counter() - start
    assert burst_s < 0.5  # nothing blocked (50 calls)
    assert accepted == [True] * 4 + [False] * 46
    stats = writer.stats
    assert stats.dropped == {"/lvd/odometry": 46, POSE_TOPIC: 46, TF_TOPIC: 46}
    assert stats.queued == 4 and stats.queue_high_water == 4
    writer._process = process  # type: ignore[method-assign]
    release.set()
    wait_until(lambda: writer.stats.queued == 0)
    assert writer.write(samples.odometry(51))  # room again
    writer.close()
    assert writer.stats.written["/lvd/odometry"] == 6

    records = list(read_log(writer.parts[0], log_time_order=False))
    (event,) = [r.value for r in records if r.topic == EVENTS_TOPIC]
    assert event["level"] == "warning" and event["source"] == "log"
    assert event["data"] == {"dropped": {"/lvd/odometry": 46}, "total": 46}
    assert "dropped 46" in event["text"]
    # the drops show as a sequence gap: 1..5 written, 6..51 dropped, 52 written
    sequences = [r.sequence for r in records if r.topic == "/lvd/odometry"]
    assert sequences == [1, 2, 3, 4, 5, 52]
    info = {c.topic: c for c in log_info(writer.parts[0]).channels}
    assert info["/lvd/odometry"].missing == 46 and info["/lvd/odometry"].gaps == [(5, 52)]
    assert info[TF_TOPIC].missing == 46


def test_the_queue_is_bounded_in_bytes_too(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path, "bytes", queue_bytes=20_000)
    release = threading.Event()
    process = writer._process

    def stalled_process(item: Any) -> None:
        release.wait(10)
        process(item)

    writer._process = stalled_process  # type: ignore[method-assign]
    writer.write(samples.odometry(0))
    wait_until(lambda: writer.stats.queued == 0)  # taken by the stalled thread
    accepted = [writer.write(samples.camera(i, 6000)) for i in range(10)]
    assert accepted.count(True) == 3  # 3 x ~6.3 kB fit in 20 kB
    release.set()
    writer.close()
    assert writer.stats.dropped[IMAGE_TOPIC] == 7


def test_chunks_reach_the_file_within_the_chunk_interval(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path, "interval", chunk_interval_s=0.1)
    try:
        for i in range(5):
            writer.write(samples.odometry(i))
        path = writer.parts[0]

        def on_disk() -> int:
            return sum(1 for raw in McapScanner(path).messages({"/lvd/odometry"}))

        wait_until(lambda: on_disk() == 5, timeout=2.0)  # far below the 1 MB chunk size
        assert read_log(path).truncated  # still open: no footer yet
    finally:
        writer.close()
    assert not read_log(path).truncated


def test_flush_writes_the_chunk_now(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path, "flush", chunk_interval_s=None)
    writer.write(samples.status(1))
    assert writer.flush()
    assert [r.value for r in read_log(writer.parts[0])] == [samples.status(1)]
    writer.close()
    assert not writer.flush()


def test_writes_after_close_are_dropped_and_counted(tmp_path: Path) -> None:
    with LogWriter(tmp_path, "closed") as writer:
        writer.write(samples.odometry(1))
    assert writer.closed
    assert not writer.write(samples.odometry(2))
    assert writer.stats.dropped["/lvd/odometry"] == 1
    writer.close()  # twice is fine
    assert [r.value for r in read_log(writer.parts[0], topics=["/lvd/odometry"])] == [samples.odometry(1)]


async def test_aclose_from_the_event_loop(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path, "async")
    for i in range(100):
        writer.write(samples.odometry(i))  # from the loop: never blocks
    await writer.aclose()
    assert writer.closed and writer.stats.written["/lvd/odometry"] == 100
    assert writer.stats.writer_cpu_s > 0.0


def test_run_directories_do_not_collide(tmp_path: Path) -> None:
    a = LogWriter(tmp_path, "same")
    b = LogWriter(tmp_path, "same")
    a.close()
    b.close()
    assert a.run_dir != b.run_dir and a.run_dir.parent == b.run_dir.parent == tmp_path
    assert a.run_dir.name[:15].replace("-", "").isdigit()  # YYYYmmdd-HHMMSS


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 256 KiB tmpfs: writes past it fail with ENOSPC, as on a full disk."""
    with small_tmpfs(tmp_path, "256k") as mount_point:
        yield mount_point


def test_a_full_disk_stops_logging_without_raising_into_callers(small_disk: Path) -> None:
    writer = LogWriter(small_disk, "diskfull", chunk_size=16_384, chunk_interval_s=0.05)
    for i in range(200):  # 200 x ~6 kB of incompressible image data: far more than 256 KiB
        writer.write(samples.camera(i, 6000))
        if writer.stats.error is not None:
            break
        time.sleep(0.002)  # kept: paced writes; the loop stops once the writer reports the full disk
    wait_until(lambda: writer.stats.error is not None)
    assert "No space left" in str(writer.stats.error)
    assert not writer.write(samples.odometry(1))  # dropped, counted, no exception
    writer.close()
    assert writer.stats.dropped["/lvd/odometry"] == 1
    # what reached the disk before it filled up is still readable
    frames = [r.value for r in read_log(writer.parts[0], topics=["/lvd/camera/front"])]
    assert frames and frames == [samples.camera(i, 6000) for i in range(len(frames))]


@pytest.mark.parametrize("interval", [0.1, None])
def test_the_open_part_is_fdatasynced_every_interval(tmp_path: Path, interval: float | None) -> None:
    """With `sync_interval_s` the finished chunks of the open part are on the disk within about
    that long (what a power loss may lose); without, a part is synced only when it ends."""
    writer = LogWriter(tmp_path, "sync", chunk_size=4096, chunk_interval_s=0.02, sync_interval_s=interval)
    for i in range(40):
        assert writer.write(samples.camera(i, 3000))
        time.sleep(0.01)
    time.sleep(0.3)  # the writer wakes for the chunk deadline and, with an interval, the sync
    stats = writer.stats
    assert stats.bytes_written > 100_000
    if interval is None:
        assert stats.synced_bytes == 0
    else:
        assert 0.8 * stats.bytes_written <= stats.synced_bytes <= stats.bytes_written
    writer.close()
    assert writer.stats.synced_bytes == (writer.stats.bytes_written if interval is not None else 0)
