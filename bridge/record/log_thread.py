"""The log writer's thread and the bounded queue that feeds it.

`LogThread` is the half of `bridge.record.log_writer.LogWriter` that the writer thread runs:
the queue (a deque under a condition; `_submit` puts an item on it or counts it as dropped), the
batches taken off it, the serialisation of each item into its MCAP records, and the parts (opened,
rotated by size or age, finished). `LogWriter` adds the public `write_*` calls, flush, close and
the stats; see its module docstring.
"""

from __future__ import annotations

import collections
import datetime as dt
import enum
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, Protocol, cast

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter

from bridge.record.log_files import FileSink, LogFile, software_version, untyped_mcap
from bridge.record.log_format import (
    CAN_TX_TOPIC,
    DESIRED_PATH_TOPIC,
    EVENTS_TOPIC,
    FORMAT_METADATA,
    POSE_TOPIC,
    PREDICTED_PATH_TOPIC,
    PROFILE,
    TF_TOPIC,
    ChannelSpec,
    decode_can_frame,
    decoded_topic,
    encode_json,
    encode_model,
    image_message,
    path_message,
    pose_message,
    seconds_to_ns,
    static_channels,
    transform_message,
)
from bridge.record.scene import SceneMirror
from bridge.wire.messages import CameraFrame, Message, Odometry, Plan

log = logging.getLogger(__name__)

EVENT_SOURCE: Final = "log"
_SEQ_MASK: Final = 0xFFFFFFFF  # MCAP sequence is a uint32


class ItemKind(enum.IntEnum):
    MESSAGE = 1
    CAN = 2
    SIGNALS = 3
    EVENT = 4
    JSON = 5
    FLUSH = 6
    SCENE = 7  # the simulator's obstacles (`write_scene_truth`)


class RecordSink(Protocol):
    """Something that is given every record the writer writes, on the writer thread (the live view),
    and told when a batch of them is complete. It must not block: it runs between the writer's MCAP
    writes."""

    def write(self, spec: ChannelSpec, log_time: int, payload: bytes) -> None: ...

    def flush(self) -> None: ...


@dataclass(slots=True)
class Item:
    kind: ItemKind
    log_time: int
    sequence: int
    payload: Any
    size: int  # approximate bytes held while queued
    topics: tuple[str, ...]  # channels this item writes (for the drop counters)
    primary: str  # the stream whose sequence it carries


class LogThread:
    """The queue and the writer thread of a `LogWriter` (see the module docstring)."""

    def __init__(
        self,
        run_dir: Path,
        run_name: str,
        metadata: dict[str, dict[str, str]],
        *,
        compression: CompressionType,
        chunk_size: int,
        chunk_interval_s: float | None,
        max_part_bytes: int | None,
        max_part_duration_s: float | None,
        queue_items: int,
        queue_bytes: int,
        batch_interval_s: float,
        sync_interval_s: float | None = None,
        scene: SceneMirror | None = None,
        sink: RecordSink | None = None,
    ) -> None:
        self.run_dir = run_dir
        self._scene = scene or SceneMirror(None)
        self._sink = sink
        self._sink_failed = False
        self._sync_interval = sync_interval_s  # s between fdatasyncs of the open part; None: at its end only
        self.parts: list[Path] = []
        self._compression = compression
        self._chunk_size = chunk_size
        self._chunk_interval = chunk_interval_s
        self._max_part_bytes = max_part_bytes
        self._max_part_duration = max_part_duration_s
        self._queue_items = queue_items
        self._queue_bytes_limit = queue_bytes
        self._batch_interval = batch_interval_s
        self._batch_wake_items = max(1, min(64, queue_items // 2))
        self._wake_items = self._batch_wake_items  # queued items that wake the writer at once
        self._wake_bytes = queue_bytes // 2
        self._metadata = metadata

        # Shared state, guarded by _cond.
        self._cond = threading.Condition()
        self._queue: collections.deque[Item] = collections.deque()
        self._queued_bytes = 0
        self._high_water = 0
        self._sequences: dict[str, int] = {}
        self._dropped: collections.Counter[str] = collections.Counter()
        self._pending_drops: collections.Counter[str] = collections.Counter()
        self._dynamic: dict[str, ChannelSpec] = {}  # write_json channels, by topic
        self._closing = False
        self._failed: str | None = None

        # Writer-thread state (read by `stats` without a lock: ints and dict copies only).
        self._written: dict[str, int] = {}
        self._bytes_done = 0  # bytes of finished parts
        self._synced_done = 0  # bytes of finished parts that were fdatasync'd at their end
        self._encode_errors = 0
        self._cpu_s = 0.0

        self._part: LogFile | None = self._open_part()
        self._thread = threading.Thread(target=self._run, name=f"log-writer-{run_name}", daemon=True)
        self._thread.start()

    # --- the calling side -------------------------------------------------------------------

    def _next_sequence(self, stream: str) -> int:
        """The next sequence number of a stream (caller holds _cond). Counts from 1."""
        seq = self._sequences.get(stream, 0) % _SEQ_MASK + 1
        self._sequences[stream] = seq
        return seq

    def _submit(
        self,
        kind: ItemKind,
        primary: str,
        topics: tuple[str, ...],
        payload: Any,
        log_time_ns: int | None,
        size: int,
    ) -> bool:
        log_time = time.time_ns() if log_time_ns is None else log_time_ns
        with self._cond:
            seq = self._next_sequence(primary)
            full = len(self._queue) >= self._queue_items or (
                self._queued_bytes > 0 and self._queued_bytes + size > self._queue_bytes_limit
            )
            if full or self._closing or self._failed is not None:
                for topic in topics:
                    self._dropped[topic] += 1
                if full and not self._closing and self._failed is None:
                    self._pending_drops[primary] += 1
                return False
            self._queue.append(Item(kind, log_time, seq, payload, size, topics, primary))
            self._queued_bytes += size
            self._high_water = max(self._high_water, len(self._queue))
            if len(self._queue) >= self._wake_items or self._queued_bytes >= self._wake_bytes:
                self._cond.notify()
        return True

    # --- the writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:
            log.exception("log writer %s failed; logging stops", self.run_dir)
            with self._cond:
                self._failed = f"{type(exc).__name__}: {exc}"
                self._dropped.update(t for item in self._queue for t in item.topics)
                self._queue.clear()
            self._abandon_part()
        finally:
            self._cpu_s = time.thread_time()

    def _loop(self) -> None:
        while True:
            with self._cond:
                # Wake every batch interval (or earlier: a burst, flush, close, a chunk or part
                # deadline) rather than per item: one wake-up per item costs the callers a
                # thread switch each and the writer more CPU than the writing itself.
                if not self._closing and len(self._queue) < self._wake_items:
                    timeout = self._batch_interval
                    deadline = self._next_deadline()
                    if deadline is not None:
                        timeout = min(timeout, deadline)
                    if timeout > 0.0:
                        self._cond.wait(timeout)
                batch = list(self._queue)
                self._queue.clear()
                self._wake_items = self._batch_wake_items
                drops = dict(self._pending_drops)
                self._pending_drops.clear()
                closing = self._closing
            if drops:
                self._write_drop_event(drops)
            for item in batch:
                self._process(item)
                part = self._part
                if self._max_part_bytes is not None and part is not None and part.sink.bytes >= self._max_part_bytes:
                    self._rotate()
            with self._cond:
                self._queued_bytes -= sum(item.size for item in batch)
            self._flush_sink()
            self._check_timers()
            self._cpu_s = time.thread_time()
            if closing:
                with self._cond:
                    if self._queue:
                        continue  # written before close() returned; finish those too
                self._finish_part()
                return

    def _next_deadline(self) -> float | None:
        """Seconds until the writer must wake without new items (chunk age, part age)."""
        part = self._part
        if part is None:
            return None
        now = time.monotonic()
        deadlines = []
        if self._chunk_interval is not None and part.unflushed_since is not None:
            deadlines.append(part.unflushed_since + self._chunk_interval - now)
        if self._max_part_duration is not None:
            deadlines.append(part.opened + self._max_part_duration - now)
        if self._sync_interval is not None and part.sink.bytes > part.synced_bytes:
            deadlines.append(part.synced + self._sync_interval - now)
        return min(deadlines) if deadlines else None

    def _check_timers(self) -> None:
        part = self._part
        if part is None:
            return
        now = time.monotonic()
        if self._max_part_duration is not None and now - part.opened >= self._max_part_duration:
            self._rotate()
        elif (
            self._chunk_interval is not None
            and part.unflushed_since is not None
            and now - part.unflushed_since >= self._chunk_interval
        ):
            untyped_mcap(part.writer).flush()
            part.unflushed_since = None
        part = self._part
        if (
            part is not None
            and self._sync_interval is not None
            and now - part.synced >= self._sync_interval
            and part.sink.bytes > part.synced_bytes
        ):
            part.sink.sync()  # the finished chunks so far survive a power loss, not only a crash
            part.synced, part.synced_bytes = now, part.sink.bytes

    def _process(self, item: Item) -> None:
        if item.kind is ItemKind.FLUSH:
            if self._part is not None:
                untyped_mcap(self._part.writer).flush()
                self._part.unflushed_since = None
            cast(threading.Event, item.payload).set()
            return
        try:
            records = self._encode(item)
        except Exception as exc:  # a message that cannot be serialised must not stop the log
            self._encode_errors += 1
            log.warning("cannot log an item of %s: %s", item.primary, exc)
            text = f"could not serialise a message of {item.primary}: {type(exc).__name__}: {exc}"
            self._add_event("error", text, {"topic": item.primary})
            return
        for topic, sequence, publish_time, payload in records:
            self._add(topic, item.log_time, publish_time, sequence, payload)

    def _encode(self, item: Item) -> list[tuple[str, int, int, bytes]]:
        """(topic, sequence, publish_time, payload) of every record of an item."""
        seq = item.sequence
        if item.kind is ItemKind.MESSAGE:
            message = cast(Message, item.payload)
            publish = seconds_to_ns(message.stamp)
            records = []
            if isinstance(message, CameraFrame):
                image_topic, image = image_message(message)
                records.append((image_topic, seq, publish, image.SerializeToString()))
            records.append((item.primary, seq, publish, encode_model(message)))
            if isinstance(message, Odometry):
                records.append((POSE_TOPIC, seq, publish, pose_message(message).SerializeToString()))
                records.append((TF_TOPIC, seq, publish, transform_message(message).SerializeToString()))
            elif isinstance(message, Plan):
                desired = path_message(message.stamp, message.desired_path)
                predicted = path_message(message.stamp, message.predicted_path)
                records.append((DESIRED_PATH_TOPIC, seq, publish, desired.SerializeToString()))
                records.append((PREDICTED_PATH_TOPIC, seq, publish, predicted.SerializeToString()))
            return records + self._scene.for_message(message, seq, item.log_time)
        if item.kind is ItemKind.CAN:
            fields, name, decoded_seq = item.payload
            publish = seconds_to_ns(fields["timestamp"])
            records = [(item.primary, seq, publish, encode_json(fields))]
            if name is not None:
                try:
                    result = decode_can_frame(fields["arbitration_id"], bytes.fromhex(fields["data"]))
                except Exception as exc:
                    direction = "rx" if item.primary != CAN_TX_TOPIC else "tx"
                    text = f"{direction} frame 0x{fields['arbitration_id']:X} ({name}) does not decode: {exc}"
                    self._add_event("warning", text, {"topic": decoded_topic(name)})
                else:
                    if result is not None:
                        records.append((decoded_topic(name), decoded_seq, publish, encode_json(result[1])))
            return records
        if item.kind is ItemKind.SIGNALS:
            signals, stamp = item.payload
            return [(item.primary, seq, seconds_to_ns(stamp), encode_json(signals))]
        if item.kind is ItemKind.EVENT:
            mirror = self._scene.for_event(item.payload, seq, item.log_time)
            return [(item.primary, seq, item.log_time, encode_json(item.payload)), mirror]
        if item.kind is ItemKind.JSON:
            spec, payload, publish_ns = item.payload
            part = self._part
            if part is not None and spec.topic not in part.channel_ids:
                part.register(spec)
            publish = item.log_time if publish_ns is None else publish_ns
            scene = self._scene.for_json(spec.topic, payload, item.log_time)
            return [(item.primary, seq, publish, encode_json(payload)), *scene]
        if item.kind is ItemKind.SCENE:
            boxes, stamp = item.payload
            return [self._scene.for_truth(boxes, seconds_to_ns(stamp), item.log_time)]
        raise AssertionError(f"unknown item kind {item.kind}")

    def _add(self, topic: str, log_time: int, publish_time: int, sequence: int, payload: bytes) -> None:
        part = self._part
        if part is None:
            return
        before = part.sink.bytes
        part.writer.add_message(part.channel_ids[topic], log_time, payload, publish_time, sequence)
        self._written[topic] = self._written.get(topic, 0) + 1
        if self._sink is not None and not self._sink_failed:
            self._mirror(topic, log_time, payload)
        if part.sink.bytes != before:
            part.unflushed_since = None  # the chunk (with this message in it) went to the file
        elif part.unflushed_since is None:
            part.unflushed_since = time.monotonic()

    def _mirror(self, topic: str, log_time: int, payload: bytes) -> None:
        spec = static_channels().get(topic) or self._dynamic.get(topic)
        if spec is None or self._sink is None:
            return
        try:
            self._sink.write(spec, log_time, payload)
        except Exception:  # the live view must never stop the log
            self._sink_failed = True
            log.exception("the live view failed; the log goes on without it")

    def _flush_sink(self) -> None:
        if self._sink is None or self._sink_failed:
            return
        try:
            self._sink.flush()
        except Exception:  # the live view must never stop the log
            self._sink_failed = True
            log.exception("the live view failed; the log goes on without it")

    def _add_event(self, level: str, text: str, data: Mapping[str, Any] | None = None) -> None:
        """An event from the writer itself (on the writer thread, not through the queue)."""
        with self._cond:
            seq = self._next_sequence(EVENTS_TOPIC)
        event: dict[str, Any] = {"level": level, "source": EVENT_SOURCE, "text": text}
        if data is not None:
            event["data"] = dict(data)
        now = time.time_ns()
        self._add(EVENTS_TOPIC, now, now, seq, encode_json(event))
        topic, sequence, publish, payload = self._scene.for_event(event, seq, now)  # its /log mirror
        self._add(topic, now, publish, sequence, payload)

    def _write_drop_event(self, drops: Mapping[str, int]) -> None:
        total = sum(drops.values())
        detail = ", ".join(f"{topic} {n}" for topic, n in sorted(drops.items()))
        text = f"log queue full: dropped {total} message(s) ({detail})"
        log.warning("%s: %s", self.run_dir.name, text)
        self._add_event("warning", text, {"dropped": dict(drops), "total": total})

    def _open_part(self) -> LogFile:
        index = len(self.parts)
        path = self.run_dir / f"part-{index:04d}.mcap"
        sink = FileSink(path)
        writer = McapWriter(cast(IO[Any], sink), chunk_size=self._chunk_size, compression=self._compression)
        writer.start(profile=PROFILE, library=f"lvd-nmpc/{software_version()} {LIBRARY_IDENTIFIER}")
        for name, data in self._metadata.items():
            if name == FORMAT_METADATA:
                data = {**data, "part": str(index), "part_started": dt.datetime.now(dt.UTC).isoformat()}
            writer.add_metadata(name, data)
        part = LogFile(path, writer, sink)
        for spec in static_channels().values():
            part.register(spec)
        with self._cond:
            dynamic = list(self._dynamic.values())
        for spec in dynamic:
            part.register(spec)
        self.parts.append(path)
        return part

    def _finish_part(self) -> None:
        part = self._part
        if part is None:
            return
        try:
            untyped_mcap(part.writer).finish()
            if self._sync_interval is not None:
                part.sink.sync()
                self._synced_done += part.sink.bytes
        finally:
            part.sink.close()
            self._bytes_done += part.sink.bytes
            self._part = None

    def _rotate(self) -> None:
        self._finish_part()
        self._part = self._open_part()

    def _abandon_part(self) -> None:
        part = self._part
        if part is None:
            return
        try:
            untyped_mcap(part.writer).finish()
        except Exception:
            log.warning("could not finish %s after the failure; `lvd log recover` reads it", part.path)
        finally:
            part.sink.close()
            self._bytes_done += part.sink.bytes
            self._part = None
