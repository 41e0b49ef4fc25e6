"""The wire format: round trips of every message type, strict rejection, fuzzing, stream checks."""

from __future__ import annotations

import json
import math
import struct
from typing import ClassVar

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.wire.codec import MAGIC, PREFIX_SIZE, VERSION, DecodeError, StreamChecker, decode, encode
from bridge.wire.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    CameraIntrinsics,
    ImageEncoding,
    InputHealth,
    Message,
    Odometry,
    PathPoint,
    Plan,
    Route,
    Sigma,
    SolverStats,
    Status,
    Waypoint,
)

STAMP = 1_767_225_600.125  # 2026-01-01, with a fraction


def small_jpeg(width: int = 64, height: int = 48) -> bytes:
    image = np.zeros((height, width, 3), np.uint8)
    image[:, :, 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    image[:, :, 2] = np.linspace(255, 0, height, dtype=np.uint8)[:, None]
    cv2.circle(image, (width // 2, height // 2), min(width, height) // 4, (0, 255, 0), -1)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return bytes(jpeg.tobytes())


def samples() -> list[Message]:
    """A realistic instance of every message type (two camera encodings)."""
    jpeg = CameraFrame(
        stamp=STAMP,
        seq=41,
        width=64,
        height=48,
        intrinsics=CameraIntrinsics(fx=52.0, fy=52.5, cx=31.5, cy=23.5, distortion=(-0.12, 0.03, 0.0, 0.0, 0.0)),
        data=small_jpeg(),
    )
    rgb = np.arange(8 * 6 * 3, dtype=np.uint8).reshape(6, 8, 3)
    raw = CameraFrame(
        stamp=STAMP,
        seq=7,
        encoding=ImageEncoding.RGB8,
        width=8,
        height=6,
        intrinsics_ref="calib/front.yaml",
        data=rgb.tobytes(),
    )
    odometry = Odometry(
        stamp=STAMP,
        seq=1000,
        x=12.5,
        y=-3.25,
        heading=0.7853981633974483,
        speed=8.3,
        yaw_rate=-0.02,
        sigma=Sigma(x=0.05, y=0.05, heading=0.01, speed=0.1, yaw_rate=0.005),
    )
    route = Route(
        stamp=STAMP,
        seq=2,
        route_id="loop-a",
        waypoints=tuple(
            Waypoint(x=float(i), y=0.1 * i * i, s=1.01 * i, t=0.5 * i if i % 2 else None, speed=10.0) for i in range(50)
        ),
    )
    path = tuple(PathPoint(x=0.5 * i, y=0.01 * i, heading=0.002 * i) for i in range(30))
    plan = Plan(
        stamp=STAMP + 0.02,
        seq=77,
        frame_stamp=STAMP,
        curvature=-0.0123,
        width=0.62,
        desired_path=path,
        predicted_path=path[::-1],
        q_diag=(10.0, 10.0, 1.0, 0.5),
        r_diag=(0.1, 0.01),
        solver=SolverStats(status="solved", iterations=25, solve_time_ms=0.31, cost=12.75, max_violation=1e-6),
    )
    status = Status(
        stamp=STAMP,
        seq=3,
        state="ENGAGED",
        inputs={
            "camera": InputHealth(alive=True, age_s=0.03, rate_hz=30.0, rejected=1, dropped=4),
            "route": InputHealth(alive=False),
        },
        counters={"can_tx": 12345, "mpc_fallback": 2},
        latencies_ms={"perception_p99": 4.1, "mpc_p99": 0.42},
    )
    return [jpeg, raw, odometry, route, plan, status]


SAMPLES = samples()
ENCODED = [encode(m) for m in SAMPLES]
JPEG_FRAME, RGB_FRAME = SAMPLES[0], SAMPLES[1]
assert isinstance(JPEG_FRAME, CameraFrame) and isinstance(RGB_FRAME, CameraFrame)


def _header(payload: bytes) -> tuple[int, int, dict[str, object], bytes]:
    magic, version, kind, header_len = struct.unpack_from("<2sBBI", payload)
    assert magic == MAGIC and version == VERSION
    header = json.loads(payload[PREFIX_SIZE : PREFIX_SIZE + header_len])
    return kind, header_len, header, payload[PREFIX_SIZE + header_len :]


def _frame(msg: Message, kind: int | None = None, header: bytes | None = None, tail: bytes = b"") -> bytes:
    """A payload built by hand, for the rejection tests."""
    head = msg.model_dump_json(exclude={"data"}).encode() if header is None else header
    return struct.pack("<2sBBI", MAGIC, VERSION, msg.kind if kind is None else kind, len(head)) + head + tail


def test_every_message_type_is_sampled() -> None:
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: f"{type(m).__name__}")
def test_round_trip(msg: Message) -> None:
    payload = encode(msg)
    assert isinstance(payload, bytes)
    for buffer in (payload, bytearray(payload), memoryview(payload)):
        decoded = decode(buffer)
        assert type(decoded) is type(msg)
        assert decoded == msg
        assert decode(buffer, type(msg)) == msg


def test_layout_keeps_images_out_of_json() -> None:
    frame = SAMPLES[0]
    assert isinstance(frame, CameraFrame)
    kind, header_len, header, tail = _header(ENCODED[0])
    assert kind == CameraFrame.kind
    assert "data" not in header
    assert header["width"] == 64 and header["encoding"] == "jpeg"
    assert tail == frame.data  # the image follows the header verbatim
    assert len(ENCODED[0]) == PREFIX_SIZE + header_len + len(frame.data)
    decoded = decode(ENCODED[0], CameraFrame)
    image = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (48, 64, 3)


def test_other_messages_have_no_binary_part() -> None:
    for msg, payload in zip(SAMPLES[2:], ENCODED[2:], strict=True):
        kind, _, header, tail = _header(payload)
        assert kind == msg.kind and tail == b""
        assert header["seq"] == msg.seq


def test_encode_rejects_unregistered_types() -> None:
    class Custom(Message):
        kind: ClassVar[int] = 2  # collides with Odometry on purpose
        topic: ClassVar[str] = "custom"

    with pytest.raises(TypeError, match="not a registered message type"):
        encode(Custom(stamp=0.0, seq=0))


ODOMETRY = SAMPLES[2]
GOOD_ODOMETRY = ENCODED[2]


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "truncated"),
        (b"L", "truncated"),
        (b"LV\x01", "truncated"),
        (b"XX", "bad_magic"),
        (b"\x89PNG\r\n\x1a\n....", "bad_magic"),
        (b"LV\x02" + GOOD_ODOMETRY[3:], "unsupported_version"),
        (b"LV\x01\x63" + GOOD_ODOMETRY[4:], "unknown_kind"),
        (b"LV\x01\x00" + GOOD_ODOMETRY[4:], "unknown_kind"),
        (GOOD_ODOMETRY[:-1], "truncated"),
        (GOOD_ODOMETRY + b"\x00", "trailing_data"),
        (_frame(ODOMETRY, header=b"{not json"), "bad_header"),
        (_frame(ODOMETRY, header=b"\xff\xfe\x00"), "bad_header"),
        (_frame(SAMPLES[0], header=b"[1, 2]", tail=b"\xff\xd8\xff\xd9"), "bad_header"),
        (_frame(SAMPLES[0], header=b'{"data": "x"}', tail=b"\xff\xd8\xff\xd9"), "bad_header"),
        (_frame(SAMPLES[0], header=b'{"a":' * 10_000, tail=b"\xff\xd8\xff\xd9"), "bad_header"),
        (_frame(ODOMETRY, header=ODOMETRY.model_dump_json().replace('"x":12.5', '"x":NaN').encode()), "invalid"),
        (_frame(ODOMETRY, header=ODOMETRY.model_dump_json().replace('"x":12.5', '"x":1e999').encode()), "invalid"),
        (_frame(ODOMETRY, header=b"{}"), "invalid"),
        (_frame(ODOMETRY, header=ODOMETRY.model_dump_json()[:-1].encode() + b',"extra":1}'), "invalid"),
        (_frame(JPEG_FRAME, tail=JPEG_FRAME.data[:-2]), "invalid"),  # JPEG cut short: no EOI marker
        (_frame(SAMPLES[0], tail=b"GIF89a"), "invalid"),
        (_frame(RGB_FRAME, tail=RGB_FRAME.data[:-3]), "invalid"),  # rgb8 one pixel short
        (
            _frame(
                SAMPLES[1],
                header=SAMPLES[1].model_dump_json(exclude={"data"}).replace('"width":8', '"width":0').encode(),
                tail=b"",
            ),
            "invalid",
        ),
    ],
)
def test_rejects_with_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        decode(payload)
    assert info.value.reason == reason
    assert str(info.value).startswith(f"{reason}: ")
    assert isinstance(info.value, ValueError)


def test_expected_type_is_enforced() -> None:
    with pytest.raises(DecodeError) as info:
        decode(GOOD_ODOMETRY, CameraFrame)
    assert info.value.reason == "wrong_kind"
    assert "Odometry" in str(info.value) and "CameraFrame" in str(info.value)


def test_invalid_names_the_field() -> None:
    header = ODOMETRY.model_dump_json().replace('"speed":0.1', '"speed":-1.0').encode()  # sigma.speed
    with pytest.raises(DecodeError, match=r"Odometry\.sigma\.speed"):
        decode(_frame(ODOMETRY, header=header))


def test_non_byte_memoryview() -> None:
    padded = GOOD_ODOMETRY + b"\x00" * (-len(GOOD_ODOMETRY) % 4)
    words = np.frombuffer(padded, np.uint32).data  # itemsize 4: decode casts it to bytes
    if padded == GOOD_ODOMETRY:
        assert decode(words) == ODOMETRY
    with pytest.raises(DecodeError) as trailing:
        decode(np.frombuffer(padded + b"\x00" * 4, np.uint32).data)
    assert trailing.value.reason == "trailing_data"
    assert decode(np.frombuffer(GOOD_ODOMETRY, np.uint8).data) == ODOMETRY
    strided = memoryview(bytes(range(32)))[::2]
    with pytest.raises(DecodeError) as info:
        decode(strided)
    assert info.value.reason == "bad_buffer"


# -- fuzzing: nothing but DecodeError escapes -------------------------------------------------------


def _decode_or_reject(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except DecodeError as exc:
        assert exc.reason
        return
    assert isinstance(msg, Message)
    assert all(math.isfinite(v) for v in (msg.stamp,))


FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes(payload: bytes) -> None:
    _decode_or_reject(payload)


@FUZZ
@given(st.sampled_from([*sorted({m.kind for m in SAMPLES}), 0, 99]), st.binary(max_size=512))
def test_fuzz_random_bytes_after_a_valid_prefix(kind: int, rest: bytes) -> None:
    _decode_or_reject(MAGIC + bytes([VERSION, kind]) + rest)


@FUZZ
@given(st.sampled_from(ENCODED), st.data())
def test_fuzz_truncations(payload: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(DecodeError):  # every strict prefix is invalid: lengths and markers catch it
        decode(payload[:cut])


@FUZZ
@given(st.sampled_from(ENCODED), st.data())
def test_fuzz_single_byte_mutations(payload: bytes, data: st.DataObject) -> None:
    index = data.draw(st.integers(0, len(payload) - 1))
    value = data.draw(st.integers(0, 255).filter(lambda v: v != payload[index]))
    mutated = bytearray(payload)
    mutated[index] = value
    _decode_or_reject(bytes(mutated))


@FUZZ
@given(st.sampled_from(ENCODED), st.integers(0, 2**32 - 1))
def test_fuzz_header_length(payload: bytes, header_len: int) -> None:
    _decode_or_reject(payload[:4] + struct.pack("<I", header_len) + payload[8:])


def test_every_prefix_is_rejected() -> None:
    for payload in ENCODED:  # every cut, exhaustively (the JPEG has FFD9 only at its end)
        for cut in range(len(payload)):
            with pytest.raises(DecodeError):
                decode(payload[:cut])


# -- StreamChecker ------------------------------------------------------------------------------------


def _odo(seq: int, stamp: float) -> Odometry:
    return Odometry(stamp=stamp, seq=seq, x=0.0, y=0.0, heading=0.0, speed=0.0, yaw_rate=0.0)


def test_stream_checker_counts_gaps_duplicates_and_restarts() -> None:
    checker = StreamChecker("odometry")
    for seq, stamp in [(5, 1.0), (6, 1.1), (9, 1.2), (9, 1.2), (10, 1.3), (0, 2.0), (1, 2.1)]:
        checker.check(_odo(seq, stamp))
    assert checker.accepted == 7
    assert (checker.gaps, checker.lost) == (1, 2)  # 7 and 8 missing
    assert checker.duplicates == 1
    assert checker.restarts == 1
    assert (checker.last_seq, checker.last_stamp) == (1, 2.1)


def test_stream_checker_rejects_stamps_going_backwards() -> None:
    checker = StreamChecker("odometry")
    checker.check(_odo(0, 10.0))
    with pytest.raises(DecodeError) as info:
        checker.check(_odo(1, 9.999))
    assert info.value.reason == "stamp_backwards"
    assert "odometry" in str(info.value)
    assert (checker.accepted, checker.last_seq, checker.last_stamp) == (1, 0, 10.0)  # not updated
    checker.check(_odo(2, 10.0))  # the same stamp is not backwards
    assert (checker.gaps, checker.lost) == (1, 1)  # seq 1 was rejected: counted as lost


def test_a_stamp_far_ahead_of_the_streams_clock_is_rejected_and_leaves_it_as_it_was() -> None:
    checker = StreamChecker("odometry", max_lead_s=1.0)
    checker.check(_odo(0, 100.0), now=0.0)
    checker.check(_odo(1, 100.5), now=0.01)  # 0.49 s ahead of the stream's clock: within 1 s
    with pytest.raises(DecodeError) as info:
        checker.check(_odo(2, 3700.0), now=0.02)  # an hour ahead
    assert info.value.reason == "stamp_ahead"
    assert (checker.last_seq, checker.last_stamp) == (1, 100.5)
    checker.check(_odo(3, 100.52), now=0.03)  # the real publisher goes on, not "backwards"
    checker.check(_odo(4, 105.0), now=4.0)  # 4.5 s later by stamp, 3.97 s by the clock: within 1 s
    assert checker.accepted == 4 and checker.rebased == 0


def test_a_publisher_whose_clock_moved_is_followed_after_a_run_that_agrees() -> None:
    checker = StreamChecker("odometry", max_lead_s=1.0, rebase_after=10)
    checker.check(_odo(0, 100.0), now=0.0)
    for k in range(9):  # restarted with its clock at 0: backwards, 9 times in a row
        with pytest.raises(DecodeError):
            checker.check(_odo(k, 0.01 * k), now=0.01 * (k + 1))
    checker.check(_odo(9, 0.09), now=0.1)  # the 10th agrees with the run: the stream follows
    assert checker.rebased == 1 and checker.last_stamp == 0.09
    checker.check(_odo(10, 0.1), now=0.11)


def test_a_forger_interleaved_with_the_real_publisher_never_rebases_the_stream() -> None:
    checker = StreamChecker("odometry", max_lead_s=1.0, rebase_after=3)
    checker.check(_odo(0, 10.0), now=0.0)
    for k in range(1, 40):
        with pytest.raises(DecodeError) as info:
            checker.check(_odo(1000 + k, 5000.0 + 0.01 * k), now=0.01 * k)  # the forger's future samples
        assert info.value.reason == "stamp_ahead"
        checker.check(_odo(k, 10.0 + 0.01 * k), now=0.01 * k + 0.001)  # the real one in between
    assert checker.rebased == 0 and checker.last_stamp == pytest.approx(10.39)


FINITE = st.floats(allow_nan=False, allow_infinity=False)


@FUZZ
@given(
    st.floats(0.0, 4e9),
    st.integers(0, 2**63),
    FINITE,
    FINITE,
    FINITE,
    FINITE,
    FINITE,
    st.floats(0.0, 1e3),
)
def test_odometry_round_trips_any_finite_values(
    stamp: float, seq: int, x: float, y: float, heading: float, speed: float, yaw_rate: float, sigma: float
) -> None:
    msg = Odometry(
        stamp=stamp,
        seq=seq,
        x=x,
        y=y,
        heading=heading,
        speed=speed,
        yaw_rate=yaw_rate,
        sigma=Sigma(x=sigma, heading=sigma),
    )
    assert decode(encode(msg), Odometry) == msg


@FUZZ
@given(st.integers(1, 16), st.integers(1, 16), st.data())
def test_rgb8_frames_round_trip_any_pixels(width: int, height: int, data: st.DataObject) -> None:
    pixels = data.draw(st.binary(min_size=width * height * 3, max_size=width * height * 3))
    msg = CameraFrame(stamp=1.0, seq=0, encoding=ImageEncoding.RGB8, width=width, height=height, data=pixels)
    assert decode(encode(msg), CameraFrame) == msg
