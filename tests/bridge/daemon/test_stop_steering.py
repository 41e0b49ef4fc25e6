"""The minimum-risk stop's steering along the route (pure pursuit), on the simulator's roads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.daemon.stop_steering import StopSteering
from control.policies.interface import RouteView
from vehicle.params import PASSENGER_CAR

P = PASSENGER_CAR


def _arc_then_straight(radius: float) -> RouteView:
    """A left quarter circle of `radius` m from (0, 0) heading +x, then straight on along +y."""
    t = np.linspace(0.0, math.pi / 2, 60)
    arc = np.stack((radius * np.sin(t), radius * (1.0 - np.cos(t))), axis=1)
    line = np.stack((np.full(40, radius), radius + np.linspace(2.0, 200.0, 40)), axis=1)
    return RouteView.from_points("bend", np.concatenate((arc, line)))


def test_in_the_bend_it_steers_the_bend_and_after_it_straightens() -> None:
    radius = 40.0
    route = _arc_then_straight(radius)
    steering = StopSteering(P)
    # mid-bend, on the arc, heading along it at 8 m/s: the bend's own angle, atan(L / R)
    a = math.pi / 4
    mid = steering.angle(radius * math.sin(a), radius * (1 - math.cos(a)), a, 8.0, route)
    assert mid == pytest.approx(math.atan(P.wheelbase / radius), rel=0.15)
    # past the bend, on the straight, heading along it: held, the angle would keep turning; this says 0
    after = steering.angle(radius, radius + 30.0, math.pi / 2, 8.0, route)
    assert abs(after) < 0.01


def test_off_to_one_side_it_steers_back_and_stays_within_the_lock() -> None:
    route = RouteView.from_points("straight", np.stack((np.linspace(0, 300, 31), np.zeros(31)), axis=1))
    steering = StopSteering(P)
    left_of_it = steering.angle(50.0, 1.5, 0.0, 10.0, route)
    assert left_of_it < 0.0  # back to the right
    far = steering.angle(50.0, 40.0, math.pi, 0.5, route)  # facing away, far off: the lock at most
    assert abs(far) <= P.max_steer


def test_a_new_route_is_projected_afresh() -> None:
    steering = StopSteering(P)
    first = RouteView.from_points("a", np.stack((np.linspace(0, 300, 31), np.zeros(31)), axis=1))
    steering.angle(250.0, 0.0, 0.0, 10.0, first)  # the projection near s = 250 m
    second = RouteView.from_points("b", np.stack((np.linspace(200, 500, 31), np.full(31, 1.0)), axis=1))
    # on the new route the car is at s = 50 m: searched near 250 m it would aim 200 m ahead
    assert steering.angle(250.0, 0.0, 0.0, 10.0, second) > 0.0  # towards y = 1, left
    assert steering.angle(250.0, 0.0, 0.0, 10.0, second) < 0.2
