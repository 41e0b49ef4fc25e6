"""The files of a run: its directory, its MCAP parts written straight to the OS, their metadata."""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mcap.writer import Writer as McapWriter

from bridge.record.log_format import (
    CONFIG_METADATA,
    FORMAT_METADATA,
    FORMAT_VERSION,
    MODEL_METADATA,
    VEHICLE_METADATA,
    ChannelSpec,
)
from vehicle.params import VehicleParams


def software_version() -> str:
    """The installed lvd-nmpc version, or "unknown"."""
    try:
        return importlib.metadata.version("lvd-nmpc")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class FileSink:
    """An append-only file without a user-space buffer: each write reaches the OS at once."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.bytes = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.bytes += total
        return total

    def tell(self) -> int:
        return self.bytes

    def flush(self) -> None:
        pass  # nothing is buffered here

    def sync(self) -> None:
        """The bytes written so far onto the disk (fdatasync): they survive a power loss."""
        if self._fd >= 0:
            os.fdatasync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class LogFile:
    """One open MCAP file."""

    def __init__(self, path: Path, writer: McapWriter, sink: FileSink) -> None:
        self.path = path
        self.writer = writer
        self.sink = sink
        self.channel_ids: dict[str, int] = {}
        self.schema_ids: dict[tuple[str, str, bytes], int] = {}
        self.opened = time.monotonic()
        self.unflushed_since: float | None = None  # monotonic time of the oldest unwritten message
        self.synced = self.opened  # monotonic time of the last fdatasync
        self.synced_bytes = 0  # the file's size then

    def register(self, spec: ChannelSpec) -> int:
        key = (spec.schema_name, spec.schema_encoding, spec.schema_data)
        schema_id = self.schema_ids.get(key)
        if schema_id is None:
            schema_id = self.writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
            self.schema_ids[key] = schema_id
        channel_id = self.writer.register_channel(spec.topic, spec.message_encoding, schema_id)
        self.channel_ids[spec.topic] = channel_id
        return channel_id


def build_metadata(
    run_name: str,
    started: dt.datetime,
    config: Mapping[str, Any] | None,
    vehicle: VehicleParams | None,
    weights_hash: str | None,
) -> dict[str, dict[str, str]]:
    """The metadata records every part of a run repeats (its format version, config, vehicle, weights)."""
    metadata = {
        FORMAT_METADATA: {
            "format_version": str(FORMAT_VERSION),
            "software_version": software_version(),
            "run_name": run_name,
            "run_started": started.isoformat(),
        },
        CONFIG_METADATA: {"json": json.dumps(dict(config or {}), sort_keys=True, default=str)},
    }
    if vehicle is not None:
        metadata[VEHICLE_METADATA] = {
            k: v if isinstance(v, str) else json.dumps(v) for k, v in vehicle.model_dump().items()
        }
    if weights_hash is not None:
        metadata[MODEL_METADATA] = {"weights_hash": weights_hash}
    return metadata


def untyped_mcap(writer: McapWriter) -> Any:
    """The MCAP writer, untyped: its flush() and finish() carry no annotations."""
    return writer


def make_run_dir(log_dir: Path, started: dt.datetime, run_name: str) -> Path:
    stem = f"{started:%Y%m%d-%H%M%S}-{run_name}"
    log_dir.mkdir(parents=True, exist_ok=True)
    for attempt in range(100):
        path = log_dir / (stem if attempt == 0 else f"{stem}-{attempt}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"cannot create a run directory {stem} in {log_dir}")
