"""`/scene/candidates` (`foxglove.SceneUpdate`, frame `map`): LVD-NMPC's route-relative candidate
trajectories, as the policy builds them (`perception.candidates.build_candidates`), drawn on the
log writer's thread from what a control step hands over (`ControlOutput.candidate`: the index
driven, the pose, the start speed and the allowed speed, on `/mpc/solver`) and the frame's learned
scores (`/perception`). The control step builds only the candidate it drives; the other K - 1 are
built here, at most every `CANDIDATES_PERIOD_S` of log time, so the control path does no more.

Entities: `plan/candidates`, every candidate as a thin, faint line coloured by its score relative
to the frame's others (red lowest, yellow, green highest; grey without scores), and
`plan/candidates/chosen`, the driven one, thick and opaque. Metadata: the chosen index, its
target offset and speed level, and every score (JSON)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, Final

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.timestamp_pb2 import Timestamp

from bridge.record.log_format import MAP_FRAME
from perception.candidates import CandidateSettings, build_candidates
from vehicle.params import VehicleParams

RGBA = tuple[float, float, float, float]

CANDIDATES_PERIOD_S: Final = 0.2  # s of log time between candidate scenes (5 Hz; 36 lines each)
POINT_STRIDE: Final = 2  # every other point of a candidate (0.2 s apart on the MPC's grid), and the last
FAINT_ALPHA: Final = 0.35
CHOSEN_COLOUR: Final = (1.0, 0.2, 0.9, 1.0)  # magenta: apart from the plan's green and blue
UNSCORED_COLOUR: Final = (0.7, 0.7, 0.7, FAINT_ALPHA)


def score_colour(relative: float) -> RGBA:
    """Red (0, the frame's lowest score) through yellow to green (1, its highest), faint."""
    r = min(1.0, max(0.0, relative))
    return (min(1.0, 2.0 * (1.0 - r)), min(1.0, 2.0 * r), 0.1, FAINT_ALPHA)


def relative_scores(scores: Sequence[float] | None, count: int) -> list[float] | None:
    """Scores mapped to [0, 1] over their range (0.5 each when they are all equal); None without
    `count` finite scores."""
    if scores is None or len(scores) != count or not all(math.isfinite(q) for q in scores):
        return None
    lo, hi = min(scores), max(scores)
    return [0.5] * count if hi - lo <= 0.0 else [(q - lo) / (hi - lo) for q in scores]


def _line(entity: SceneEntity, xy: np.ndarray[Any, Any], rgba: RGBA, width: float) -> None:
    line = entity.lines.add(type=LinePrimitive.LINE_STRIP, thickness=width)
    line.pose.orientation.w = 1.0
    line.color.CopyFrom(Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))
    for x, y in xy.tolist():
        point = line.points.add()
        point.x, point.y = x, y


def logged_candidates(policy: object) -> CandidateSettings | None:
    """The candidate settings of a policy that drives candidates (LVD-NMPC's `candidates`), else None."""
    settings = getattr(policy, "candidates", None)
    return settings if isinstance(settings, CandidateSettings) else None


def candidates_scene(
    route_xy: np.ndarray[Any, Any],
    drive: Mapping[str, Any],
    scores: Sequence[float] | None,
    params: VehicleParams,
    settings: CandidateSettings,
    stamp_ns: int,
    line_width: float,
) -> SceneUpdate:
    """Every candidate from the pose, speeds and index in `drive` (an `lvd.MpcStats` record's
    `candidate`), coloured by `scores`; ValueError for inputs `build_candidates` refuses."""
    pose = (float(drive["x"]), float(drive["y"]), float(drive["heading"]))
    cands = build_candidates(route_xy, pose, float(drive["speed"]), float(drive["allowed"]), params, settings)
    k = int(drive["index"])
    if not 0 <= k < len(cands):
        raise ValueError(f"candidate {k} of {len(cands)}")
    n = cands.path.shape[1]
    keep = sorted({*range(0, n, POINT_STRIDE), n - 1})
    relative = relative_scores(scores, len(cands))
    update = SceneUpdate()
    stamp = Timestamp(seconds=stamp_ns // 1_000_000_000, nanos=stamp_ns % 1_000_000_000)
    every: SceneEntity = update.entities.add(id="plan/candidates", frame_id=MAP_FRAME)
    every.timestamp.CopyFrom(stamp)
    for i in range(len(cands)):
        colour = UNSCORED_COLOUR if relative is None else score_colour(relative[i])
        _line(every, cands.path[i, keep, :2], colour, 0.35 * line_width)
    chosen: SceneEntity = update.entities.add(id="plan/candidates/chosen", frame_id=MAP_FRAME)
    chosen.timestamp.CopyFrom(stamp)
    chosen.metadata.add(key="index", value=str(k))
    chosen.metadata.add(key="offset_m", value=f"{cands.offset[k]:g}")
    chosen.metadata.add(key="level", value=f"{cands.level[k]:g}")
    if scores is not None:
        chosen.metadata.add(key="scores", value=json.dumps([round(float(q), 4) for q in scores]))
    _line(chosen, cands.path[k, :, :2], CHOSEN_COLOUR, line_width)
    return update


__all__ = ["CANDIDATES_PERIOD_S", "candidates_scene", "logged_candidates", "relative_scores", "score_colour"]
