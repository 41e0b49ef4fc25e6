"""Log lines of the daemon: journald-aware formatting and rate limiting of repeated events.

Under systemd, stderr is a journald stream (`$JOURNAL_STREAM` holds its `device:inode`): each
line is prefixed with its syslog priority as `<N>` (sd-daemon(3); journald strips it and files
the line at that priority) and carries no timestamp (journald adds its own). Elsewhere lines are
`HH:MM:SS.mmm LEVEL name: message`.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, TextIO

CONSOLE_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
CONSOLE_DATE_FORMAT = "%H:%M:%S"
QUIET_LIBRARIES = ("can",)  # their INFO chatter (python-can: one line per socket) only with --verbose
MAX_KEYS = 256  # RateLimitedLog keeps state for at most this many distinct keys


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (sd-daemon(3): 2 crit, 3 err, 4 warning, 6 info, 7 debug)."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


class JournalFormatter(logging.Formatter):
    """`<N>name: message`, every line of a multi-line record (a traceback) prefixed, no timestamp."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines())


def console_formatter() -> logging.Formatter:
    return logging.Formatter(CONSOLE_FORMAT, CONSOLE_DATE_FORMAT)


def stderr_is_journal(stream: TextIO | None = None, environ: Mapping[str, str] | None = None) -> bool:
    """Whether `stream` (stderr) is the journald stream systemd named in `$JOURNAL_STREAM`.

    The variable is inherited by children whose stderr may be redirected elsewhere, so the stream's
    device and inode must match it (systemd.exec(5))."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    device, _, inode = value.partition(":")
    try:
        expected = (int(device), int(inode))
        stat = os.fstat((sys.stderr if stream is None else stream).fileno())
    except (ValueError, OSError, AttributeError):  # unset/garbled, or a stream without a descriptor
        return False
    return (stat.st_dev, stat.st_ino) == expected


def configure_logging(
    verbose: bool, journald: bool | None = None, *, stream: TextIO | None = None, quiet: bool = False
) -> logging.Handler:
    """Route all logging to one stderr handler (replacing the root's handlers); returns it.

    `journald` None detects it (`stderr_is_journal`). DEBUG with `verbose`, WARNING with `quiet`,
    else INFO with the chatty libraries at WARNING."""
    stream = sys.stderr if stream is None else stream
    if journald is None:
        journald = stderr_is_journal(stream)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JournalFormatter() if journald else console_formatter())
    root = logging.getLogger()
    for old in root.handlers[:]:
        root.removeHandler(old)
        old.close()
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    for name in QUIET_LIBRARIES:
        logging.getLogger(name).setLevel(logging.NOTSET if verbose else logging.WARNING)
    return handler


class RateLimitedLog:
    """At most one line per key per `period_s` for a repeated event.

    The first event of a key is logged; the following ones within `period_s` are counted, and the
    next event logged after the period says "(N more in the last X s)". `flush()` (e.g. from a
    1 Hz status tick) reports a pending count without waiting for the next event. The key
    defaults to the message format string. `clock` is `time.monotonic` unless given (tests)."""

    def __init__(
        self,
        logger: logging.Logger,
        period_s: float,
        *,
        level: int = logging.WARNING,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s!r}")
        self.logger = logger
        self.period_s = period_s
        self.level = level
        self._clock = clock
        self._windows: dict[str, tuple[float, int]] = {}  # key -> (time of the last line, suppressed since)
        self.suppressed_total = 0

    def log(self, msg: str, *args: Any, key: str | None = None, level: int | None = None) -> bool:
        """Log `msg % args` unless its key logged less than `period_s` ago; whether it was logged."""
        key = msg if key is None else key
        now = self._clock()
        window = self._windows.get(key)
        if window is not None and now - window[0] < self.period_s:
            self._windows[key] = (window[0], window[1] + 1)
            self.suppressed_total += 1
            return False
        if window is None and len(self._windows) >= MAX_KEYS:
            self._windows.pop(next(iter(self._windows)))  # forget the oldest key
        suffix = ""
        if window is not None and window[1]:
            suffix = f" ({window[1]} more in the last {now - window[0]:.1f} s)"
        self._windows.pop(key, None)
        self._windows[key] = (now, 0)  # re-inserted: the dict stays ordered oldest first
        self.logger.log(self.level if level is None else level, msg + suffix, *args)
        return True

    def flush(self) -> int:
        """Log "KEY: N more in the last X s" for every key with events suppressed for a full period;
        the number of lines logged."""
        now = self._clock()
        lines = 0
        for key, (last, suppressed) in list(self._windows.items()):
            if suppressed and now - last >= self.period_s:
                self.logger.log(self.level, "%s: %d more in the last %.1f s", key, suppressed, now - last)
                self._windows[key] = (now, 0)
                lines += 1
        return lines
