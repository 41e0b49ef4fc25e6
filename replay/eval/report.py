"""The evaluation report: `DIR/report.md`, `DIR/report.json` and the PNG figures.

`report.json` holds, per method, `crash_pct, goal_pct, avg_speed, e_xy, e_xy_std, e_c, e_c_std,
step_ms_p50, step_ms_p99` (`vehicle.sim.metrics.summarize`; NaN is written as null) and then the
trial count, the crash / goal counts with their Wilson 95 % intervals `crash_ci`, `goal_ci` ([lo,
hi] in %) and e_xy / e_c on the worlds every method completed (`replay.eval.tables.EXTRA_KEYS`);
the per-route breakdown, the per-cause counts, every trial (world seed, route, outcome, cause, the
obstacle hit, distance, time, speed, its e_xy and e_c), the paper's GridSim row (Table I,
experiment I) for comparison, the obstacle detector's measured performance, the exact command and
the wall time. The markdown quotes the metric definitions (`replay.eval.tables.FORMULAS`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from replay.eval.audit import Audit, format_audit
from replay.eval.candidate_figure import CandidateCapture, plot_candidates
from replay.eval.choice_audit import audit_rows
from replay.eval.closed_loop import run_trial
from replay.eval.figures import route_figures as _route_figures
from replay.eval.plots import (
    MODEL_OBSTACLE_S,
    model_car_world,
    plot_model_car_drive,
    plot_summary_bars,
)
from replay.eval.tables import (
    FORMULAS,
    PAPER_GRIDSIM,
    SUMMARY_KEYS,
    by_method,
    cause_counts,
    cause_table,
    hit_lines,
    json_number,
    method_summaries,
    outcome_counts,
    route_summaries,
    route_table,
    summary_dict,
    table_i,
    trial_row,
)
from replay.eval.trial_setup import EVAL_ROUTES, make_policy
from vehicle.params import VehicleParams
from vehicle.sim.trial_record import TrialRecord
from vehicle.sim.world import SeedSet, seed_split

VALIDATION_NOTE = [
    "Validation worlds: training seeds that no training set draws from (`vehicle.sim.world`, "
    "VALIDATION_SEED_START), for choosing among variants and checkpoints without looking at the "
    "evaluation worlds; Table I is measured on those (`lvd eval` without `--validation`).",
    "",
]

PolicyMaker = Callable[[str, VehicleParams], Any]


@dataclass
class RunInfo:
    """How the evaluation was run (quoted in the report)."""

    command: str
    wall_s: float
    seed: int
    trials: int
    fast: bool
    policies: list[str]
    routes: list[str]
    workers: int = 1
    detector_check: bool = True  # LVD-NMPC with its detector check (`models.lvd_detector_check`)


@dataclass
class Figures:
    paths: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# --- the obstacle detector's measured performance ------------------------------------------------


def detector_performance(routes: Sequence[str], worlds: int, frames: int) -> dict[str, Any]:
    """`perception.train.detector_eval` on evaluation worlds of `routes` (the DWA-NMPC's perception)."""
    from perception.obstacle_detector import ObstacleDetector
    from perception.train.detector_eval import EvalConfig, evaluate, format_report

    config = EvalConfig(routes=tuple(routes), worlds_per_route=worlds, frames_per_world=frames)
    rep = evaluate(config, {"adaptive": ObstacleDetector})["adaptive"]
    return {
        "routes": list(routes),
        "worlds_per_route": worlds,
        "frames_per_world": frames,
        "frames": rep.frames,
        "recall": json_number(rep.recall),
        "fp_per_frame": json_number(rep.fp_per_frame),
        "pos_err_m_p50": json_number(rep.error(50)),
        "pos_err_m_p90": json_number(rep.error(90)),
        "max_reliable_range_m": json_number(rep.max_reliable_range),
        "detect_ms_p50": json_number(rep.ms(50)),
        "detect_ms_p99": json_number(rep.ms(99)),
        "bins": [
            {"lo_m": b.lo, "hi_m": json_number(b.hi), "obstacles": b.truths, "recall": json_number(b.recall)}
            for b in rep.bins
        ],
        "table": format_report([rep]),
    }


# --- figures ---------------------------------------------------------------------------------------


def route_figures(records: Sequence[TrialRecord], out_dir: Path) -> Figures:
    """Per route, the first seed's world: the lateral offset and speed of every method and the expert."""
    return Figures(_route_figures(records, out_dir))


def model_car_figures(
    out_dir: Path,
    policies: Sequence[str],
    make: PolicyMaker | None = None,
    *,
    candidate_range: float = 2.0,
    max_time: float | None = None,
) -> tuple[Figures, list[TrialRecord]]:
    """The 10 m model-car drive (obstacle at 5 m) of every policy that can be built, and LVD-NMPC's
    route-relative candidates in the first frame with the obstacle at most `candidate_range` m
    ahead (`replay.eval.candidate_figure`)."""
    from control.policies.factory import PolicyError
    from replay.eval.trial_setup import expert_reference

    build = make or (lambda name, params: make_policy(name, params))
    world = model_car_world()
    figs = Figures()
    records: list[TrialRecord] = []
    capture = CandidateCapture(world, MODEL_OBSTACLE_S, candidate_range)
    for name in policies:
        try:
            policy = build(name, world.params)
        except (PolicyError, OSError) as exc:
            figs.notes.append(f"model-car drive: {name} left out ({exc})")
            continue
        records.append(
            run_trial(
                name,
                world.road.name,
                world.seed,
                world=world,
                policy=policy,
                reference=False,
                on_frame=capture,
                max_time=max_time,
            )
        )
    reference = expert_reference(world)
    figs.paths.append(plot_model_car_drive(world, records, reference, out_dir / "model-car-10m.png"))
    snap = capture.best
    if snap is not None:
        figs.paths.append(plot_candidates(world, snap, out_dir / "candidates.png"))
        if capture.snapshot is None:
            figs.notes.append(
                f"candidate paths: LVD-NMPC came no nearer than {snap.ahead:.1f} m to the obstacle "
                f"(not within {candidate_range:g} m): the figure shows that frame"
            )
    else:
        figs.notes.append(
            "candidate paths: no LVD-NMPC frame with scored route candidates "
            "(lvd-nmpc not run, or weights without route candidates?)"
        )
    return figs, records


# --- writing -----------------------------------------------------------------------------------------


def report_data(
    records: Sequence[TrialRecord],
    run: RunInfo,
    detector: Mapping[str, Any] | None,
    figures: Figures,
    audit: Audit | None = None,
) -> dict[str, Any]:
    summaries = method_summaries(records)
    per_route = route_summaries(records)
    return {
        "command": run.command,
        "wall_s": run.wall_s,
        "mode": "fast" if run.fast else "transport",
        "seed": run.seed,
        "seed_set": seed_split(run.seed).value,
        "trials_per_route": run.trials,
        "workers": run.workers,
        "detector_check": run.detector_check,
        "policies": run.policies,
        "routes": run.routes,
        "evaluation_set": list(EVAL_ROUTES),
        "methods": {name: summary_dict(s) for name, s in summaries.items()},
        "outcomes": outcome_counts(records),
        "causes": cause_counts(records),
        "per_route": {r: {m: summary_dict(s) for m, s in ms.items()} for r, ms in per_route.items()},
        "paper_gridsim": PAPER_GRIDSIM,
        "detector": {k: v for k, v in (detector or {}).items() if k != "table"} or None,
        "audit": None if audit is None else audit.to_json(),
        "choice_audit": [
            {"method": r.method, "route": r.route, "seed": r.seed, **r.extra["choice_audit"]}
            for r in records
            if isinstance(r.extra.get("choice_audit"), dict)
        ]
        or None,
        "trials": [trial_row(r) for r in records],
        "figures": [p.name for p in figures.paths],
    }


def _f(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def render_markdown(
    records: Sequence[TrialRecord],
    run: RunInfo,
    detector: Mapping[str, Any] | None,
    figures: Figures,
    audit: Audit | None = None,
) -> str:
    summaries = method_summaries(records)
    mode = "fast (the pipeline code in simulated time, no transport)" if run.fast else "transport (real time)"
    per_method = {name: len(recs) for name, recs in by_method(records).items()}
    validation = seed_split(run.seed) is SeedSet.VALIDATION
    lines = [
        "# lvd eval: validation worlds (not Table I)"
        if validation
        else "# lvd eval: Table I, experiment I, in our simulator",
        "",
        f"Command: `{run.command}`",
        "",
        *(VALIDATION_NOTE if validation else []),
        f"Wall time {run.wall_s:.1f} s; mode {mode}; {run.trials} trial(s) per route from "
        f"{'validation' if validation else 'evaluation'} seed "
        f"{run.seed:,} (trial i: seed {run.seed:,} + i, the same worlds for every method); "
        f"{run.workers} worker(s); routes: {', '.join(run.routes)}; trials per method: "
        + ", ".join(f"{m} {n}" for m, n in per_method.items())
        + "."
        + (
            f" LVD-NMPC {'with' if run.detector_check else 'without'} its detector check (`models.lvd_detector_check`)."
            if "lvd-nmpc" in per_method
            else ""
        ),
        "",
        "## Results (the paper's GridSim row in brackets)",
        "",
        *table_i(summaries),
        "",
        "Rates with their Wilson 95 % interval in square brackets; n: the trials the figure is over",
        "(avg. speed: those that reached the goal; e_xy common: the worlds every method completed).",
        "GridSim drives occupancy grids, we drive camera images: the bracketed figures are the paper's,",
        "for orientation, not a like-for-like comparison; processing times are from this machine's CPU.",
        "",
        "## Metrics",
        "",
        FORMULAS.rstrip(),
        "",
        "## Per route",
        "",
        *route_table(route_summaries(records)),
        "",
        "## Per cause (how the trials ended)",
        "",
        *cause_table(records),
        "",
    ]
    hits = hit_lines(records)
    if hits:
        lines += ["Obstacles hit:", "", *hits, ""]
    if audit is not None:
        lines += ["## Scenario audit (the evaluation worlds and the reference drivers)", "", format_audit(audit)]
    choices = audit_rows(records)
    if choices:
        lines += ["## Why LVD-NMPC crashed: its candidates against the truth (`--choice-audit`)", "", *choices, ""]
    lines += ["## DWA-NMPC's obstacle detector (measured)", ""]
    if detector:
        lines += [
            f"`perception/train/detector_eval.py` on {detector['frames']} rendered frames of evaluation worlds "
            f"({detector['worlds_per_route']} per route, {detector['frames_per_world']} frames each; routes "
            f"{', '.join(detector['routes'])}): recall {_f(detector['recall'], 3)}, false positives per frame "
            f"{_f(detector['fp_per_frame'], 3)}, position error p50 {_f(detector['pos_err_m_p50'])} m / p90 "
            f"{_f(detector['pos_err_m_p90'])} m, max reliable range {_f(detector['max_reliable_range_m'], 0)} m, "
            f"{_f(detector['detect_ms_p50'])} ms p50 / {_f(detector['detect_ms_p99'])} ms p99 per frame.",
            "",
            "```",
            str(detector.get("table", "")),
            "```",
            "",
        ]
    else:
        lines += ["Not measured in this run (`--detector-frames 0`); see `python bench/detector.py`.", ""]
    lines += ["## Figures", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures.paths]
    lines += [f"- {note}" for note in figures.notes]
    notes = [(r, n) for r in records for n in r.extra.get("notes", [])]
    if notes:
        lines += ["", "## Trial notes", ""]
        lines += [f"- {r.method} on {r.route} seed {r.seed}: {n}" for r, n in notes]
    return "\n".join(lines) + "\n"


def write_report(
    out_dir: Path,
    records: Sequence[TrialRecord],
    run: RunInfo,
    *,
    detector: Mapping[str, Any] | None = None,
    figures: Figures | None = None,
    plots: bool = True,
    audit: Audit | None = None,
) -> tuple[Path, Path]:
    """Write report.md, report.json and the per-route trajectory plots; (md, json) paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = Figures(list(figures.paths), list(figures.notes)) if figures else Figures()
    if plots and records:
        route_figs = route_figures(records, out_dir)
        figs.paths = route_figs.paths + figs.paths
        summaries = {m: summary_dict(s) for m, s in method_summaries(records).items()}
        clean = {m: {k: (math.nan if s[k] is None else s[k]) for k in SUMMARY_KEYS} for m, s in summaries.items()}
        figs.paths.append(plot_summary_bars(clean, out_dir / "summary.png"))
    md = out_dir / "report.md"
    js = out_dir / "report.json"
    md.write_text(render_markdown(records, run, detector, figs, audit), encoding="utf-8")
    js.write_text(json.dumps(report_data(records, run, detector, figs, audit), indent=2, allow_nan=False) + "\n")
    return md, js


__all__ = [
    "PAPER_GRIDSIM",
    "SUMMARY_KEYS",
    "Figures",
    "RunInfo",
    "detector_performance",
    "method_summaries",
    "model_car_figures",
    "render_markdown",
    "report_data",
    "route_figures",
    "route_summaries",
    "summary_dict",
    "trial_row",
    "write_report",
]
