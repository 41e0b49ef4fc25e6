"""What a crash leaves: a writer process killed with SIGKILL, files cut at any byte, and the
tools (`info`, `recover`) and errors around them."""

from __future__ import annotations

import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

import bridge.record.log_files
from bridge.record.log_format import CAN_RX_TOPIC, RECOVERY_METADATA, can_fields, lvd_topic
from bridge.record.log_writer import LogWriter
from replay.log.cli import main as log_cli
from replay.log.reader import LogFormatError, read_log
from replay.log.records import FormatVersionError, NotALogError
from replay.log.tools import format_info, log_info, recover_log
from tests import samples
from tests.replay.log import crash_writer
from tests.samples import norm

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[3]
STREAM_TOPICS = {
    "camera": "/lvd/camera/front",
    "odometry": "/lvd/odometry",
    "status": "/lvd/status",
    "can": CAN_RX_TOPIC,
}


def comparable(value: Any) -> Any:
    return can_fields(value) if hasattr(value, "arbitration_id") else value


def expected_stream(n: int) -> list[tuple[str, int, Any]]:
    """(topic, log time, value) of the first n items the crash writer writes."""
    out = []
    for j in range(n):
        kind, message = samples.stream_item(j)
        out.append((STREAM_TOPICS[kind], crash_writer.log_time(j), comparable(message)))
    return out


def recovered_stream(path: Path) -> tuple[list[tuple[str, int, Any]], Any]:
    reader = read_log(path, topics=set(STREAM_TOPICS.values()))
    got = [(r.topic, r.log_time_ns, comparable(r.value)) for r in reader]
    return got, reader


# Lower estimates of what one item adds to a chunk, uncompressed: its JSON or payload plus the
# derived Foxglove records (pose + tf of an odometry, decoded signals of a CAN frame) and the MCAP
# record headers. Kept on the low side so that "lost < one chunk" cannot pass by overestimating.
_ITEM_OVERHEAD = {"camera": 300, "odometry": 350, "can": 150, "status": 450}


def item_bytes(j: int) -> int:
    """About what item j adds to a chunk, uncompressed (a lower estimate)."""
    kind, message = samples.stream_item(j)
    if kind == "camera":
        return len(message.data) + _ITEM_OVERHEAD["camera"]
    return _ITEM_OVERHEAD.get(kind, 150)


class Child:
    """The crash writer in a subprocess, with its stdout read by a thread."""

    def __init__(self, log_dir: Path, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.replay.log.crash_writer", str(log_dir), *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        threading.Thread(target=self._pump, args=(self.proc.stdout,), daemon=True).start()
        self.part = Path(self.next_line(20))

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.put(line.strip())
        self.lines.put("<eof>")

    def next_line(self, timeout: float) -> str:
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            self.kill()
            raise AssertionError(f"crash writer silent for {timeout} s; stderr: {self.stderr()}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stderr(self) -> str:
        return self.proc.stderr.read() if self.proc.stderr and self.proc.poll() is not None else ""

    def drain(self) -> list[str]:
        out = []
        while (line := self.next_line(10)) != "<eof>":
            out.append(line)
        return out


def test_sigkill_mid_write_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    child = Child(tmp_path, "continuous")
    try:
        deadline = time.monotonic() + 20
        while child.part.stat().st_size < 6 * crash_writer.CHUNK_SIZE:  # a few chunks on disk
            assert time.monotonic() < deadline, "crash writer too slow"
            child.next_line(10)
    finally:
        child.kill()
    assert child.proc.returncode == -signal.SIGKILL
    printed = [int(line) for line in child.drain() if line.isdigit()]
    submitted = (printed[-1] + 1) if printed else 0  # items whose write() returned before the kill
    size = child.part.stat().st_size

    # the seeking reader cannot open it ...
    with child.part.open("rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    # ... ours reads every complete chunk, in order: an exact prefix of what was written
    got, reader = recovered_stream(child.part)
    assert reader.truncated
    assert 0 <= reader.unreadable_bytes < crash_writer.CHUNK_SIZE + 8 * 1024  # at most a cut-off chunk
    assert len(got) > 50
    assert got == expected_stream(len(got))
    # what is missing fits in the chunk that was being built (plus the odd item in the queue)
    lost = range(len(got), max(submitted, len(got)) + 1)
    assert sum(item_bytes(j) for j in lost) < crash_writer.CHUNK_SIZE + 3 * item_bytes(0)

    # info says so
    info = log_info(child.part)
    assert info.truncated and info.unreadable_bytes == reader.unreadable_bytes and info.size == size
    assert "TRUNCATED" in format_info(info)

    # recover: an indexed file the seeking reader opens, with the same messages
    out = tmp_path / "recovered.mcap"
    report = recover_log(child.part, out)
    assert report.truncated and report.bytes_lost == reader.unreadable_bytes
    raw_truncated = [(r.channel.topic, r.message) for _, r in read_log(child.part).raw_messages()]
    assert report.messages == len(raw_truncated)
    with out.open("rb") as f:
        seeking = make_reader(f)
        assert seeking.get_summary() is not None
        raw_recovered = [(c.topic, m) for _, c, m in seeking.iter_messages(log_time_order=False)]
        metadata = {m.name: m.metadata for m in seeking.iter_metadata()}
    assert raw_recovered == raw_truncated
    assert metadata[RECOVERY_METADATA]["truncated"] == "true"
    recovered_reader = read_log(out)
    assert not recovered_reader.truncated
    assert recovered_stream(out)[0] == got
    assert recovered_reader.metadata["lvd-nmpc"] == reader.metadata["lvd-nmpc"]


def test_sigkill_of_an_idle_writer_loses_only_the_chunk_in_memory(tmp_path: Path) -> None:
    n = 400
    child = Child(tmp_path, "idle", str(n))
    try:
        assert child.next_line(20) == "idle"
    finally:
        child.kill()
    got, reader = recovered_stream(child.part)
    assert reader.truncated and reader.unreadable_bytes == 0  # killed between writes: no partial record
    assert got == expected_stream(len(got))
    assert 0 < len(got) < n
    assert sum(item_bytes(j) for j in range(len(got), n)) < crash_writer.CHUNK_SIZE + item_bytes(0)


def chunk_ends_and_counts(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of every chunk of a complete file, in file order."""
    from mcap.stream_reader import breakup_chunk

    out = []
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(index.chunk_start_offset + 9)
            from mcap.data_stream import ReadDataStream
            from mcap.records import Chunk, Message

            chunk = Chunk.read(ReadDataStream(f))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            out.append((index.chunk_start_offset + index.chunk_length, count))
    return out


def test_a_file_cut_at_any_byte_reads_every_complete_chunk(tmp_path: Path) -> None:
    with LogWriter(tmp_path, "cut", chunk_size=4096, chunk_interval_s=None) as writer:
        for j in range(300):
            kind, message = samples.stream_item(j)
            if kind == "can":
                writer.write_can(message, crash_writer.log_time(j))
            else:
                writer.write(message, crash_writer.log_time(j))
    full = writer.parts[0]
    data = full.read_bytes()
    expected = [norm(r) for r in read_log(full, log_time_order=False)]
    raw_expected = [(r.channel.topic, r.message) for _, r in read_log(full, log_time_order=False).raw_messages()]
    chunks = chunk_ends_and_counts(full)
    assert len(chunks) > 20
    # bytes of the largest chunk: 4096 of messages, or the first, which also holds every schema
    largest = max(b - a for a, b in itertools.pairwise([0, *(end for end, _ in chunks)]))
    assert largest < 4096 + 4096
    cuts = {len(data) - 1, len(data) - 30, chunks[0][0] - 1, chunks[0][0], chunks[0][0] + 1}
    cuts |= {end + d for end, _ in chunks[1::4] for d in (-1, 0, 9, 40)}
    cuts |= set(range(400, len(data), len(data) // 15))
    cut_file = tmp_path / "cut.mcap"
    for cut in sorted(cuts):
        cut_file.write_bytes(data[:cut])
        reader = read_log(cut_file, log_time_order=False)
        got = [norm(r) for r in reader]
        assert reader.truncated, cut
        assert got == expected[: len(got)], cut
        raw = [(r.channel.topic, r.message) for _, r in reader.raw_messages()]
        complete = sum(count for end, count in chunks if end <= cut)
        assert len(raw) >= complete, cut  # every complete chunk read
        assert raw == raw_expected[: len(raw)], cut
        assert 0 <= reader.unreadable_bytes < largest + 2048, cut  # at most one cut-off chunk
    # recover a cut inside the data: the result is indexed and holds the same messages
    cut = chunks[len(chunks) // 2][0] + 17
    cut_file.write_bytes(data[:cut])
    out = tmp_path / "fixed.mcap"
    report = recover_log(cut_file, out)
    assert report.truncated and 0 < report.bytes_lost < 4096 + 2048
    with out.open("rb") as f:
        again = [(c.topic, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert again == raw_expected[: len(again)] and len(again) == report.messages
    assert len(again) >= sum(count for end, count in chunks if end <= cut)


def test_info_on_a_complete_log(tmp_path: Path) -> None:
    with LogWriter(tmp_path, "info") as writer:
        for i in range(101):
            writer.write(samples.odometry(i), log_time_ns=1_000_000_000 + i * 10_000_000)  # 100 Hz for 1 s
        writer.write_can(samples.can_frame(1), log_time_ns=1_000_000_000)
    info = log_info(writer.parts[0])
    channels = {c.topic: c for c in info.channels}
    odometry = channels["/lvd/odometry"]
    assert (odometry.messages, odometry.missing, odometry.schema_name) == (101, 0, "lvd.Odometry")
    assert odometry.rate_hz == pytest.approx(100.0)
    assert channels["/tf"].schema_name == "foxglove.FrameTransform" and channels["/tf"].messages == 101
    assert channels["/lvd/plan"].messages == 0  # registered, unused
    assert info.duration_s == pytest.approx(1.0) and not info.truncated and info.unreadable_bytes == 0
    text = format_info(info)
    assert "intact:    yes" in text and "/lvd/odometry" in text and "100.00" in text
    assert info.as_dict()["channels"][0]["topic"]


def test_cli_info_and_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with LogWriter(tmp_path, "cli", chunk_size=2048, chunk_interval_s=None) as writer:
        for i in range(200):
            writer.write(samples.odometry(i))
    data = writer.parts[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])

    assert log_cli(["log", "info", str(writer.parts[0])]) == 0
    assert "intact:    yes" in capsys.readouterr().out
    assert log_cli(["log", "info", "--json", str(cut)]) == 0
    as_json = json.loads(capsys.readouterr().out)
    assert as_json["truncated"] is True and as_json["unreadable_bytes"] >= 0
    out = tmp_path / "out.mcap"
    assert log_cli(["log", "recover", str(cut), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "recovered" in printed and "byte(s) lost" in printed
    assert log_cli(["log", "recover", str(cut), "-o", str(out)]) == 2  # exists: refused
    assert "exists" in capsys.readouterr().err
    recovered = [r.value for r in read_log(out, topics=[lvd_topic(samples.odometry(0).__class__)])]
    assert recovered == [samples.odometry(i) for i in range(len(recovered))] and len(recovered) > 50

    # the subprocess entry point
    result = subprocess.run(
        [sys.executable, "-m", "replay.log.cli", "log", "info", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 0 and "intact:    yes" in result.stdout


def test_not_a_log_gives_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(NotALogError, match="not an MCAP file"):
        read_log(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotALogError, match="not an MCAP file"):
        read_log(empty)
    with pytest.raises(NotALogError, match="not an MCAP file"):
        recover_log(junk, tmp_path / "x.mcap")
    assert log_cli(["log", "info", str(junk)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err

    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2", library="someone-else")
        schema = w.register_schema("x", "jsonschema", b"{}")
        channel = w.register_channel("/x", "json", schema)
        w.add_message(channel, 1, b"{}", 1)
        w.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(NotALogError, match=r"not an lvd-nmpc log.*ros2"):
        read_log(foreign)
    # recover is generic MCAP: it copies a foreign file too
    assert recover_log(foreign, tmp_path / "foreign-copy.mcap").messages == 1
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "missing.mcap")


def test_another_format_version_gives_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bridge.record.log_files, "FORMAT_VERSION", 99)
    with LogWriter(tmp_path, "future") as writer:
        writer.write(samples.odometry(1))
    with pytest.raises(FormatVersionError, match=r"version 99.*version 1"):
        read_log(writer.parts[0])
    assert issubclass(FormatVersionError, LogFormatError)
    # truncated too: the check does not need the index
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(writer.parts[0].read_bytes()[:-100])
    with pytest.raises(FormatVersionError):
        read_log(cut)
