"""The fast closed-loop trial (`run_trial(fast=True)`, see `replay.eval.closed_loop`): the daemon's
pipeline code without transport in simulated time, the vehicle stepped every 10 ms through the
safety envelope, the E2E command frames and the pure ECUs (`vehicle.sim.step`)."""

from __future__ import annotations

import math
import time

import numpy as np

from bridge.can.safety import ActuatorRequest, EngagementState, SafetyEnvelope
from control.policies.interface import DrivingPolicy, Image, PerceptionOutput, VehicleState, decode_camera_frame
from perception.frames import encode_jpeg
from replay.eval.trial_setup import (
    CONTROL_PERIOD,
    PERCEPTION_FAILURES,
    FrameHook,
    Steps,
    implied_desired,
    route_view,
)
from vehicle.sim.standstill import STALL_S, STILL_S, StandstillJudge
from vehicle.sim.step import CommandedEcus, SimDrive
from vehicle.sim.trial_record import TrialRecord
from vehicle.sim.world import Cause, Collision, Outcome, World, default_cause


def fast_trial(
    policy_name: str,
    route: str,
    seed: int,
    world: World,
    policy: DrivingPolicy,
    max_time: float,
    camera_hz: float,
    on_frame: FrameHook | None,
) -> TrialRecord:
    wall0 = time.perf_counter()
    p = world.params
    rd = world.road
    view = route_view(rd, p)
    policy.reset()
    drive = SimDrive.create(world, seed)
    plant, camera = drive.plant, drive.camera
    ecus = CommandedEcus(p)
    steering, powertrain = ecus.steering, ecus.powertrain
    dt = ecus.period  # s, 10 ms
    envelope = SafetyEnvelope(p, dt)  # engaged after its first, disengaged tick: the ECUs arm on the edge
    control_every = max(1, round(CONTROL_PERIOD / dt))
    counters = {"frames": 0, "perception_errors": 0, "control_steps": 0, "stop_requests": 0, "mpc_fallbacks": 0}
    notes: list[str] = []
    steps = Steps()
    perception: PerceptionOutput | None = None
    request: ActuatorRequest | None = None
    failures = 0
    reason = ""
    outcome = Outcome.TIMEOUT
    cause = Cause.TIMEOUT  # why it ended: the outcome, refined (the report's per-cause table)
    hit: Collision | None = None
    odo = plant.odometry()
    # a method that never looks at the pixels (the reference drivers) gets no rendered frame: the
    # same frame times, a third of the trial's work less
    looks = bool(getattr(policy, "uses_camera_image", True))
    image: Image = np.zeros((1, 1, 3), dtype=np.uint8)
    standstill = StandstillJudge(world)  # the end rules shared with the real-time simulator
    s, t = 0.0, 0.0
    n_steps = math.ceil(max_time / dt)
    for k in range(n_steps + 1):
        t = k * dt
        pose = plant.pose
        s, judged = world.judge(*pose, t, s_hint=s)
        if judged is not Outcome.RUNNING:
            outcome = judged
            hit = world.collision(*pose, t) if judged is Outcome.COLLISION else None
            cause = hit.cause if hit is not None else default_cause(judged)
            break
        ended = standstill.update(powertrain.speed, s, dt)
        if ended is Cause.STOPPED_BEFORE_BLOCK:
            outcome, cause = Outcome.STOPPED, ended  # the right answer before a block
            break
        if standstill.still_s >= STILL_S and envelope.state is EngagementState.SAFE_STOP:
            notes.append(f"t {t:.2f} s: standstill after the minimum-risk stop")
            cause = Cause.SAFE_STOP
            break
        if ended is Cause.STALL:
            notes.append(f"t {t:.2f} s: stalled ({STALL_S:.0f} s standing, nothing blocking)")
            cause = ended
            break
        if k == n_steps:
            break
        state = VehicleState(t, odo.x, odo.y, odo.heading, odo.speed, odo.yaw_rate, steering.angle)
        if counters["frames"] <= t * camera_hz + 1e-9:  # a camera frame is due
            if looks:
                rendered = camera.render_world(world, pose, t, counters["frames"])
                height, width = rendered.shape[:2]  # decoded as the daemon decodes the camera's JPEG
                image = decode_camera_frame(policy, encode_jpeg(rendered), "jpeg", width, height)
            counters["frames"] += 1
            try:
                out = policy.perceive(image, t, state, view)
                if not (math.isfinite(out.c) and math.isfinite(out.w)):
                    raise ValueError(f"non-finite output c={out.c} w={out.w}")
                perception, failures = out, 0
                if on_frame is not None:
                    on_frame(policy, t, state, out)
            except Exception as exc:  # the daemon's rule: counted; a run of them stops the vehicle
                counters["perception_errors"] += 1
                failures += 1
                if failures == PERCEPTION_FAILURES:
                    notes.append(f"t {t:.2f} s: perception failing ({type(exc).__name__}: {exc})")
                    envelope.degrade("perception failing")
        if k % control_every == 0:
            ctrl = policy.control(state, view, perception)
            counters["control_steps"] += 1
            if ctrl.mpc is not None and ctrl.mpc.fallback:
                counters["mpc_fallbacks"] += 1
            if ctrl.stop_requested and perception is not None and envelope.state is EngagementState.ENGAGED:
                counters["stop_requests"] += 1
                notes.append(f"t {t:.2f} s: stop requested ({ctrl.note or 'controller'})")
                envelope.degrade(ctrl.note or "controller requested a stop")
            finite = math.isfinite(ctrl.steer) and math.isfinite(ctrl.speed)
            request = ActuatorRequest(ctrl.steer, ctrl.speed) if finite else None
            steps.rows.append((t, *pose, powertrain.speed, steering.angle))
            steps.c.append(ctrl.c if perception is not None else math.nan)
            perceive_s = perception.compute_s if perception is not None else 0.0
            steps.ms.append(1e3 * (perceive_s + ctrl.compute_s))
            steps.desired.append(implied_desired(ctrl, state, p))
        if k == 1:
            envelope.engage(steering.angle, powertrain.speed)
        cmd = envelope.step(request)
        reason = cmd.reason
        _, odo = ecus.step(plant, t, cmd.enable, cmd.steer_angle, cmd.speed)
    if envelope.state is not EngagementState.ENGAGED:
        notes.append(f"envelope {envelope.state.name}: {reason}")
    extra: dict[str, object] = {
        "fast": True,
        "vehicle": p.name,
        "distance": float(min(s, rd.length)),
        "route_length": rd.length,
        "duration": t,
        "wall_s": time.perf_counter() - wall0,
        "counters": counters,
        "notes": notes,
    }
    record = steps.record(policy_name, route, seed, outcome, extra)
    record.cause, record.hit = cause, hit
    return record
