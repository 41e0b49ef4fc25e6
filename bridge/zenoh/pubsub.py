"""Typed Zenoh publishers and "latest value wins" asyncio subscribers.

Zenoh has no asyncio API and runs subscriber callbacks on its own thread. `LatestSubscriber`'s
callback therefore only copies the payload out of Zenoh and hands it to the event loop with
`loop.call_soon_threadsafe`; decoding, validation and the stream checks run on the loop. At most
`max_pending` payloads are in flight between the two (the loop's ready queue is not allowed to
grow without bound when the loop stalls); beyond that the newest payloads are discarded on the
Zenoh thread and counted in `overflowed` (and `dropped`). On the loop only the newest valid
message is kept: one overwritten before it was consumed counts in `dropped`.

With `on_thread`, a subscriber hands its messages to a thread instead: the payload is decoded and
checked on the Zenoh thread and passed to `on_thread` there (the daemon's camera frames go
straight to its perception thread: two event-loop hops, up to 3 ms each on a busy loop, were on
the camera -> CAN path). `next()` and `poll()` then deliver nothing.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from types import TracebackType
from typing import Any, Generic, Self, TypeVar

import zenoh

from bridge.wire.codec import PREFIX_SIZE, DecodeError, StreamChecker, decode, encode
from bridge.wire.messages import Message, key_expr

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

DEFAULT_MAX_PENDING = 8  # payloads between the Zenoh thread and the loop (8 camera frames ~ 0.3 s)
REJECT_LOG_INTERVAL = 5.0  # s, at most one log line per rejection reason per interval


class SubscriberClosedError(RuntimeError):
    """`next()` on a subscriber that is (or got) closed."""


class Publisher(Generic[M]):
    """Publishes one message type on `lvd/<vehicle>/<topic>`. `publish` never blocks: a congested
    link drops (Zenoh CongestionControl.DROP) rather than stall the caller."""

    def __init__(
        self,
        session: zenoh.Session,
        vehicle: str,
        message_type: type[M],
        *,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP,
        priority: zenoh.Priority | None = None,
        express: bool | None = None,
    ) -> None:
        self.message_type = message_type
        self.key = key_expr(vehicle, message_type)
        self._publisher: zenoh.Publisher | None = session.declare_publisher(
            self.key, congestion_control=congestion_control, priority=priority, express=express
        )
        self.published = 0
        self.bytes_published = 0

    def publish(self, msg: M) -> None:
        """Encode and put `msg` (TypeError for another type; ZError once the session is closed)."""
        if type(msg) is not self.message_type:
            raise TypeError(f"{self.key} publishes {self.message_type.__name__}, not {type(msg).__name__}")
        if self._publisher is None:
            raise RuntimeError(f"publisher on {self.key} is closed")
        payload = encode(msg)
        self._publisher.put(payload)
        self.published += 1
        self.bytes_published += len(payload)

    @property
    def matching(self) -> bool:
        """Whether a subscriber matches the key (Zenoh 1.10 returns a MatchingStatus object)."""
        if self._publisher is None:
            return False
        status: Any = self._publisher.matching_status
        return bool(getattr(status, "matching", status))

    def close(self) -> None:
        publisher, self._publisher = self._publisher, None
        if publisher is not None:
            try:
                publisher.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError as exc:  # the session was closed first
                log.debug("undeclaring the publisher on %s: %s", self.key, exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class LatestSubscriber(Generic[M]):
    """The newest message of one stream, for asyncio. Use as `async with`; the Zenoh subscriber
    is declared on entry and undeclared on exit.

    `max_payload` (bytes): a larger payload is dropped on the Zenoh thread before it is copied or
    decoded (rejected "too_large"); `max_lead_s`: the StreamChecker's bound on a stamp running
    ahead of the stream's clock (None: none).

    Counters: `received` valid messages accepted, `rejected` invalid payloads by DecodeError
    reason (also "stamp_backwards"/"stamp_ahead" from the StreamChecker), `dropped` messages never consumed
    (`overwritten` by a newer one, or `overflowed` before reaching the loop), `last_receive_time`
    the `time.monotonic()` of the last accepted message (None before the first). `checker` holds
    the seq gap/duplicate counts.
    """

    def __init__(
        self,
        session: zenoh.Session,
        vehicle: str,
        message_type: type[M],
        *,
        max_pending: int = DEFAULT_MAX_PENDING,
        reject_log_interval: float = REJECT_LOG_INTERVAL,
        on_thread: Callable[[M], object] | None = None,
        max_payload: int | None = None,
        max_lead_s: float | None = None,
    ) -> None:
        if max_pending < 1:
            raise ValueError("max_pending must be at least 1")
        if max_payload is not None and max_payload < PREFIX_SIZE:
            raise ValueError(f"max_payload must be at least {PREFIX_SIZE} bytes, got {max_payload}")
        self.message_type = message_type
        self.key = key_expr(vehicle, message_type)
        self.checker = StreamChecker(self.key, max_lead_s)
        self.max_payload = max_payload
        self.received = 0
        self.rejected: Counter[str] = Counter()
        self.overwritten = 0  # accepted, then replaced by a newer one before it was consumed
        self.overflowed = 0  # discarded on the Zenoh thread: max_pending payloads already in flight
        self.last_receive_time: float | None = None
        self._session = session
        self._max_pending = max_pending
        self._reject_log_interval = reject_log_interval
        self._on_thread = on_thread  # None: messages go to the loop (next/poll)
        self._lock = threading.Lock()  # guards _pending and overflowed (Zenoh thread vs loop)
        self._pending = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subscriber: zenoh.Subscriber[None] | None = None
        self._closed = False
        self._latest: M | None = None
        self._unconsumed: M | None = None
        self._wakeup = asyncio.Event()
        self._last_reject_log: dict[str, float] = {}
        self._unlogged: Counter[str] = Counter()

    # -- lifecycle (on the loop) ------------------------------------------------------------

    async def __aenter__(self) -> Self:
        if self._loop is not None:
            raise RuntimeError(f"subscriber on {self.key} was already started")
        self._loop = asyncio.get_running_loop()
        self._subscriber = self._session.declare_subscriber(self.key, self._on_sample)
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the subscriber; waiting `next()` calls raise SubscriberClosedError."""
        self._closed = True
        subscriber, self._subscriber = self._subscriber, None
        if subscriber is not None:
            try:
                subscriber.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError as exc:  # the session was closed first
                log.debug("undeclaring the subscriber on %s: %s", self.key, exc)
        self._wakeup.set()

    # -- consumption (on the loop) ----------------------------------------------------------

    @property
    def latest(self) -> M | None:
        """The newest accepted message, consumed or not (None before the first)."""
        return self._latest

    @property
    def dropped(self) -> int:
        """Messages never consumed: overwritten by a newer one, or overflowed before decoding."""
        return self.overwritten + self.overflowed

    @property
    def pending(self) -> int:
        """Payloads handed to the loop and not processed yet."""
        return self._pending

    def poll(self) -> M | None:
        """The newest message not consumed yet, consuming it; None if there is none."""
        msg, self._unconsumed = self._unconsumed, None
        return msg

    async def next(self, timeout: float | None = None) -> M:
        """The newest message not consumed yet, waiting for one if needed.

        TimeoutError after `timeout` seconds; SubscriberClosedError once closed."""
        if self._on_thread is not None:
            raise RuntimeError(f"subscriber on {self.key} hands its messages to a thread, not to next()")
        async with asyncio.timeout(timeout):
            while self._unconsumed is None:
                if self._closed:
                    raise SubscriberClosedError(f"subscriber on {self.key} is closed")
                self._wakeup.clear()
                await self._wakeup.wait()
        msg, self._unconsumed = self._unconsumed, None
        return msg

    # -- the Zenoh thread -------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Runs on a Zenoh thread: copy the bytes out and hand them to the loop, nothing else."""
        try:
            loop = self._loop
            if loop is None or self._closed:
                return
            size = len(sample.payload)
            if self.max_payload is not None and size > self.max_payload:
                exc = DecodeError("too_large", f"{size} bytes, the cap is {self.max_payload}")
                if self._on_thread is not None:
                    with self._lock:  # where this subscriber's other rejections are counted
                        self._reject(exc)
                else:
                    loop.call_soon_threadsafe(self._reject, exc)
                return
            if self._on_thread is not None:
                self._deliver_on_thread(sample.payload.to_bytes(), self._on_thread)
                return
            with self._lock:
                if self._pending >= self._max_pending:
                    self.overflowed += 1
                    return
                self._pending += 1
            try:
                loop.call_soon_threadsafe(self._deliver, sample.payload.to_bytes())
            except RuntimeError:  # the loop is closed: nobody is listening any more
                with self._lock:
                    self._pending -= 1
        except Exception:  # never raise into Zenoh
            log.exception("subscriber callback on %s failed", self.key)

    def _deliver_on_thread(self, payload: bytes, on_thread: Callable[[M], object]) -> None:
        with self._lock:  # Zenoh may call back on more than one thread: the checks stay in order
            msg = self._accept(payload)
        if msg is not None:
            on_thread(msg)

    def _accept(self, payload: bytes) -> M | None:
        """The decoded, stream-checked message (counted as received), or None (counted as rejected)."""
        try:
            msg = decode(payload, self.message_type)
            self.checker.check(msg)
        except DecodeError as exc:
            self._reject(exc)
            return None
        self._latest = msg
        self.received += 1
        self.last_receive_time = time.monotonic()
        return msg

    # -- delivery (on the loop) -------------------------------------------------------------

    def _deliver(self, payload: bytes) -> None:
        with self._lock:
            self._pending -= 1
        if self._closed:
            return
        msg = self._accept(payload)
        if msg is None:
            return
        if self._unconsumed is not None:
            self.overwritten += 1
        self._unconsumed = msg
        self._wakeup.set()

    def _reject(self, exc: DecodeError) -> None:
        self.rejected[exc.reason] += 1
        now = time.monotonic()
        last = self._last_reject_log.get(exc.reason)
        if last is not None and now - last < self._reject_log_interval:
            self._unlogged[exc.reason] += 1
            return
        self._last_reject_log[exc.reason] = now
        suppressed = self._unlogged.pop(exc.reason, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        log.warning("rejected a payload on %s: %s%s", self.key, exc, more)
