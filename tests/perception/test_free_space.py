"""The free-space geometry the teacher's labels and LVD-NMPC's detector check share: obstacle
circles as route spans (on a loop too), the free distance of each offset, and the collision
penalty the teacher charges a candidate that meets an obstacle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.candidates import CandidateSettings, build_candidates, candidate_grid
from perception.free_space import (
    COLLISION,
    HIT_MARGIN,
    OFF_ROAD,
    Span,
    circle_spans,
    collision_penalty,
    edge_penalty,
    free_along,
)
from perception.route_line import polyline
from vehicle.params import PASSENGER_CAR

P = PASSENGER_CAR
CFG = CandidateSettings()
XY = np.stack((np.linspace(0.0, 400.0, 401), np.zeros(401)), axis=1)
BRAKE = CFG.brake_fraction * P.max_decel


def _cand(speed: float = 10.0) -> object:
    return build_candidates(XY, (50.0, 0.0, 0.0), speed, speed, P, CFG)


def test_a_circle_becomes_a_span_grown_by_the_margin_and_continued_by_the_depth() -> None:
    (sp,) = circle_spans(np.array([[80.0, -1.5, 0.6]]), polyline(XY), 50.0, depth=4.0, margin=0.2)
    assert sp.s_lo == pytest.approx(80.0 - 0.8) and sp.s_hi == pytest.approx(80.0 + 0.8 + 4.0)
    assert sp.d_lo == pytest.approx(-1.5 - 0.8) and sp.d_hi == pytest.approx(-1.5 + 0.8)
    assert circle_spans(np.zeros((0, 3)), polyline(XY), 50.0, 4.0, 0.0) == []


def test_on_a_loop_a_circle_just_past_the_start_lies_ahead_of_a_car_just_before_it() -> None:
    theta = np.linspace(0.0, 2.0 * math.pi, 721)[:-1]
    ring = np.stack((50.0 * np.cos(theta), 50.0 * np.sin(theta)), axis=1)  # counter-clockwise, R 50 m
    line = polyline(ring)
    length = float(line.cum[-1])
    near_end = length - 10.0  # the car, 10 m before the start
    at = 5.0 / 50.0  # the circle 5 m past the start, on the centreline
    (sp,) = circle_spans(np.array([[50.0 * math.cos(at), 50.0 * math.sin(at), 0.5]]), line, near_end, 0.0, 0.0)
    assert 0.5 * (sp.s_lo + sp.s_hi) == pytest.approx(length + 5.0, abs=0.1)  # 15 m ahead, not a lap behind


def test_the_free_distance_of_each_offset_ends_at_a_span_on_its_line() -> None:
    cand = _cand()
    offsets = np.asarray(CFG.offsets)
    span = Span(80.0, 82.0, -0.5, 0.5)  # a box on the centreline, 30 m ahead of the car's centre
    free = free_along(cand, [span], None, 60.0, P)
    centre = CFG.offsets.index(0.0)
    assert free[centre] == pytest.approx(80.0 - 0.5 * P.length - 50.0, abs=0.5)
    band = (0.5 + HIT_MARGIN) * P.width
    wide = np.abs(offsets) - band > 0.5 + 0.1  # the footprint clear of the box once moved over
    assert np.all(free[wide] == 60.0)
    # the road's edge ends an offset too: a 5 m road leaves the widest offsets off it from the start
    narrow = free_along(cand, [], lambda s: np.full_like(s, 5.0), 60.0, P)
    assert narrow[0] < 20.0 and narrow[-1] < 20.0 and narrow[centre] == 60.0
    with pytest.raises(ValueError, match="finite positive sight"):
        free_along(cand, [], None, math.inf, P)


def test_a_candidate_meeting_a_static_span_loses_what_the_teacher_charges_a_hit() -> None:
    cand = _cand(10.0)
    offsets, levels = candidate_grid(CFG)
    span = Span(77.0, 79.0, -0.8, 0.8)  # 27 m ahead on the centreline
    pen = collision_penalty(cand, [span], P, BRAKE)
    centre_top = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    assert COLLISION * 0.5 < pen[centre_top] < COLLISION  # met within the horizon, not at its first point
    wide = np.abs(offsets) >= 2.5
    assert np.all(pen[wide] == 0.0)  # round it on either side
    # the centre's stop halts short of it (10 m/s stops in 22 m at the planning deceleration): no charge
    centre_stop = int(np.flatnonzero((offsets == 0.0) & (levels == 0.0))[0])
    assert pen[centre_stop] == 0.0
    # a span beyond the horizon that a moving candidate cannot stop short of counts at its last point
    far = Span(cand.s[centre_top, -1] + 5.0, cand.s[centre_top, -1] + 7.0, -0.8, 0.8)
    pen_far = collision_penalty(cand, [far], P, BRAKE)
    assert pen_far[centre_top] == pytest.approx(COLLISION * (1.0 - 0.5 * (CFG.steps - 1) / CFG.steps))
    assert pen_far[centre_stop] == 0.0
    assert np.all(collision_penalty(cand, [], P, BRAKE) == 0.0)


def test_only_the_candidates_near_the_roads_edge_lose_the_off_road_score() -> None:
    cand = _cand()
    offsets, _ = candidate_grid(CFG)
    pen = edge_penalty(cand, lambda s: np.full_like(s, 7.0), P, HIT_MARGIN * P.width)
    # +-2.5 m leaves 8.5 cm to the edge of a 7 m road: within the margin once moved over
    wide = np.abs(offsets) == 2.5
    assert np.all(pen[wide] > 0.0) and np.all(pen[wide] < OFF_ROAD)
    assert np.all(pen[~wide] == 0.0)
    # a 3.6 m road (the narrowing's end): only the centre keeps clear of the edges
    narrow = edge_penalty(cand, lambda s: np.full_like(s, 3.6), P, HIT_MARGIN * P.width)
    assert np.all(narrow[offsets == 0.0] == 0.0) and np.all(narrow[np.abs(offsets) >= 1.0] > 0.0)
