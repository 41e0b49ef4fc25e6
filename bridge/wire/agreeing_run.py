"""A run of rejected messages that agree with each other: the sign that a source really moved
(a restarted clock, a relocalization) rather than that a forger injected one."""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class AgreeingRun(Generic[T]):
    """Rejected items in a row, each agreeing with the one before (`agrees(previous, item)`); `add`
    says when the run reaches `needed` items, and counts it in `completed`. An accepted item in
    between ends the run (`clear`), so a forger interleaved with the real source never completes one."""

    def __init__(self, needed: int, agrees: Callable[[T, T], bool]) -> None:
        if needed < 1:
            raise ValueError(f"needed must be at least 1, got {needed!r}")
        self.needed = needed
        self._agrees = agrees
        self._items: list[T] = []
        self.completed = 0

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: T) -> bool:
        """This rejected item joins the run (or starts a new one); True when it completes it."""
        items = self._items
        if items and not self._agrees(items[-1], item):
            items.clear()
        items.append(item)
        if len(items) < self.needed:
            return False
        self.completed += 1
        return True

    def clear(self) -> None:
        self._items.clear()
