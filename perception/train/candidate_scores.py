"""The teacher's scores of the route-relative candidates (`perception.candidates`), from the
simulator's truth: what the network's Q head learns to rank.

Each candidate is followed point by point (t + dt .. t + n dt) in the road's Frenet frame against
the obstacles where they will be then (static boxes; the other cars moving as the world moves
them), and scored

    score = progress - COLLISION * hit - OFF_ROAD * off - CLEARANCE * exp(-gap / CLEARANCE_SCALE)
            - DEVIATION * |offset| / max |offset|

with progress the arc length gained over the most any candidate that stays clear of obstacles and
on the road gains in the horizon (0..1; what the allowed speed gains where none does); a pass
closer than HIT_MARGIN of the car's width to an obstacle counts as a hit;
hit / off between 0.5 and 1 where the candidate meets an obstacle or leaves the road (1 at its
first point, 0.5 at its last: the earlier, the heavier, and any hit costs more than all
progress); gap the smallest lateral clearance to an obstacle alongside (m); the deviation term
keeps the lane centre first where nothing is in the way (at the softmax's temperature a metre
off costs a factor of e^1.2 in the target: the learner is not told that every offset of an
empty road is as good). A candidate that cannot stop, from its last point at the planning
deceleration, short of a static obstacle on its line counts as hitting it at its last point:
where the road is blocked every moving candidate hits, and the stops that halt short of the
block score best. Only the obstacles within `sight` of the car's front count: the teacher must
not rank on what a camera of the detector's range could not have shown. `soft_targets` turns the scores into a
distribution over the candidates (a softmax at `TEMPERATURE`), so the network learns a ranking,
not an average of left and right.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from perception.candidates import (
    SCORE_TEMPERATURE,
    Candidates,
    CandidateSettings,
    allowed_speed,
    build_candidates,
    sight_of,
)
from perception.free_space import COLLISION, HIT_MARGIN, OFF_ROAD, Span, charge, free_along, stop_meets
from vehicle.params import VehicleParams
from vehicle.sim.routes import Road
from vehicle.sim.world import World

FloatArray = NDArray[np.float64]

# COLLISION and OFF_ROAD (perception.free_space): lost by a candidate that hits an obstacle or
# leaves the road at its first point
CLEARANCE = 0.3  # lost at zero lateral clearance alongside an obstacle
CLEARANCE_SCALE = 0.5  # m: the clearance penalty falls by 1/e per half metre
DEVIATION = 0.3  # lost at the widest offset: the lane centre wins, clearly at the softmax temperature
TEMPERATURE = SCORE_TEMPERATURE  # of the softmax over scores
DECISION_MARGIN = 0.3  # score units: where the lane centre at full speed is this much worse, a decision frame
FREE_RANGE = 35.0  # m: the free distances' default sight (the driven candidates' `--sight`)
# HIT_MARGIN (perception.free_space): a pass closer than that share of the car's width counts as a
# hit; with a zero margin the teacher ranked first passes that the car then grazed


class _Obstacles:
    """A world's obstacles in the road's Frenet frame: the static boxes projected once, the other
    cars from their own arc length and lateral offset at the time asked."""

    def __init__(self, world: World) -> None:
        self.world = world
        road = world.road
        self.static: list[Span] = []
        for ob in world.static:
            corners = ob.box.corners()
            proj = road.project(corners[:, 0], corners[:, 1], s_hint=ob.s, window=4.0 * world.params.length)
            self.static.append(
                Span(float(proj.s.min()), float(proj.s.max()), float(proj.lateral.min()), float(proj.lateral.max()))
            )

    def spans(self, t: float, s_near: float, reach: float, moving: bool = True, seen: float = np.inf) -> list[Span]:
        """The obstacles (with `moving`, the other cars too) within [s_near - reach, s_near + 2 reach]
        at t whose near end lies at most `seen` m beyond s_near (m)."""
        lo, hi = s_near - reach, min(s_near + 2.0 * reach, s_near + seen)
        out = [sp for sp in self.static if sp.s_hi >= lo and sp.s_lo <= hi]
        if moving:
            road = self.world.road
            for car in self.world.dynamic:
                if not car.active(road, t):
                    continue
                s_c = car.s_at(t)
                d_c = car.lateral_at(s_c)
                sp = Span(s_c - 0.5 * car.length, s_c + 0.5 * car.length, d_c - 0.5 * car.width, d_c + 0.5 * car.width)
                if sp.s_hi >= lo and sp.s_lo <= hi:
                    out.append(sp)
        return out


class CandidateScorer:
    """`score_candidates` for one world, its static obstacles projected once (a dataset scores every
    frame of an episode on the same world)."""

    def __init__(self, world: World, sight: float = np.inf) -> None:
        self.world = world
        self.sight = sight
        self._obstacles = _Obstacles(world)

    def score(self, cand: Candidates, t: float, allowed_speed: float, dt: float, brake: float) -> FloatArray:
        return _score(self.world, self._obstacles, cand, t, allowed_speed, dt, brake, self.sight)

    def hits(self, cand: Candidates, t: float, dt: float, brake: float) -> NDArray[np.bool_]:
        """[K] whether each candidate meets an obstacle or leaves the road within its horizon (the
        hits that `score` charges COLLISION and OFF_ROAD for)."""
        hit, off, _ = _contacts(self.world, self._obstacles, cand, t, dt, brake, self.sight)
        out: NDArray[np.bool_] = np.isfinite(hit) | np.isfinite(off)
        return out

    def width(self, s0: float, t: float, ahead: float) -> float:
        """`traversable_width` at the car's arc length s0 (m), time t, over `ahead` m, within sight."""
        return traversable_width(self.world, self._obstacles, s0, t, ahead, self.sight)

    def free(self, cand: Candidates, t: float, reach: float = FREE_RANGE) -> FloatArray:
        """`free_distances` of the candidates' offsets at time t, within `reach` m."""
        return free_distances(self.world, self._obstacles, cand, t, reach)


def score_candidates(
    world: World, cand: Candidates, t: float, allowed_speed: float, dt: float, brake: float, sight: float = np.inf
) -> FloatArray:
    """[K] scores of the candidates built at time t (s) on `world` (module docstring); `dt` the
    candidates' point spacing (s), `allowed_speed` (m/s) their level 1, `brake` (m/s^2) the
    planning deceleration of the stop after the horizon. `sight` (m): only the obstacles whose
    near end lies at most this far beyond the car's front count (what a camera of that range could
    have shown; the teacher must not rank on what the learner cannot see)."""
    return _score(world, _Obstacles(world), cand, t, allowed_speed, dt, brake, sight)


def _contacts(
    world: World, obstacles: _Obstacles, cand: Candidates, t: float, dt: float, brake: float, sight: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """[K] each candidate's first point meeting an obstacle (hit) and leaving the road (off), inf
    where none, and its smallest lateral clearance alongside an obstacle (gap, m; inf: none)."""
    p = world.params
    k_count, n = cand.s.shape
    half_l, half_w = 0.5 * p.length, 0.5 * p.width
    tail = cand.speed[:, -1] ** 2 / (2.0 * brake)  # m, the stop after the last point
    reach = max(float(np.max(cand.s[:, -1] + tail) - cand.s0), p.length) + p.length
    hit = np.full(k_count, np.inf)  # index of the first colliding point
    off = np.full(k_count, np.inf)
    gap = np.full(k_count, np.inf)  # m, smallest lateral clearance alongside an obstacle
    half_road = 0.5 * world.road.width_at(cand.s)  # [K, n]
    beyond = np.abs(cand.lateral) + half_w > half_road
    seen = half_l + sight  # m beyond the car's centre (its arc length s0)
    margin = HIT_MARGIN * p.width  # m, a closer pass counts as a hit
    for i in range(n):
        off = np.where(beyond[:, i] & ~np.isfinite(off), i, off)
        for sp in obstacles.spans(t + (i + 1) * dt, cand.s0, reach, seen=seen):
            s_i, d_i = cand.s[:, i], cand.lateral[:, i]
            alongside = (s_i + half_l >= sp.s_lo) & (s_i - half_l <= sp.s_hi)
            # beyond the margin (< 0: overlap, or a pass too close to be sure of)
            clearance = np.maximum(sp.d_lo - (d_i + half_w), (d_i - half_w) - sp.d_hi) - margin
            overlap = alongside & (clearance < 0.0)
            hit = np.where(overlap & ~np.isfinite(hit), i, hit)
            gap = np.where(alongside & (clearance >= 0.0), np.minimum(gap, clearance), gap)
    for sp in obstacles.spans(t + n * dt, cand.s0, reach, moving=False, seen=seen):  # the stop after the horizon
        hit = np.where(stop_meets(cand, sp, p, tail) & ~np.isfinite(hit), n - 1, hit)
    return hit, off, gap


def _score(
    world: World,
    obstacles: _Obstacles,
    cand: Candidates,
    t: float,
    allowed_speed: float,
    dt: float,
    brake: float,
    sight: float,
) -> FloatArray:
    k_count, n = cand.s.shape
    hit, off, gap = _contacts(world, obstacles, cand, t, dt, brake, sight)
    # progress counts only up to the first hit (standing short of a block beats driving into it)
    last = np.where(np.isfinite(hit), np.maximum(hit - 1, -1), n - 1).astype(int)
    gained = np.where(last >= 0, cand.s[np.arange(k_count), np.maximum(last, 0)] - cand.s0, 0.0)
    # over the most a candidate that stays clear and on the road gains: from standstill every
    # candidate gains little of what the allowed speed would (the acceleration limits them), and
    # against that the stop and the start differed by less than the softmax's temperature (the
    # learner stalled); the allowed speed's gain where no candidate stays clear
    clear = ~np.isfinite(hit) & ~np.isfinite(off)
    ideal = float(np.max(gained[clear])) if clear.any() else allowed_speed * n * dt
    progress = np.clip(gained / max(ideal, 1e-6), 0.0, 1.0)
    weight_hit, weight_off = charge(hit, n), charge(off, n)
    near = np.where(np.isfinite(gap), np.exp(-np.nan_to_num(gap, posinf=0.0) / CLEARANCE_SCALE), 0.0)
    widest = max(float(np.max(np.abs(cand.offset))), 1e-6)
    deviation = DEVIATION * np.abs(cand.offset) / widest
    out: FloatArray = progress - COLLISION * weight_hit - OFF_ROAD * weight_off - CLEARANCE * near - deviation
    return out


def traversable_width(
    world: World, obstacles: _Obstacles | None, s0: float, t: float, ahead: float, sight: float = np.inf
) -> float:
    """The paper's w: the widest free lateral corridor of the road (m, between the edges and the
    obstacles whose arc-length extent meets [s0, s0 + ahead] at time t, those at most `sight` m
    ahead only) over the road's width there; 0 where no corridor admits the car (its width plus a
    tenth: the way is closed, the car must stop). An empty road: 1."""
    p = world.params
    obs = obstacles or _Obstacles(world)
    half_road = 0.5 * float(world.road.width_at(np.array([s0]))[0])
    lo, hi = s0 - 0.5 * p.length, s0 + ahead + 0.5 * p.length
    blocks = sorted(
        (max(sp.d_lo, -half_road), min(sp.d_hi, half_road))
        for sp in obs.spans(t, s0, ahead, seen=0.5 * p.length + sight)
        if sp.s_hi >= lo and sp.s_lo <= hi and sp.d_hi > -half_road and sp.d_lo < half_road
    )
    widest, edge = 0.0, -half_road
    for d_lo, d_hi in blocks:
        widest = max(widest, d_lo - edge)
        edge = max(edge, d_hi)
    widest = max(widest, half_road - edge)
    return 0.0 if widest < 1.1 * p.width else min(1.0, widest / (2.0 * half_road))


def free_distances(
    world: World, obstacles: _Obstacles | None, cand: Candidates, t: float, sight: float = FREE_RANGE
) -> FloatArray:
    """[O] m, one per offset of `cand` (ascending, the order of `candidate_grid`'s offsets): how far
    the car's centre can travel along the route, following that offset's lateral move (its
    level-1 candidate's ramp, the target held after it), before its footprint (widened by
    HIT_MARGIN of its width each side) meets an obstacle where it is at t (the other cars frozen
    where they are, so a lead car's gap) or leaves the road; `sight` (m, finite) where nothing
    within `sight` of the car's front is in the way. What the network's free-distance head learns
    and LVD-NMPC's speed cap (`perception.candidates.free_speed_cap`) reads."""
    p = world.params
    obs = obstacles or _Obstacles(world)
    spans = obs.spans(t, cand.s0, sight + p.length, seen=0.5 * p.length + sight) if np.isfinite(sight) else []
    return free_along(cand, spans, world.road.width_at, sight, p)


def soft_targets(scores: FloatArray, temperature: float = TEMPERATURE) -> FloatArray:
    """[K] softmax of the scores at `temperature`: the teacher's distribution over the candidates."""
    z = (np.asarray(scores, dtype=float) - np.max(scores)) / temperature
    e = np.exp(z)
    out: FloatArray = e / e.sum()
    return out


def soft_target_loss(logits: Tensor, targets: Tensor, weights: Tensor | None = None) -> Tensor:
    """Cross-entropy of the network's candidate scores logits [B, K] against the teacher's
    distributions targets [B, K] (rows of `soft_targets`): a ranking of the candidates, not an
    average of left and right. Minimal (the targets' entropy) where softmax(logits) = targets.
    `weights` [B]: each sample's weight (a weighted mean)."""
    if logits.shape != targets.shape or logits.dim() != 2:
        raise ValueError(
            f"soft_target_loss needs logits and targets [B, K] alike, got {tuple(logits.shape)}, {tuple(targets.shape)}"
        )
    per = -(targets * torch.log_softmax(logits, dim=-1)).sum(dim=-1)
    if weights is None:
        return per.mean()
    return (weights * per).sum() / weights.sum().clamp(min=1e-12)


def decision_weights(scores: Tensor, default: int, boost: float, margin: float = DECISION_MARGIN) -> Tensor:
    """[B] sample weights: 1 + `boost` where the teacher's best candidate beats the `default` one
    (the lane centre at full speed) by more than `margin` score units: the frames where something
    is in the way (a box, a wall, a slower car, a bend too fast), a minority of any drive, which
    the ranking must not be averaged away on."""
    gap = scores.max(dim=-1).values - scores[:, default]
    return 1.0 + boost * (gap > margin).to(scores.dtype)


__all__ = [
    "CandidateScorer",
    "decision_weights",
    "frame_candidates",
    "free_distances",
    "free_labels",
    "score_candidates",
    "soft_target_loss",
    "soft_targets",
    "traversable_width",
]


def route_waypoints(rd: Road, params: VehicleParams) -> FloatArray:
    """[K, 2] route waypoints as the live route topic carries them."""
    out: FloatArray = np.ascontiguousarray(rd.vehicle_waypoints(params)[:, :2], dtype=float)
    return out


def frame_candidates(
    rd: Road,
    route_xy: FloatArray,
    pose: tuple[float, float, float],
    speed: float,
    params: VehicleParams,
    cfg: CandidateSettings,
) -> tuple[Candidates, float]:
    """The candidates of a frame at `pose` and `speed` (m/s), and their level 1 (m/s), from what the
    daemon knows too: the route (`route_waypoints`), its speed limit, the pose."""
    allowed = allowed_speed(route_xy, pose, speed, rd.speed_limit, params, cfg)
    return build_candidates(route_xy, pose, speed, allowed, params, cfg), allowed


def truth_labels(
    world: World,
    t: NDArray[np.float64],
    poses: NDArray[np.float64],
    speeds: NDArray[np.float64],
    horizon: float,
    candidates: CandidateSettings | None = None,
    free_range: float = FREE_RANGE,
) -> dict[str, NDArray[np.float32]]:
    """The labels of a drive's frames (times t [N] s, world-frame poses [N, 3], speeds [N] m/s) that
    come from the simulator's truth, not from a teacher's drive: `w` (the traversable width over the
    next `horizon` s at the frame's speed), `allowed` (the candidates' level 1, m/s) and `scores`
    [N, K] (the teacher's score of every candidate of `candidates`, default `CandidateSettings()`)
    and `free` [N, O] (`free_labels`: within `free_range` m, of the candidates as they are driven
    with that sight): `dataset.label_frames` and `relabel.relabel_dataset` both call it."""
    rd, params = world.road, world.params
    cand_cfg = candidates or CandidateSettings()
    route_xy = route_waypoints(rd, params)
    n_frames = len(t)
    scores = np.empty((n_frames, cand_cfg.count), np.float32)
    widths = np.empty(n_frames, np.float32)
    allowed = np.empty(n_frames, np.float32)
    driven = replace(cand_cfg, sight=free_range)  # the candidates the free distances are of
    # the teacher ranks on the obstacles a camera of the detector's range could have shown
    scorer = CandidateScorer(world, sight_of(cand_cfg, params))
    brake = cand_cfg.brake_fraction * params.max_decel
    for k in range(n_frames):
        tk = float(t[k])
        pose = (float(poses[k, 0]), float(poses[k, 1]), float(poses[k, 2]))
        v = float(speeds[k])
        cand, allowed[k] = frame_candidates(rd, route_xy, pose, v, params, cand_cfg)
        scores[k] = scorer.score(cand, tk, float(allowed[k]), cand_cfg.dt, brake)
        widths[k] = scorer.width(cand.s0, tk, max(horizon * v, 2.0 * params.length))
    free = free_labels(world, t, poses, speeds, driven)
    return {"w": widths, "allowed": allowed, "scores": scores, "free": free}


def free_labels(
    world: World,
    t: NDArray[np.float64],
    poses: NDArray[np.float64],
    speeds: NDArray[np.float64],
    candidates: CandidateSettings,
) -> NDArray[np.float32]:
    """[N, O] `free_distances` of a drive's frames (times t [N] s, world-frame poses [N, 3], speeds
    [N] m/s) within the candidates' sight: the labels of the free-distance head
    (`perception.train.free_head`), from the frames' candidates as the daemon builds them."""
    rd, params = world.road, world.params
    route_xy = route_waypoints(rd, params)
    sight = sight_of(candidates, params)
    obstacles = _Obstacles(world)
    out = np.empty((len(t), len(candidates.offsets)), np.float32)
    for k in range(len(t)):
        pose = (float(poses[k, 0]), float(poses[k, 1]), float(poses[k, 2]))
        cand, _ = frame_candidates(rd, route_xy, pose, float(speeds[k]), params, candidates)
        out[k] = free_distances(world, obstacles, cand, float(t[k]), sight)
    return out
