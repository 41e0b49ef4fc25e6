"""The wire format of every message on Zenoh (and of the payloads the log stores).

One payload, little-endian::

    offset  size  field
    0       2     magic b"LV"
    2       1     version (1)
    3       1     kind: the message class's `Message.kind`
    4       4     u32 header length H
    8       H     header: the model as compact JSON (UTF-8); a CameraFrame without its `data`
    8+H     ...   binary part: CameraFrame.data (JPEG or raw rgb8 bytes); empty for every other kind

Images are never base64'd or put in JSON. `decode` validates everything (framing, kind, JSON,
the pydantic model: finiteness, ranges, image sizes and JPEG markers) and raises one error type,
`DecodeError`, whose `reason` says what was wrong; no other exception escapes it for any input.
`StreamChecker` adds the per-stream checks a subscriber needs (stamps never go backwards, `seq`
gaps and duplicates counted).
"""

from __future__ import annotations

import struct
import time
from typing import Final, Literal, TypeVar, overload

import pydantic_core
from pydantic import ValidationError

from bridge.wire.agreeing_run import AgreeingRun
from bridge.wire.messages import TYPE_BY_KIND, CameraFrame, Message

M = TypeVar("M", bound=Message)

MAGIC: Final = b"LV"
VERSION: Final = 1
_PREFIX: Final = struct.Struct("<2sBBI")  # magic, version, kind, header length
PREFIX_SIZE: Final = _PREFIX.size  # 8 bytes
# rejected messages in a row that agree on a new clock before a stream follows it: 0.1 s of
# odometry at 100 Hz, 0.5 s of camera at 20 Hz
REBASE_AFTER: Final = 10

Reason = Literal[
    "bad_buffer",  # not a byte buffer (a memoryview that cannot be cast to bytes)
    "truncated",  # shorter than the prefix, or than the header length says
    "bad_magic",
    "unsupported_version",
    "unknown_kind",
    "wrong_kind",  # a valid kind, but not the expected one
    "bad_header",  # the header is not a JSON object
    "trailing_data",  # a binary part after the header of a message that has none
    "invalid",  # the model's validation failed (NaN/inf, ranges, image size, JPEG markers...)
    "stamp_backwards",  # StreamChecker: older than the stream's previous message
    "stamp_ahead",  # StreamChecker: ahead of the stream's clock by more than its max_lead_s
    "too_large",  # LatestSubscriber: a payload over the stream's size cap, dropped before decoding
]


class DecodeError(ValueError):
    """A payload that is not a valid message. `reason` is short and machine-readable."""

    def __init__(self, reason: Reason, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason: Reason = reason


def encode(msg: Message) -> bytes:
    """The wire bytes of `msg` (one copy of a camera image, into the result)."""
    kind = msg.kind
    if TYPE_BY_KIND.get(kind) is not type(msg):
        raise TypeError(f"{type(msg).__name__} is not a registered message type")
    if isinstance(msg, CameraFrame):
        header = msg.model_dump_json(exclude={"data"}).encode()
        return b"".join((_PREFIX.pack(MAGIC, VERSION, kind, len(header)), header, msg.data))
    header = msg.model_dump_json().encode()
    return _PREFIX.pack(MAGIC, VERSION, kind, len(header)) + header


@overload
def decode(payload: bytes | bytearray | memoryview, expected: None = None) -> Message: ...
@overload
def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M: ...
def decode(payload: bytes | bytearray | memoryview, expected: type[Message] | None = None) -> Message:
    """The message in `payload`, validated; `expected` restricts the accepted type.

    Raises DecodeError (and nothing else) for any input bytes. A camera image is copied once
    (out of the payload, into the frame's `data`).
    """
    try:
        buf = memoryview(payload)
        if buf.ndim != 1 or buf.itemsize != 1 or not buf.c_contiguous:
            buf = buf.cast("B")
    except (TypeError, ValueError, BufferError) as exc:
        raise DecodeError("bad_buffer", f"not a contiguous byte buffer: {exc}") from None
    size = len(buf)
    if size < PREFIX_SIZE:
        if bytes(buf[:2]) != MAGIC[:size]:
            raise DecodeError("bad_magic", f"{size} bytes, not starting with {MAGIC!r}")
        raise DecodeError("truncated", f"{size} bytes, shorter than the {PREFIX_SIZE}-byte prefix")
    magic, version, kind, header_len = _PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise DecodeError("bad_magic", f"starts with {magic!r}, not {MAGIC!r}")
    if version != VERSION:
        raise DecodeError("unsupported_version", f"version {version}, this build reads {VERSION}")
    message_type = TYPE_BY_KIND.get(kind)
    if message_type is None:
        raise DecodeError("unknown_kind", f"kind {kind} is no known message type")
    if expected is not None and message_type is not expected:
        raise DecodeError("wrong_kind", f"kind {kind} ({message_type.__name__}), expected {expected.__name__}")
    body = PREFIX_SIZE + header_len
    if body > size:
        raise DecodeError("truncated", f"header of {header_len} bytes, only {size - PREFIX_SIZE} follow the prefix")
    header = bytes(buf[PREFIX_SIZE:body])
    if message_type is CameraFrame:
        return _decode_camera(header, buf, body)
    if body != size:
        raise DecodeError("trailing_data", f"{size - body} bytes after the header of a {message_type.__name__}")
    try:
        return message_type.model_validate_json(header)
    except ValidationError as exc:
        raise _validation_error(message_type, exc) from None
    except Exception as exc:  # a validator raising something unexpected is still an invalid payload
        raise DecodeError("invalid", f"{message_type.__name__}: {type(exc).__name__}: {exc}") from None


def _decode_camera(header: bytes, buf: memoryview, body: int) -> CameraFrame:
    try:
        fields = pydantic_core.from_json(header)
    except ValueError as exc:
        raise DecodeError("bad_header", f"CameraFrame header is not JSON: {exc}") from None
    if not isinstance(fields, dict):
        raise DecodeError("bad_header", f"CameraFrame header is a JSON {type(fields).__name__}, not an object")
    if "data" in fields:
        raise DecodeError("bad_header", "CameraFrame header carries `data`; the image travels after the header")
    fields["data"] = buf[body:].tobytes()  # the one copy of the image
    try:
        return CameraFrame.model_validate(fields)
    except ValidationError as exc:
        raise _validation_error(CameraFrame, exc) from None
    except Exception as exc:
        raise DecodeError("invalid", f"CameraFrame: {type(exc).__name__}: {exc}") from None


def _validation_error(message_type: type[Message], exc: ValidationError) -> DecodeError:
    errors = exc.errors(include_url=False, include_input=False)
    if errors and errors[0]["type"] == "json_invalid":
        return DecodeError("bad_header", f"{message_type.__name__} header is not JSON: {errors[0]['msg']}")
    first = errors[0] if errors else {"loc": (), "msg": str(exc)}
    where = ".".join(str(part) for part in first["loc"]) or "(model)"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return DecodeError("invalid", f"{message_type.__name__}.{where}: {first['msg']}{more}")


class StreamChecker:
    """Per-stream checks on decoded messages, in arrival order.

    A message whose `stamp` is older than the previous accepted one is rejected (DecodeError
    "stamp_backwards"), and with `max_lead_s` one whose stamp runs ahead of the stream's own clock
    (the previous accepted stamp plus the local time since it arrived) by more than `max_lead_s`
    ("stamp_ahead": one sample stamped an hour ahead would otherwise make every later real sample
    go backwards). A rejected message does not update the state. A publisher whose clock really
    moved (restarted, re-based) sends stamps that agree with each other: after `rebase_after` such
    rejected messages in a row (non-decreasing, none ahead of the previous one's clock by more
    than `max_lead_s`) the stream follows the new clock (`rebased` counts it); an accepted message
    in between ends the run, so a forger interleaved with the real publisher never re-bases it.
    `seq` is counted, never rejected: `lost` is the number of messages missing in the gaps (`gaps`
    gap events), `duplicates` counts a repeated `seq`, `restarts` a `seq` that went back with a
    stamp that did not (a restarted publisher). `now` (the local clock, s) defaults to
    `time.monotonic()`.
    """

    def __init__(self, name: str = "", max_lead_s: float | None = None, rebase_after: int = REBASE_AFTER) -> None:
        if max_lead_s is not None and not max_lead_s > 0:
            raise ValueError(f"max_lead_s must be > 0 s or None, got {max_lead_s!r}")
        if rebase_after < 1:
            raise ValueError(f"rebase_after must be at least 1, got {rebase_after!r}")
        self.name = name
        self.max_lead_s = max_lead_s
        self.rebase_after = rebase_after
        self.accepted = 0
        self.gaps = 0
        self.lost = 0
        self.duplicates = 0
        self.restarts = 0
        self.last_seq: int | None = None
        self.last_stamp: float | None = None
        self.last_local: float | None = None  # the local clock when the last accepted message arrived, s
        # (stamp, local) of the rejected messages in a row that agree: non-decreasing, none ahead of the last
        self._run: AgreeingRun[tuple[float, float]] = AgreeingRun(
            rebase_after, lambda a, b: b[0] >= a[0] and not self._ahead(b[0], b[1], *a)
        )

    def check(self, msg: Message, now: float | None = None) -> None:
        """Accept `msg` into the stream or raise DecodeError ("stamp_backwards", "stamp_ahead")."""
        local = time.monotonic() if now is None else now
        if self.last_stamp is not None and self.last_local is not None:
            reason: Reason | None = None
            if msg.stamp < self.last_stamp:
                reason = "stamp_backwards"
            elif self._ahead(msg.stamp, local, self.last_stamp, self.last_local):
                reason = "stamp_ahead"
            if reason is not None and not self._run.add((msg.stamp, local)):
                what = "<" if reason == "stamp_backwards" else f"more than {self.max_lead_s} s ahead of"
                name = self.name or type(msg).__name__
                raise DecodeError(reason, f"{name}: stamp {msg.stamp!r} {what} previous {self.last_stamp!r}")
        self._run.clear()
        if self.last_seq is not None:
            step = msg.seq - self.last_seq
            if step > 1:
                self.gaps += 1
                self.lost += step - 1
            elif step == 0:
                self.duplicates += 1
            elif step < 0:
                self.restarts += 1
        self.last_seq = msg.seq
        self.last_stamp = msg.stamp
        self.last_local = local
        self.accepted += 1

    def _ahead(self, stamp: float, local: float, ref_stamp: float, ref_local: float) -> bool:
        return self.max_lead_s is not None and stamp - ref_stamp > max(0.0, local - ref_local) + self.max_lead_s

    @property
    def rebased(self) -> int:
        """Times the stream followed a moved clock."""
        return self._run.completed
