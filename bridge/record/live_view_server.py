"""The live view's own process: a Foxglove WebSocket server (foxglove-sdk) fed by the daemon.

    python -m bridge.record.live_view_server --fd FD --host 127.0.0.1 --port 8765 [--nice 10] [--idle]

Started by `bridge.record.live_view.LiveView`, never by hand: it reads the records of
`bridge.record.live_view_wire` from the inherited stream socket FD and serves each on its channel.
It prints one line on stdout once it listens, `ready PORT`, or `error: WHY` and exits 2. It lowers
its own CPU priority first, before the SDK starts its threads (they inherit it), so that encoding
and sending to clients yields to the control path on a small vehicle computer: `--nice` adds to its
niceness, and `--idle` (Linux) puts it in the SCHED_IDLE class, which runs only on CPU time no
other class wants: a waking control thread preempts it at once, where under CFS a niced thread
already running may keep the core for the rest of its slice. It ends when the stream ends (the
daemon closed it, or died), stopping the server and so disconnecting the clients.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from typing import TYPE_CHECKING, Final

from bridge.record.live_view_wire import WireChannel, WireError, read_records

if TYPE_CHECKING:
    import foxglove

log = logging.getLogger("lvd.live_view")

SERVER_NAME: Final = "lvd-nmpc"
CLIENT_BACKLOG: Final = 256  # data messages buffered per client before the oldest is dropped
READ_BUFFER: Final = 1 << 20  # bytes read from the daemon's stream at a time


class FoxgloveServer:
    """The SDK's server on a `foxglove.Context` of its own (no MCAP sink, no other listener)."""

    def __init__(self, host: str, port: int) -> None:
        import foxglove  # the SDK starts its runtime threads when used: only in this process

        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._channels: dict[int, foxglove.Channel] = {}
        self._server = foxglove.start_server(
            name=SERVER_NAME, host=host, port=port, context=self._context, message_backlog_size=CLIENT_BACKLOG
        )
        self.port: int = self._server.port

    def add(self, channel: WireChannel) -> None:
        schema = self._foxglove.Schema(
            name=channel.schema_name, encoding=channel.schema_encoding, data=channel.schema_data
        )
        self._channels[channel.id] = self._foxglove.Channel(
            channel.topic, schema=schema, message_encoding=channel.message_encoding, context=self._context
        )

    def log(self, channel_id: int, log_time: int, payload: bytes) -> None:
        channel = self._channels.get(channel_id)
        if channel is None:
            raise WireError(f"a message on channel {channel_id}, which was never announced")
        channel.log(payload, log_time=log_time)

    def stop(self) -> None:
        self._server.stop()
        for channel in self._channels.values():
            channel.close()


def take_idle_class() -> bool:
    """This process (and the threads it starts from now on) in the SCHED_IDLE class; False where the
    platform has none (the niceness alone then applies). Lowering the class needs no privilege."""
    idle = getattr(os, "SCHED_IDLE", None)
    if idle is None:
        return False
    try:
        os.sched_setscheduler(0, idle, os.sched_param(0))
    except OSError as exc:  # a seccomp profile may refuse it: the niceness alone then applies
        log.warning("live view: SCHED_IDLE refused (%s); running niced only", exc)
        return False
    return True


def serve(stream: socket.socket, server: FoxgloveServer) -> int:
    """Serve what the daemon sends until it closes the stream; the number of messages served."""
    served = 0
    with stream.makefile("rb", buffering=READ_BUFFER) as reader:
        for record in read_records(reader):
            if isinstance(record, WireChannel):
                server.add(record)
            else:
                server.log(record.id, record.log_time, record.payload)
                served += 1
    return served


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.record.live_view_server", description=__doc__)
    parser.add_argument("--fd", type=int, required=True, help="the stream socket the daemon writes records to")
    parser.add_argument("--host", required=True, help="the address to listen on (the daemon checked it)")
    parser.add_argument("--port", type=int, required=True, help="the port to listen on (0: any free one)")
    parser.add_argument("--nice", type=int, default=0, help="added to this process's niceness (0-19)")
    parser.add_argument("--idle", action="store_true", help="run in the SCHED_IDLE scheduling class (Linux)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    if args.nice:
        os.nice(args.nice)
    if args.idle:
        take_idle_class()
    stream = socket.socket(fileno=args.fd)
    try:
        server = FoxgloveServer(args.host, args.port)
    except Exception as exc:  # the SDK's own error type: say what could not be served
        print(f"error: cannot serve on {args.host}:{args.port}: {exc}", flush=True)
        return 2
    print(f"ready {server.port}", flush=True)
    try:
        serve(stream, server)
    except (WireError, OSError) as exc:
        log.error("live view: stopped reading the daemon's records: %s", exc)
        return 1
    finally:
        server.stop()
        stream.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
