"""The evaluation report (markdown, JSON, figures) and `lvd eval` on the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest

from control.policies.interface import DrivingPolicy
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import build_candidates
from replay.eval.candidate_figure import CHOSEN_COLOUR, CandidateCapture, candidates_figure
from replay.eval.cli import main
from replay.eval.closed_loop import run_trial
from replay.eval.methods import default_methods
from replay.eval.plots import MODEL_OBSTACLE_S, model_car_world
from replay.eval.report import PAPER_GRIDSIM, SUMMARY_KEYS, RunInfo, model_car_figures, write_report
from replay.eval.tables import EXTRA_KEYS
from replay.eval.trial_setup import make_policy
from tests.bridge.daemon.harness import random_lvd_policy
from vehicle.params import VehicleParams
from vehicle.sim.expert import run_episode
from vehicle.sim.trial_record import Trajectory, TrialRecord
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, Cause, Collision, Outcome

SEED = EVAL_SEED_START


def _straight(method: str, outcome: Outcome, offset: float, seed: int) -> TrialRecord:
    """A hand-made drive along y = offset at 10 m/s on the `straight` route, the expert on y = 0."""
    t = np.arange(0.0, 5.0, 0.02)
    x = 10.0 * t
    ref = Trajectory(t, x, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 10.0))
    return TrialRecord(
        method=method,
        route="straight",
        seed=seed,
        outcome=outcome,
        t=t,
        x=x,
        y=np.full_like(t, offset),
        heading=np.zeros_like(t),
        speed=np.full_like(t, 10.0),
        steer=np.zeros_like(t),
        c_pred=np.zeros_like(t),
        step_ms=np.full_like(t, 4.0),
        reference=ref,
        extra={"distance": 50.0, "route_length": 300.0, "duration": 5.0, "notes": []},
    )


def test_report_json_has_the_table_fields_and_markdown_quotes_the_paper(tmp_path: Path) -> None:
    crash = _straight("dwa-nmpc", Outcome.COLLISION, 0.5, SEED + 1)
    crash.cause, crash.hit = Cause.COLLISION_BLOCKING, Collision("blocking", 2, 51.0, 0.0, 51.0, 4.9)
    records = [
        _straight("dwa-nmpc", Outcome.GOAL, 0.5, SEED),
        crash,
        _straight("pilotnet", Outcome.OFF_ROAD, 1.0, SEED),
        _straight("pilotnet", Outcome.TIMEOUT, 1.0, SEED + 1),
    ]
    records[3].cause = Cause.STALL
    run = RunInfo("lvd eval --fast", 12.5, SEED, 2, True, ["dwa-nmpc", "pilotnet"], ["straight"])
    md, js = write_report(tmp_path, records, run)
    data = json.loads(js.read_text())
    assert set(data["methods"]) == {"dwa-nmpc", "pilotnet"}
    for summary in data["methods"].values():
        assert tuple(summary) == SUMMARY_KEYS + EXTRA_KEYS
    dwa, pilot = data["methods"]["dwa-nmpc"], data["methods"]["pilotnet"]
    assert (dwa["crash_pct"], dwa["goal_pct"], dwa["trials"]) == (50.0, 50.0, 2)
    assert dwa["crash_ci"] == pytest.approx([9.45, 90.55], abs=0.01)  # Wilson, 1 of 2
    assert (pilot["crash_pct"], pilot["goal_pct"]) == (50.0, 0.0)  # off-road + stall
    assert dwa["e_xy"] == pytest.approx(0.5) and pilot["e_xy"] == pytest.approx(1.0)  # the cross-track offset
    assert dwa["common_trials"] == 0 and dwa["e_xy_common"] is None  # pilotnet completed no world
    assert dwa["avg_speed"] == pytest.approx(10.0) and dwa["speed_trials"] == 1 and pilot["avg_speed"] is None
    assert dwa["step_ms_p99"] == pytest.approx(4.0)
    assert data["per_route"]["straight"]["pilotnet"]["crash_pct"] == 50.0
    assert data["causes"]["pilotnet"]["off-road"] == 1 and data["causes"]["pilotnet"]["stall"] == 1
    assert data["paper_gridsim"] == PAPER_GRIDSIM and data["command"] == "lvd eval --fast"
    trial = data["trials"][1]
    assert {k: trial[k] for k in ("method", "route", "seed", "outcome", "cause")} == {
        "method": "dwa-nmpc", "route": "straight", "seed": SEED + 1, "outcome": "COLLISION",
        "cause": "collision: blocking obstacle",
    }  # fmt: skip
    assert trial["hit"] == {"kind": "blocking", "index": 2, "x": 51.0, "y": 0.0, "s": 51.0, "t": 4.9}
    assert trial["distance_m"] == 50.0 and trial["duration_s"] == 5.0 and trial["avg_speed"] == pytest.approx(10.0)
    assert trial["e_xy"] == pytest.approx(0.5) and data["trials"][0]["hit"] is None
    text = md.read_text()
    assert "lvd eval --fast" in text and "(13%)" in text and "(30.15)" in text and "## Per route" in text
    assert "50% [9, 91]" in text and "## Per cause" in text and "Codevilla" in text
    assert "blocking obstacle #2 at s 51.0 m" in text
    assert (tmp_path / "trajectories-straight.png").stat().st_size > 1000
    assert (tmp_path / "summary.png").exists()


def test_a_crash_is_scored_over_the_whole_route(tmp_path: Path) -> None:
    """A crash after 2 of the expert's 5 s: its e_xy counts the lag behind the expert afterwards."""
    early = _straight("lvd-nmpc", Outcome.COLLISION, 0.0, SEED)
    keep = early.t < 2.0
    for name in ("t", "x", "y", "heading", "speed", "steer", "c_pred", "step_ms"):
        setattr(early, name, getattr(early, name)[keep])
    run = RunInfo("lvd eval", 1.0, SEED, 1, True, ["lvd-nmpc"], ["straight"])
    _, js = write_report(tmp_path, [early, _straight("dwa-nmpc", Outcome.GOAL, 0.3, SEED)], run, plots=False)
    data = json.loads(js.read_text())
    assert data["methods"]["lvd-nmpc"]["e_xy"] > 5.0  # 10 m/s x up to 3 s behind, held at the crash
    assert data["methods"]["dwa-nmpc"]["e_xy"] == pytest.approx(0.3)
    assert data["detector_check"] is True
    assert "LVD-NMPC with its detector check" in (tmp_path / "report.md").read_text()
    off = RunInfo("lvd eval --no-detector-check", 1.0, SEED, 1, True, ["lvd-nmpc"], ["straight"], detector_check=False)
    md, _ = write_report(tmp_path / "off", [early], off, plots=False)
    assert "LVD-NMPC without its detector check" in md.read_text()


def test_model_car_world_has_one_passable_obstacle_at_5_m() -> None:
    world = model_car_world()
    assert world.road.length == pytest.approx(10.0)
    (ob,) = world.static
    assert ob.s == pytest.approx(MODEL_OBSTACLE_S) and ob.lateral == 0.0 and not ob.blocking
    episode = run_episode(world)
    assert episode.outcome is Outcome.GOAL  # the expert sidesteps it
    assert np.max(np.abs(episode.y)) > 0.2


def _lvd(name: str, params: VehicleParams) -> DrivingPolicy:
    return random_lvd_policy(params) if name == "lvd-nmpc" else make_policy(name, params)


def test_model_car_and_candidate_figures(tmp_path: Path) -> None:
    figs, records = model_car_figures(tmp_path, ["lvd-nmpc"], _lvd, candidate_range=10.0, max_time=0.5)
    names = {p.name for p in figs.paths}
    assert names == {"model-car-10m.png", "candidates.png"}, figs.notes
    assert all(1000 < p.stat().st_size < 200_000 for p in figs.paths)
    assert [r.method for r in records] == ["lvd-nmpc"]


def test_candidate_figure_draws_the_policys_route_candidates_with_a_colour_key() -> None:
    """A real short trial: the figure's candidates are the policy's (`build_candidates` from the
    control step's pose and speeds), coloured by the frame's scores, the driven one highlighted."""
    world = model_car_world()
    policy = _lvd("lvd-nmpc", world.params)
    assert isinstance(policy, LvdNmpcPolicy) and policy.candidates is not None, "weights without route candidates"
    capture = CandidateCapture(world, MODEL_OBSTACLE_S, 10.0)
    short = CandidateCapture(world, MODEL_OBSTACLE_S, 0.5)  # never that near in 0.5 s: the nearest frame

    def both(*frame: Any) -> None:
        capture(*frame)
        short(*frame)

    run_trial("lvd-nmpc", world.road.name, world.seed, world=world, policy=policy, reference=False,
              on_frame=both, max_time=0.5)  # fmt: skip
    snap = capture.snapshot
    assert snap is not None and len(snap.scores) == policy.candidates.count
    assert short.snapshot is None and short.best is short.nearest and short.nearest is not None
    assert short.nearest.ahead > 0.5 and snap.ahead <= 10.0
    assert 0 <= snap.chosen < len(snap.scores) and snap.allowed >= 0.0
    fig = candidates_figure(world, snap)
    ax, *bars = fig.axes
    assert len(bars) == 1 and "score" in bars[0].get_ylabel()  # the colour bar: the key to the colours
    cands = build_candidates(snap.route_xy, snap.pose, snap.speed, snap.allowed, world.params, snap.settings)
    legend = ax.get_legend()
    assert legend is not None
    driven = [t.get_text() for t in legend.get_texts() if t.get_text().startswith("driven:")]
    assert driven == [f"driven: offset {cands.offset[snap.chosen]:+.2f} m, speed level "
                      f"{cands.level[snap.chosen]:.2f}, score {snap.scores[snap.chosen]:.2f}"]  # fmt: skip
    (line,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("driven:")]
    assert np.allclose(line.get_xydata(), cands.path[snap.chosen, :, :2])
    assert line.get_color() == CHOSEN_COLOUR
    (end,) = [ln for ln in ax.get_lines() if ln.get_label() == "end of the driven one"]
    assert np.allclose(end.get_xydata(), cands.path[snap.chosen, -1:, :2])  # seen even for a stop at rest
    coloured = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == snap.settings.steps]
    assert len(coloured) >= len(cands)  # every candidate drawn (and the driven one again)
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    plt.close(fig)


def test_cli_refuses_training_seeds_and_unknown_routes(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["eval", "--policies", "dwa-nmpc", "--seed", "5", "--out", str(tmp_path), "--fast"]) == 2
    assert "training seed" in capsys.readouterr().err
    assert main(["eval", "--policies", "dwa-nmpc", "--routes", "moon", "--out", str(tmp_path), "--fast"]) == 2
    assert "unknown route" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--policies", "dwa-nmpc,nope"])


def test_cli_validation_runs_on_the_validation_worlds(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = ["eval", "--validation", "--policies", "dwa-nmpc", "--routes", "model-s-bend", "--trials", "1", "--fast"]
    args += ["--max-time", "0.5", "--detector-frames", "0", "--no-plots", "--no-audit", "--out", str(tmp_path)]
    assert main(args) == 0
    data = json.loads((tmp_path / "report.json").read_text())
    assert (data["seed"], data["seed_set"]) == (VALIDATION_SEED_START, "validation")
    assert [t["seed"] for t in data["trials"]] == [VALIDATION_SEED_START]
    md = (tmp_path / "report.md").read_text()
    assert md.startswith("# lvd eval: validation worlds (not Table I)") and "from validation seed 900,000" in md
    assert main([*args[:1], "--validation", "--seed", str(EVAL_SEED_START), *args[2:]]) == 2
    assert "validation seeds are 900,000 .. 999,999" in capsys.readouterr().err


def test_cli_small_run_writes_the_report(tmp_path: Path) -> None:
    args = ["eval", "--policies", "dwa-nmpc", "--routes", "model-s-bend", "--trials", "1", "--fast"]
    args += [
        "--max-time",
        "0.5",
        "--detector-frames",
        "2",
        "--detector-worlds",
        "1",
        "--no-plots",
        "--out",
        str(tmp_path),
    ]
    assert main(args) == 0
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["mode"] == "fast" and data["routes"] == ["model-s-bend"]
    assert data["detector"]["frames"] == 2 and math.isfinite(data["detector"]["detect_ms_p50"])
    assert data["command"].startswith("lvd eval --policies dwa-nmpc")
    assert [t["outcome"] for t in data["trials"]] == ["TIMEOUT"]
    # the scenario audit: the one world, both experts driven on it (no expert trials in this run)
    (route_audit,) = data["audit"]["routes"]
    assert route_audit["route"] == "model-s-bend" and route_audit["worlds"] == 1
    assert "## Scenario audit" in (tmp_path / "report.md").read_text()


def test_default_methods_are_table_i_rows_in_order() -> None:
    assert default_methods(fast=True) == (
        "expert",
        "camera-expert",
        "lvd-nmpc",
        "dwa-nmpc",
        "dwa-nmpc-true",
        "pilotnet",
    )
    assert default_methods(fast=False) == ("lvd-nmpc", "dwa-nmpc", "pilotnet")  # the world-aware ones need --fast
