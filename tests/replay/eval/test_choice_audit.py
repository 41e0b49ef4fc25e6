"""The choice audit: LVD-NMPC's candidate at each frame judged on the simulator's truth."""

from __future__ import annotations

from types import SimpleNamespace
from typing import cast

import numpy as np

from control.policies.interface import DrivingPolicy, PerceptionOutput, VehicleState
from perception.candidates import CandidateSettings, candidate_grid
from replay.eval.choice_audit import CLASSES, ChoiceAudit, audit_rows
from replay.eval.closed_loop import run_trial
from replay.eval.report import Figures, RunInfo, report_data
from vehicle.sim.routes import params_for, road
from vehicle.sim.world import EVAL_SEED_START, Box, StaticObstacle, World

OBSTACLE_X = 60.0  # m along the straight route (its x axis), a car-sized box on the centreline


def _world() -> World:
    box = Box(OBSTACLE_X, 0.0, 0.0, 4.0, 1.8, 1.5)
    return World(
        road("straight"), params_for("straight"), EVAL_SEED_START, static=[StaticObstacle(box, OBSTACLE_X, 0.0, False)]
    )


def _state(x: float, speed: float = 10.0) -> VehicleState:
    return VehicleState(0.0, x, 0.0, 0.0, speed, 0.0, 0.0)


def _scores(top: int, count: int) -> np.ndarray:
    q = np.zeros(count)
    q[top] = 1.0
    return q


def test_each_frame_is_classed_by_what_the_truth_says_of_the_candidate_driven() -> None:
    cfg = CandidateSettings()
    offsets, levels = candidate_grid(cfg)
    centre = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    audit = ChoiceAudit(_world(), cfg)
    hit = audit.hits(0.0, _state(OBSTACLE_X - 32.0))
    assert hit[centre] and not hit.all()  # the box is in sight: straight on hits it, a way round is clear
    side = int(np.flatnonzero(~hit)[0])
    assert not audit.hits(0.0, _state(-500.0)).any()  # nothing in sight: every candidate clear
    assert audit.hits(0.0, _state(OBSTACLE_X - 7.0)).all()  # too near at 10 m/s: none is

    def frame(t: float, x: float, top: int, chosen: int | None) -> str:
        policy = cast(DrivingPolicy, SimpleNamespace(chosen=chosen))
        audit(policy, t, _state(x), PerceptionOutput(t, 0.0, 1.0, 0.0, scores=_scores(top, offsets.size)))
        return audit.frames[-1].kind

    assert frame(0.0, OBSTACLE_X - 32.0, side, None) == "clear"
    assert frame(0.1, OBSTACLE_X - 32.0, centre, None) == "ranked"  # the network's first choice hits
    assert frame(0.2, OBSTACLE_X - 32.0, centre, centre) == "ranked"
    assert frame(0.3, OBSTACLE_X - 32.0, side, centre) == "kept"  # ranked right, the hysteresis kept it
    assert frame(0.4, OBSTACLE_X - 7.0, centre, centre) == "late"
    stale = PerceptionOutput(0.5, 0.0, 1.0, 0.0, fresh=False, scores=_scores(centre, offsets.size))
    audit(cast(DrivingPolicy, SimpleNamespace(chosen=centre)), 0.5, _state(OBSTACLE_X - 6.0), stale)
    assert len(audit.frames) == 5  # a frame the network skipped is not judged again

    crash = audit.summary(0.45, crashed=True)
    assert crash["counts"] == {"clear": 1, "ranked": 2, "kept": 1, "late": 1}
    assert crash["lead_s"] == 0.35  # avoidable from the first of the run ranked, ranked, kept
    assert crash["gap"] == 1.0  # the network's best less its best clear candidate's, a clear miss
    assert audit.summary(0.45, crashed=False)["lead_s"] is None
    assert set(CLASSES) == set(crash["window"])


def test_an_audited_trial_carries_its_summary_and_the_report_its_section() -> None:
    lvd = run_trial("lvd-nmpc", "straight", EVAL_SEED_START, max_time=3.0, reference=False, choice_audit=True)
    audit = lvd.extra["choice_audit"]
    assert isinstance(audit, dict) and 20 <= audit["frames"] <= 32  # the network's 10 Hz over 3 s
    assert sum(audit["counts"].values()) == audit["frames"]
    dwa = run_trial("dwa-nmpc", "straight", EVAL_SEED_START, max_time=1.0, reference=False, choice_audit=True)
    assert "choice_audit" not in dwa.extra  # no candidates: nothing to judge
    rows = audit_rows([lvd, dwa])
    assert rows[rows.index("|---|---|---|---|---|---|---|---|---|---|---|") + 1].startswith(
        f"| lvd-nmpc | 1 | {audit['frames']} |"
    )
    assert audit_rows([dwa]) == []
    run = RunInfo(
        command="test", wall_s=0.0, seed=EVAL_SEED_START, trials=1, fast=True, policies=[], routes=[], workers=1
    )
    data = report_data([lvd, dwa], run, None, Figures())
    assert data["choice_audit"] == [{"method": "lvd-nmpc", "route": "straight", "seed": EVAL_SEED_START, **audit}]
    assert report_data([dwa], run, None, Figures())["choice_audit"] is None
