"""A minimal client of Foxglove's WebSocket protocol (subprotocol `foxglove.sdk.v1`), on `websockets`.

What Foxglove's app does when it connects: read `serverInfo` and the `advertise` messages (JSON text
frames), `subscribe` to channels by id with subscription ids of its own, then read the binary
message-data frames: opcode 0x01, uint32 subscription id, uint64 log time (ns), the payload
(little-endian). Written from the protocol, not from foxglove-sdk, so the test checks the wire.
"""

from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass
class Received:
    topic: str
    log_time: int
    payload: bytes
    at: float = field(default_factory=time.monotonic)  # s, when the client read it


@dataclass
class FoxgloveClient:
    ws: ClientConnection
    server_info: dict[str, Any]
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> advertised channel
    _subscriptions: dict[int, str] = field(default_factory=dict)  # subscription id -> topic

    @classmethod
    async def connect(cls, url: str, timeout: float = 10.0) -> FoxgloveClient:
        ws = await asyncio.wait_for(connect(url, subprotocols=[SUBPROTOCOL], max_size=None), timeout)  # type: ignore[list-item]
        assert ws.subprotocol == SUBPROTOCOL, ws.subprotocol
        info = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        assert info["op"] == "serverInfo", info
        return cls(ws, info)

    def _take(self, text: str | bytes) -> Received | None:
        if isinstance(text, str):
            message = json.loads(text)
            if message["op"] == "advertise":
                for channel in message["channels"]:
                    self.channels[channel["topic"]] = channel
            return None
        opcode, sub_id, log_time = _HEADER.unpack_from(text)
        assert opcode == MESSAGE_DATA, opcode
        return Received(self._subscriptions[sub_id], log_time, bytes(text[_HEADER.size :]))

    async def wait_for_channels(self, topics: set[str], timeout: float = 10.0) -> None:
        async with asyncio.timeout(timeout):
            while not topics <= set(self.channels):
                self._take(await self.ws.recv())

    async def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def collect(self, wanted: dict[str, int], timeout: float) -> dict[str, list[Received]]:
        """Message data until every topic of `wanted` has that many messages (or the timeout)."""
        got: dict[str, list[Received]] = {topic: [] for topic in self._subscriptions.values()}
        try:
            async with asyncio.timeout(timeout):
                while any(len(got[t]) < n for t, n in wanted.items()):
                    received = self._take(await self.ws.recv())
                    if received is not None:
                        got[received.topic].append(received)
        except TimeoutError:
            pass  # the caller's assertions say what is missing
        return got

    async def close(self) -> None:
        await self.ws.close()
