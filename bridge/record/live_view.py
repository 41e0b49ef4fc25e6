"""The live view: the log's channels served over Foxglove's WebSocket protocol (foxglove-sdk).

    view = LiveView.open("127.0.0.1:8765")          # loopback only unless allow_non_loopback
    writer = LogWriter(..., sink=view)               # every record the log writes is mirrored
    ...
    writer.close(); view.close()

`LiveView` is a `RecordSink` of the log writer: the writer thread hands it each record it has just
written to the MCAP file (the same topic, schema, encoding and payload bytes), so the daemon's
control path does nothing more with the view on than with it off, and Foxglove shows live exactly
what it shows when it opens the log. The view uses a `foxglove.Context` of its own with the
WebSocket server as its only sink: the SDK writes no MCAP file and opens no socket but the one
listener. Channels are advertised at start (the fixed ones) or on their first record (the
`write_json` ones). `Channel.log` costs next to nothing while no client subscribes to the channel;
a slow client loses the oldest data messages (the SDK's per-client backlog), never blocks the writer.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
from typing import TYPE_CHECKING, Final

from bridge.record.log_format import ChannelSpec, static_channels

if TYPE_CHECKING:
    import foxglove

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 8765  # Foxglove's default for a WebSocket connection
DEFAULT_ENDPOINT: Final = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
SERVER_NAME: Final = "lvd-nmpc"
BACKLOG: Final = 256  # data messages buffered per client before the oldest is dropped


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 or localhost."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_endpoint(text: str, *, allow_non_loopback: bool = False) -> tuple[str, int]:
    """(host, port) of `HOST:PORT`, `:PORT` or `PORT` (host 127.0.0.1; port 0: any free one).

    ValueError for a malformed endpoint, and for a host that is not loopback unless
    `allow_non_loopback` (the same rule as Zenoh's endpoints: a deployment opts in explicitly)."""
    host, sep, port_text = text.strip().rpartition(":")
    if not sep:
        host, port_text = "", text.strip()
    host = host or DEFAULT_HOST
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"live view endpoint {text!r}: not HOST:PORT") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"live view endpoint {text!r}: port {port} out of range")
    if not allow_non_loopback and not is_loopback(host):
        raise ValueError(
            f"live view endpoint {text!r}: host {host} is not loopback (127.0.0.1, localhost, [::1]); "
            "serving other interfaces needs an explicit opt-in (foxglove.allow_non_loopback)"
        )
    return host.strip("[]"), port


class LiveView:
    """A Foxglove WebSocket server serving log records (see the module docstring). Thread-safe."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_non_loopback: bool = False) -> None:
        if not allow_non_loopback and not is_loopback(host):
            raise ValueError(f"live view host {host} is not loopback; pass allow_non_loopback to serve it")
        import foxglove  # only with the view on: the SDK starts its runtime when used

        self._foxglove = foxglove
        self._context = foxglove.Context()  # ours alone: no MCAP sink, no other server
        self._lock = threading.Lock()
        self._channels: dict[str, foxglove.Channel] = {}
        try:
            self._server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, context=self._context, message_backlog_size=BACKLOG
            )
        except Exception as exc:  # the SDK's own error type; say what could not be served
            raise OSError(f"live view: cannot serve on {host}:{port}: {exc}") from exc
        self.host = host
        self.port: int = self._server.port
        for spec in static_channels().values():
            self._channel(spec)
        self._closed = False
        log.info("live view: Foxglove WebSocket on ws://%s:%d", host, self.port)

    @classmethod
    def open(cls, endpoint: str = DEFAULT_ENDPOINT, *, allow_non_loopback: bool = False) -> LiveView:
        host, port = parse_endpoint(endpoint, allow_non_loopback=allow_non_loopback)
        return cls(host, port, allow_non_loopback=allow_non_loopback)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def _channel(self, spec: ChannelSpec) -> foxglove.Channel:
        with self._lock:
            channel = self._channels.get(spec.topic)
            if channel is None:
                schema = self._foxglove.Schema(
                    name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data
                )
                channel = self._foxglove.Channel(
                    spec.topic, schema=schema, message_encoding=spec.message_encoding, context=self._context
                )
                self._channels[spec.topic] = channel
            return channel

    def write(self, spec: ChannelSpec, log_time: int, payload: bytes) -> None:
        """Serve one record (`RecordSink`): `log_time` ns since the epoch, `payload` as logged."""
        channel = self._channels.get(spec.topic) or self._channel(spec)
        channel.log(payload, log_time=log_time)

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._server.stop()
        with self._lock:
            for channel in self._channels.values():
                channel.close()
            self._channels.clear()
