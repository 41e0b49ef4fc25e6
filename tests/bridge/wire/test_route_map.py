"""The route's map data on the wire: `Waypoint.width` and `Waypoint.speed_limit` round-trip, are left
out of the JSON when unknown (a route without them encodes as before they existed), and old payloads
and logs without them still decode."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest

from bridge.wire.codec import MAGIC, VERSION, DecodeError, decode, encode
from bridge.wire.messages import Route, Waypoint
from replay.log.reader import read_log

GOLDEN = Path(__file__).resolve().parents[2] / "data" / "golden-demo"


def _route(width: float | None = None, limit: float | None = None) -> Route:
    wps = tuple(Waypoint(x=float(i), y=0.5 * i, s=float(i) * 1.118, width=width, speed_limit=limit) for i in range(4))
    return Route(stamp=1_767_225_600.5, seq=3, route_id="ring-road", waypoints=wps)


def _payload(header: dict[str, object], kind: int = Route.kind) -> bytes:
    body = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<2sBBI", MAGIC, VERSION, kind, len(body)) + body


def test_a_route_with_map_data_round_trips() -> None:
    msg = _route(width=6.5, limit=13.9)
    back = decode(encode(msg), Route)
    assert back == msg
    assert [w.width for w in back.waypoints] == [6.5] * 4
    assert [w.speed_limit for w in back.waypoints] == [13.9] * 4


def test_a_route_without_map_data_encodes_as_before_the_fields_existed() -> None:
    msg = _route()
    wire = encode(msg)
    header = json.loads(wire[8:])
    assert all(set(w) == {"x", "y", "s", "t", "speed"} for w in header["waypoints"])
    assert decode(wire, Route) == msg
    # the pre-map JSON, written out by hand: the same bytes
    before = '{"x":1.0,"y":0.5,"s":1.118,"t":null,"speed":null}'
    assert before in wire.decode("utf-8", errors="replace")


def test_an_old_payload_without_the_fields_decodes_with_none() -> None:
    old = {
        "stamp": 12.0,
        "seq": 0,
        "route_id": "straight",
        "waypoints": [{"x": 0.0, "y": 0.0, "s": 0.0, "t": None, "speed": None}, {"x": 2.0, "y": 0.0, "s": 2.0}],
    }
    msg = decode(_payload(old), Route)
    assert [(w.width, w.speed_limit) for w in msg.waypoints] == [(None, None), (None, None)]


def test_the_golden_logs_routes_decode_and_re_encode_byte_for_byte() -> None:
    # the log's JSON payloads as the daemon wrote them (the golden log carries the map data since
    # its regeneration; a payload without it: test_an_old_payload_without_the_fields_decodes_with_none)
    raws = [bytes(raw.message.data) for _, raw in read_log(GOLDEN, ["/lvd/route"]).raw_messages()]
    assert raws
    for raw in raws:
        route = Route.model_validate_json(raw)
        assert all(w.width is not None and w.speed_limit is not None for w in route.waypoints)
        assert route.model_dump_json().encode() == raw


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"width": 0.0}, "greater than 0"),  # a road of no width
        ({"speed_limit": -3.0}, "greater than 0"),
        ({"width": 7.0, "only_first": True}, "width given on 1 of 2 waypoints"),
        ({"speed_limit": 20.0, "only_first": True}, "speed_limit given on 1 of 2 waypoints"),
    ],
)
def test_bad_map_data_is_refused_clearly(change: dict[str, object], reason: str) -> None:
    only_first = bool(change.pop("only_first", False))
    first = {"x": 0.0, "y": 0.0, "s": 0.0, **change}
    second = {"x": 3.0, "y": 0.0, "s": 3.0, **({} if only_first else change)}
    payload = _payload({"stamp": 1.0, "seq": 0, "route_id": "r", "waypoints": [first, second]})
    with pytest.raises(DecodeError, match=reason) as err:
        decode(payload, Route)
    assert err.value.reason == "invalid"


def test_non_finite_map_data_is_refused() -> None:
    wps = [{"x": 0.0, "y": 0.0, "s": 0.0, "width": math.inf}, {"x": 1.0, "y": 0.0, "s": 1.0, "width": math.inf}]
    with pytest.raises(DecodeError) as err:
        decode(_payload({"stamp": 1.0, "seq": 0, "route_id": "r", "waypoints": wps}), Route)
    assert err.value.reason == "invalid"
