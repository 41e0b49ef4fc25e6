"""The log writer: MCAP files written by a thread of their own, fed by a bounded queue.

    with LogWriter("logs", "hall-test", config=settings, vehicle=MODEL_CAR) as log:
        log.write(odometry)                 # any bridge.wire.messages message
        log.write_can(frame)                # a python-can frame (+ its decoded signals)
        log.write_event("warning", "mpc", "solver fell back")

Every `write_*` call only puts the item on a bounded queue and returns at once: True when queued,
False when the queue was full (or the writer closed or failed). A dropped item is counted per
channel, its stream's sequence number still advances (so the log shows the gap), and once the
writer thread takes items off the queue again it writes an `/events` record saying how many
were dropped. Serialisation, compression and file I/O all happen on the writer thread, which
takes the queued items in batches: every `batch_interval_s` (20 ms), or at once when the queue
fills up (64 items or half its byte limit), on `flush()` and on `close()`.

Files: `<log_dir>/<YYYYmmdd-HHMMSS>-<run name>/part-0000.mcap`, `part-0001.mcap`, ... (the time
is the run's start, UTC). A part is closed and the next one opened when it reaches
`max_part_bytes` (give or take one chunk) or `max_part_duration_s`; every part is a complete
MCAP file with every schema, channel and metadata record. Sequence numbers continue across parts.

Crash safety: every chunk goes straight to the OS in one write (no user-space buffer), so a
process killed with SIGKILL loses only the chunk still being built (at most `chunk_size` bytes
or `chunk_interval_s` seconds of data, whichever comes first) and whatever was still queued.
A power loss loses what the OS had not written yet: the open part is fdatasync'd every
`sync_interval_s` (1 s; None: only when a part ends) and every part when it ends, so at most
that much more. The reader reads such a file back; `lvd log recover` rebuilds its index.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import os
import re
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Literal, Self

import can
from mcap.writer import CompressionType

from bridge.record.json_records import record_schema
from bridge.record.log_files import build_metadata, make_run_dir
from bridge.record.log_format import (
    CALIBRATION_TOPIC,
    DESIRED_PATH_TOPIC,
    EVENT_LEVELS,
    EVENTS_TOPIC,
    GENERIC_JSON_SCHEMA,
    IMAGE_TOPIC,
    POSE_TOPIC,
    PREDICTED_PATH_TOPIC,
    RAW_IMAGE_TOPIC,
    SCENE_TRUTH_TOPIC,
    TF_TOPIC,
    can_fields,
    can_topic,
    decoded_channels,
    decoded_topic,
    json_channel,
    lvd_topic,
    static_channels,
)
from bridge.record.log_thread import Item, ItemKind, LogThread, RecordSink
from bridge.record.scene import Box, SceneMirror
from bridge.wire.messages import CameraFrame, ImageEncoding, Message, Odometry, Plan
from perception.candidates import CandidateSettings
from vehicle.can_db import database
from vehicle.params import VehicleParams

log = logging.getLogger(__name__)

MiB: Final = 1024 * 1024
DEFAULT_CHUNK_SIZE: Final = 1 * MiB
DEFAULT_PART_BYTES: Final = 512 * MiB
DEFAULT_QUEUE_ITEMS: Final = 8192
DEFAULT_QUEUE_BYTES: Final = 64 * MiB
_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")

Compression = Literal["zstd", "lz4", "none"]
COMPRESSION_TYPES: Final[dict[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


@dataclass(frozen=True)
class LogStats:
    """A snapshot of the writer's counters."""

    written: Mapping[str, int]  # messages written, per channel
    dropped: Mapping[str, int]  # messages dropped (queue full, closed or failed), per channel
    bytes_written: int  # bytes in all parts so far (complete chunks and records)
    parts: int  # files opened so far
    queued: int  # items waiting now
    queue_high_water: int  # most items ever waiting at once
    encode_errors: int  # items that could not be serialised (an event records each)
    writer_cpu_s: float  # CPU time of the writer thread
    error: str | None  # the I/O error that stopped the writer, if any
    synced_bytes: int = 0  # bytes known to be on the disk (fdatasync'd): what survives a power loss

    @property
    def total_written(self) -> int:
        return sum(self.written.values())

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())


_ODOMETRY_TOPICS: Final = (lvd_topic(Odometry), POSE_TOPIC, TF_TOPIC)
_PLAN_TOPICS: Final = (lvd_topic(Plan), DESIRED_PATH_TOPIC, PREDICTED_PATH_TOPIC)


class LogWriter(LogThread):
    """Writes one run's log off the event loop; see the module docstring.

    Thread-safe: `write_*` may be called from any thread (the event loop, a CAN notifier).
    Messages are frozen pydantic models and CAN frames are copied on the call, so nothing is
    shared mutably with the writer thread.
    """

    def __init__(
        self,
        log_dir: str | os.PathLike[str],
        run_name: str = "run",
        *,
        config: Mapping[str, Any] | None = None,
        vehicle: VehicleParams | None = None,
        weights_hash: str | None = None,
        compression: Compression = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval_s: float | None = 1.0,
        max_part_bytes: int | None = DEFAULT_PART_BYTES,
        max_part_duration_s: float | None = None,
        queue_items: int = DEFAULT_QUEUE_ITEMS,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        decode_can: bool = True,
        batch_interval_s: float = 0.02,
        sync_interval_s: float | None = 1.0,
        sink: RecordSink | None = None,
        candidates: CandidateSettings | None = None,
    ) -> None:
        """`sink`: also given every record written (the live view, `bridge.record.live_view`);
        `candidates`: the LVD policy's candidate settings, for `/scene/candidates` (None: none)."""
        if not _RUN_NAME.match(run_name):
            raise ValueError(f"run name {run_name!r}: use letters, digits, '.', '_' or '-' (at most 64)")
        if compression not in COMPRESSION_TYPES:
            raise ValueError(f"compression {compression!r}: choose one of {sorted(COMPRESSION_TYPES)}")
        if chunk_size <= 0 or queue_items <= 0 or queue_bytes <= 0:
            raise ValueError("chunk_size, queue_items and queue_bytes must be positive")
        if max_part_bytes is not None and max_part_bytes <= 0:
            raise ValueError("max_part_bytes must be positive (or None: no size limit)")
        if max_part_duration_s is not None and max_part_duration_s <= 0:
            raise ValueError("max_part_duration_s must be positive (or None: no time limit)")
        if chunk_interval_s is not None and chunk_interval_s <= 0:
            raise ValueError("chunk_interval_s must be positive (or None: chunks close by size only)")
        if batch_interval_s <= 0:
            raise ValueError("batch_interval_s must be positive")
        if sync_interval_s is not None and sync_interval_s <= 0:
            raise ValueError("sync_interval_s must be positive (or None: fdatasync at a part's end only)")
        self.run_name = run_name
        self.started = dt.datetime.now(dt.UTC)
        run_dir = make_run_dir(Path(log_dir), self.started, run_name)
        self._decode_can = decode_can
        metadata = build_metadata(run_name, self.started, config, vehicle, weights_hash)
        self._frame_names = {int(m.frame_id): str(m.name) for m in database().messages if not m.is_extended_frame}
        super().__init__(
            run_dir,
            run_name,
            metadata,
            compression=COMPRESSION_TYPES[compression],
            chunk_size=chunk_size,
            chunk_interval_s=chunk_interval_s,
            max_part_bytes=max_part_bytes,
            max_part_duration_s=max_part_duration_s,
            queue_items=queue_items,
            queue_bytes=queue_bytes,
            batch_interval_s=batch_interval_s,
            sync_interval_s=sync_interval_s,
            scene=SceneMirror(vehicle, candidates),
            sink=sink,
        )

    # --- public API -------------------------------------------------------------------------

    def write(self, message: Message, log_time_ns: int | None = None) -> bool:
        """Log one of our messages (and its Foxglove channels). `log_time_ns`: receive time."""
        topic = lvd_topic(type(message))
        if isinstance(message, CameraFrame):
            image = RAW_IMAGE_TOPIC if message.encoding is ImageEncoding.RGB8 else IMAGE_TOPIC
            topics = (topic, image) if message.intrinsics is None else (topic, image, CALIBRATION_TOPIC)
            return self._submit(ItemKind.MESSAGE, topic, topics, message, log_time_ns, len(message.data) + 256)
        if isinstance(message, Odometry):
            return self._submit(ItemKind.MESSAGE, topic, _ODOMETRY_TOPICS, message, log_time_ns, 512)
        if isinstance(message, Plan):
            size = 1024 + 128 * (len(message.desired_path) + len(message.predicted_path))
            return self._submit(ItemKind.MESSAGE, topic, _PLAN_TOPICS, message, log_time_ns, size)
        if topic not in static_channels():
            raise TypeError(f"{type(message).__name__} has no log channel")
        return self._submit(ItemKind.MESSAGE, topic, (topic,), message, log_time_ns, 1024)

    def write_can(self, frame: can.Message, log_time_ns: int | None = None) -> bool:
        """Log a raw CAN frame on /can/rx or /can/tx (by `frame.is_rx`) and, when the DBC knows
        its ID, its decoded signals on /can/decoded/<FrameName>. The frame is copied now."""
        fields = can_fields(frame)
        topic = can_topic(fields["is_rx"])
        name = None
        if self._decode_can and not (fields["is_extended_id"] or fields["is_remote_frame"] or fields["is_error_frame"]):
            name = self._frame_names.get(fields["arbitration_id"])
        if name is None:
            return self._submit(ItemKind.CAN, topic, (topic,), (fields, None, 0), log_time_ns, 160)
        decoded = decoded_topic(name)
        with self._cond:
            decoded_seq = self._next_sequence(decoded)
        return self._submit(ItemKind.CAN, topic, (topic, decoded), (fields, name, decoded_seq), log_time_ns, 320)

    def write_can_signals(
        self,
        frame_name: str,
        signals: Mapping[str, float | int],
        *,
        timestamp: float,
        log_time_ns: int | None = None,
    ) -> bool:
        """Log decoded signals of a DBC frame directly (e.g. commands before they are encoded)."""
        if frame_name not in decoded_channels():
            raise KeyError(f"{frame_name!r} is not a frame of the DBC")
        topic = decoded_topic(frame_name)
        return self._submit(ItemKind.SIGNALS, topic, (topic,), (dict(signals), timestamp), log_time_ns, 256)

    def write_event(
        self,
        level: str,
        source: str,
        text: str,
        *,
        data: Mapping[str, Any] | None = None,
        log_time_ns: int | None = None,
    ) -> bool:
        """Log an event on /events. `level`: debug, info, warning or error."""
        if level not in EVENT_LEVELS:
            raise ValueError(f"event level {level!r}: choose one of {EVENT_LEVELS}")
        event: dict[str, Any] = {"level": level, "source": source, "text": text}
        if data is not None:
            event["data"] = dict(data)
        return self._submit(ItemKind.EVENT, EVENTS_TOPIC, (EVENTS_TOPIC,), event, log_time_ns, 256 + len(text))

    def write_json(
        self,
        topic: str,
        schema_name: str,
        payload: Mapping[str, Any],
        *,
        schema: Mapping[str, Any] | None = None,
        publish_time_ns: int | None = None,
        log_time_ns: int | None = None,
    ) -> bool:
        """Log a JSON object on a channel of its own (e.g. /mpc/solver). The channel is created on
        first use with `schema` (default: the model's of a `json_records` name, else any object);
        later calls must use the same name."""
        with self._cond:
            spec = self._dynamic.get(topic)
            if spec is None:
                if topic in static_channels():
                    raise ValueError(f"{topic} is a fixed channel of the log format; use its own write method")
                if schema is None:  # the model's schema for our named records, else any object
                    schema = record_schema(schema_name) or GENERIC_JSON_SCHEMA
                spec = json_channel(topic, schema_name, schema)
                self._dynamic[topic] = spec
            elif spec.schema_name != schema_name:
                raise ValueError(f"{topic} already has schema {spec.schema_name}, not {schema_name}")
        item = (spec, dict(payload), publish_time_ns)
        return self._submit(ItemKind.JSON, topic, (topic,), item, log_time_ns, 512)

    def write_scene_truth(self, boxes: Sequence[Box], *, stamp: float, log_time_ns: int | None = None) -> bool:
        """Log the simulator's obstacles at `stamp` (s): oriented boxes (x, y, heading, length, width,
        height; m, rad, map frame) on /scene/obstacles/true. Sim runs only: a vehicle has no truth."""
        copied = [(float(x), float(y), float(h), float(ln), float(w), float(z)) for x, y, h, ln, w, z in boxes]
        size = 256 + 64 * len(copied)
        return self._submit(ItemKind.SCENE, SCENE_TRUTH_TOPIC, (SCENE_TRUTH_TOPIC,), (copied, stamp), log_time_ns, size)

    def flush(self, timeout: float | None = 5.0) -> bool:
        """Write everything queued so far and close the current chunk. Blocks (not for the loop)."""
        done = threading.Event()
        with self._cond:
            if self._closing or self._failed or not self._thread.is_alive():
                return False
            self._queue.append(Item(ItemKind.FLUSH, 0, 0, done, 0, (), ""))
            self._wake_items = 0  # at once, then back to batching (reset by the writer)
            self._cond.notify()
        return done.wait(timeout)

    def close(self, timeout: float | None = 30.0) -> None:
        """Write everything queued, finish the current part (index, footer) and stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("log writer %s did not finish within %s s", self.run_dir, timeout)

    async def aclose(self) -> None:
        """`close` from async code, without blocking the event loop."""
        await asyncio.to_thread(self.close)

    @property
    def error(self) -> str | None:
        """Why the writer thread failed (logging has stopped), or None while it works."""
        with self._cond:
            return self._failed

    @property
    def closed(self) -> bool:
        return self._closing and not self._thread.is_alive()

    @property
    def stats(self) -> LogStats:
        with self._cond:
            dropped = dict(self._dropped)
            queued = len(self._queue)
            high = self._high_water
            error = self._failed
        part = self._part
        current = part.sink.bytes if part is not None else 0
        synced = self._synced_done + (part.synced_bytes if part is not None else 0)
        return LogStats(
            written=self._written.copy(),
            dropped=dropped,
            bytes_written=self._bytes_done + current,
            parts=len(self.parts),
            queued=queued,
            queue_high_water=high,
            encode_errors=self._encode_errors,
            writer_cpu_s=self._cpu_s,
            error=error,
            synced_bytes=synced,
        )

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
