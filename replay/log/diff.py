"""`lvd replay diff A B`: two logs compared channel by channel.

    report = diff_logs("yesterday.mcap", "rerun.mcap", Tolerances(atol=1e-9, per_field={"solver.cost": (1e-6, 1e-6)}))
    report.same, report.first, report.channels, report.format()

Per channel: the message counts, then message by message in order (index i of A against index i
of B: the writer numbers each stream from 1, so order is sequence): every field of the decoded
message (our pydantic messages, raw CAN frames, decoded signals, JSON channels, and the
Foxglove protobuf messages as their fields) is compared on its dotted path (`desired_path.3.x`);
numbers with `|a - b| <= atol + rtol * |b|` (per field, see `Tolerances`), everything else exactly
(bytes — images, CAN data — byte for byte). A divergence names the channel, the index, both log
times, the field path and both values.

Fields that legitimately differ between two runs of the same inputs are ignored by default
(`DEFAULT_IGNORE`: wall-clock stamps of outputs and CAN frames, latencies and solve times, input
ages and rates measured by the daemon, the scene entities' stamps), and so are the `/events`
channel (writer drops, faults with wall-clock text) and its Foxglove mirror `/log`. The software
version, run name and start times are metadata, which is not compared. `Tolerances(ignore=...)` /
`--ignore TOPIC:FIELD` adds patterns (fnmatch); a pattern without `TOPIC:` matches the field on
every channel.
"""

from __future__ import annotations

import fnmatch
import hashlib
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can
from google.protobuf.json_format import MessageToDict
from pydantic import BaseModel

from bridge.record.log_format import can_fields
from replay.log.reader import read_log

# TOPIC:FIELD patterns (fnmatch); FIELD alone = on every channel.
DEFAULT_IGNORE: Final[tuple[str, ...]] = (
    "/lvd/plan:stamp",  # the producer's wall clock
    "/lvd/status:stamp",
    "/can/*:timestamp",  # python-can receive/send time (wall clock)
    "/plan/*:timestamp",  # the Foxglove paths carry the plan's stamp
    "/scene/*:entities.*.timestamp",  # so do the scene's entities (the plan's, the log time's)
    "latencies_ms",
    "latencies_ms.*",
    "*solve_time_ms",
    "inputs.*.age_s",
    "inputs.*.rate_hz",
)
DEFAULT_IGNORE_TOPICS: Final[tuple[str, ...]] = ("/events", "/log")  # /log: the events for Foxglove
MAX_LISTED: Final = 5  # divergences kept per channel (the first is always kept)


@dataclass(frozen=True)
class Tolerances:
    """Numeric tolerances and ignored fields. `per_field`: FIELD or TOPIC:FIELD pattern ->
    (atol, rtol), the first matching pattern wins over the defaults."""

    atol: float = 0.0
    rtol: float = 0.0
    per_field: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    ignore: tuple[str, ...] = DEFAULT_IGNORE
    ignore_topics: tuple[str, ...] = DEFAULT_IGNORE_TOPICS

    def __post_init__(self) -> None:
        values = [self.atol, self.rtol, *(v for pair in self.per_field.values() for v in pair)]
        if any(not (v >= 0 and math.isfinite(v)) for v in values):
            raise ValueError("tolerances must be finite and non-negative")

    def ignored(self, topic: str, path: str) -> bool:
        return any(_match(pattern, topic, path) for pattern in self.ignore)

    def topic_ignored(self, topic: str) -> bool:
        return any(fnmatch.fnmatchcase(topic, p) for p in self.ignore_topics)

    def close(self, topic: str, path: str, a: float, b: float) -> bool:
        atol, rtol = self.atol, self.rtol
        for pattern, (pa, pr) in self.per_field.items():
            if _match(pattern, topic, path):
                atol, rtol = pa, pr
                break
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= atol + rtol * abs(b)


def _match(pattern: str, topic: str, path: str) -> bool:
    if ":" in pattern:
        topic_pattern, field_pattern = pattern.split(":", 1)
        return fnmatch.fnmatchcase(topic, topic_pattern) and fnmatch.fnmatchcase(path, field_pattern)
    return fnmatch.fnmatchcase(path, pattern)


@dataclass(frozen=True)
class Digest:
    """Bytes, held by length and hash (images are not kept in memory)."""

    size: int
    sha256: str

    def __str__(self) -> str:
        return f"<{self.size} bytes sha256 {self.sha256[:12]}>"


@dataclass(frozen=True)
class Divergence:
    topic: str
    index: int  # message index in the channel (0-based); the count for a count mismatch
    log_time_a_ns: int | None
    log_time_b_ns: int | None
    path: str  # dotted field path; "" for the whole message; "#count" for the message count
    a: Any
    b: Any

    def describe(self) -> str:
        if self.path == "#count":
            return f"{self.topic}: {self.a} message(s) in A, {self.b} in B"
        when = f"log time {_seconds(self.log_time_a_ns)} (A) / {_seconds(self.log_time_b_ns)} (B)"
        where = self.path or "(message)"
        return f"{self.topic}[{self.index}] at {when}: {where}: A = {_show(self.a)}, B = {_show(self.b)}"


@dataclass
class ChannelDiff:
    topic: str
    count_a: int
    count_b: int
    compared: int = 0  # messages compared (the common prefix)
    differing: int = 0  # of those, messages with at least one divergent field
    divergences: list[Divergence] = field(default_factory=list)  # the first MAX_LISTED
    ignored: bool = False  # the whole channel was ignored

    @property
    def same(self) -> bool:
        return self.ignored or (self.count_a == self.count_b and self.differing == 0)

    @property
    def first(self) -> Divergence | None:
        return self.divergences[0] if self.divergences else None


@dataclass
class DiffReport:
    a: Path
    b: Path
    channels: list[ChannelDiff]
    damage: list[str] = field(default_factory=list)  # what could not be read, of either log

    @property
    def same(self) -> bool:
        return all(c.same for c in self.channels)

    @property
    def first(self) -> Divergence | None:
        """The earliest divergence by A's log time (a count mismatch only if nothing else differs)."""
        found = [d for c in self.channels for d in c.divergences]
        timed = [d for d in found if d.path != "#count"]
        if timed:
            return min(timed, key=lambda d: (d.log_time_a_ns if d.log_time_a_ns is not None else 2**64, d.topic))
        return found[0] if found else None

    def format(self) -> str:
        lines = [f"A: {self.a}", f"B: {self.b}"]
        lines += [f"damaged: {line}" for line in self.damage]
        first = self.first
        lines.append("same" if self.same else f"first divergence: {first.describe() if first else '?'}")
        width = max([len(c.topic) for c in self.channels] + [7])
        lines.append("")
        lines.append(f"{'channel':<{width}}  {'A':>7}  {'B':>7}  {'compared':>8}  {'differ':>6}  result")
        for c in sorted(self.channels, key=lambda c: c.topic):
            if c.ignored:
                result = "ignored"
            elif c.same:
                result = "same"
            else:
                result = "; ".join(d.describe() for d in c.divergences[:1])
            lines.append(
                f"{c.topic:<{width}}  {c.count_a:>7}  {c.count_b:>7}  {c.compared:>8}  {c.differing:>6}  {result}"
            )
        return "\n".join(lines)


def diff_logs(
    a: str | os.PathLike[str],
    b: str | os.PathLike[str],
    tolerances: Tolerances | None = None,
    *,
    topics: Iterable[str] | None = None,
) -> DiffReport:
    """Compare two logs (files or run directories); see the module docstring. Raises
    LogFormatError/OSError for a file that is not a readable log."""
    tol = tolerances or Tolerances()
    wanted = frozenset(topics) if topics is not None else None
    side_a, damage_a = _load(Path(a), wanted)
    side_b, damage_b = _load(Path(b), wanted)
    channels = []
    for topic in sorted(set(side_a) | set(side_b)):
        ma, mb = side_a.get(topic, []), side_b.get(topic, [])
        diff = ChannelDiff(topic, len(ma), len(mb))
        channels.append(diff)
        if tol.topic_ignored(topic):
            diff.ignored = True
            continue
        for i, ((ta, va), (tb, vb)) in enumerate(zip(ma, mb, strict=False)):
            diff.compared += 1
            found: list[Divergence] = []
            _compare(topic, i, ta, tb, "", va, vb, tol, found)
            if found:
                diff.differing += 1
                diff.divergences.extend(found[: max(0, MAX_LISTED - len(diff.divergences))])
        if len(ma) != len(mb):
            diff.divergences.append(Divergence(topic, min(len(ma), len(mb)), None, None, "#count", len(ma), len(mb)))
    damage = [f"A {line}" for line in damage_a] + [f"B {line}" for line in damage_b]
    return DiffReport(Path(a), Path(b), channels, damage)


def _load(path: Path, topics: frozenset[str] | None) -> tuple[dict[str, list[tuple[int, Any]]], list[str]]:
    """(log time, normalised value) of every message, per channel, in order."""
    reader = read_log(path, topics)
    out: dict[str, list[tuple[int, Any]]] = {}
    for record in reader:
        out.setdefault(record.topic, []).append((record.log_time_ns, normalise(record.value)))
    return out, reader.damage_report()


def normalise(value: Any) -> Any:
    """Plain dicts, lists, numbers, strings and `Digest`s of any record value."""
    if isinstance(value, BaseModel):
        return normalise(value.model_dump())
    if isinstance(value, can.Message):
        fields = can_fields(value)
        fields["data"] = bytes(value.data)
        return normalise(fields)
    if hasattr(value, "DESCRIPTOR") and hasattr(value, "SerializeToString"):  # protobuf
        data = getattr(value, "data", None)
        fields = MessageToDict(value, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)
        if isinstance(data, bytes):
            fields["data"] = data
        return normalise(fields)
    if isinstance(value, Mapping):
        return {str(k): normalise(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [normalise(v) for v in value]
    if isinstance(value, bytes | bytearray | memoryview):
        data = bytes(value)
        return Digest(len(data), hashlib.sha256(data).hexdigest())
    return value


def _compare(
    topic: str, index: int, ta: int, tb: int, path: str, a: Any, b: Any, tol: Tolerances, out: list[Divergence]
) -> None:
    if path and tol.ignored(topic, path):
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            sub = f"{path}.{key}" if path else key
            if key not in a or key not in b:
                if not tol.ignored(topic, sub):
                    out.append(Divergence(topic, index, ta, tb, sub, a.get(key, "<absent>"), b.get(key, "<absent>")))
                continue
            _compare(topic, index, ta, tb, sub, a[key], b[key], tol, out)
        return
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(Divergence(topic, index, ta, tb, f"{path}#len" if path else "#len", len(a), len(b)))
        for k, (x, y) in enumerate(zip(a, b, strict=False)):
            _compare(topic, index, ta, tb, f"{path}.{k}" if path else str(k), x, y, tol, out)
        return
    if _number(a) and _number(b):
        if not tol.close(topic, path, float(a), float(b)):
            out.append(Divergence(topic, index, ta, tb, path, a, b))
        return
    if a != b or type(a) is not type(b):
        out.append(Divergence(topic, index, ta, tb, path, a, b))


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _seconds(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.6f} s"


def _show(value: Any) -> str:
    text = repr(value) if not isinstance(value, Digest) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


__all__ = [
    "DEFAULT_IGNORE",
    "DEFAULT_IGNORE_TOPICS",
    "ChannelDiff",
    "DiffReport",
    "Digest",
    "Divergence",
    "Tolerances",
    "diff_logs",
    "normalise",
]
