"""python-can reader and writer for our MCAP logs, so python-can's tools work on them:

    python -m can.logconvert drive.mcap drive.asc      # our /can/tx + /can/rx -> ASC
    python -m can.logconvert drive.asc frames.mcap     # back: a log of our format
    python -m can.player drive.mcap                    # replays the frames on a bus
    python -m can.logger -f capture.mcap               # records a bus into a log of our format

python-can finds them through the entry points `can.io.message_reader` / `can.io.message_writer`
(key: the suffix `.mcap`), declared in pyproject.toml.

`McapCanReader` yields the frames of `/can/tx` and `/can/rx` in log-time order as `can.Message`s
with their python-can timestamp and direction (`is_rx`), from a file or run directory, complete
or truncated. `McapCanWriter` writes one MCAP file of our log format (profile, format metadata,
every fixed channel) with each frame on `/can/rx` or `/can/tx` (by `is_rx`) and, when the DBC
knows the frame, its decoded signals on `/can/decoded/<Frame>`. The log time of a frame is its
timestamp (0 for none; relative timestamps, as `.asc` files give, stay relative). Thread-safe:
python-can's Notifier calls it from its own thread.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, cast

import can
from can.io.generic import MessageReader, SizedMessageWriter
from mcap.writer import LIBRARY_IDENTIFIER
from mcap.writer import Writer as McapWriter

from bridge.record.log_files import software_version
from bridge.record.log_format import (
    CAN_RX_TOPIC,
    CAN_TX_TOPIC,
    CONFIG_METADATA,
    FORMAT_METADATA,
    FORMAT_VERSION,
    PROFILE,
    can_fields,
    can_topic,
    decode_can_frame,
    decoded_topic,
    encode_json,
    seconds_to_ns,
    static_channels,
)
from bridge.record.log_writer import COMPRESSION_TYPES, DEFAULT_CHUNK_SIZE, Compression
from replay.log.reader import LogReader, read_log

log = logging.getLogger(__name__)

CAN_TOPICS = frozenset({CAN_TX_TOPIC, CAN_RX_TOPIC})


def _path(file: Any, what: str) -> Path:
    if not isinstance(file, str | os.PathLike):
        raise TypeError(f"{what} takes a file name, not {type(file).__name__} (MCAP needs to seek)")
    return Path(file)


class McapCanReader(MessageReader):
    """The CAN frames of a log (`/can/tx` and `/can/rx`), in log-time order."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        self.path = _path(file, "McapCanReader")
        self.reader: LogReader = read_log(self.path, CAN_TOPICS)  # LogFormatError for a file not ours
        self.frames = 0

    def __iter__(self) -> Iterator[can.Message]:
        for record in self.reader:
            if isinstance(record.value, can.Message):
                self.frames += 1
                yield record.value
        for line in self.reader.damage_report():
            log.warning("%s: %s", self.path, line)
        if self.frames == 0:  # python-can's tools write an empty file without a word
            log.warning("%s: no CAN frames on /can/tx or /can/rx (was it written with log.raw_can=false?)", self.path)

    def stop(self) -> None:
        pass  # the reader holds no open file between iterations


class McapCanWriter(SizedMessageWriter):
    """A log of our format with the CAN frames given to it (see the module docstring)."""

    def __init__(
        self,
        file: Any,
        *,
        compression: Compression = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        decode: bool = True,
        **kwargs: Any,
    ) -> None:
        self.path = _path(file, "McapCanWriter")
        if kwargs.get("append"):
            raise ValueError(f"{self.path}: an MCAP log cannot be appended to; write a new file")
        if compression not in COMPRESSION_TYPES:
            raise ValueError(f"compression {compression!r}: choose one of {sorted(COMPRESSION_TYPES)}")
        self._lock = threading.Lock()
        self._decode = decode
        self._file: IO[bytes] | None = self.path.open("wb")
        self._writer = McapWriter(
            cast(IO[Any], self._file), chunk_size=chunk_size, compression=COMPRESSION_TYPES[compression]
        )
        self._writer.start(profile=PROFILE, library=f"lvd-nmpc/{software_version()} {LIBRARY_IDENTIFIER}")
        now = dt.datetime.now(dt.UTC).isoformat()
        self._writer.add_metadata(
            FORMAT_METADATA,
            {
                "format_version": str(FORMAT_VERSION),
                "software_version": software_version(),
                "run_name": self.path.stem,
                "run_started": now,
                "part": "0",
                "part_started": now,
                "source": "python-can",
            },
        )
        self._writer.add_metadata(CONFIG_METADATA, {"json": "{}"})
        self._channels: dict[str, int] = {}
        schemas: dict[tuple[str, str, bytes], int] = {}
        for spec in static_channels().values():
            key = (spec.schema_name, spec.schema_encoding, spec.schema_data)
            if key not in schemas:
                schemas[key] = self._writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
            self._channels[spec.topic] = self._writer.register_channel(spec.topic, spec.message_encoding, schemas[key])
        self._sequences: dict[str, int] = {}
        self.written = 0
        self.undecodable = 0  # frames the DBC knows whose data does not decode (raw frame still written)

    def on_message_received(self, msg: can.Message) -> None:
        fields = can_fields(msg)
        stamp_ns = seconds_to_ns(fields["timestamp"])  # relative stamps (from .asc, say) stay relative
        with self._lock:
            if self._file is None:
                return
            self._add(can_topic(fields["is_rx"]), stamp_ns, encode_json(fields))
            if self._decode and not (fields["is_extended_id"] or fields["is_remote_frame"] or fields["is_error_frame"]):
                try:
                    decoded = decode_can_frame(fields["arbitration_id"], bytes(msg.data))
                except Exception:  # a frame of the DBC's ID with other data: the raw frame is enough
                    self.undecodable += 1
                    decoded = None
                if decoded is not None:
                    self._add(decoded_topic(decoded[0]), stamp_ns, encode_json(decoded[1]))
            self.written += 1

    def _add(self, topic: str, stamp_ns: int, payload: bytes) -> None:
        seq = self._sequences.get(topic, 0) % 0xFFFFFFFF + 1
        self._sequences[topic] = seq
        self._writer.add_message(self._channels[topic], stamp_ns, payload, stamp_ns, seq)

    def file_size(self) -> int:
        with self._lock:
            return self._file.tell() if self._file is not None else self.path.stat().st_size

    def stop(self) -> None:
        with self._lock:
            file, self._file = self._file, None
            if file is None:
                return
            try:
                cast(Any, self._writer).finish()  # untyped in mcap
            finally:
                file.close()


__all__ = ["CAN_TOPICS", "McapCanReader", "McapCanWriter"]
