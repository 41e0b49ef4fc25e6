"""The route-relative candidate trajectories: offsets along the route's normal, the expert's ramp
shape, speed profiles within the car's limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.candidates import (
    CandidateSettings,
    allowed_speed,
    build_candidates,
    candidate_descriptors,
    lateral_ramp,
)
from perception.route_line import frenet, frenet_to_world, polyline
from vehicle.params import PASSENGER_CAR

P = PASSENGER_CAR
STRAIGHT = np.stack((np.linspace(0.0, 400.0, 81), np.zeros(81)), axis=1)
R = 60.0  # m, a left-hand circle round the origin, starting at (0, -R) heading +x
ANGLES = np.linspace(-0.5 * math.pi, 1.5 * math.pi, 721)[:-1]
CIRCLE = np.stack((R * np.cos(ANGLES), R * np.sin(ANGLES)), axis=1)


def test_frenet_round_trips_on_a_circle() -> None:
    line = polyline(CIRCLE)
    pts = frenet_to_world(line, [10.0, 100.0, 300.0], [1.5, -2.0, 0.0])
    for (x, y, _), (s_want, d_want) in zip(pts, [(10.0, 1.5), (100.0, -2.0), (300.0, 0.0)], strict=True):
        s, d = frenet(line, x, y)
        assert (s, d) == pytest.approx((s_want, d_want), abs=0.02)  # the polyline's chords: ~1 cm
    assert np.hypot(pts[0, 0], pts[0, 1]) == pytest.approx(R - 1.5, abs=0.02)  # left of a left turn: inside


def test_count_order_and_lookup() -> None:
    cfg = CandidateSettings()
    cand = build_candidates(STRAIGHT, (20.0, 0.0, 0.0), 10.0, 20.0, P, cfg)
    assert len(cand) == cfg.count == len(cfg.offsets) * len(cfg.levels)
    assert cand.path.shape == (cfg.count, cfg.steps, 3) and cand.speed.shape == (cfg.count, cfg.steps)
    k = cand.index(1.0, 0.33)
    assert (cand.offset[k], cand.level[k]) == (1.0, 0.33)
    assert cand.offset[0] == cfg.offsets[0] and cand.level[1] == cfg.levels[1]  # offset-major


def test_offsets_ramp_from_the_car_to_the_target_along_the_normal() -> None:
    cfg = CandidateSettings(horizon=8.0, steps=80)  # long enough for the whole ramp
    cand = build_candidates(STRAIGHT, (20.0, 0.4, 0.0), 10.0, 10.0, P, cfg)
    assert cand.s0 == pytest.approx(20.0) and cand.d0 == pytest.approx(0.4)
    for k in range(len(cand)):
        if cand.level[k] < 0.5:
            continue  # slow candidates do not finish the ramp in the horizon
        lat = cand.lateral[k]
        np.testing.assert_allclose(cand.path[k, :, 1], lat, atol=1e-9)  # straight route: y is the offset
        assert lat[-1] == pytest.approx(cand.offset[k], abs=1e-6)
        moves = np.diff(np.concatenate(([0.4], lat))) * np.sign(cand.offset[k] - 0.4)
        assert np.all(moves >= -1e-12)  # monotone towards the target
    ramp = max(cfg.min_ramp * P.length, cfg.ramp_time * 10.0)
    u = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 2.0])
    np.testing.assert_allclose(
        lateral_ramp(u), [0.0, 0.5 - 0.5 * math.sqrt(0.5), 0.5, 0.5 + 0.5 * math.sqrt(0.5), 1.0, 1.0]
    )
    k = cand.index(2.5, 1.0)
    half = int(np.argmin(np.abs(cand.s[k] - 20.0 - 0.5 * ramp)))
    assert cand.lateral[k, half] == pytest.approx(0.4 + 0.5 * (2.5 - 0.4), abs=0.1)  # halfway at half the ramp


def test_on_a_curve_the_offsets_follow_the_curve() -> None:
    cand = build_candidates(CIRCLE, (0.0, -R, 0.0), 10.0, 10.0, P, CandidateSettings(horizon=8.0, steps=80))
    for k in (cand.index(-2.5, 1.0), cand.index(0.0, 1.0), cand.index(2.5, 1.0)):
        radius = np.hypot(cand.path[k, -1, 0], cand.path[k, -1, 1])
        assert radius == pytest.approx(R - cand.offset[k], abs=0.05)
    # headings along the way: the direction of travel between points
    k = cand.index(2.5, 1.0)
    chord = np.arctan2(np.diff(cand.path[k, :, 1]), np.diff(cand.path[k, :, 0]))
    mid = 0.5 * (cand.path[k, 1:, 2] + cand.path[k, :-1, 2])
    assert np.max(np.abs(np.angle(np.exp(1j * (chord - mid))))) < 0.01


def test_the_path_is_driven_at_the_profiles_speed_beside_a_curve_and_in_the_move() -> None:
    # the MPC takes the speed from the points' spacing: 2.5 m outside a 60 m circle the route's arc
    # length is 4 % shorter than the path, and the move's slope lengthens it as well
    for start in ((0.0, -R, 0.0), (0.0, -R + 2.5, 0.0)):  # on the centre; 2.5 m inside
        cand = build_candidates(CIRCLE, start, 10.0, 10.0, P, CandidateSettings())
        begin = frenet_to_world(polyline(CIRCLE), [cand.s0], [cand.d0])[0, :2]
        for k in (cand.index(-2.5, 1.0), cand.index(2.5, 1.0), cand.index(-2.5, 0.5)):
            points = np.concatenate((begin[None], cand.path[k, :, :2]))
            driven = np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))  # m along the path
            mean = 0.5 * (cand.speed[k] + np.concatenate(([10.0], cand.speed[k, :-1])))  # m/s over each step
            # within the polyline's offset points' jumps at its vertices (~2 cm); 4 % off unscaled
            assert driven == pytest.approx(np.cumsum(mean) * CandidateSettings().dt, abs=0.05)


def test_speed_levels_within_the_cars_limits() -> None:
    cfg = CandidateSettings()
    cand = build_candidates(STRAIGHT, (20.0, 0.0, 0.0), 12.0, 20.0, P, cfg)
    v = np.concatenate((np.full((len(cand), 1), 12.0), cand.speed), axis=1)
    dv = np.diff(v, axis=1) / cfg.dt
    assert np.all(dv <= P.max_accel + 1e-9) and np.all(dv >= -cfg.brake_fraction * P.max_decel - 1e-9)
    assert np.all(cand.speed <= 20.0 + 1e-9) and np.all(cand.speed >= 0.0)
    stop = cand.index(0.0, 0.0)
    brake = cfg.brake_fraction * P.max_decel
    assert cand.speed[stop, -1] == pytest.approx(max(0.0, 12.0 - brake * cfg.horizon))
    slow = build_candidates(STRAIGHT, (20.0, 0.0, 0.0), 0.5 * brake * cfg.horizon, 20.0, P, cfg)
    assert slow.speed[stop, -1] == 0.0  # from a speed it can shed in the horizon: standing at its end
    assert np.all(np.diff(cand.s[stop]) >= 0.0)  # it never backs up
    full = cand.index(0.0, 1.0)
    assert cand.speed[full, -1] == pytest.approx(min(20.0, 12.0 + P.max_accel * cfg.horizon))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        build_candidates(STRAIGHT, (math.nan, 0.0, 0.0), 10.0, 20.0, P)
    with pytest.raises(ValueError, match="finite"):
        build_candidates(STRAIGHT, (0.0, 0.0, 0.0), 10.0, math.inf, P)
    with pytest.raises(ValueError):
        CandidateSettings(levels=(1.2,))


def test_descriptors_follow_the_candidates_order() -> None:
    cfg = CandidateSettings()
    d = candidate_descriptors(cfg)
    cands = build_candidates(STRAIGHT, (10.0, 0.0, 0.0), 10.0, 20.0, P, cfg)
    assert d.shape == (len(cands), 2)
    assert np.all(np.abs(d) <= 1.0)
    np.testing.assert_allclose(d[:, 0] * max(abs(o) for o in cfg.offsets), cands.offset)
    np.testing.assert_allclose(0.5 * (d[:, 1] + 1.0), cands.level)


def test_allowed_speed_on_a_straight_is_the_stop_within_sight() -> None:
    """No curve and a limit above it: the stop at 0.8 max_decel, a length short of the 60 m seen,
    after the speed loop's lag at the speed driven."""
    cfg = CandidateSettings()
    for speed in (0.0, 15.0):
        gap = 60.0 - cfg.standoff * P.length - speed * P.speed_time_constant
        want = math.sqrt(2.0 * cfg.sight_decel * P.max_decel * gap)
        got = allowed_speed(STRAIGHT, (100.0, 0.0, 0.0), speed, 30.0, P, cfg)
        assert want - 0.6 < got <= want + 1e-9  # the seen road is sampled every quarter length
    assert allowed_speed(STRAIGHT, (100.0, 0.0, 0.0), 0.0, 12.0, P) == 12.0  # the limit, when lower
    assert allowed_speed(STRAIGHT, (100.0, 0.0, 0.0), 0.0, None, P) <= P.max_speed


def test_allowed_speed_on_a_circle_is_the_curves() -> None:
    """A 60 m circle: sqrt(a_lat R) = sqrt(2.5 * 60) = 12.2 m/s (the sight cap is higher there)."""
    got = allowed_speed(CIRCLE, (0.0, -R, 0.0), 10.0, 30.0, P)
    assert abs(got - math.sqrt(2.5 * R)) < 0.3


def test_allowed_speed_sees_less_where_the_road_bends_out_of_view() -> None:
    """A straight that turns hard left 20 m ahead: the road leaves the image there, so the stop must
    fit in the ~20 m seen, far below the straight's 21 m/s."""
    corner = np.array([[0.0, 0.0], [120.0, 0.0], [120.0, 100.0]])
    before = allowed_speed(corner, (100.0, 0.0, 0.0), 0.0, 30.0, P)
    assert before < 0.6 * allowed_speed(STRAIGHT, (100.0, 0.0, 0.0), 0.0, 30.0, P)


def test_one_candidate_is_that_row_of_all_of_them() -> None:
    """The policy builds only the candidate it drives; it must be the same trajectory."""
    pose = (30.0, 0.4, 0.02)
    every = build_candidates(CIRCLE, (0.0, -R + 0.3, 0.05), 9.0, 12.0, P)
    for k in (0, 17, len(every) - 1):
        one = build_candidates(CIRCLE, (0.0, -R + 0.3, 0.05), 9.0, 12.0, P, only=k)
        assert len(one) == 1 and one.offset[0] == every.offset[k] and one.level[0] == every.level[k]
        np.testing.assert_array_equal(one.path[0], every.path[k])
        np.testing.assert_array_equal(one.speed[0], every.speed[k])
        assert one.ramp[0] == every.ramp[k]
    with pytest.raises(ValueError, match="candidate 36 of 36"):
        build_candidates(STRAIGHT, pose, 9.0, 12.0, P, only=36)
