"""Loop task `daemon:retention`: the log directory kept to `log.retain_bytes`, off the loop."""

from __future__ import annotations

import asyncio
from pathlib import Path

from bridge.daemon.core import Core
from bridge.record.retention import prune_runs


async def run_retention(core: Core, run_dir: Path) -> None:
    """At start and every `log.retention_check_s`: the oldest runs deleted (in a worker thread:
    listing and deleting a directory of runs takes a while) until the runs fit; each deletion is
    an event, and a running run alone over the limit a warning once."""
    cfg = core.settings.log
    limit = cfg.retain_bytes
    if limit is None:
        return
    warned = False
    while True:
        result = await asyncio.to_thread(prune_runs, cfg.directory, limit, run_dir)
        for path in result.deleted:
            core.counters["log.retention_deleted"] += 1
            core.event("info", "log", f"retention: deleted {path.name} (runs {result.total_bytes} B > {limit} B)")
        if result.over_limit and not warned:
            warned = True
            core.event("warning", "log", f"retention: the running log alone exceeds log.retain_bytes ({limit} B)")
        await asyncio.sleep(cfg.retention_check_s)
