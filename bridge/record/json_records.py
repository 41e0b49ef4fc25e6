"""The JSON channels that are dicts, not wire messages (`LogWriter.write_json`): their pydantic models.

The models describe the records the daemon and `lvd replay rerun` write (`bridge.daemon.records`,
`bridge.daemon.latency`); their JSON Schemas are embedded in the log, so Foxglove and any MCAP
reader know every field. The writer does not validate each record against them (that would cost
the writer thread a model per record); `tests/bridge/record/test_scene.py` checks that real
records validate, and the reader still hands out plain dicts.
"""

from __future__ import annotations

from functools import cache
from typing import Any, Final

from pydantic import BaseModel, ConfigDict, Field

from bridge.wire.messages import StateSample


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Perception(_Record):
    """One camera frame's perception: the state paired with it and the vision output."""

    frame_stamp: float = Field(description="source stamp of the camera frame, s since the epoch")
    frame_seq: int = Field(ge=0, description="the camera frame's sequence number")
    state: StateSample = Field(description="the vehicle state the policy paired with the frame")
    c: float = Field(description="road curvature estimate, 1/m")
    w: float = Field(ge=0.0, le=1.0, description="traversable width / speed fraction, 0..1")
    steer: float | None = Field(description="PilotNet: the network's steering angle, rad; else null")
    obstacles: list[list[float]] = Field(
        description="DWA-NMPC, LVD-NMPC's detector check: the camera detector's obstacles [x, y, radius] (m, map frame)"
    )
    obstacles_stamp: float | None = Field(
        default=None,
        description="source stamp of the frame the obstacles were found in where not this one (LVD-NMPC's "
        "detector check runs a frame behind the network), s since the epoch; null: this frame's",
    )
    scores: list[float] | None = Field(description="LVD-NMPC: the route-relative candidates' learned scores")
    compute_ms: float = Field(ge=0.0, description="time of the perception stage, ms")
    fresh: bool = Field(description="false: the network skipped this frame, values repeated")
    latency_ms: float = Field(description="camera frame stamp -> perception done, ms")


class CandidateDrive(_Record):
    """LVD-NMPC's candidate driven at a control step and the inputs the candidates were built from."""

    index: int = Field(ge=0, description="the candidate driven (offset-major: offset index * levels + level index)")
    x: float = Field(description="the pose the candidates start from, m (map frame)")
    y: float = Field(description="m (map frame)")
    heading: float = Field(description="rad")
    speed: float = Field(description="the speed the candidates start from (the last command, lagged), m/s")
    allowed: float = Field(description="the candidates' level 1, the allowed speed, m/s")


class MpcStats(_Record):
    """One control step's MPC solve."""

    stamp: float = Field(description="source stamp of the odometry the step used, s")
    solve_time_ms: float = Field(ge=0.0, description="solve time, ms")
    qp_iterations: int = Field(ge=0, description="OSQP iterations, all SQP iterations together")
    sqp_iterations: int = Field(ge=0, description="sequential linearisations")
    status: str = Field(description="OSQP status text, or fallback / stop")
    cost: float | None = Field(description="objective value (null when not finite)")
    max_violation: float | None = Field(description="largest constraint violation")
    max_slack: float | None = Field(description="largest slack of the softened constraints")
    fallback: bool = Field(description="the shifted previous solution was used")
    fallback_reason: str | None = Field(description="why it fell back")
    consecutive_failures: int = Field(ge=0, description="failed solves in a row")
    stop_requested: bool = Field(description="the MPC asked for the minimum-risk stop")
    caps_relaxed: bool = Field(
        default=False,
        description="the plan beyond its first input ignored the speed caps (their QP ran past caps_max_iter)",
    )
    candidate: CandidateDrive | None = Field(
        default=None, description="LVD-NMPC with candidates: the one driven (none: another policy, an older log)"
    )


class Latency(_Record):
    """One camera frame whose command reached CAN: the stage latencies from the frame's stamp."""

    frame_stamp: float = Field(description="source stamp of the camera frame, s since the epoch")
    vision_ms: float = Field(ge=0.0, description="frame -> vision output, ms")
    mpc_ms: float = Field(description="frame -> MPC command, ms")
    can_ms: float = Field(description="frame -> CAN frame sent, ms")
    steer: float = Field(description="front-wheel angle sent, rad")
    speed: float = Field(ge=0.0, description="target speed sent, m/s")


RECORD_MODELS: Final[dict[str, type[BaseModel]]] = {
    "lvd.Perception": Perception,
    "lvd.MpcStats": MpcStats,
    "lvd.Latency": Latency,
}


@cache
def record_schema(schema_name: str) -> dict[str, Any] | None:
    """The JSON Schema of a named record (None for a name without a model here)."""
    model = RECORD_MODELS.get(schema_name)
    return None if model is None else model.model_json_schema()
