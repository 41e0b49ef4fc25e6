"""The log reader: typed records out of a log file, a run directory, or what a crash left.

    reader = read_log("logs/20250101-120000-hall/part-0000.mcap", topics=["/lvd/odometry"])
    for record in reader:
        record.topic, record.log_time_ns, record.publish_time_ns, record.sequence, record.value
    reader.truncated, reader.unreadable_bytes

`value` is the pydantic message for `/lvd/*` channels (a CameraFrame with its image bytes, taken
from the image channel of the same sequence number), a `can.Message` for `/can/tx` and
`/can/rx`, a dict for decoded signals, events and other JSON channels, and the decoded protobuf
message for the Foxglove channels.

A complete file is read with MCAP's seeking reader (index, log-time order by default). A file
without a valid footer (the writer was killed) is read in file order record by record up to
the last complete one: every complete chunk is read, the loss is logged once and
`truncated`/`unreadable_bytes` say what happened. A file that is not MCAP, not ours, or of
another format version raises `LogFormatError` (`NotALogError`, `FormatVersionError`).
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, McapRecord, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap_protobuf.decoder import DecoderFactory

from bridge.messages import CameraFrame
from replay.log_format import (
    CAN_RX_TOPIC,
    CAN_TX_TOPIC,
    CONFIG_METADATA,
    FORMAT_METADATA,
    FORMAT_VERSION,
    IMAGE_TOPIC,
    MODEL_METADATA,
    PROFILE,
    RAW_IMAGE_TOPIC,
    TYPE_BY_TOPIC,
    VEHICLE_METADATA,
    LogFormatError,
    decode_camera,
    decode_can,
    decode_model,
    lvd_topic,
    model_schema_name,
)
from vehicle.params import VehicleParams

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
CAMERA_TOPIC = lvd_topic(CameraFrame)
_IMAGE_TOPICS = (IMAGE_TOPIC, RAW_IMAGE_TOPIC)
_MAX_UNPAIRED = 256  # camera metadata/images kept while waiting for their other half


class NotALogError(LogFormatError):
    """Not an MCAP file, or an MCAP file not written by this project."""


class FormatVersionError(LogFormatError):
    """A log of another format version."""


class LogRecord(NamedTuple):
    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    value: Any


class RawMessage(NamedTuple):
    """An undecoded message with its channel and schema."""

    schema: Schema | None
    channel: Channel
    message: McapMessage


# --- file-order scanning, tolerant of a truncated end -------------------------------------------


class McapScanner:
    """Reads an MCAP file's data section in file order, one record at a time, and stops cleanly
    at the first incomplete record. Works on any MCAP file, complete or cut short.

    After (or during) `records()`: `valid_end` is the offset just past the last complete record,
    `bad_bytes` the bytes of complete chunks that did not decompress or failed their CRC,
    `complete` whether the data section ended properly (DataEnd or Footer seen).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.size = self.path.stat().st_size
        self.valid_end = 0
        self.bad_bytes = 0
        self.bad_chunks = 0
        self.complete = False

    @property
    def unreadable_bytes(self) -> int:
        """Bytes at the end that were not a complete record, plus bad chunks."""
        tail = 0 if self.complete else self.size - self.valid_end
        return tail + self.bad_bytes

    def _frames(self, f: BinaryIO, *, bodies: Collection[int] | None) -> Iterator[tuple[int, int, bytes]]:
        """(offset, opcode, body) of every complete record; body is b"" for opcodes not in
        `bodies` (None: all bodies read)."""
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise NotALogError(f"{self.path}: not an MCAP file (bad magic {magic[:8]!r})")
        pos = len(MAGIC)
        self.valid_end = pos
        while pos + _RECORD_HEAD.size <= self.size:
            f.seek(pos)
            opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
            end = pos + _RECORD_HEAD.size + length
            if end > self.size:
                return  # cut off inside this record
            if bodies is None or opcode in bodies:
                body = f.read(length)
                if len(body) != length:
                    return  # the file shrank under us
            else:
                body = b""
            self.valid_end = end
            yield pos, opcode, body
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.complete = True
                return  # what follows is the summary section
            pos = end

    def header_and_metadata(self) -> tuple[Header | None, list[Metadata]]:
        """The header and every metadata record, reading only those records' bodies."""
        header: Header | None = None
        metadata: list[Metadata] = []
        with self.path.open("rb") as f:
            for _, opcode, body in self._frames(f, bodies=(Opcode.HEADER, Opcode.METADATA)):
                if opcode == Opcode.HEADER:
                    header = Header.read(_stream(body))
                elif opcode == Opcode.METADATA:
                    metadata.append(Metadata.read(_stream(body)))
        return header, metadata

    def records(self) -> Iterator[McapRecord]:
        """Header, Metadata, Attachment, Schema, Channel and Message records in file order
        (chunks opened; a chunk that does not decode is counted in `bad_bytes` and skipped)."""
        self.bad_bytes = 0
        self.bad_chunks = 0
        with self.path.open("rb") as f:
            for offset, opcode, body in self._frames(f, bodies=None):
                if opcode == Opcode.CHUNK:
                    try:
                        chunk = Chunk.read(_stream(body))
                        contents = breakup_chunk(chunk, validate_crc=True)
                    except Exception as exc:  # zstd/lz4 errors, CRC mismatch, garbage lengths
                        self.bad_bytes += _RECORD_HEAD.size + len(body)
                        self.bad_chunks += 1
                        log.warning("%s: chunk at offset %d is unreadable (%s); skipped", self.path, offset, exc)
                        continue
                    yield from contents
                elif opcode == Opcode.HEADER:
                    yield Header.read(_stream(body))
                elif opcode == Opcode.METADATA:
                    yield Metadata.read(_stream(body))
                elif opcode == Opcode.ATTACHMENT:
                    yield Attachment.read(_stream(body))
                elif opcode == Opcode.SCHEMA:
                    yield Schema.read(_stream(body))
                elif opcode == Opcode.CHANNEL:
                    yield Channel.read(_stream(body))
                elif opcode == Opcode.MESSAGE:
                    yield McapMessage.read(_stream(body), len(body))

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Every message in file order with its channel and schema."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in self.records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, McapMessage):
                channel = channels.get(record.channel_id)
                if channel is None:
                    log.warning("%s: message on unknown channel %d skipped", self.path, record.channel_id)
                    continue
                if topics is not None and channel.topic not in topics:
                    continue
                yield RawMessage(schemas.get(channel.schema_id), channel, record)


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


# --- one part ------------------------------------------------------------------------------------


@dataclass
class LogPart:
    """One MCAP file of a log: its header, metadata and how intact it is."""

    path: Path
    header: Header
    metadata: dict[str, dict[str, str]]
    indexed: bool  # footer and summary valid: read through the index (seeking reader)
    truncated: bool  # no valid footer/summary (the writer did not close it, or the file was cut)
    unreadable_bytes: int  # data bytes lost: the cut-off tail (bad chunks are added while reading)
    size: int

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, check_format: bool = True) -> LogPart:
        path = Path(path)
        scanner = McapScanner(path)
        if scanner.size < len(MAGIC) + _RECORD_HEAD.size:
            raise NotALogError(f"{path}: not an MCAP file ({scanner.size} bytes)")
        with path.open("rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise NotALogError(f"{path}: not an MCAP file (no MCAP magic)")
        indexed = False
        truncated = True
        metadata_records: list[Metadata] = []
        header: Header | None = None
        try:
            with path.open("rb") as f:
                reader = SeekingReader(f)
                summary = reader.get_summary()
                truncated = False  # footer, magic and summary read back
                if summary is not None and summary.chunk_indexes:
                    header = reader.get_header()
                    metadata_records = list(reader.iter_metadata())
                    indexed = True
        except Exception as exc:  # no footer, a cut-off summary, ...: read in file order
            log.debug("%s: seeking reader failed (%s); reading in file order", path, exc)
        unreadable = 0
        if not indexed:
            header, metadata_records = scanner.header_and_metadata()
            unreadable = scanner.unreadable_bytes
        if header is None:
            raise NotALogError(f"{path}: MCAP file without a header record")
        metadata = {m.name: dict(m.metadata) for m in metadata_records}
        part = cls(path, header, metadata, indexed, truncated, unreadable, scanner.size)
        if check_format:
            part.check_format()
        return part

    def check_format(self) -> None:
        if self.header.profile != PROFILE:
            raise NotALogError(
                f"{self.path}: not an lvd-nmpc log (MCAP profile {self.header.profile!r}, "
                f"library {self.header.library!r}; expected profile {PROFILE!r})"
            )
        info = self.metadata.get(FORMAT_METADATA)
        if info is None or "format_version" not in info:
            raise NotALogError(f"{self.path}: MCAP profile {PROFILE!r} but no {FORMAT_METADATA!r} metadata record")
        if info["format_version"] != str(FORMAT_VERSION):
            raise FormatVersionError(
                f"{self.path}: log format version {info['format_version']}, this reader reads version "
                f"{FORMAT_VERSION} only (software {info.get('software_version', '?')} wrote it)"
            )

    def raw_messages(
        self, topics: Collection[str] | None = None, *, log_time_order: bool = True
    ) -> Iterator[RawMessage]:
        """Undecoded messages: through the index (log-time order unless told), else file order."""
        if not self.indexed:
            scanner = McapScanner(self.path)
            yield from scanner.messages(topics)
            self.unreadable_bytes = scanner.unreadable_bytes
            return
        with self.path.open("rb") as f:
            reader = SeekingReader(f)
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=log_time_order):
                yield RawMessage(schema, channel, message)


# --- decoding ------------------------------------------------------------------------------------


class _Decoders:
    """Per-channel decoders, built on first use from the channel and its schema."""

    def __init__(self) -> None:
        self._protobuf = DecoderFactory()
        self._by_channel: dict[tuple[Path, int], Any] = {}

    def decode(self, part: Path, raw: RawMessage) -> Any:
        key = (part, raw.channel.id)
        decoder = self._by_channel.get(key)
        if decoder is None:
            decoder = self._make(raw.schema, raw.channel)
            self._by_channel[key] = decoder
        return decoder(raw.message.data)

    def _make(self, schema: Schema | None, channel: Channel) -> Any:
        encoding = channel.message_encoding
        model = TYPE_BY_TOPIC.get(channel.topic)
        if model is not None and schema is not None and schema.name == model_schema_name(model):
            if model is CameraFrame:
                return lambda data: data  # paired with its image by the iterator
            return lambda data: decode_model(model, data)
        if channel.topic in (CAN_TX_TOPIC, CAN_RX_TOPIC) and encoding == MessageEncoding.JSON:
            return decode_can
        if encoding == MessageEncoding.JSON:
            return json.loads
        if encoding == MessageEncoding.Protobuf:
            decoder = self._protobuf.decoder_for(encoding, schema)
            if decoder is not None:
                return decoder
        return lambda data: data  # unknown encoding: the bytes as they are


# --- the reader ----------------------------------------------------------------------------------


@dataclass
class LogReader:
    """Typed records of one log file or a run directory (its parts in order). Iterable, more
    than once; see the module docstring."""

    path: Path
    topics: frozenset[str] | None = None
    log_time_order: bool = True
    parts: list[LogPart] = field(default_factory=list)
    unpaired_camera: int = 0  # camera metadata or images whose other half was missing

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        files = _part_files(self.path)
        self.parts = [LogPart.open(p) for p in files]
        damaged = [p for p in self.parts if p.truncated]
        if damaged:
            names = ", ".join(p.path.name for p in damaged)
            log.warning(
                "%s: truncated log (%s): no index; reading every complete chunk in file order, "
                "%d byte(s) at the end unreadable",
                self.path,
                names,
                sum(p.unreadable_bytes for p in damaged),
            )

    @property
    def truncated(self) -> bool:
        """Some part had no valid footer (the writer did not close it)."""
        return any(p.truncated for p in self.parts)

    @property
    def unreadable_bytes(self) -> int:
        """Bytes that could not be read: cut-off tails, plus bad chunks met while reading."""
        return sum(p.unreadable_bytes for p in self.parts)

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """The metadata records of the first part (every part repeats them)."""
        return self.parts[0].metadata

    @property
    def format_version(self) -> int:
        return int(self.metadata[FORMAT_METADATA]["format_version"])

    @property
    def config(self) -> dict[str, Any]:
        record = self.metadata.get(CONFIG_METADATA)
        return dict(json.loads(record["json"])) if record and "json" in record else {}

    @property
    def vehicle(self) -> VehicleParams | None:
        record = self.metadata.get(VEHICLE_METADATA)
        return VehicleParams.model_validate(record) if record else None

    @property
    def weights_hash(self) -> str | None:
        record = self.metadata.get(MODEL_METADATA)
        return record.get("weights_hash") if record else None

    def raw_messages(self, *, log_time_order: bool | None = None) -> Iterator[tuple[LogPart, RawMessage]]:
        """Undecoded messages of every part, with the part they are in."""
        order = self.log_time_order if log_time_order is None else log_time_order
        for part in self.parts:
            for raw in part.raw_messages(self._wanted(), log_time_order=order):
                yield part, raw

    def __iter__(self) -> Iterator[LogRecord]:
        decoders = _Decoders()
        want = self.topics
        want_camera = want is None or CAMERA_TOPIC in want
        metas: dict[int, RawMessage] = {}
        images: dict[int, Any] = {}
        self.unpaired_camera = 0
        for part, raw in self.raw_messages():
            topic = raw.channel.topic
            message = raw.message
            if topic == CAMERA_TOPIC and raw.schema is not None and raw.schema.name == model_schema_name(CameraFrame):
                image = images.pop(message.sequence, None)
                if image is None:
                    metas[message.sequence] = raw
                    self._bound(metas)
                else:
                    yield self._camera(raw, image)
                continue
            value = decoders.decode(part.path, raw)
            if topic in _IMAGE_TOPICS and want_camera:
                meta = metas.pop(message.sequence, None)
                if meta is None:
                    images[message.sequence] = value
                    self._bound(images)
                else:
                    yield self._camera(meta, value)
            if want is None or topic in want:
                yield LogRecord(topic, message.log_time, message.publish_time, message.sequence, value)
        self.unpaired_camera += len(metas) + len(images)

    def _camera(self, meta: RawMessage, image: Any) -> LogRecord:
        m = meta.message
        return LogRecord(CAMERA_TOPIC, m.log_time, m.publish_time, m.sequence, decode_camera(m.data, image))

    def _bound(self, pending: dict[int, Any]) -> None:
        while len(pending) > _MAX_UNPAIRED:
            pending.pop(next(iter(pending)))
            self.unpaired_camera += 1

    def _wanted(self) -> frozenset[str] | None:
        """The topics to read (a camera frame needs its image channel too)."""
        if self.topics is None:
            return None
        if CAMERA_TOPIC in self.topics:
            return self.topics | set(_IMAGE_TOPICS)
        return self.topics


def read_log(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None, *, log_time_order: bool = True
) -> LogReader:
    """A reader of a log file or run directory; iterate it for `LogRecord`s.

    `topics`: only these channels. `log_time_order`: indexed files in log-time order (False:
    file order); a truncated file is always read in file order. Raises LogFormatError (and
    OSError) at once for a file that cannot be a log of this format.
    """
    wanted = frozenset(topics) if topics is not None else None
    return LogReader(Path(path), wanted, log_time_order)


def _part_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(path.glob("part-*.mcap"))
        if not files:
            raise NotALogError(f"{path}: a directory without part-*.mcap files")
        return files
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log file or run directory")
    return [path]


__all__ = [
    "FormatVersionError",
    "LogFormatError",
    "LogPart",
    "LogReader",
    "LogRecord",
    "McapScanner",
    "NotALogError",
    "RawMessage",
    "read_log",
]
