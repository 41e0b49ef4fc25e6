"""`lvd eval`: the paper's Experiment I (goal-navigation trials) in our simulator, closed loop.

One trial is one policy driving one seeded world (`vehicle.sim.world.make_world`) from the start of a
route to its goal, a crash, a stop or a time limit. Two ways to run it, the same driving:

- fast (`fast=True`, `replay.eval.fast_trial`): the daemon's pipeline code without transport, in
  simulated time, with the simulated vehicle `bridge.sim.record.record_episode` steps
  (`vehicle.sim.step`): every 10 ms (the CAN command period) the safety envelope
  (`bridge.can.safety.SafetyEnvelope`, engaged at the start) turns the newest actuator request into
  E2E-protected command frames (`vehicle.sim.step.CommandFrames`) for the pure ECUs
  (`vehicle.sim.ecu`), which drive the `Plant`. At each camera frame (20 Hz, the
  daemon's expected rate) the camera renders the true pose, the frame goes through JPEG as on the
  wire, and `policy.perceive` gets it with the (noisy) odometry of that tick; every 20 ms
  `policy.control` gives the next request. A `stop_requested` degrades the envelope (the
  minimum-risk stop) exactly as the daemon does. Perception costs no simulated time here (the
  daemon's is a few ms of real latency); the MPC deadline is off (a timing decision: the result
  must not depend on the machine's load).
- transport (`fast=False`): `bridge.sim.demo.run_demo`, the real daemon against the real-time
  simulator over loopback Zenoh and a python-can virtual bus; the record is read back from the
  daemon's log (plans) and the demo's trajectory samples (20 Hz). Real time: slow.

Outcomes: GOAL, COLLISION and OFF_ROAD from `World.judge`; STOPPED when the vehicle has stood
still for `STILL_S` before a blocking obstacle; TIMEOUT at `max_time`, after a stall or after the
minimum-risk stop (`vehicle.sim.standstill`: the same rules in both modes). Each policy drives the
same worlds: trial i uses evaluation seed `base + i` (`trial_seeds`), for every route and policy.

Processing time of a control step: the compute of the perception output it used (the network or
the detector on that frame) plus its own control compute (MPC, DWA, PilotNet's law), i.e. the time
from a frame to a command if the two stages ran back to back (the paper's "processing time").

The pieces of a trial (routes, seeds, the policy, the per-step record) are
`replay.eval.trial_setup`'s; this module runs trials, one or many, and is the evaluation's API.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from control.policies.factory import DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS
from control.policies.interface import DrivingPolicy, PerceptionOutput, VehicleState
from perception.candidates import CandidateSettings
from perception.geometry import desired_path, to_world
from replay.eval.causes import transport_cause
from replay.eval.checkpoints import TrialStore
from replay.eval.choice_audit import ChoiceAudit
from replay.eval.fast_trial import fast_trial
from replay.eval.methods import build_world_method, is_world_method, method_names
from replay.eval.trial_setup import (
    CAMERA_HZ,
    EvaluationError,
    FrameHook,
    Steps,
    TrialJob,
    default_max_time,
    expert_reference,
    info,
    make_policy,
    trial_seeds,
    warn_seed,
)
from vehicle.params import VehicleParams
from vehicle.progress import Progress
from vehicle.sim.routes import ROUTES, params_for, road
from vehicle.sim.trial_record import CRASH_OUTCOMES, TrialRecord
from vehicle.sim.world import World, make_world


def run_trial(
    policy_name: str,
    route: str,
    seed: int,
    *,
    fast: bool = True,
    policy: DrivingPolicy | None = None,
    world: World | None = None,
    params: VehicleParams | None = None,
    max_time: float | None = None,
    camera_hz: float = CAMERA_HZ,
    reference: bool = True,
    lvd_weights: Path = DEFAULT_LVD_WEIGHTS,
    pilotnet_weights: Path = DEFAULT_PILOTNET_WEIGHTS,
    torch_threads: int = 1,
    on_frame: FrameHook | None = None,
    log_dir: Path | None = None,
    overrides: Sequence[str] = (),
    choice_audit: bool = False,
    lvd_detector: bool | None = None,
) -> TrialRecord:
    """One trial of `policy_name` on `route`'s world of `seed` (or the given `world`), as a
    `TrialRecord` with one sample per control step (true pose, actuated speed and steering),
    the expert's drive of the same world as its `reference` (unless `reference=False`) and in
    `extra`: distance, route_length, duration (s simulated), wall_s, vehicle, fast, counters, notes.

    `policy`: an already built policy (default: built from the shipped weights); `on_frame`
    sees every perception output (plots). Transport mode needs a named route and shipped weights
    (the daemon builds its own policy); its daemon log goes to `log_dir` (a temporary folder) and
    `overrides` (`key=value`, as `lvd run --set`) change the daemon's configuration. `choice_audit`
    (fast mode, a policy driving route candidates): `extra["choice_audit"]`, the candidates driven
    judged on the truth (`replay.eval.choice_audit`). `lvd_detector`: LVD-NMPC's detector check
    (`models.lvd_detector_check`; None: the daemon's default, on)."""
    warn_seed(seed)
    if world is None:
        if route not in ROUTES:
            raise EvaluationError(f"unknown route {route!r}; choose from {', '.join(ROUTES)}")
        world = make_world(road(route), params or params_for(route), seed)
    p = world.params
    limit = default_max_time(world.road, p) if max_time is None else max_time
    if not fast:
        if is_world_method(policy_name):
            raise EvaluationError(f"{policy_name} knows the simulated world: it runs only in fast mode")
        if policy is not None or on_frame is not None or route not in ROUTES or world.road is not road(route):
            raise EvaluationError("transport mode runs a shipped policy on a named route's world")
        weights: tuple[str, ...] = (f"models.lvd_weights={lvd_weights}", f"models.pilotnet_weights={pilotnet_weights}")
        if lvd_detector is not None:
            weights += (f"models.lvd_detector_check={str(lvd_detector).lower()}",)
        record = _transport_trial(policy_name, route, seed, limit, camera_hz, log_dir, weights + tuple(overrides))
    else:
        if policy is None and is_world_method(policy_name):
            policy = build_world_method(policy_name, world)
        if policy is None:
            policy = make_policy(
                policy_name,
                p,
                lvd_weights=lvd_weights,
                pilotnet_weights=pilotnet_weights,
                torch_threads=torch_threads,
                lvd_detector=lvd_detector,
            )
        audit = _choice_audit(world, policy) if choice_audit else None
        hook = on_frame if audit is None else _both(audit, on_frame)
        record = fast_trial(policy_name, route, seed, world, policy, limit, camera_hz, hook)
        if audit is not None:
            end = float(record.t[-1]) if len(record.t) else 0.0
            record.extra["choice_audit"] = audit.summary(end, record.outcome in CRASH_OUTCOMES)
    if reference:
        record.reference = expert_reference(world)
    return record


def _choice_audit(world: World, policy: DrivingPolicy) -> ChoiceAudit | None:
    """The audit of a policy that drives route candidates (LVD-NMPC's candidate weights), else None."""
    settings = getattr(policy, "candidates", None)
    return ChoiceAudit(world, settings) if isinstance(settings, CandidateSettings) else None


def _both(first: FrameHook, second: FrameHook | None) -> FrameHook:
    if second is None:
        return first

    def hook(policy: DrivingPolicy, t: float, state: VehicleState, out: PerceptionOutput) -> None:
        first(policy, t, state, out)
        second(policy, t, state, out)

    return hook


def _transport_trial(
    policy_name: str,
    route: str,
    seed: int,
    max_time: float,
    camera_hz: float,
    log_dir: Path | None,
    overrides: tuple[str, ...],
) -> TrialRecord:
    from bridge.sim.demo import run_demo

    wall0 = time.perf_counter()
    p = params_for(route)
    rd = road(route)
    with tempfile.TemporaryDirectory(prefix="lvd-eval-") as tmp:
        out_dir = log_dir or Path(tmp)
        result = asyncio.run(
            run_demo(
                route=route,
                policy=policy_name,
                seed=seed,
                duration=max_time,
                out=out_dir,
                camera_hz=camera_hz,
                overrides=overrides,
            )
        )
        steps = _plans(result.log_dir, p) if result.log_dir is not None else Steps()
    extra: dict[str, object] = {
        "fast": False,
        "vehicle": p.name,
        "distance": float(min(result.distance_m, rd.length)),
        "route_length": rd.length,
        "duration": result.duration_s,
        "wall_s": time.perf_counter() - wall0,
        "counters": dict(result.counters),
        "notes": [],
        "trajectory": result.trajectory,  # [K, 5] t, x, y, heading, speed: the true pose at 20 Hz
        "latency_ms": dict(result.latency_ms),
    }
    record = steps.record(policy_name, route, seed, result.outcome, extra)
    world = make_world(rd, p, seed)  # the simulator's world: the cause and the obstacle hit
    record.cause, record.hit = transport_cause(world, result.outcome, result.trajectory, len(result.stops))
    return record


def _plans(log_dir: Path, params: VehicleParams) -> Steps:
    """The daemon's control steps from its log: /lvd/plan (c, desired, the odometry state it used,
    the requested steering) and /perception (compute time of each frame); time from the first plan.
    A step's processing time here is its frame's perception compute plus the MPC solve time (the
    plan carries no control compute time)."""
    from bridge.daemon.records import PERCEPTION_TOPIC
    from bridge.record.log_format import lvd_topic
    from bridge.wire.messages import Plan
    from replay.log.reader import read_log

    plan_topic = lvd_topic(Plan)
    perceive_ms: dict[float, float] = {}
    plans: list[Plan] = []
    for rec in read_log(log_dir, [plan_topic, PERCEPTION_TOPIC]):
        if rec.topic == plan_topic and isinstance(rec.value, Plan) and rec.value.state is not None:
            plans.append(rec.value)
        elif rec.topic == PERCEPTION_TOPIC and isinstance(rec.value, dict):
            perceive_ms[float(rec.value["frame_stamp"])] = float(rec.value.get("compute_ms", 0.0))
    steps = Steps()
    t0 = plans[0].stamp if plans else 0.0
    for plan in plans:
        st = plan.state
        assert st is not None
        steps.rows.append((plan.stamp - t0, st.x, st.y, st.heading, st.speed, st.steer))
        steps.c.append(plan.curvature)
        steps.ms.append(perceive_ms.get(plan.frame_stamp, 0.0) + plan.solver.solve_time_ms)
        desired = np.array([(q.x, q.y, q.heading) for q in plan.desired_path], dtype=float).reshape(-1, 3)
        if not len(desired):
            arc = desired_path(plan.curvature, plan.width, params.max_speed, horizon=3.0, n=30)
            desired = to_world(arc, (st.x, st.y, st.heading))
        steps.desired.append(desired)
    return steps


# --- many trials -------------------------------------------------------------------------------


def _run_job(job: TrialJob) -> TrialRecord:
    import cv2
    import torch

    torch.set_num_threads(1)  # one intra-op thread per worker: the workers are the parallelism
    cv2.setNumThreads(1)
    return run_trial(
        job.policy,
        job.route,
        job.seed,
        fast=job.fast,
        max_time=job.max_time,
        lvd_weights=job.lvd_weights,
        pilotnet_weights=job.pilotnet_weights,
        overrides=job.overrides,
        choice_audit=job.choice_audit,
        lvd_detector=job.lvd_detector,
    )


def plan_jobs(
    policies: Sequence[str],
    routes: Sequence[str],
    trials: int,
    seed: int,
    *,
    fast: bool = True,
    max_time: float | None = None,
    lvd_weights: Path = DEFAULT_LVD_WEIGHTS,
    pilotnet_weights: Path = DEFAULT_PILOTNET_WEIGHTS,
    overrides: tuple[str, ...] = (),
    choice_audit: bool = False,
    lvd_detector: bool | None = None,
) -> list[TrialJob]:
    """Every (policy, route, seed) trial, grouped by world so that the methods meet the same ones."""
    for name in policies:
        if name not in method_names():
            raise EvaluationError(f"unknown policy {name!r}; choose from {', '.join(method_names())}")
        if not fast and is_world_method(name):
            raise EvaluationError(f"{name} knows the simulated world: it runs only with --fast")
    if not policies:
        raise EvaluationError("no policies given")
    seeds = trial_seeds(seed, trials)
    return [
        TrialJob(pol, r, s, fast, max_time, lvd_weights, pilotnet_weights, overrides, choice_audit, lvd_detector)
        for r in routes
        for s in seeds
        for pol in policies
    ]


def run_evaluation(
    jobs: Sequence[TrialJob],
    *,
    workers: int = 1,
    report: Callable[[str], None] | None = None,
    cluster: str | None = None,
    store: TrialStore | None = None,
) -> list[TrialRecord]:
    """Run the trials (in `workers` spawned processes when > 1, or on the Dask scheduler at
    `cluster`: `replay.eval.cluster`); a progress line per finished trial with the elapsed time and
    the ETA. Results in job order. With `store`, every finished trial is kept there at once and the
    trials it holds already are not run again (an interrupted evaluation resumes). Transport
    trials run in real time: more than one worker on two cores disturbs their timing."""
    total = len(jobs)
    if total == 0:
        raise EvaluationError("no trials to run")
    progress = Progress("trials", total, report=report)
    results: dict[int, TrialRecord] = {}
    if store is not None:
        for i, job in enumerate(jobs):
            kept = store.load(job)
            if kept is not None:
                results[i] = kept
        if results:
            progress.say(f"resuming: {len(results)} of {total} trials already done in {store.directory}")
    resumed = len(results)
    todo = [(i, job) for i, job in enumerate(jobs) if i not in results]
    wall0 = time.perf_counter()

    def done(i: int, rec: TrialRecord) -> None:
        if store is not None:
            store.save(jobs[i], rec)
        results[i] = rec
        n = len(results)
        elapsed = time.perf_counter() - wall0
        eta = elapsed / (n - resumed) * (total - n)
        progress.update(
            n,
            f"[{n}/{total}] {rec.method} on {rec.route} seed {rec.seed}: {rec.outcome.name} "
            f"at {info(rec, 'distance'):.0f}/{info(rec, 'route_length'):.0f} m "
            f"({info(rec, 'duration'):.1f} s sim, {info(rec, 'wall_s'):.1f} s wall); "
            f"elapsed {_clock(elapsed)}, ETA {_clock(eta)}",
        )

    with progress:
        progress.update(resumed)
        if cluster is not None:
            from replay.eval.cluster import run_on_cluster

            run_on_cluster([job for _, job in todo], cluster, _run_job, lambda k, rec: done(todo[k][0], rec))
        elif workers <= 1 or len(todo) <= 1:
            for i, job in todo:
                done(i, _run_job(job))
        else:
            # spawn: a clean interpreter per worker (no inherited torch or OpenCV thread pools)
            context = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(min(workers, len(todo)), mp_context=context) as pool:
                futures = {pool.submit(_run_job, job): i for i, job in todo}
                for future in concurrent.futures.as_completed(futures):
                    done(futures[future], future.result())
    return [results[i] for i in range(total)]


def _clock(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m}:{s:02d}" if m < 60 else f"{m // 60}:{m % 60:02d}:{s:02d}"
