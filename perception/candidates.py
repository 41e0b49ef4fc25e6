"""Route-relative candidate trajectories: the paper's set of desired trajectories z_d, among which
the learned Q-function picks the one to drive.

Each candidate is a lateral target offset from the route's centreline (left positive) and a speed
level, shaped like the privileged expert's manoeuvres (`vehicle.sim.expert.Expert.lateral_plan`):
the lateral offset moves from where the car is to the target on a raised-cosine ramp over
`ramp_time` s of driving (at least `min_ramp` vehicle lengths), while the speed moves from the
current speed towards `level * allowed` within the car's acceleration and a comfortable share of its
deceleration (level 0: a stop). One function, `build_candidates`, makes them for training, the
evaluation, the ablation and the daemon, so that what the network scores is what the car drives.

Frames: world (map) frame poses (x, y, heading); the route is its world-frame polyline [K, 2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.route_line import frenet, frenet_to_world, polyline
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CandidateSettings:
    # m, target lateral offsets from the centreline (left positive): across a 3.5 m lane and its
    # neighbour, where the expert's sidesteps of 1-2.5 m land
    offsets: tuple[float, ...] = (-2.5, -1.75, -1.0, -0.5, 0.0, 0.5, 1.0, 1.75, 2.5)
    levels: tuple[float, ...] = (1.0, 0.66, 0.33, 0.0)  # fractions of the allowed speed; 0: stop
    horizon: float = 3.0  # s, the MPC's
    steps: int = 30  # points: one per 0.1 s, the MPC's
    ramp_time: float = 2.0  # s of driving for the lateral move (the expert's ramp_time)
    min_ramp: float = 4.0  # vehicle lengths: the shortest lateral move (the expert's)
    brake_fraction: float = 0.45  # of max_decel: the planning deceleration (the expert's)

    def __post_init__(self) -> None:
        if not self.offsets or not self.levels:
            raise ValueError("CandidateSettings needs at least one offset and one speed level")
        if any(not 0.0 <= lv <= 1.0 for lv in self.levels):
            raise ValueError(f"speed levels are fractions in [0, 1], got {self.levels}")
        if self.steps < 2 or self.horizon <= 0.0 or self.ramp_time <= 0.0 or self.min_ramp <= 0.0:
            raise ValueError("CandidateSettings needs steps >= 2 and positive horizon, ramp_time, min_ramp")
        if not 0.0 < self.brake_fraction <= 1.0:
            raise ValueError(f"brake_fraction must be in (0, 1], got {self.brake_fraction}")

    @property
    def count(self) -> int:
        return len(self.offsets) * len(self.levels)

    @property
    def dt(self) -> float:
        return self.horizon / self.steps


@dataclass(frozen=True)
class Candidates:
    """K = len(offsets) * len(levels) candidates, offset-major (candidate k: offset k // L, level k % L)."""

    offset: FloatArray  # [K] m, lateral target
    level: FloatArray  # [K] fraction of the allowed speed
    s: FloatArray  # [K, n] m, arc length along the route of each point
    lateral: FloatArray  # [K, n] m, lateral offset of each point (left positive)
    speed: FloatArray  # [K, n] m/s at each point
    path: FloatArray  # [K, n, 3] world-frame (x, y, heading): z_d, one point per dt from t + dt
    s0: float  # m, the car's arc length
    d0: float  # m, the car's lateral offset

    def __len__(self) -> int:
        return len(self.offset)

    def index(self, offset: float, level: float) -> int:
        """The candidate nearest to (offset, level)."""
        return int(np.argmin(np.abs(self.offset - offset) + 10.0 * np.abs(self.level - level)))


def _grid(cfg: CandidateSettings) -> tuple[FloatArray, FloatArray]:
    """[K] target offsets and [K] speed levels, offset-major (the candidates' order)."""
    offsets = np.repeat(np.asarray(cfg.offsets, dtype=float), len(cfg.levels))
    levels = np.tile(np.asarray(cfg.levels, dtype=float), len(cfg.offsets))
    return offsets, levels


def candidate_descriptors(settings: CandidateSettings | None = None) -> FloatArray:
    """[K, 2] what the Q-function is told of each candidate, in `build_candidates`' order: the target
    offset over the largest one and the speed level mapped to [-1, 1] (-1: the stop)."""
    offsets, levels = _grid(settings or CandidateSettings())
    reach = max(float(np.max(np.abs(offsets))), 1e-9)
    out: FloatArray = np.stack((offsets / reach, 2.0 * levels - 1.0), axis=-1)
    return out


def lateral_ramp(u: ArrayLike) -> FloatArray:
    """The raised-cosine blend 0 -> 1 over u in [0, 1] (0 before, 1 after): zero slope at both ends."""
    out: FloatArray = 0.5 - 0.5 * np.cos(np.pi * np.clip(np.asarray(u, dtype=float), 0.0, 1.0))
    return out


def speed_profile(v0: float, target: float, n: int, dt: float, accel: float, decel: float) -> FloatArray:
    """[n] speeds at t + dt .. t + n dt moving from v0 to target at most `accel` up, `decel` down."""
    k = np.arange(1, n + 1) * dt
    out: FloatArray = np.where(target >= v0, np.minimum(target, v0 + accel * k), np.maximum(target, v0 - decel * k))
    return np.maximum(out, 0.0)


def build_candidates(
    route_xy: ArrayLike,
    pose: ArrayLike,
    speed: float,
    allowed_speed: float,
    params: VehicleParams,
    settings: CandidateSettings | None = None,
) -> Candidates:
    """The candidates from the car at `pose` (world frame) driving at `speed` (m/s) on the route
    `route_xy` ([K, 2] world frame), where `allowed_speed` (m/s: the route's limit, the curve's,
    the car's top speed, whichever is lowest) is level 1. ValueError for a non-finite input."""
    cfg = settings or CandidateSettings()
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.shape[0] < 3 or not np.all(np.isfinite(p[:3])) or not math.isfinite(speed) or not math.isfinite(allowed_speed):
        raise ValueError(f"build_candidates needs a finite pose and speeds, got {p}, {speed}, {allowed_speed}")
    line = polyline(route_xy)
    s0, d0 = frenet(line, float(p[0]), float(p[1]))
    v0, v_top = max(0.0, speed), max(0.0, allowed_speed)
    offsets, levels = _grid(cfg)
    n, dt = cfg.steps, cfg.dt
    speeds = np.stack(
        [speed_profile(v0, lv * v_top, n, dt, params.max_accel, cfg.brake_fraction * params.max_decel) for lv in levels]
    )
    # arc length travelled: trapezoids between the speeds at the step ends (v0 at t)
    ds = 0.5 * dt * (speeds + np.concatenate((np.full((len(levels), 1), v0), speeds[:, :-1]), axis=1))
    travelled = np.cumsum(ds, axis=1)
    ramp = np.maximum(cfg.min_ramp * params.length, cfg.ramp_time * np.maximum(v0, levels * v_top))  # [K] m
    lateral = d0 + (offsets - d0)[:, None] * lateral_ramp(travelled / ramp[:, None])
    s = s0 + travelled
    path = frenet_to_world(line, s.ravel(), lateral.ravel()).reshape(len(levels), n, 3)
    # heading: the route's plus the angle of the lateral move (d lateral / d arc length)
    slope = (offsets - d0)[:, None] * 0.5 * np.pi * np.sin(np.pi * np.clip(travelled / ramp[:, None], 0.0, 1.0))
    inside = (travelled > 0.0) & (travelled < ramp[:, None])
    path[..., 2] += np.where(inside, np.arctan(slope / ramp[:, None]), 0.0)
    return Candidates(offsets, levels, s, lateral, speeds, path, s0, d0)


__all__ = [
    "CandidateSettings",
    "Candidates",
    "build_candidates",
    "candidate_descriptors",
    "lateral_ramp",
    "speed_profile",
]
