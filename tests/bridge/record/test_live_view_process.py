"""The live view's own process: the byte stream the daemon feeds it, its lower CPU priority, and what
happens when it falls behind or dies (the writer never waits, records are dropped and counted, the
log goes on). Real processes, a real local socket, a real Foxglove client on loopback."""

from __future__ import annotations

import io
import os
import signal
import socket
import time
from contextlib import closing
from pathlib import Path

import psutil
import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from bridge.record.live_view import LiveView
from bridge.record.live_view_wire import (
    WireChannel,
    WireError,
    WireMessage,
    encode_channel,
    encode_message,
    read_records,
)
from bridge.record.log_format import POSE_TOPIC, json_channel, static_channels
from bridge.record.log_writer import LogWriter
from replay.log.reader import read_log
from tests import samples
from tests.bridge.record.foxglove_client import FoxgloveClient, Received
from vehicle.params import PASSENGER_CAR

pytestmark = pytest.mark.timeout(60)


def test_the_stream_round_trips_and_a_broken_one_is_an_error() -> None:
    channel = WireChannel(7, "/a", "json", "lvd.A", "jsonschema", b'{"type":"object"}')
    stream = encode_channel(channel) + encode_message(7, 123456789012345, b"\x00payload") + encode_message(7, 1, b"")
    assert list(read_records(io.BytesIO(stream))) == [
        channel,
        WireMessage(7, 123456789012345, b"\x00payload"),
        WireMessage(7, 1, b""),
    ]
    for cut in (1, 5, len(encode_channel(channel)) + 3, len(stream) - 1):  # the stream ends inside a record
        with pytest.raises(WireError, match="ended inside a record"):
            list(read_records(io.BytesIO(stream[:cut])))
    with pytest.raises(WireError, match="unknown record kind"):
        list(read_records(io.BytesIO(b"X" + stream)))


def test_the_view_runs_niced_and_idle_class_in_its_own_process_with_one_loopback_listener(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # where an SDK's own MCAP sink would write
    me = psutil.Process()
    before = {(c.laddr.ip, c.laddr.port) for c in me.net_connections(kind="inet")}
    with closing(LiveView("127.0.0.1", 0, nice=7)) as view:
        process = psutil.Process(view.pid)
        assert process.ppid() == os.getpid() and process.nice() == me.nice() + 7
        threads = [t.id for t in process.threads()]
        assert len(threads) > 1 and all(psutil.Process(t).nice() == me.nice() + 7 for t in threads)  # the SDK's too
        if hasattr(os, "SCHED_IDLE"):  # all its threads in the idle class, ours left as they were
            assert {os.sched_getscheduler(t) for t in threads} == {os.SCHED_IDLE}
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
        listening = {(c.type, c.laddr.ip, c.laddr.port, c.status) for c in process.net_connections(kind="inet")}
        assert listening == {(socket.SOCK_STREAM, "127.0.0.1", view.port, psutil.CONN_LISTEN)}
        assert {(c.laddr.ip, c.laddr.port) for c in me.net_connections(kind="inet")} == before  # none in ours
    assert not psutil.pid_exists(view.pid) or psutil.Process(view.pid).status() == psutil.STATUS_ZOMBIE
    assert list(tmp_path.iterdir()) == []
    if hasattr(os, "SCHED_IDLE"):
        with closing(LiveView("127.0.0.1", 0, idle=False)) as view:  # foxglove.idle = false: the niceness alone
            assert {os.sched_getscheduler(t.id) for t in psutil.Process(view.pid).threads()} == {os.SCHED_OTHER}


async def test_a_stalled_view_drops_batches_without_blocking_and_recovers() -> None:
    """The view's process stopped (SIGSTOP, as a starved one would be): the socket fills, then the
    backlog, then whole batches are dropped and counted while write and flush return at once; resumed,
    a client gets new records, on channels first announced in a dropped batch too."""
    late = json_channel("/late", "lvd.Late", {"type": "object"})
    pose = static_channels()[POSE_TOPIC]
    with closing(LiveView("127.0.0.1", 0, backlog_bytes=256 << 10)) as view:
        os.kill(view.pid, signal.SIGSTOP)  # ours
        try:
            payload = os.urandom(32 << 10)
            slowest = 0.0
            for i in range(200):  # 6.4 MB: more than the kernel's buffer and the backlog together
                start = time.monotonic()
                view.write(pose, i, payload)
                if i == 150:
                    view.write(late, i, b"{}")  # announced in a batch that is dropped
                view.flush()
                slowest = max(slowest, time.monotonic() - start)
            assert view.dropped > 0 and view.served > 0 and view.served + view.dropped <= 201  # the rest queued
            assert slowest < 0.5, f"a write waited {slowest:.3f} s for the stalled view"
        finally:
            os.kill(view.pid, signal.SIGCONT)
        client = await FoxgloveClient.connect(view.url)
        try:
            await client.wait_for_channels({POSE_TOPIC})
            view.write(late, time.time_ns(), b"{}")  # its next record announces it again
            view.flush()
            await client.wait_for_channels({"/late"})
            await client.subscribe([POSE_TOPIC, "/late"])
            got: dict[str, list[Received]] = {POSE_TOPIC: [], "/late": []}
            for _ in range(100):
                view.write(pose, time.time_ns(), PoseInFrame(frame_id="map").SerializeToString())
                view.write(late, time.time_ns(), b'{"k": 1}')
                view.flush()
                for topic, received in (await client.collect({POSE_TOPIC: 1, "/late": 1}, 0.2)).items():
                    got[topic] += received
                if got[POSE_TOPIC] and got["/late"]:
                    break
        finally:
            await client.close()
    assert got[POSE_TOPIC] and PoseInFrame.FromString(got[POSE_TOPIC][0].payload).frame_id == "map"
    assert got["/late"][0].payload == b'{"k": 1}'


def test_the_log_goes_on_when_the_view_process_dies(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with closing(LiveView("127.0.0.1", 0)) as view:
        with LogWriter(tmp_path, "dies", vehicle=PASSENGER_CAR, sink=view) as writer:
            for i in range(20):
                writer.write(samples.odometry(i))
            assert writer.flush()
            os.kill(view.pid, signal.SIGKILL)  # ours
            process = psutil.Process(view.pid)
            while process.status() != psutil.STATUS_ZOMBIE:  # dead, not reaped: the view reaps its own
                time.sleep(0.01)
            # a zombie's other threads may still hold its end of the socket for a moment, so the
            # first sends can still be taken: the drop is counted once the socket says so
            n, deadline = 20, time.monotonic() + 5.0
            while n < 60 or (view.dropped == 0 and time.monotonic() < deadline):
                writer.write(samples.odometry(n))
                n += 1
                if n % 10 == 0:
                    assert writer.flush()
                    if n >= 60:
                        time.sleep(0.01)
            assert writer.flush()
        assert view.dropped > 0
    assert any("live view stopped" in r.message and "rc -9" in r.message for r in caplog.records)
    assert len(list(read_log(writer.run_dir, topics=["/lvd/odometry"]))) == n  # nothing lost in the log
