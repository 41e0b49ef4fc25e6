"""The daemon's memory across a hostile flood, bounded.

The hostile tests run the daemon in their own process (tests/bridge/daemon/harness.py), beside the
simulator and the test itself, so the process's RSS says little about the daemon, and tracemalloc
(which hooks every allocation of every thread) starves the simulated vehicle's real-time threads
until the daemon's rate checks trip. What is measured instead is what the daemon holds: every
object reachable from the `Daemon` (its components, queues, buffers, counters, caches, the
policy's state), each counted once with `sys.getsizeof`, not descending into shared code
(modules, classes, functions), the event loop or threads (whose references reach the simulator
too), nor into the open MCAP part's writer (LOG_PART). An unbounded queue, list or dict of the
daemon's grows it; nothing is traced in between.

`bounded_growth` takes that size after a warm-up, runs the flood (the body), lets the daemon
settle, takes it again, and fails when it grew by `limit` bytes or more, naming the types that
grew. Each size is the least of SAMPLES walks SAMPLE_GAP_S apart (what stays, not a frame in
flight in a queue). The walks run in a worker thread: they share the GIL with the daemon's
threads instead of stalling its loop (a test that times the daemon does so within `body`, the
flood's own span). Each test sizes its flood so that an input kept per message would hold
several times the limit.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import math
import sys
import threading
import time
import types
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import can

from bridge.daemon.daemon import Daemon

WARMUP_S = 1.0  # s of normal running before the first size
SETTLE_S = 0.5  # s after the flood for the daemon's queues to drain
SAMPLES = 3  # walks before and after, the least taken
SAMPLE_GAP_S = 0.1  # s between them
KiB = 1024
MiB = 1024 * KiB
DEFAULT_LIMIT = 1 * MiB  # bytes the daemon may hold more after a flood than before
# shared code and machinery, not the daemon's data (their references reach everything)
NOT_DATA = (
    type,
    types.ModuleType,
    types.FunctionType,
    types.BuiltinFunctionType,
    types.MethodType,
    types.CodeType,
    types.FrameType,
    types.CoroutineType,
    types.GeneratorType,
    asyncio.AbstractEventLoop,
    asyncio.Future,
    threading.Thread,
    can.BusABC,  # python-can's: a virtual bus reaches every other node's queue (on a car: the kernel's)
)
# the open MCAP part's writer: its chunk buffer swings by up to a chunk between two walks, its
# indexes grow with the part until it rotates (log.max_part_bytes); both bounded by the log's settings
LOG_PART = "mcap."


@dataclass
class Held:
    """What the daemon holds: bytes and objects, and bytes by type name."""

    bytes: int = 0
    objects: int = 0
    by_type: collections.Counter[str] = field(default_factory=collections.Counter)


def held_by(root: object) -> Held:
    """Every object reachable from `root` (outside NOT_DATA), each once."""
    held = Held()
    seen: set[int] = set()
    stack = [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, NOT_DATA) or type(obj).__module__.startswith(LOG_PART):
            continue
        seen.add(id(obj))
        size = sys.getsizeof(obj, 0)
        held.bytes += size
        held.objects += 1
        held.by_type[type(obj).__qualname__] += size
        stack.extend(gc.get_referents(obj))
    return held


async def held_now(daemon: Daemon) -> Held:
    """The least of SAMPLES walks (per type too), in a worker thread."""
    least: Held | None = None
    for i in range(SAMPLES):
        if i:
            await asyncio.sleep(SAMPLE_GAP_S)
        held = await asyncio.to_thread(held_by, daemon)
        if least is None or held.bytes < least.bytes:
            least = held
    assert least is not None
    return least


@dataclass
class Growth:
    """What `bounded_growth` measured (set when the body is done)."""

    before: Held = field(default_factory=Held)
    after: Held = field(default_factory=Held)
    body: tuple[float, float] = (0.0, math.inf)  # time.monotonic() when the flood began and ended

    @property
    def bytes(self) -> int:
        return self.after.bytes - self.before.bytes

    def top(self, n: int = 8) -> str:
        grown = self.after.by_type.copy()
        grown.subtract(self.before.by_type)
        return ", ".join(f"{name} {size / KiB:+.0f} KiB" for name, size in grown.most_common(n))


@contextlib.asynccontextmanager
async def bounded_growth(daemon: Daemon, what: str, limit: int = DEFAULT_LIMIT) -> AsyncIterator[Growth]:
    """Fail when what `daemon` holds grows by `limit` bytes or more across the body (`what`: the flood)."""
    await asyncio.sleep(WARMUP_S)
    growth = Growth(before=await held_now(daemon))
    start = time.monotonic()
    yield growth
    growth.body = (start, time.monotonic())
    await asyncio.sleep(SETTLE_S)
    growth.after = await held_now(daemon)
    assert growth.bytes < limit, (
        f"{what}: the daemon holds {growth.bytes / KiB:.0f} KiB more (limit {limit / KiB:.0f} KiB, "
        f"{growth.before.bytes / MiB:.1f} MiB before); grown most: {growth.top()}"
    )
