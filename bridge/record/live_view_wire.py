"""The byte stream from the daemon to its live-view process (`bridge.record.live_view_server`).

A flat sequence of records over a local stream socket, each self-delimiting, little-endian:
  channel  b"C" u16 id, then five u32-length-prefixed fields: topic, message encoding, schema name,
           schema encoding, schema data (sent once per channel, before its first message)
  message  b"M" u16 id, u64 log time (ns since the epoch), u32 length, payload (the logged bytes)
The sender appends whole records only (a batch is taken or dropped as a whole), so the stream never
holds half a record. No pickle: the receiver decodes nothing but lengths and bytes.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Final, Protocol

CHANNEL: Final = b"C"
MESSAGE: Final = b"M"
_ID = struct.Struct("<H")
_LEN = struct.Struct("<I")
_MESSAGE = struct.Struct("<HQI")  # id, log time, payload length
MAX_CHANNELS: Final = 1 << 16  # u16 ids


class Readable(Protocol):
    def read(self, n: int, /) -> bytes: ...


class WireError(ValueError):
    """The stream is not what the sender writes (a bug, or something else wrote to the socket)."""


@dataclass(frozen=True, slots=True)
class WireChannel:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(frozen=True, slots=True)
class WireMessage:
    id: int
    log_time: int
    payload: bytes


def encode_channel(channel: WireChannel) -> bytes:
    fields = (
        channel.topic.encode(),
        channel.message_encoding.encode(),
        channel.schema_name.encode(),
        channel.schema_encoding.encode(),
        channel.schema_data,
    )
    return b"".join([CHANNEL, _ID.pack(channel.id), *(_LEN.pack(len(f)) + f for f in fields)])


def encode_message(channel_id: int, log_time: int, payload: bytes) -> bytes:
    return MESSAGE + _MESSAGE.pack(channel_id, log_time, len(payload)) + payload


def _exactly(stream: Readable, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise WireError(f"the stream ended inside a record ({len(data)} of {n} bytes)")
    return data


def read_records(stream: Readable) -> Iterator[WireChannel | WireMessage]:
    """The records of `stream` until it ends (EOF between records); WireError on anything else."""
    while True:
        kind = stream.read(1)
        if not kind:
            return
        if kind == MESSAGE:
            channel_id, log_time, size = _MESSAGE.unpack(_exactly(stream, _MESSAGE.size))
            yield WireMessage(channel_id, log_time, _exactly(stream, size))
        elif kind == CHANNEL:
            (channel_id,) = _ID.unpack(_exactly(stream, _ID.size))
            fields = []
            for _ in range(5):
                (size,) = _LEN.unpack(_exactly(stream, _LEN.size))
                fields.append(_exactly(stream, size))
            topic, encoding, schema_name, schema_encoding = (f.decode() for f in fields[:4])
            yield WireChannel(channel_id, topic, encoding, schema_name, schema_encoding, fields[4])
        else:
            raise WireError(f"unknown record kind {kind!r}")
