"""The typed hand-offs between threads: `Handoff` and `Shared` slots, and `LoopPosts` (in order,
gated by a future), with real threads and a real event loop."""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any

from bridge.runtime.handoff import Handoff, Shared
from bridge.runtime.loop_posts import LoopPosts
from tests.waiting import wait_until_async


def test_handoff_put_peek_take() -> None:
    slot: Handoff[str] = Handoff("test")
    assert slot.peek() is None and slot.take() is None
    slot.put("a")
    slot.put("b")  # latest wins
    assert slot.peek() == "b" and slot.peek() == "b"
    assert slot.take() == "b"
    assert slot.take() is None
    assert "test" in repr(slot)


def test_take_if_leaves_an_item_that_fails_the_check() -> None:
    slot: Handoff[int] = Handoff("test")
    assert slot.take_if(lambda v: True) is None
    slot.put(3)
    assert slot.take_if(lambda v: v == 4) is None
    assert slot.peek() == 3
    assert slot.take_if(lambda v: v == 3) == 3
    assert slot.peek() is None


def test_take_if_takes_each_item_once_across_threads() -> None:
    """One thread puts, another takes when its check passes: no item is taken twice or lost."""
    slot: Handoff[int] = Handoff("test")
    n = 20_000
    taken: list[int] = []
    done = threading.Event()

    def consumer() -> None:
        while not done.is_set() or slot.peek() is not None:
            item = slot.take_if(lambda v: v % 2 == 0)
            if item is not None:
                taken.append(item)

    thread = threading.Thread(target=consumer)
    thread.start()
    for i in range(n):
        slot.put(i)
    done.set()
    slot.put(n)  # even: the consumer takes it and ends
    thread.join(10)
    assert not thread.is_alive()
    assert len(taken) == len(set(taken)) and taken == sorted(taken)
    assert taken[-1] == n and all(v % 2 == 0 for v in taken)


def test_shared_get_set_update_from_threads() -> None:
    count = Shared("count", 0)
    assert count.get() == 0
    count.set(5)
    assert count.get() == 5

    def add() -> None:
        for _ in range(10_000):
            count.update(lambda v: v + 1)

    threads = [threading.Thread(target=add) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert count.get() == 5 + 40_000  # update is atomic: no increment lost
    assert "count" in repr(count)


def _guard(seen: list[str]) -> Callable[..., None]:
    def guard(callback: Callable[..., None], *args: Any) -> None:
        assert threading.current_thread() is threading.main_thread()  # on the loop
        seen.append(f"guard:{callback.__name__}")
        callback(*args)

    return guard


async def _drained(seen: list[str], count: int) -> None:
    await wait_until_async(
        lambda: len([s for s in seen if not s.startswith("guard:")]) >= count,
        interval=0.001,
        what=f"{count} posts to run",
        describe=lambda: f"ran {seen}",
    )


async def test_loop_posts_run_in_order_behind_a_pending_future() -> None:
    seen: list[str] = []
    posts = LoopPosts(_guard(seen))
    posts.loop = asyncio.get_running_loop()
    gate: concurrent.futures.Future[int] = concurrent.futures.Future()

    def record(name: str) -> None:
        seen.append(name)

    def worker() -> None:  # another thread posts, as the perception thread does
        posts.post(record, "first")
        posts.post(record, "gated", after=gate)
        posts.post(record, "behind the gate")

    await asyncio.to_thread(worker)
    await _drained(seen, 1)
    # kept: a window in which nothing may run; the gated post and the one behind it wait for the future
    await asyncio.sleep(0.05)
    assert [s for s in seen if not s.startswith("guard:")] == ["first"]
    assert posts.waiting() == 2  # what a hung step holds back (the camera path caps it)
    threading.Thread(target=gate.set_result, args=(1,)).start()  # done on a third thread
    await _drained(seen, 3)
    assert posts.waiting() == 0
    assert [s for s in seen if not s.startswith("guard:")] == ["first", "gated", "behind the gate"]
    assert seen.count("guard:record") == 3  # every callback went through the guard


async def test_loop_posts_after_a_done_future_run_at_once_and_without_a_loop_are_dropped() -> None:
    seen: list[str] = []
    posts = LoopPosts(_guard(seen))
    done: concurrent.futures.Future[int] = concurrent.futures.Future()
    done.set_result(0)
    posts.post(seen.append, "dropped")  # no loop attached yet
    posts.loop = asyncio.get_running_loop()
    posts.post(seen.append, "done already", after=done)
    await _drained(seen, 1)
    assert [s for s in seen if not s.startswith("guard:")] == ["done already"]
