"""A log-writing child process for the crash tests: `python -m tests.replay.log.crash_writer DIR MODE`.

MODE `continuous`: writes the deterministic stream of `samples.stream_item` for ever, about one
item per millisecond, printing each item's index after it was submitted.
MODE `idle N`: writes N items, waits until the writer thread has written them all (nothing
queued, only the chunk in memory unwritten), prints `idle`, then sleeps.
Either way the parent kills it with SIGKILL. The first line printed is the part file's path.
"""

from __future__ import annotations

import itertools
import sys
import time

from bridge.record.log_writer import LogWriter
from tests.samples import stream_item

CHUNK_SIZE = 16 * 1024
LOG_TIME_BASE_NS = 1_760_000_000_000_000_000
RECORDS_PER_KIND = {"camera": 3, "odometry": 3, "status": 1, "can": 2}  # camera: meta, image, calibration


def log_time(j: int) -> int:
    return LOG_TIME_BASE_NS + j * 1000


def write_item(writer: LogWriter, j: int) -> str:
    kind, message = stream_item(j)
    ok = writer.write_can(message, log_time(j)) if kind == "can" else writer.write(message, log_time(j))
    if not ok:
        raise SystemExit(f"item {j} dropped")
    return kind


def main() -> None:
    log_dir, mode = sys.argv[1], sys.argv[2]
    writer = LogWriter(
        log_dir, "crash", chunk_size=CHUNK_SIZE, chunk_interval_s=None, queue_items=1_000_000, queue_bytes=1 << 30
    )
    print(writer.parts[0], flush=True)
    if mode == "continuous":
        for j in itertools.count():
            write_item(writer, j)
            print(j, flush=True)
            time.sleep(0.001)
    n = int(sys.argv[3])
    records = sum(RECORDS_PER_KIND[write_item(writer, j)] for j in range(n))
    deadline = time.monotonic() + 20
    while writer.stats.total_written < records and time.monotonic() < deadline:
        time.sleep(0.005)
    print("idle" if writer.stats.total_written == records else "stuck", flush=True)
    time.sleep(60)


if __name__ == "__main__":
    main()
