"""Free distances along the route-relative candidates' offsets, from obstacles in the route's Frenet frame.

One sweep, `free_along`, serves both the teacher and the live path: the free-distance head's labels
(`perception.train.candidate_scores.free_distances`, the simulator's true obstacles) and LVD-NMPC's
cross-check of that head against the camera obstacle detector (`control.policies.detector_check`,
the detector's tracked circles through `circle_spans`), so the two measure the same thing.
`collision_penalty` charges the candidates that meet such spans what the teacher charges a hit
(`COLLISION`, `perception.train.candidate_scores`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from perception.candidates import Candidates, lateral_ramp
from perception.route_line import Polyline, frenet
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]
FREE_STEP = 0.5  # m between the arc lengths a free distance is searched at (its resolution)
# of the car's width: a candidate passing an obstacle closer than this counts as hitting it. The
# controller does not follow a candidate to the centimetre (the passenger car's closed loop: ~0.2 m
# off it in a sidestep, and yawed, so its footprint is wider than its width)
HIT_MARGIN = 0.15
COLLISION = 2.0  # score units lost by a candidate that hits an obstacle at its first point (half at its last)
OFF_ROAD = 1.5  # lost by one that leaves the road at its first point (half at its last)


@dataclass(frozen=True)
class Span:
    """An obstacle in the route's Frenet frame at one time: arc-length and lateral extent, m."""

    s_lo: float
    s_hi: float
    d_lo: float
    d_hi: float


def free_along(
    cand: Candidates,
    spans: Iterable[Span],
    road_width: Callable[[FloatArray], FloatArray] | None,
    sight: float,
    params: VehicleParams,
) -> FloatArray:
    """[O] m, one per offset of `cand` (ascending, the order of `candidate_grid`'s offsets): how far
    the car's centre can travel along the route, following that offset's lateral move (its
    level-1 candidate's ramp, the target held after it), before its footprint (widened by
    HIT_MARGIN of its width each side) meets one of `spans` or leaves the road (`road_width`(s):
    edge to edge at arc lengths s, m; None: no edges known); `sight` (m, finite) where nothing within
    `sight` is in the way."""
    if not np.isfinite(sight) or sight <= 0.0:
        raise ValueError(f"free distances need a finite positive sight, got {sight}")
    first = np.sort(np.unique(cand.offset, return_index=True)[1])  # each offset's first row: its top level
    target, ramp = cand.offset[first], cand.ramp[first]
    travel = np.arange(0.0, sight + FREE_STEP, FREE_STEP)  # m the centre travels
    s_c = cand.s0 + travel
    lateral = cand.d0 + (target[:, None] - cand.d0) * lateral_ramp(travel[None, :] / ramp[:, None])  # [O, M]
    half_l, band = 0.5 * params.length, (0.5 + HIT_MARGIN) * params.width
    out = np.full(len(target), float(sight))
    if road_width is not None:  # the road's edge ends it too (a narrowing): where the footprint would leave it
        beyond = np.abs(lateral) + 0.5 * params.width > 0.5 * np.asarray(road_width(s_c), dtype=float)[None, :]
        out = np.where(beyond.any(axis=1), travel[np.argmax(beyond, axis=1)], out)
    for sp in spans:
        along = (s_c + half_l >= sp.s_lo) & (s_c - half_l <= sp.s_hi)  # [M]
        meet = along[None, :] & (sp.d_lo < lateral + band) & (sp.d_hi > lateral - band)
        reached = meet.any(axis=1)
        out = np.where(reached, np.minimum(out, travel[np.argmax(meet, axis=1)]), out)
    return out


def circle_spans(circles: ArrayLike, line: Polyline, s_near: float, depth: float, margin: float) -> list[Span]:
    """The obstacle circles [K, >= 3] (x, y, radius m, map frame: the detector's tracks, which sit on
    the face the camera saw) as spans of the route `line`: each circle's extent grown by `margin`
    (m: the detector's lateral error), continued `depth` m along the route beyond it (the box behind
    that face). Arc lengths near `s_near` (m, the car's): on a loop a circle just past the start is
    ahead of a car just before it."""
    obs = np.asarray(circles, dtype=float)
    obs = obs.reshape(0, 3) if obs.size == 0 else np.atleast_2d(obs)
    length = float(line.cum[-1])
    out: list[Span] = []
    for x, y, r in obs[:, :3]:
        s, d = frenet(line, float(x), float(y))
        if line.closed:  # the lap nearest to the car's arc length
            s += length * round((s_near - s) / length)
        grown = float(r) + margin
        out.append(Span(s - grown, s + grown + depth, d - grown, d + grown))
    return out


def charge(first: FloatArray, n: int) -> FloatArray:
    """[K] the share of a full charge for each candidate's first offending point `first` (of `n`;
    inf: none): 1 at its first point, half at its last, 0 where none (the teacher's weighting)."""
    out: FloatArray = np.where(np.isfinite(first), 1.0 - 0.5 * np.nan_to_num(first, posinf=n) / n, 0.0)
    return out


def stop_meets(cand: Candidates, sp: Span, params: VehicleParams, tail: FloatArray) -> NDArray[np.bool_]:
    """[K] whether each candidate's stop after its last point (`tail` [K] m) runs into the span `sp`
    on its line (the footprint within HIT_MARGIN of the car's width of it)."""
    half_l, half_w = 0.5 * params.length, 0.5 * params.width
    s_end, d_end = cand.s[:, -1], cand.lateral[:, -1]
    ahead = (s_end + tail + half_l >= sp.s_lo) & (s_end - half_l <= sp.s_hi)
    on_line = np.maximum(sp.d_lo - (d_end + half_w), (d_end - half_w) - sp.d_hi) < HIT_MARGIN * params.width
    out: NDArray[np.bool_] = ahead & on_line
    return out


def collision_penalty(cand: Candidates, spans: Sequence[Span], params: VehicleParams, brake: float) -> FloatArray:
    """[K] score units each candidate loses for meeting one of the (static) `spans`, as the teacher
    charges it: COLLISION at its first point, half at its last, 0 where it stays clear. A candidate
    meets a span where its footprint (widened by HIT_MARGIN of the car's width) overlaps it at one of
    its points, or where its stop after the last point, at `brake` m/s^2, does not end short of a
    span on its line."""
    k_count, n = cand.s.shape
    hit = np.full(k_count, np.inf)  # index of the first point that meets a span
    half_l, half_w, margin = 0.5 * params.length, 0.5 * params.width, HIT_MARGIN * params.width
    tail = cand.speed[:, -1] ** 2 / (2.0 * brake)  # m, the stop after the last point
    for sp in spans:
        along = (cand.s + half_l >= sp.s_lo) & (cand.s - half_l <= sp.s_hi)  # [K, n]
        beside = np.maximum(sp.d_lo - (cand.lateral + half_w), (cand.lateral - half_w) - sp.d_hi) < margin
        meet = along & beside
        first = np.where(meet.any(axis=1), np.argmax(meet, axis=1), np.inf)
        first = np.where(stop_meets(cand, sp, params, tail), np.minimum(first, n - 1), first)
        hit = np.minimum(hit, first)
    return COLLISION * charge(hit, n)


def edge_penalty(
    cand: Candidates, road_width: Callable[[FloatArray], FloatArray], params: VehicleParams, margin: float
) -> FloatArray:
    """[K] score units each candidate loses for coming within `margin` (m) of the road's edge
    (`road_width`(s): edge to edge at arc lengths s, m) with its footprint: OFF_ROAD at its first
    point, half at its last, 0 where it keeps that far inside."""
    n = cand.s.shape[1]
    half_road = 0.5 * np.asarray(road_width(cand.s), dtype=float)
    out_at = np.abs(cand.lateral) + 0.5 * params.width + margin > half_road  # [K, n]
    first = np.where(out_at.any(axis=1), np.argmax(out_at, axis=1), np.inf)
    return OFF_ROAD * charge(first, n)


__all__ = [
    "COLLISION",
    "FREE_STEP",
    "HIT_MARGIN",
    "OFF_ROAD",
    "Span",
    "charge",
    "circle_spans",
    "collision_penalty",
    "edge_penalty",
    "free_along",
    "stop_meets",
]
