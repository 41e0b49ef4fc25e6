"""Callbacks posted from a worker thread to the event loop, run there strictly in the posted order.

A post may wait for a `concurrent.futures.Future` (`after`): it does not run before that future is
done, and nothing posted later runs before it. The daemon's perception thread posts the loop's
bookkeeping of a frame this way: the frame's log record first, its perception record only once
the control step on it is done, the next frame's records behind both (the log keeps frame order).

`post` runs on any thread; the callbacks run on the loop, through `call_soon_threadsafe`, each
wrapped by `guard` (which must not raise). Posts made before the loop is attached, or after it
closed, are dropped.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import threading
from collections.abc import Callable
from typing import Any

# what `guard` gets: the callback and its arguments; it calls `callback(*args)` on the loop
Guard = Callable[..., None]

# (the future the post waits for, or None; the callback; its arguments)
_Post = tuple[concurrent.futures.Future[Any] | None, Callable[..., None], tuple[Any, ...]]


class LoopPosts:
    """An ordered queue of loop callbacks fed by other threads (one lock guards it)."""

    def __init__(self, guard: Guard) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None  # set once by the owner, on the loop
        self._guard = guard
        self._posts: collections.deque[_Post] = collections.deque()
        self._lock = threading.Lock()

    def post(
        self, callback: Callable[..., None], *args: Any, after: concurrent.futures.Future[Any] | None = None
    ) -> None:
        """Any thread: run `guard(callback, *args)` on the loop after everything posted before it
        and, with `after`, not before that future is done."""
        with self._lock:
            self._posts.append((after, callback, args))
            self._flush_locked()
        if after is not None:  # its done callback flushes the queue (at once if it is done already)
            after.add_done_callback(self._flush)

    def waiting(self) -> int:
        """Posts not handed to the loop yet (behind a future that is not done)."""
        with self._lock:
            return len(self._posts)

    def _flush(self, _done: object = None) -> None:
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        loop = self.loop
        while self._posts:
            after, callback, args = self._posts[0]
            if after is not None and not after.done():
                return  # its done callback flushes again
            self._posts.popleft()
            if loop is not None:
                with contextlib.suppress(RuntimeError):  # a closed loop drops it
                    loop.call_soon_threadsafe(self._guard, callback, *args)
