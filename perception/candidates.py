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
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.route_line import Polyline, frenet, frenet_to_world, polyline, sample
from vehicle.camera import CameraGeometry, sight_range
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]
# score units per logit: the network learns the teacher's scores through a softmax at this
# temperature (`perception.train.candidate_scores.soft_targets`), so its logits are scores / T
# plus an offset; times T they are differences of scores again (a hit costs >= 1)
SCORE_TEMPERATURE = 0.1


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
    # level 1, the allowed speed (`allowed_speed`):
    lat_accel: float = 2.5  # m/s^2 on the route's curves, at most half of max_decel (the expert's)
    sight_decel: float = 0.8  # of max_decel: the stop within the seen road (the camera-limited expert's)
    standoff: float = 1.0  # vehicle lengths left short of the end of the seen road
    sight: float | None = None  # m the camera is trusted to see; None: `vehicle.camera.sight_range`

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
    ramp: FloatArray  # [K] m of arc length over which each moves from d0 to its offset

    def __len__(self) -> int:
        return len(self.offset)

    def index(self, offset: float, level: float) -> int:
        """The candidate nearest to (offset, level)."""
        return int(np.argmin(np.abs(self.offset - offset) + 10.0 * np.abs(self.level - level)))


def candidate_settings(saved: object) -> CandidateSettings | None:
    """The settings a weight file's `route_candidates` metadata records (`dataclasses.asdict` of
    them), None where it records none (weights that drive the curvature path). TypeError or
    ValueError for a malformed record."""
    if saved is None or saved is False:
        return None
    if not isinstance(saved, dict):
        raise TypeError(f"route_candidates must be a mapping of CandidateSettings, got {type(saved).__name__}")
    fields: dict[str, Any] = {str(k): tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
    return CandidateSettings(**fields)


def candidate_grid(cfg: CandidateSettings) -> tuple[FloatArray, FloatArray]:
    """[K] target offsets and [K] speed levels, offset-major (the candidates' order)."""
    offsets = np.repeat(np.asarray(cfg.offsets, dtype=float), len(cfg.levels))
    levels = np.tile(np.asarray(cfg.levels, dtype=float), len(cfg.offsets))
    return offsets, levels


def candidate_descriptors(settings: CandidateSettings | None = None) -> FloatArray:
    """[K, 2] what the Q-function is told of each candidate, in `build_candidates`' order: the target
    offset over the largest one and the speed level mapped to [-1, 1] (-1: the stop)."""
    offsets, levels = candidate_grid(settings or CandidateSettings())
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


def sight_of(settings: CandidateSettings, params: VehicleParams) -> float:
    """m: the settings' sight, else the vehicle's camera's (`vehicle.camera.sight_range`)."""
    return settings.sight if settings.sight is not None else sight_range(params)


def allowed_speed(
    route_xy: ArrayLike,
    pose: ArrayLike,
    speed: float,
    speed_limit: float | None,
    params: VehicleParams,
    settings: CandidateSettings | None = None,
    camera: CameraGeometry | None = None,
) -> float:
    """m/s: the candidates' level 1 for the car at `pose` (world frame) driving at `speed` (m/s) on
    the route `route_xy`, the lowest of
    - the route's speed limit (`speed_limit`; None: none) and the car's top speed,
    - the curves ahead: sqrt(lat_accel / |curvature|), braked to at the planning deceleration,
    - the road the camera shows (`camera`, default the vehicle's; `vehicle.camera.sight_range`):
      a stop at `sight_decel` of max_decel, after the speed loop's lag, `standoff` lengths short of
      the first point of the route ahead (on the car's current offset) outside the field of view or
      beyond sight. An open route's end counts as seen (the goal is on the map).
    Training's labels and the policy use this one function, so that level 1 means the same to both."""
    cfg = settings or CandidateSettings()
    p = np.asarray(pose, dtype=float).reshape(-1)
    line = polyline(route_xy)
    s0, d0 = frenet(line, float(p[0]), float(p[1]))
    v_top = min(params.max_speed, speed_limit if speed_limit is not None else math.inf)
    a_brake = cfg.brake_fraction * params.max_decel
    a_lat = min(cfg.lat_accel, 0.5 * params.max_decel)
    sight = sight_of(cfg, params)
    step = 0.25 * params.length  # m between the samples ahead
    front = s0 + 0.5 * params.length
    reach = max(sight, v_top**2 / (2.0 * a_brake)) + step
    arc = front + np.arange(0.0, reach + step, step)
    # curvature: of the circle through the route's points a chord either side (the polyline's
    # segment headings are too coarse on a finely sampled curve)
    chord = max(step, 0.5 * params.length)
    p0, p1, p2 = sample(line, arc - chord), sample(line, arc), sample(line, arc + chord)
    a, b = p1 - p0, p2 - p1
    cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    lengths = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(p2 - p0, axis=1)
    kappa = 2.0 * cross / np.maximum(lengths, 1e-12)
    v_curve = np.sqrt(a_lat / np.maximum(kappa, 1e-9))
    cap = min(v_top, float(np.min(np.sqrt(v_curve**2 + 2.0 * a_brake * (arc - front)))))
    cam = camera or CameraGeometry.for_vehicle(params)
    near = arc <= front + sight + step
    ahead = arc[near]
    pts = frenet_to_world(line, ahead, d0)
    past_end = None if line.closed else ahead > float(line.cum[-1])
    seen = cam.visible_distance(pts[:, :2], ahead, (float(p[0]), float(p[1]), float(p[2])), sight, past_end)
    if past_end is None or not (bool(past_end[-1]) and seen >= float(ahead[-1] - ahead[0])):
        cap = min(cap, _stop_within(seen, speed, params, cfg)[0])
    return max(0.0, cap)


def _stop_within(distance: float, speed: float, params: VehicleParams, cfg: CandidateSettings) -> tuple[float, float]:
    """(the highest speed m/s from which the car stops at `sight_decel` of max_decel, after the speed
    loop's lag, `standoff` lengths short of `distance` m ahead; the gap m left for braking from
    `speed` m/s)."""
    gap = distance - cfg.standoff * params.length - max(0.0, speed) * params.speed_time_constant
    return math.sqrt(2.0 * cfg.sight_decel * params.max_decel * max(0.0, gap)), gap


def free_speed_cap(
    free: float, speed: float, params: VehicleParams, settings: CandidateSettings | None = None
) -> tuple[float, float]:
    """(cap m/s, brake fraction): the highest speed from which the car stops at `sight_decel` of
    max_decel, after the speed loop's lag, `standoff` lengths short of an obstacle `free` m ahead on
    the offset driven (its free distance: `perception.train.candidate_scores.free_distances`, the
    network's free-distance head live), allowed_speed's stop within the seen road with the obstacle
    as the end of it; and the share of max_decel (at least `brake_fraction`, at most 1) that stops
    the car from `speed` (m/s) within that gap, for the driven candidate's speed profile. A free
    distance that is not finite: no cap (inf) and the planning deceleration."""
    cfg = settings or CandidateSettings()
    if not math.isfinite(free):
        return math.inf, cfg.brake_fraction
    v = max(0.0, speed)
    cap, gap = _stop_within(free, v, params, cfg)
    if v <= cap:
        return cap, cfg.brake_fraction
    need = v * v / (2.0 * max(gap, 1e-3)) / params.max_decel
    return cap, min(1.0, max(cfg.brake_fraction, need))


def manoeuvre(
    line: Polyline, s: FloatArray, start_s: float, start_d: float, target: ArrayLike, length: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The lateral move from offset `start_d` at arc length `start_s` to `target` over `length` m
    (the raised-cosine ramp; m, left positive) at the arc lengths `s` [..., n]: (lateral offsets
    [..., n], world-frame path [..., n, 3] whose heading is the route's plus the move's angle).
    `build_candidates` starts every move at the car; the policy keeps the chosen one's start while
    its target holds, so the car does not restart the ramp (flat at its start) every tick."""
    tgt = np.asarray(target, dtype=float)
    ln = np.asarray(length, dtype=float)
    u = (s - start_s) / ln
    lateral: FloatArray = start_d + (tgt - start_d) * lateral_ramp(u)
    path = frenet_to_world(line, s.ravel(), lateral.ravel()).reshape(*s.shape, 3)
    slope = (tgt - start_d) * 0.5 * np.pi * np.sin(np.pi * np.clip(u, 0.0, 1.0)) / ln  # d lateral / d s
    path[..., 2] += np.where((u > 0.0) & (u < 1.0), np.arctan(slope), 0.0)
    return lateral, path


def build_candidates(
    route_xy: ArrayLike,
    pose: ArrayLike,
    speed: float,
    allowed_speed: float,
    params: VehicleParams,
    settings: CandidateSettings | None = None,
    only: int | None = None,
) -> Candidates:
    """The candidates from the car at `pose` (world frame) driving at `speed` (m/s) on the route
    `route_xy` ([K, 2] world frame), where `allowed_speed` (m/s: the route's limit, the curve's,
    the car's top speed, whichever is lowest) is level 1. `only`: just candidate `only` (the one
    being driven; a `Candidates` of one, the same numbers as that row of all of them). ValueError
    for a non-finite input or an index out of range."""
    cfg = settings or CandidateSettings()
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.shape[0] < 3 or not np.all(np.isfinite(p[:3])) or not math.isfinite(speed) or not math.isfinite(allowed_speed):
        raise ValueError(f"build_candidates needs a finite pose and speeds, got {p}, {speed}, {allowed_speed}")
    line = polyline(route_xy)
    s0, d0 = frenet(line, float(p[0]), float(p[1]))
    v0, v_top = max(0.0, speed), max(0.0, allowed_speed)
    offsets, levels = candidate_grid(cfg)
    if only is not None:
        if not 0 <= only < len(offsets):
            raise ValueError(f"candidate {only} of {len(offsets)}")
        offsets, levels = offsets[only : only + 1], levels[only : only + 1]
    n, dt = cfg.steps, cfg.dt
    speeds = np.stack(
        [speed_profile(v0, lv * v_top, n, dt, params.max_accel, cfg.brake_fraction * params.max_decel) for lv in levels]
    )
    # arc length travelled: trapezoids between the speeds at the step ends (v0 at t)
    ds = 0.5 * dt * (speeds + np.concatenate((np.full((len(levels), 1), v0), speeds[:, :-1]), axis=1))
    travelled = np.cumsum(ds, axis=1)
    ramp = np.maximum(cfg.min_ramp * params.length, cfg.ramp_time * np.maximum(v0, levels * v_top))  # [K] m
    s = s0 + travelled
    lateral, path = manoeuvre(line, s, s0, d0, offsets[:, None], ramp[:, None])
    # The profile's speeds are the car's along its own path: an offset beside a curve's centre and the
    # move's slope make that path longer or shorter than the route's arc length (1 - curvature x
    # offset: +6 % at 1.75 m outside an R 30 m bend), so each step's arc length is scaled by the
    # first pass's ratio of the step wanted to the step got. Unscaled, the MPC tracked the faster
    # points and the next profile started from its command: on the outside of a bend the car sped up past the
    # curve's limit (10 -> 15 m/s on R 30 m) and left the road.
    start = frenet_to_world(line, np.array([s0]), np.array([d0]))[0, :2]
    steps = np.diff(np.concatenate((np.broadcast_to(start, (len(levels), 1, 2)), path[..., :2]), axis=1), axis=1)
    length = np.linalg.norm(steps, axis=2)  # [K, n] m of path per step
    s = s0 + np.cumsum(ds * np.where(length > 1e-9, ds / np.maximum(length, 1e-9), 1.0), axis=1)
    lateral, path = manoeuvre(line, s, s0, d0, offsets[:, None], ramp[:, None])
    return Candidates(offsets, levels, s, lateral, speeds, path, s0, d0, ramp)


__all__ = [
    "SCORE_TEMPERATURE",
    "CandidateSettings",
    "Candidates",
    "allowed_speed",
    "build_candidates",
    "candidate_descriptors",
    "candidate_grid",
    "candidate_settings",
    "free_speed_cap",
    "lateral_ramp",
    "manoeuvre",
    "sight_of",
    "speed_profile",
]
