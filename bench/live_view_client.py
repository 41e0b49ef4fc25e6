"""A Foxglove WebSocket client for `bench/latency.py --foxglove`: connects to the live view, subscribes
to every channel it advertises (also those advertised later) and reads everything, as Foxglove's app
would, in a process of its own (a viewer never shares the daemon's interpreter).

Usage: .venv/bin/python bench/live_view_client.py ws://127.0.0.1:PORT [--idle]
(--idle: in Linux's SCHED_IDLE class, as the live view's own process runs by default.)
Prints `subscribed N` once subscribed, then `received MESSAGES BYTES` every second.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import time

from websockets.asyncio.client import ClientConnection, connect

from bridge.record.live_view_server import take_idle_class

SUBPROTOCOL = "foxglove.sdk.v1"


async def main(url: str) -> None:
    for _ in range(100):  # the daemon may still be starting
        try:
            ws = await connect(url, subprotocols=[SUBPROTOCOL], max_size=None)  # type: ignore[list-item]
            break
        except OSError:
            await asyncio.sleep(0.1)
    else:
        raise SystemExit(f"no live view at {url}")
    done = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, done.set)  # close cleanly when told to
    reading = asyncio.ensure_future(_read(ws))
    await asyncio.wait({reading, asyncio.ensure_future(done.wait())}, return_when=asyncio.FIRST_COMPLETED)
    reading.cancel()
    await ws.close()


async def _read(ws: ClientConnection) -> None:
    subscribed: set[int] = set()
    messages = size = 0
    next_report = time.monotonic() + 1.0
    async for frame in ws:
        if isinstance(frame, str):
            message = json.loads(frame)
            if message.get("op") == "advertise":
                new = [c["id"] for c in message["channels"] if c["id"] not in subscribed]
                subs = [{"id": channel_id, "channelId": channel_id} for channel_id in new]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                subscribed.update(new)
                print(f"subscribed {len(subscribed)}", flush=True)
        else:
            messages += 1
            size += len(frame)
        if time.monotonic() >= next_report:
            next_report += 1.0
            print(f"received {messages} {size}", flush=True)


if __name__ == "__main__":
    if "--idle" in sys.argv[2:]:
        take_idle_class()  # before any thread starts
    asyncio.run(main(sys.argv[1]))
