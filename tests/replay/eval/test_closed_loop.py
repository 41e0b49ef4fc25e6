"""The closed-loop evaluation runner: seeds, the fast pipeline loop, and fast vs transport."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.policies.lvd_nmpc import LvdNmpcPolicy
from control.reference import Path as RefPath
from replay.eval.closed_loop import plan_jobs, run_evaluation, run_trial
from replay.eval.trial_setup import EVAL_ROUTES, EvaluationError, resolve_routes, trial_seeds
from tests.bridge.daemon.harness import random_lvd_policy
from vehicle.params import MODEL_CAR
from vehicle.sim.metrics import summarize
from vehicle.sim.routes import ROUTES, params_for
from vehicle.sim.trial_record import TrialRecord
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START, Outcome

SEED = EVAL_SEED_START


def test_seeds_are_held_out_seeds_and_training_seeds_are_refused() -> None:
    assert trial_seeds(SEED + 7, 3) == [SEED + 7, SEED + 8, SEED + 9]
    assert trial_seeds(VALIDATION_SEED_START, 2) == [VALIDATION_SEED_START, VALIDATION_SEED_START + 1]
    assert trial_seeds(SEED - 2, 2) == [SEED - 2, SEED - 1]  # the last validation seeds
    with pytest.raises(EvaluationError, match="training seed"):
        trial_seeds(5, 3)
    with pytest.raises(EvaluationError, match="training seed"):
        trial_seeds(VALIDATION_SEED_START - 1, 3)
    with pytest.raises(EvaluationError, match="one set a run"):
        trial_seeds(SEED - 2, 3)  # the third trial's world would be an evaluation world
    with pytest.raises(EvaluationError, match="at least 1"):
        trial_seeds(SEED, 0)


def test_route_set_is_ten_known_routes() -> None:
    assert resolve_routes("all") == list(EVAL_ROUTES)
    assert len(EVAL_ROUTES) == 10 and all(r in ROUTES for r in EVAL_ROUTES)
    assert resolve_routes("straight, s-bend") == ["straight", "s-bend"]
    with pytest.raises(EvaluationError, match="unknown route"):
        resolve_routes("straight,nowhere")


def test_jobs_give_every_method_the_same_worlds() -> None:
    jobs = plan_jobs(["dwa-nmpc", "pilotnet"], ["straight", "circle"], 2, SEED)
    worlds = {(j.route, j.seed) for j in jobs}
    assert worlds == {(r, s) for r in ("straight", "circle") for s in (SEED, SEED + 1)}
    for world in worlds:
        assert sorted(j.policy for j in jobs if (j.route, j.seed) == world) == ["dwa-nmpc", "pilotnet"]
    with pytest.raises(EvaluationError, match="unknown policy"):
        plan_jobs(["nope"], ["straight"], 1, SEED)


def test_fast_trial_drives_through_the_envelope_and_is_deterministic() -> None:
    a = run_trial("dwa-nmpc", "model-s-bend", SEED, max_time=1.6)
    b = run_trial("dwa-nmpc", "model-s-bend", SEED, max_time=1.6, reference=False)
    assert isinstance(a, TrialRecord) and a.outcome is Outcome.TIMEOUT
    np.testing.assert_array_equal(a.x, b.x)  # same world, same noise seed, same code: the same drive
    assert np.allclose(np.diff(a.t), 0.02)  # one sample per 50 Hz control step
    assert a.x[-1] - a.x[0] > 0.3  # it drove forward (the envelope engaged, the ECUs armed)
    assert np.all(a.speed <= MODEL_CAR.max_speed + 1e-9) and np.all(np.abs(a.steer) <= MODEL_CAR.max_steer + 1e-9)
    assert a.extra["counters"]["frames"] == 32  # 20 Hz camera: frames at t = 0, 0.05, .. 1.55 s
    assert np.all(a.step_ms > 0) and a.desired is not None and all(d is not None and d.shape[1] == 3 for d in a.desired)
    assert a.reference is not None and len(a.reference) > 10  # the expert's drive of the same world
    summary = summarize([a])
    assert summary.crash_pct == 0.0 and math.isfinite(summary.e_xy) and summary.step_ms_p99 >= summary.step_ms_p50


def test_untrained_lvd_policy_runs_and_records_its_arcs() -> None:
    policy = random_lvd_policy(MODEL_CAR)
    assert isinstance(policy, LvdNmpcPolicy)
    rec = run_trial("lvd-nmpc", "model-s-bend", SEED + 1, policy=policy, max_time=0.6, reference=False)
    assert rec.extra["counters"]["perception_errors"] == 0
    assert rec.desired is not None and all(d is not None and d.shape == (30, 3) for d in rec.desired)
    assert np.all(np.isfinite(rec.c_pred))


def test_run_evaluation_in_spawned_workers_keeps_job_order() -> None:
    jobs = plan_jobs(["dwa-nmpc"], ["model-s-bend"], 2, SEED + 2, max_time=0.1)
    lines: list[str] = []
    recs = run_evaluation(jobs, workers=2, report=lines.append)
    assert [(r.route, r.seed) for r in recs] == [(j.route, j.seed) for j in jobs]
    assert len(lines) == 2 and lines[-1].startswith("[2/2]") and "ETA" in lines[-1]


def _motion_start(t: np.ndarray, speed: np.ndarray) -> float:
    moving = np.nonzero(speed > 0.05)[0]
    return float(t[moving[0]]) if len(moving) else math.inf


# Real-time runs on a loaded two-core machine: the daemon's health checks (input rates, ECU
# timeouts) are part of the pipeline and may stop the vehicle for reasons of timing alone.
TRANSPORT_OVERRIDES = ("health.min_rate_fraction=0.05", "health.camera_stale_frames=20", "mpc.deadline_s=null")
ATTEMPTS = 3
MODE_ROUTE = "straight"  # the first 3 s: no obstacle yet, both drives accelerate on the centre line


@pytest.mark.realtime
def test_fast_and_transport_modes_drive_the_same() -> None:
    """One short DWA-NMPC drive on the start of the straight route (passenger car), both ways.

    Tolerance (documented in the report): the same outcome; the transport drive's path within
    a tenth of the car's width of the fast one; from the moment each starts moving (the
    daemon engages after its start-up checks), the distance covered after 1.5 s within 40 % + 5 cm.
    The progress is the loose one: in real time the daemon adds 10-100 ms of latency per frame
    (measured: 112 ms vision p50 at a load of 6 on two cores) and a loaded machine runs fewer
    control steps per second (measured idle: the speeds 0.25 s apart after the start agree within
    0.08 m/s). The CI failure this once had (1.50 m vs 0.73 m) was the transport drive ending
    inside the window, not a different drive: its coverage is now asserted."""
    fast = run_trial("dwa-nmpc", MODE_ROUTE, SEED, max_time=2.5, reference=False)
    transport = None
    for _ in range(ATTEMPTS):
        # the limit counts from the daemon's start; it engages (and the car moves) after its start-up
        # checks, later on a loaded machine: 6 s leave the 1.5 s window below inside the drive
        rec = run_trial("dwa-nmpc", MODE_ROUTE, SEED, fast=False, max_time=6.0, overrides=TRANSPORT_OVERRIDES)
        if not rec.extra["counters"].get("degraded", 0):
            transport = rec
            break
    if transport is None:
        pytest.skip(f"the real-time drive was stopped by the daemon's timing checks {ATTEMPTS} times (machine load)")
    traj = transport.extra["trajectory"]  # true poses, 20 Hz
    t_f0 = _motion_start(fast.t, fast.speed)
    t_t0 = _motion_start(traj[:, 0], traj[:, 4])
    assert math.isfinite(t_f0) and math.isfinite(t_t0), "a drive never moved"
    window = 1.5  # s after each starts moving: both are still on the 3 m straight
    # np.interp would hold the last pose past a drive's end and shorten its distance (a flaky failure)
    assert traj[-1, 0] >= t_t0 + window, f"the transport drive ended {traj[-1, 0]:.2f} s, moving from {t_t0:.2f} s"
    assert fast.t[-1] >= t_f0 + window
    assert transport.outcome is fast.outcome is Outcome.TIMEOUT
    d_fast = float(np.interp(t_f0 + window, fast.t, fast.x) - fast.x[0])
    d_tr = float(np.interp(t_t0 + window, traj[:, 0], traj[:, 1]) - traj[0, 1])
    assert abs(d_fast - d_tr) <= 0.4 * d_fast + 0.05, (d_fast, d_tr)
    path = RefPath(np.stack((fast.x, fast.y), axis=1))
    inside = traj[(traj[:, 0] <= t_t0 + window)]
    s = path.project(inside[:, 1:3])
    along = s < path.length - 1e-6
    px = np.interp(s[along], path.s, path.points[:, 0])
    py = np.interp(s[along], path.s, path.points[:, 1])
    deviation = np.hypot(inside[along, 1] - px, inside[along, 2] - py)
    assert deviation.max() <= 0.1 * params_for(MODE_ROUTE).width, deviation.max()
