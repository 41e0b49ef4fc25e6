"""The daemon's log and wire records of a control step and a perceived frame (pure functions).

`plan_message` is shared with `lvd replay rerun` (one definition: a re-run compares like with like),
`perception_record` with the re-run's perception child. No state, no threads: callable anywhere.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from bridge.record.log_format import LATENCY_TOPIC, PERCEPTION_TOPIC  # defined with the log's channels
from bridge.wire.messages import CameraFrame, PathPoint, Plan, SolverStats, StateSample
from control.policies.interface import ControlOutput, PerceptionOutput, VehicleState

__all__ = ["LATENCY_TOPIC", "PERCEPTION_TOPIC", "mpc_record", "perception_record", "plan_message", "state_sample"]


def state_sample(state: VehicleState) -> StateSample:
    """The `Plan`'s copy of the state a control step used."""
    return StateSample(
        stamp=state.stamp,
        x=state.x,
        y=state.y,
        heading=state.heading,
        speed=state.speed,
        yaw_rate=state.yaw_rate,
        steer=state.steer,
    )


def plan_message(out: ControlOutput, *, stamp: float, seq: int, policy: str, state: StateSample | None) -> Plan:
    """The `Plan` of one control step (the daemon's and `lvd replay rerun`'s: one definition, so a
    re-run compares like with like). A non-finite command is logged as a zero request that asked
    for the stop; non-finite paths are left empty."""

    def points(arr: np.ndarray[Any, Any]) -> tuple[PathPoint, ...]:
        if not np.isfinite(arr).all():
            return ()
        return tuple(PathPoint(x=x, y=y, heading=h) for x, y, h in arr.tolist())  # tolist: Python floats

    stats = out.mpc
    finite = math.isfinite(out.steer) and math.isfinite(out.speed)
    solver = SolverStats(
        status="none" if stats is None else stats.status,
        iterations=0 if stats is None else stats.qp_iterations,
        solve_time_ms=1e3 * (out.compute_s if stats is None else stats.solve_time_s),
        cost=0.0 if stats is None or not math.isfinite(stats.cost) else stats.cost,
        max_violation=0.0 if stats is None or not math.isfinite(stats.max_violation) else max(0.0, stats.max_violation),
        fallback=False if stats is None else stats.fallback,
    )
    return Plan(
        stamp=stamp,
        seq=seq,
        frame_stamp=0.0 if out.frame_stamp is None else out.frame_stamp,
        curvature=out.c if math.isfinite(out.c) else 0.0,
        width=min(1.0, max(0.0, out.w)) if math.isfinite(out.w) else 0.0,
        desired_path=points(out.desired),
        predicted_path=points(out.predicted),
        q_diag=out.q_diag,
        r_diag=out.r_diag,
        solver=solver,
        policy=policy,
        state=state,
        steer_cmd=out.steer if finite else 0.0,
        speed_cmd=out.speed if finite else 0.0,
        stop_requested=out.stop_requested or not finite,
        note=out.note if finite else f"non-finite command ({out.note or 'no reason given'})",
    )


def perception_record(frame: CameraFrame, state: VehicleState, out: PerceptionOutput, done: float) -> dict[str, Any]:
    return {
        "frame_stamp": frame.stamp,
        "frame_seq": frame.seq,
        "state": {
            "stamp": state.stamp,
            "x": state.x,
            "y": state.y,
            "heading": state.heading,
            "speed": state.speed,
            "yaw_rate": state.yaw_rate,
            "steer": state.steer,
        },
        "c": out.c,
        "w": out.w,
        "steer": out.steer,
        "obstacles": [[float(v) for v in row] for row in out.obstacles],
        "obstacles_stamp": None if out.sighting is None else out.sighting.stamp,
        "scores": None if out.scores is None else [float(v) for v in out.scores],
        "compute_ms": 1e3 * out.compute_s,
        "fresh": out.fresh,
        "latency_ms": 1e3 * (done - frame.stamp),
    }


def mpc_record(out: ControlOutput) -> dict[str, Any]:
    stats = out.mpc
    assert stats is not None

    def num(x: float) -> float | None:
        return x if math.isfinite(x) else None

    return {
        "stamp": out.stamp,
        "solve_time_ms": 1e3 * stats.solve_time_s,
        "qp_iterations": stats.qp_iterations,
        "sqp_iterations": stats.sqp_iterations,
        "status": stats.status,
        "cost": num(stats.cost),
        "max_violation": num(stats.max_violation),
        "max_slack": num(stats.max_slack),
        "fallback": stats.fallback,
        "fallback_reason": stats.fallback_reason,
        "consecutive_failures": stats.consecutive_failures,
        "stop_requested": stats.stop_requested,
        "caps_relaxed": stats.caps_relaxed,
        # LVD-NMPC with candidates: the one driven and what they were built from (the log's scene)
        "candidate": None if out.candidate is None else dataclasses.asdict(out.candidate),
    }
