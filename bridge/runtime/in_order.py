"""Items numbered by their producer, released in that order though they arrive in another.

The daemon's control steps run one at a time on the control thread, numbered there; their
bookkeeping reaches the event loop by two paths (a periodic step's future, a vision step's post)
that do not keep that order. `InOrder` holds an early arrival until the ones before it came."""

from __future__ import annotations

from typing import Generic, TypeVar

T = TypeVar("T")


class InOrder(Generic[T]):
    """Releases items in the order of their numbers (0, 1, 2, ...). At most `max_held` are held for
    a missing one; past that, the missing numbers are given up (`lost` counts them), so one item
    that never comes cannot hold back every later one."""

    def __init__(self, max_held: int) -> None:
        if max_held < 1:
            raise ValueError(f"max_held must be at least 1, not {max_held}")
        self.max_held = max_held
        self.lost = 0  # numbers given up: their items never came in time
        self._next = 0  # the number due
        self._held: dict[int, T] = {}

    @property
    def held(self) -> int:
        return len(self._held)

    def push(self, seq: int, item: T) -> list[T]:
        """Take item number `seq`; the items now due, in order. An item whose number was given up
        comes too late: it is dropped (`lost` counted it when it was given up)."""
        if seq < self._next:
            return []
        if seq in self._held:
            raise ValueError(f"item {seq} pushed twice")
        self._held[seq] = item
        if len(self._held) > self.max_held:
            first = min(self._held)
            self.lost += first - self._next
            self._next = first
        out: list[T] = []
        while self._next in self._held:
            out.append(self._held.pop(self._next))
            self._next += 1
        return out
