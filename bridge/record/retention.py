"""Total-size retention of a log directory: the oldest runs go first, the running one never.

A vehicle logs for days: at ~30 MB a minute with the camera a 256 GB disk fills in a week, and a
full disk stops the car (a failed writer is a fault, `log.required`). `prune_runs` deletes whole
run directories, oldest first by their start stamp (the name `make_run_dir` gives them), until the
directory's runs add up to at most `max_bytes`. Only directories that look like runs (the
`YYYYmmdd-HHMMSS-` prefix and at least one `.mcap` inside) are touched, and never `keep` (the run
being written): what is not ours is left alone and counted, not deleted.
"""

from __future__ import annotations

import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

_RUN_DIR = re.compile(r"^\d{8}-\d{6}-")


@dataclass
class PruneResult:
    """What one pass found and did (bytes, run directories)."""

    total_bytes: int = 0  # the runs' total before the pass
    kept_bytes: int = 0  # after it
    deleted: list[Path] = field(default_factory=list)
    over_limit: bool = False  # still above max_bytes: the running run alone is larger


def _size(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file() and not p.is_symlink():
                total += p.stat().st_size
        except OSError:  # vanished while listing
            continue
    return total


def run_dirs(log_dir: Path) -> list[Path]:
    """The run directories in `log_dir`, oldest first (their names start with the start time)."""
    if not log_dir.is_dir():
        return []
    runs = [
        p
        for p in log_dir.iterdir()
        if p.is_dir() and not p.is_symlink() and _RUN_DIR.match(p.name) and any(p.glob("*.mcap"))
    ]
    return sorted(runs, key=lambda p: p.name)


def prune_runs(log_dir: Path, max_bytes: int, keep: Path | None = None) -> PruneResult:
    """Delete the oldest runs in `log_dir` until the runs total at most `max_bytes` (never `keep`)."""
    if max_bytes < 0:
        raise ValueError(f"max_bytes must not be negative, got {max_bytes}")
    runs = run_dirs(log_dir)
    sizes = {run: _size(run) for run in runs}
    result = PruneResult(total_bytes=sum(sizes.values()))
    total = result.total_bytes
    keep_resolved = keep.resolve() if keep is not None else None
    for run in runs:
        if total <= max_bytes:
            break
        if keep_resolved is not None and run.resolve() == keep_resolved:
            continue
        try:
            shutil.rmtree(run)
        except OSError as exc:
            log.warning("log retention: cannot delete %s: %s", run, exc)
            continue
        total -= sizes[run]
        result.deleted.append(run)
    result.kept_bytes = total
    result.over_limit = total > max_bytes
    return result
