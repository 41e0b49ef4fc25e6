"""The live view: the log's channels served over Foxglove's WebSocket protocol (foxglove-sdk).

    view = LiveView.open("127.0.0.1:8765")          # loopback only unless allow_non_loopback
    writer = LogWriter(..., sink=view)               # every record the log writes is mirrored
    ...
    writer.close(); view.close()

`LiveView` is a `RecordSink` of the log writer: the writer thread hands it each record it has just
written to the MCAP file (the same topic, schema, encoding and payload bytes), so Foxglove shows
live exactly what it shows when it opens the log. The WebSocket server runs in a process of its own
(`bridge.record.live_view_server`, at a lower CPU priority: `nice`, and with `idle` Linux's
SCHED_IDLE class, so it runs only on CPU time the control path leaves): serving a client costs the
SDK's runtime threads and the socket work CPU, and on a 2-core vehicle computer that CPU is taken
from the control path unless the scheduler may put the view last. The daemon's share is appending
each record to a buffer and one non-blocking write of a writer batch to a local socket; the writer
never waits for the view. When the view falls behind by more than `backlog_bytes`, whole batches
are dropped (counted in `dropped`); a slow client loses the oldest data messages (the SDK's
per-client backlog). Channels are announced at start (the fixed ones) or before their first record
(the `write_json` ones). If the view's process dies, the log goes on without it (logged once).
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import logging
import select
import socket
import subprocess
import sys
import threading
import time
from typing import Final

from bridge.record.live_view_wire import MAX_CHANNELS, WireChannel, encode_channel, encode_message
from bridge.record.log_format import ChannelSpec, static_channels

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 8765  # Foxglove's default for a WebSocket connection
DEFAULT_ENDPOINT: Final = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
DEFAULT_NICE: Final = 10  # the view's process's niceness: CFS gives it ~1/10 of a nice-0 thread's share
BACKLOG_BYTES: Final = 2 << 20  # bytes the view may lag beyond the socket's buffer before batches drop (~1.5 s)
AUTO_FLUSH_BYTES: Final = 256 << 10  # a batch this large is sent without waiting for `flush`
START_TIMEOUT_S: Final = 30.0  # s for the view's process to listen (an interpreter start and the SDK import)
SOCKET_BUFFER: Final = 512 << 10  # bytes asked of the kernel for the local socket (Linux doubles it)
FAIL_RC_WAIT: Final = 0.2  # s the writer waits, once, for an ended view process's exit status (the log line names it)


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
    """The daemon's side of the live view (see the module docstring). Thread-safe."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        allow_non_loopback: bool = False,
        nice: int = DEFAULT_NICE,
        idle: bool = True,
        backlog_bytes: int = BACKLOG_BYTES,
    ) -> None:
        if not allow_non_loopback and not is_loopback(host):
            raise ValueError(f"live view host {host} is not loopback; pass allow_non_loopback to serve it")
        self.host = host
        self.backlog_bytes = backlog_bytes
        self.served = 0  # records the view's process was given (their batch wholly sent to its socket)
        self.dropped = 0  # records dropped: the view fell behind by backlog_bytes, or its process ended
        self._lock = threading.Lock()
        self._ids: dict[str, int] = {}  # topic -> channel id on the wire
        self._announced: set[int] = set()  # channel ids whose announcement is in the stream
        self._pending: list[bytes] = []  # the current batch's records
        self._pending_bytes = 0
        self._pending_records = 0
        self._pending_new: set[int] = set()  # channels this batch announces
        self._out = bytearray()  # accepted, not yet taken by the socket
        self._out_batches: collections.deque[list[int]] = collections.deque()  # [bytes left, records] in _out
        self._failed = False
        self._closed = False
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            command = [sys.executable, "-m", "bridge.record.live_view_server", "--fd", str(theirs.fileno())]
            command += ["--host", host, "--port", str(port), "--nice", str(nice)] + (["--idle"] if idle else [])
            self._process = subprocess.Popen(
                command, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True
            )
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self._socket = ours
        try:
            self.port = self._await_ready(host, port)
        except BaseException:
            ours.close()
            self._stop_process(0.0)
            raise
        ours.setblocking(False)
        for spec in static_channels().values():
            self._channel_id(spec)
        self.flush()
        log.info("live view: Foxglove WebSocket on ws://%s:%d (process %d)", host, self.port, self.pid)

    @classmethod
    def open(
        cls,
        endpoint: str = DEFAULT_ENDPOINT,
        *,
        allow_non_loopback: bool = False,
        nice: int = DEFAULT_NICE,
        idle: bool = True,
    ) -> LiveView:
        host, port = parse_endpoint(endpoint, allow_non_loopback=allow_non_loopback)
        return cls(host, port, allow_non_loopback=allow_non_loopback, nice=nice, idle=idle)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def pid(self) -> int:
        """The view's process."""
        return self._process.pid

    def _await_ready(self, host: str, port: int) -> int:
        """The port the view's process listens on, once it says so; OSError if it cannot serve."""
        stdout = self._process.stdout
        assert stdout is not None
        ready, _, _ = select.select([stdout], [], [], START_TIMEOUT_S)
        line = stdout.readline().strip() if ready else ""
        stdout.close()  # it prints nothing more
        if line.startswith("ready "):
            return int(line.split()[1])
        if line.startswith("error: "):
            raise OSError(f"live view: {line.removeprefix('error: ')}")
        if not ready:
            raise OSError(f"live view: no server on {host}:{port} after {START_TIMEOUT_S:.0f} s")
        raise OSError(f"live view: cannot serve on {host}:{port}: its process ended (rc {self._process.wait()})")

    def _channel_id(self, spec: ChannelSpec) -> int:
        """The topic's id, announcing the channel in the current batch unless the stream has it."""
        channel_id = self._ids.get(spec.topic)
        if channel_id is None:
            if len(self._ids) >= MAX_CHANNELS:
                raise ValueError(f"live view: more than {MAX_CHANNELS} channels")
            channel_id = self._ids[spec.topic] = len(self._ids)
        if channel_id not in self._announced and channel_id not in self._pending_new:
            fields = (spec.topic, spec.message_encoding, spec.schema_name, spec.schema_encoding, spec.schema_data)
            self._append(encode_channel(WireChannel(channel_id, *fields)))
            self._pending_new.add(channel_id)
        return channel_id

    def _append(self, record: bytes) -> None:
        self._pending.append(record)
        self._pending_bytes += len(record)

    def write(self, spec: ChannelSpec, log_time: int, payload: bytes) -> None:
        """Serve one record (`RecordSink`): `log_time` ns since the epoch, `payload` as logged. It goes
        out with the batch, on `flush` (or at once once the batch holds AUTO_FLUSH_BYTES)."""
        with self._lock:
            if self._failed or self._closed:
                self.dropped += 1
                return
            self._append(encode_message(self._channel_id(spec), log_time, payload))
            self._pending_records += 1
            if self._pending_bytes >= AUTO_FLUSH_BYTES:
                self._flush_locked()

    def flush(self) -> None:
        """Hand the batch to the view's process without waiting (`RecordSink`: after each writer batch)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        if self._pending:
            if not self._failed and len(self._out) + self._pending_bytes <= self.backlog_bytes:
                self._out += b"".join(self._pending)
                self._out_batches.append([self._pending_bytes, self._pending_records])
                self._announced |= self._pending_new
            else:
                if not self._failed and self.dropped == 0:
                    log.warning("live view: %d bytes behind; dropping batches until it catches up", len(self._out))
                self.dropped += self._pending_records
            self._pending.clear()
            self._pending_new.clear()
            self._pending_bytes = self._pending_records = 0
        self._send()

    def _send(self) -> None:
        """Give the socket what it takes now; never waits."""
        while self._out and not self._failed:
            try:
                sent = self._socket.send(self._out)
            except BlockingIOError:
                return
            except OSError as exc:  # the view's process ended: the log goes on without it
                self._fail(exc)
                return
            del self._out[:sent]
            self._taken(sent)

    def _taken(self, sent: int) -> None:
        """`sent` bytes went to the socket: the batches wholly sent count as served."""
        batches = self._out_batches
        while sent > 0 and batches:
            head = batches[0]
            used = min(sent, head[0])
            head[0] -= used
            sent -= used
            if head[0] == 0:
                self.served += head[1]
                batches.popleft()

    def _fail(self, exc: BaseException) -> None:
        self._failed = True
        try:  # its socket can close before the kernel has finished its exit: wait a moment for the rc
            rc: int | None = self._process.wait(FAIL_RC_WAIT)
        except subprocess.TimeoutExpired:
            rc = None
        log.error("live view stopped (%s; its process %s); the log goes on without it", exc,
                  "still running" if rc is None else f"ended with rc {rc}")  # fmt: skip
        self.dropped += sum(records for _, records in self._out_batches)  # never reached the view
        self._out_batches.clear()
        self._out.clear()

    def close(self, timeout: float = 5.0) -> None:
        """Send what is left (for up to `timeout` s), end the stream and the view's process (its clients
        are disconnected). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            self._closed = True
            deadline = time.monotonic() + timeout
            if self._out and not self._failed:
                try:
                    self._socket.settimeout(timeout)
                    self._socket.sendall(self._out)
                    self._taken(len(self._out))
                except OSError as exc:
                    self._fail(exc)
            self._out.clear()
        with contextlib.suppress(OSError):
            self._socket.shutdown(socket.SHUT_WR)  # end of stream: the process stops its server and exits
        self._socket.close()
        self._stop_process(max(0.5, deadline - time.monotonic()))
        log.info("live view closed: %d records served, %d dropped", self.served, self.dropped)

    def _stop_process(self, timeout: float) -> None:
        """Wait for the view's process to end (it does at the end of the stream), killing it after `timeout` s."""
        try:
            self._process.wait(timeout)
        except subprocess.TimeoutExpired:
            self._process.kill()  # ours, by its handle
            self._process.wait()
