"""A condition that must hold for a while before it counts (a disagreement between two sensors,
a measured value off its command): a moment of it is noise, a second of it a fault."""

from __future__ import annotations


class Sustained:
    """Tracks since when a condition has held; `update` says how long, once that is `window_s` or more."""

    def __init__(self, window_s: float) -> None:
        if not window_s >= 0:
            raise ValueError(f"window_s must be >= 0 s, got {window_s!r}")
        self.window_s = window_s
        self.since: float | None = None  # s, when the condition started to hold (None: it does not)

    def update(self, now: float, holds: bool) -> float | None:
        """The condition at `now` (s): how long it has held once that is at least the window, else None."""
        if not holds:
            self.since = None
            return None
        if self.since is None:
            self.since = now
        held = now - self.since
        return held if held >= self.window_s else None

    def reset(self) -> None:
        self.since = None
