"""The highest accepted counter of each operator key, on disk: a restarted daemon still refuses a
signed command captured before the restart (replay protection across restarts).

The file (`engage.counter_file`, by default `operator-counters.json` in the log directory) is
JSON, `{"version": 1, "counters": {"alice": 1766534400123456}}`. It is written before the command
it records is obeyed, atomically: a temporary file in the same directory, fsync, rename over the
old one, fsync of the directory; a crash leaves the old file or the new one, never half of one.
A missing file is a fresh start (a new vehicle, a wiped disk); one that does not read or does not
validate is `CounterFileError`, which the gate turns into a refusal of every remote command
(`counters_unreadable`) until someone repairs or removes it: forgetting the counters silently
would re-open the replay window this file closes.

Execution context: the event loop (the gate's check). A write is a few hundred bytes and two
fsyncs, only for an authentic, fresh command (forged and replayed ones never reach it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError

from bridge.wire.signed import KeyId

Counter = Annotated[StrictInt, Field(ge=1, le=2**63 - 1)]


class CounterFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    version: Literal[1] = 1
    counters: dict[KeyId, Counter]


class CounterFileError(ValueError):
    """The counter file exists but cannot be used (unreadable, not JSON, invalid)."""


class CounterStore:
    """The counter file at `path`."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def load(self) -> dict[str, int]:
        """The persisted counters ({} when there is no file); CounterFileError saying what is wrong."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise CounterFileError(f"{self.path}: {exc.strerror or exc}") from None
        try:
            return dict(CounterFile.model_validate_json(data).counters)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "<root>"
            raise CounterFileError(f"{self.path}: not a counter file ({where}: {first['msg']})") from None

    def save(self, counters: Mapping[str, int]) -> None:
        """Replace the file with `counters`, atomically and durably; OSError when it cannot."""
        text = CounterFile(counters=dict(counters)).model_dump_json()
        directory = self.path.parent
        directory.mkdir(parents=True, exist_ok=True)
        tmp = directory / f".{self.path.name}.tmp"
        with open(tmp, "wb", opener=lambda path, flags: os.open(path, flags, 0o600)) as out:
            out.write(text.encode())
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, self.path)
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
