"""Relabel a dataset's truth-based labels under other candidate settings, without rendering again.

The candidate scores, the candidates' level 1 (`allowed`), the traversable width `w` and the free
distances (`free`) of a shard come from the simulator's truth at each frame's pose and speed
(`dataset.truth_labels`); the frames, the teacher's curvature, steering and speed labels do not
depend on the candidates. So a change of `CandidateSettings` (e.g. the sight the teacher's scores
may use, which sets how fast level 1 drives) needs only those labels again: the world is rebuilt
from the shard's route and seed, the drive from its states, and the new shard written beside the
old ones' directory (seconds an episode instead of the minutes rendering takes). Shards already
written are kept (resumable).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from perception.candidates import CandidateSettings
from perception.train.candidate_scores import FREE_RANGE, truth_labels
from perception.train.dataset import META_FILE
from vehicle.progress import Progress, Report
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import make_world


def relabel_shard(
    data: dict[str, np.ndarray], horizon: float, candidates: CandidateSettings, free_range: float = FREE_RANGE
) -> dict[str, np.ndarray]:
    """The shard's arrays with `w`, `allowed`, `scores` and `free` (within `free_range` m) computed
    again under `candidates`."""
    route, seed = str(data["route"]), int(data["seed"])
    world = make_world(road(route), params_for(route), seed)
    st = data["states"].astype(float)
    return {
        **data,
        **truth_labels(world, data["t"].astype(float), st[:, :3], st[:, 3], horizon, candidates, free_range),
    }


def relabel_dataset(
    src: str | Path,
    dst: str | Path,
    candidates: CandidateSettings,
    report: Report | None = None,
    free_range: float = FREE_RANGE,
) -> dict[str, object]:
    """Write every shard of dataset `src` relabelled under `candidates` into `dst` with its
    meta.json (the source's, its `candidates` replaced, `relabelled_from` added); returns the meta."""
    src_dir, dst_dir = Path(src), Path(dst)
    meta_path = src_dir / META_FILE
    if not meta_path.exists():
        raise FileNotFoundError(f"{src_dir}: no {META_FILE} (not a dataset directory)")
    if src_dir.resolve() == dst_dir.resolve():
        raise ValueError("relabel into another directory: the source's shards are read while the new ones are written")
    meta = json.loads(meta_path.read_text())
    horizon = float(meta.get("settings", {}).get("horizon", 3.0))
    dst_dir.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    shards: list[str] = meta["shards"]
    with Progress("relabel", len(shards), report=report) as progress:
        for k, name in enumerate(shards):
            out = dst_dir / name
            if not out.exists():
                with np.load(src_dir / name) as z:
                    data = {key: z[key] for key in z.files}
                tmp = out.with_suffix(".tmp.npz")
                np.savez_compressed(tmp, **relabel_shard(data, horizon, candidates, free_range))  # type: ignore[arg-type]
                tmp.replace(out)
            progress.advance(line=f"[relabel {k + 1}/{len(shards)}] {name}")
    new_meta = {
        **meta,
        "candidates": asdict(candidates),
        "relabelled_from": str(src_dir),
        "free_range": free_range,
        "relabel_wall_s": time.perf_counter() - wall0,
    }
    (dst_dir / META_FILE).write_text(json.dumps(new_meta, indent=2))
    return new_meta


__all__ = ["relabel_dataset", "relabel_shard"]
