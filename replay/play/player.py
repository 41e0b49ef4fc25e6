"""`lvd replay play`: a log's input channels back on Zenoh at the recorded timing (rosbag-play style).

The player publishes the camera, odometry and route messages of a log on `lvd/<vehicle>/...`,
so a live daemon runs against the log as against the car. Each record goes out at its absolute
deadline `t0 + (log_time - segment start) / rate` (plus the time spent paused): deadlines never
drift, and a late record goes out at once (it is counted in `late`, never dropped). Records are
re-published as the daemon would receive them from the car: the reader decodes and validates the
logged payload, `bridge.wire.codec` encodes it, and the encoding is decoded again before it is sent
(an invalid one is counted in `rejected`, never sent).

Options (`PlayOptions`): `rate` (0.1x-10x) or `fast` (no waiting), `start_s`/`end_s` (seconds from
the log's first message), `loop`, `topics`/`exclude` (names `camera`, `odometry`, `route` or log
topics), `vehicle` (the key prefix; default: the log's configured vehicle, else "sim"),
`wait_for_subscribers_s` (wait until every key has a subscriber). On a `loop` pass k > 0 every
stamp is shifted by k x (segment length + `LOOP_GAP_S`), so stamps keep increasing and a
subscriber's `StreamChecker` does not reject the second pass as going backwards.

Reading (decompression, decoding) runs in a worker thread, in batches; the loop only waits and
publishes. Publishers use CongestionControl.BLOCK: a replay delivers every message.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import os
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import zenoh

from bridge.record.log_format import LogFormatError, lvd_topic
from bridge.runtime.service import AsyncService
from bridge.wire.codec import DecodeError, decode, encode
from bridge.wire.messages import CameraFrame, Message, Odometry, Route
from bridge.zenoh.pubsub import Publisher
from bridge.zenoh.session import ZenohSettings, open_session
from replay.log.reader import read_log
from replay.log.records import LogRecord
from replay.log.tools import log_info

log = logging.getLogger(__name__)

DEFAULT_VEHICLE: Final = "sim"
MIN_RATE: Final = 0.1
MAX_RATE: Final = 10.0
LOOP_GAP_S: Final = 1.0  # s added to the stamp shift of each loop pass (and waited between passes)
BATCH: Final = 64  # records read per worker-thread call
INPUT_TYPES: Final[dict[str, type[Message]]] = {"camera": CameraFrame, "odometry": Odometry, "route": Route}
INPUT_TOPICS: Final[dict[str, str]] = {name: lvd_topic(t) for name, t in INPUT_TYPES.items()}


class NoInputError(LogFormatError):
    """A log (or a selection of it) without any message on the input channels."""


def resolve_topics(names: Any) -> frozenset[str]:
    """Log topics of `names` (`camera`, `odometry`, `route`, or `/lvd/...` topics). ValueError
    for a name that is not an input channel."""
    out = set()
    for name in names:
        topic = INPUT_TOPICS.get(name, name)
        if topic not in INPUT_TOPICS.values():
            choices = ", ".join([*INPUT_TOPICS, *INPUT_TOPICS.values()])
            raise ValueError(f"{name!r} is not an input channel of the player; choose from {choices}")
        out.add(topic)
    return frozenset(out)


@dataclass(frozen=True)
class PlayOptions:
    rate: float = 1.0
    fast: bool = False  # as fast as possible (ignores rate)
    start_s: float = 0.0  # s from the log's first message
    end_s: float | None = None  # s from the log's first message; None = to the end
    loop: bool = False
    topics: frozenset[str] | None = None  # log topics to play (None: every input channel)
    exclude: frozenset[str] = frozenset()
    vehicle: str | None = None  # key prefix lvd/<vehicle>/; None = the log's, else DEFAULT_VEHICLE
    wait_for_subscribers_s: float = 0.0  # wait up to this long for a subscriber on every key

    def __post_init__(self) -> None:
        if not MIN_RATE <= self.rate <= MAX_RATE:
            raise ValueError(f"rate {self.rate}: choose {MIN_RATE} to {MAX_RATE} (or fast)")
        if self.start_s < 0 or (self.end_s is not None and self.end_s <= self.start_s):
            raise ValueError(f"start {self.start_s} s / end {self.end_s} s: need 0 <= start < end")
        if self.wait_for_subscribers_s < 0:
            raise ValueError("wait_for_subscribers_s must be non-negative")

    def selected(self) -> frozenset[str]:
        chosen = self.topics if self.topics is not None else frozenset(INPUT_TOPICS.values())
        return chosen - self.exclude


@dataclass
class PlayProgress:
    """Where playback stands (for the progress line and the tests)."""

    position_s: float = 0.0  # s into the segment, log time
    duration_s: float = 0.0  # s, the segment's length
    published: dict[str, int] = field(default_factory=dict)  # per log topic, all passes
    rejected: int = 0  # records whose wire encoding did not decode (not sent)
    late: int = 0  # records sent more than LATE_S after their deadline
    passes: int = 0  # finished passes
    paused: bool = False

    @property
    def percent(self) -> float:
        return 100.0 * self.position_s / self.duration_s if self.duration_s > 0 else 100.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


LATE_S: Final = 0.010  # s after its deadline a record counts as late


class Player(AsyncService):
    """Plays a log's input channels on Zenoh; `async with Player(...) as p: await p.wait()`."""

    def __init__(
        self,
        log_path: str | os.PathLike[str],
        zenoh_settings: ZenohSettings,
        options: PlayOptions | None = None,
        *,
        on_progress: Callable[[PlayProgress], None] | None = None,
        progress_period_s: float = 0.25,
    ) -> None:
        self.path = Path(log_path)
        self.options = options or PlayOptions()
        self.zenoh_settings = zenoh_settings
        self.progress = PlayProgress()
        self._on_progress = on_progress
        self._progress_period = progress_period_s
        reader = read_log(self.path)  # LogFormatError at once for a file that is not a log of ours
        info = log_info(self.path)
        counts = {c.topic: c.messages for c in info.channels}
        self.topics = self.options.selected()
        present = {t for t in self.topics if counts.get(t, 0) > 0}
        if not present:
            has = ", ".join(sorted(t for t, n in counts.items() if n)) or "no messages at all"
            raise NoInputError(
                f"{self.path}: no messages on the selected input channel(s) {', '.join(sorted(self.topics))} "
                f"(the log has: {has})"
            )
        self.topics = frozenset(present)
        self.damage_report = reader.damage_report
        self.log_start_ns = info.start_ns or 0
        end_ns = info.end_ns or self.log_start_ns
        self.segment_start_ns = self.log_start_ns + round(self.options.start_s * 1e9)
        last = end_ns if self.options.end_s is None else self.log_start_ns + round(self.options.end_s * 1e9)
        self.segment_end_ns = min(last, end_ns)
        if self.segment_start_ns > end_ns:
            raise NoInputError(
                f"{self.path}: --start {self.options.start_s} s is past the log's end ({info.duration_s:.3f} s)"
            )
        self.progress.duration_s = (self.segment_end_ns - self.segment_start_ns) / 1e9
        config_vehicle = reader.config.get("vehicle")
        self.vehicle = self.options.vehicle or (config_vehicle if isinstance(config_vehicle, str) else DEFAULT_VEHICLE)
        self._stack = contextlib.ExitStack()
        self._publishers: dict[str, Publisher[Any]] = {}
        self._task: asyncio.Task[None] | None = None
        self._resume = asyncio.Event()
        self._resume.set()
        self._paused_at: float | None = None
        self._paused_total = 0.0
        self._last_report = 0.0
        self.reader = reader
        # where playback is: the log time of the last record published in pass `pass_index` (None
        # before the first); read by the live view's mirror thread (`replay.play.live`)
        self.position_ns: int | None = None
        self.pass_index = 0

    # -- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        try:
            session = self._stack.enter_context(open_session(self.zenoh_settings))
            for name, message_type in INPUT_TYPES.items():
                if INPUT_TOPICS[name] in self.topics:
                    publisher = Publisher(
                        session, self.vehicle, message_type, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    self._publishers[INPUT_TOPICS[name]] = self._stack.enter_context(publisher)
        except BaseException:
            self._stack.close()
            raise
        self._task = asyncio.get_running_loop().create_task(self._play(), name="replay:play")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        self._publishers.clear()
        self._stack.close()

    async def wait(self) -> None:
        """Until playback ends (never with `loop`); re-raises what stopped it."""
        if self._task is not None:
            await asyncio.shield(self._task)

    @property
    def keys(self) -> list[str]:
        return [p.key for p in self._publishers.values()]

    # -- pause / resume -------------------------------------------------------------------------

    def pause(self) -> None:
        if self._paused_at is None:
            self._paused_at = time.monotonic()
            self._resume.clear()
            self.progress.paused = True
            self._report(force=True)

    def resume(self) -> None:
        if self._paused_at is not None:
            self._paused_total += time.monotonic() - self._paused_at
            self._paused_at = None
            self._resume.set()
            self.progress.paused = False
            self._report(force=True)

    def toggle_pause(self) -> None:
        if self._paused_at is None:
            self.pause()
        else:
            self.resume()

    # -- playback -------------------------------------------------------------------------------

    async def _play(self) -> None:
        await self._wait_for_subscribers()
        for k in itertools.count():
            shift_s = k * (self.progress.duration_s + LOOP_GAP_S)
            if k > 0:
                await asyncio.sleep(0 if self.options.fast else LOOP_GAP_S / self.options.rate)
            self.pass_index, self.position_ns = k, None
            await self._pass(shift_s)
            self.position_ns = self.segment_end_ns  # the pass is over: the mirror may serve its end
            self.progress.passes += 1
            self._report(force=True)
            if not self.options.loop:
                return

    async def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.options.wait_for_subscribers_s
        while not all(p.matching for p in self._publishers.values()) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    async def _pass(self, shift_s: float) -> None:
        records = self._records()
        rate = self.options.rate
        # Read ahead: the next batch is read (in a thread) while this one is being published, and
        # the clock starts once the first batch is in hand, so reading never makes a record late.
        batch = await asyncio.to_thread(_take, records, BATCH)
        t0 = time.monotonic()
        self._paused_total = 0.0
        try:
            while batch:
                ahead = asyncio.ensure_future(asyncio.to_thread(_take, records, BATCH))
                try:
                    for record in batch:
                        offset_s = (record.log_time_ns - self.segment_start_ns) / 1e9
                        await self._resume.wait()
                        if not self.options.fast:
                            await self._until(t0, offset_s / rate)
                        self._publish(record, shift_s)
                        self.position_ns = record.log_time_ns
                        self.progress.position_s = offset_s
                        self._report()
                finally:
                    batch = await ahead  # also on cancellation: the thread must not be left in the generator
        finally:
            await asyncio.to_thread(records.close)

    async def _until(self, t0: float, at_s: float) -> None:
        """Wait for the deadline t0 + at_s (+ the time paused); count a late record."""
        delay = t0 + self._paused_total + at_s - time.monotonic()
        if delay < -LATE_S:
            self.progress.late += 1
        while delay > 0:
            await asyncio.sleep(delay)
            await self._resume.wait()  # paused meanwhile: the deadline moved by the pause
            delay = t0 + self._paused_total + at_s - time.monotonic()

    def _records(self) -> Generator[LogRecord, None, None]:
        for record in read_log(self.path, self.topics):
            if record.log_time_ns < self.segment_start_ns:
                continue
            if record.log_time_ns > self.segment_end_ns:
                continue  # not break: a truncated file is read in file order
            yield record

    def _publish(self, record: LogRecord, shift_s: float) -> None:
        message: Message = record.value
        if shift_s:
            message = message.model_copy(update={"stamp": message.stamp + shift_s})
        publisher = self._publishers[record.topic]
        try:
            wire = decode(encode(message), publisher.message_type)  # exactly what the daemon accepts
        except DecodeError as exc:
            self.progress.rejected += 1
            log.warning(
                "%s at log time %d ns: not a valid wire message (%s); not sent", record.topic, record.log_time_ns, exc
            )
            return
        publisher.publish(wire)
        self.progress.published[record.topic] = self.progress.published.get(record.topic, 0) + 1

    def _report(self, *, force: bool = False) -> None:
        if self._on_progress is None:
            return
        now = time.monotonic()
        if force or now - self._last_report >= self._progress_period:
            self._last_report = now
            self._on_progress(self.progress)


def _take(records: Iterator[LogRecord], n: int) -> list[LogRecord]:
    return list(itertools.islice(records, n))


def progress_line(progress: PlayProgress, options: PlayOptions) -> str:
    """`[PLAY] 12.34/60.00 s  20.6 %  1.0x  1234 msgs` (the terminal's progress line)."""
    state = "PAUSE" if progress.paused else "PLAY"
    rate = "fast" if options.fast else f"{options.rate:g}x"
    extra = f"  late {progress.late}" if progress.late else ""
    extra += f"  rejected {progress.rejected}" if progress.rejected else ""
    loop = f"  pass {progress.passes + 1}" if options.loop else ""
    return (
        f"[{state}] {progress.position_s:8.2f}/{progress.duration_s:.2f} s  {progress.percent:5.1f} %  "
        f"{rate}  {progress.total} msgs{loop}{extra}"
    )


__all__ = [
    "DEFAULT_VEHICLE",
    "INPUT_TOPICS",
    "NoInputError",
    "PlayOptions",
    "PlayProgress",
    "Player",
    "progress_line",
    "resolve_topics",
]
