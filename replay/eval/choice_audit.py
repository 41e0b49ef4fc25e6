"""Why LVD-NMPC crashed: the candidate it drove at each camera frame against the simulator's truth.

LVD-NMPC drives one of its route-relative candidates (`perception.candidates`), the one its network
scores best, kept with hysteresis (`control.policies.candidate_choice`). The audit (`lvd eval
--choice-audit`) builds, at every camera frame, the candidates exactly as the training labels do
(`perception.train.candidate_scores.truth_labels`: from the car's pose and speed, the allowed speed,
and only the obstacles within the candidates' sight) and asks the truth which of them hit an
obstacle or leave the road within their horizon. Each frame is one of:

- `clear`: the candidate driven is clear;
- `ranked`: it hits, some candidate is clear, and the network ranked a hitting one first (its
  ranking is what failed);
- `kept`: it hits, the network ranked a clear one first, and the chooser kept the one driven (the
  hysteresis failed);
- `late`: every candidate hits (too late to avoid it, or the way is blocked and only a stop is left,
  which the teacher also counts as a hit when it cannot halt short).

A trial's summary counts the classes over the whole drive and over the last `WINDOW_S` before it
ended, and gives the lead time of a crash: how long before it the driven candidate had been hitting
while a clear one existed (the frames `ranked` or `kept` in one run up to the first `late` one), and
the network's score gap then (its best score less its best clear candidate's: small, a near tie).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.policies.interface import DrivingPolicy, PerceptionOutput, VehicleState
from perception.candidates import CandidateSettings, sight_of
from perception.train.candidate_scores import CandidateScorer, frame_candidates, route_waypoints
from vehicle.sim.trial_record import CRASH_OUTCOMES, TrialRecord
from vehicle.sim.world import World, default_cause

WINDOW_S = 4.0  # s before the end of a trial: what the crash summary counts
CLASSES = ("clear", "ranked", "kept", "late")


@dataclass
class _Frame:
    t: float  # s, simulated
    kind: str  # one of CLASSES
    gap: float  # score units: the network's best less its best clear candidate's (nan: none clear)


@dataclass
class ChoiceAudit:
    """An `on_frame` hook of a fast trial (`replay.eval.fast_trial`) of a candidate-driving policy."""

    world: World
    settings: CandidateSettings
    frames: list[_Frame] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._scorer = CandidateScorer(self.world, sight_of(self.settings, self.world.params))
        self._route_xy = route_waypoints(self.world.road, self.world.params)

    def hits(self, t: float, state: VehicleState) -> NDArray[np.bool_]:
        """[K] whether each candidate built at this state hits or leaves the road (the truth)."""
        p, cfg = self.world.params, self.settings
        pose = (state.x, state.y, state.heading)
        cand, _ = frame_candidates(self.world.road, self._route_xy, pose, state.speed, p, cfg)
        return self._scorer.hits(cand, t, cfg.dt, cfg.brake_fraction * p.max_decel)

    def __call__(self, policy: DrivingPolicy, t: float, state: VehicleState, out: PerceptionOutput) -> None:
        if out.scores is None or not out.fresh:
            return
        net = np.asarray(out.scores, dtype=float)
        hit = self.hits(t, state)
        top = int(np.argmax(net))
        chosen = getattr(policy, "chosen", None)
        driven = top if chosen is None else int(chosen)
        clear = ~hit
        gap = float(net[top] - np.max(net[clear])) if clear.any() else math.nan
        if not clear.any():
            kind = "late"
        elif clear[driven]:
            kind = "clear"
        elif hit[top]:
            kind = "ranked"
        else:
            kind = "kept"
        self.frames.append(_Frame(t, kind, gap))

    def summary(self, end_t: float, crashed: bool) -> dict[str, Any]:
        """Plain numbers for the trial record (`extra["choice_audit"]`)."""
        window = [f for f in self.frames if f.t >= end_t - WINDOW_S]
        out: dict[str, Any] = {
            "frames": len(self.frames),
            "counts": {k: sum(f.kind == k for f in self.frames) for k in CLASSES},
            "window": {k: sum(f.kind == k for f in window) for k in CLASSES},
            "lead_s": None,
            "gap": None,
        }
        if crashed:
            # the run of avoidable frames that ends where avoiding became impossible (or at the end)
            frames = list(self.frames)
            while frames and frames[-1].kind == "late":
                frames.pop()
            run: list[_Frame] = []
            for f in reversed(frames):
                if f.kind not in ("ranked", "kept"):
                    break
                run.append(f)
            if run:
                out["lead_s"] = round(end_t - run[-1].t, 2)
                out["gap"] = round(float(np.median([f.gap for f in run])), 3)
        return out


def audit_rows(records: Sequence[TrialRecord]) -> list[str]:
    """The report's section body: a table per method over its audited trials, then one line per crash."""
    audited = [r for r in records if isinstance(r.extra.get("choice_audit"), dict)]
    if not audited:
        return []
    lines = [
        "Each camera frame of LVD-NMPC's trials, its candidates built as the training labels build them and",
        "judged on the simulator's truth within the candidates' sight (`replay/eval/choice_audit.py`): the",
        "candidate driven was clear; it hit while a clear one existed and the network ranked a hitting one",
        "first (ranked) or ranked a clear one first and the hysteresis kept the hitting one (kept); or every",
        f"candidate hit (late). Crashes: the frames of the last {WINDOW_S:.0f} s, and the lead time of the run of",
        "avoidable frames before it became unavoidable, with the network's median score gap over that run.",
        "",
        "| Method | trials | frames | clear | ranked | kept | late | crashes | avoidable | lead p50 [s] | gap p50 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    crash_lines: list[str] = []
    for method in sorted({r.method for r in audited}):
        recs = [r for r in audited if r.method == method]
        counts = {k: sum(r.extra["choice_audit"]["counts"][k] for r in recs) for k in CLASSES}
        frames = max(1, sum(counts.values()))
        crashes = [r for r in recs if r.outcome in CRASH_OUTCOMES]
        leads = [r.extra["choice_audit"]["lead_s"] for r in crashes if r.extra["choice_audit"]["lead_s"] is not None]
        gaps = [r.extra["choice_audit"]["gap"] for r in crashes if r.extra["choice_audit"]["gap"] is not None]
        share = " | ".join(f"{100.0 * counts[k] / frames:.1f} %" for k in CLASSES)
        lead_p50 = f"{np.median(leads):.2f}" if leads else "-"
        gap_p50 = f"{np.median(gaps):.3f}" if gaps else "-"
        lines.append(
            f"| {method} | {len(recs)} | {frames} | {share} | {len(crashes)} | {len(leads)} | {lead_p50} | {gap_p50} |"
        )
        for r in crashes:
            a = r.extra["choice_audit"]
            win = ", ".join(f"{k} {a['window'][k]}" for k in CLASSES)
            lead = a["lead_s"]
            lead_text = "no avoidable run" if lead is None else f"avoidable for {lead:.2f} s (gap {a['gap']})"
            cause = (r.cause or default_cause(r.outcome)).value
            crash_lines.append(f"- {method} on {r.route} seed {r.seed} ({cause}): {win}; {lead_text}")
    return [*lines, "", *crash_lines]


__all__ = ["CLASSES", "WINDOW_S", "ChoiceAudit", "audit_rows"]
