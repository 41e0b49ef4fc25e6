"""The route message's map data reaches the policies: `route_view` carries the width and speed limit
of every waypoint into the RouteView, the simulated vehicle sends them from its road, and DWA-NMPC
plans with the message's edges and limit (no simulator table: the route's id is unknown to it)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from bridge.daemon.route_view import route_view
from bridge.sim.vehicle import route_message
from bridge.wire.messages import Route, Waypoint
from control.policies.dwa_nmpc import DwaNmpcPolicy
from control.policies.interface import FloatArray, Image, RouteView, VehicleState
from vehicle.model import heading_rate, steer_to_slip, step
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import ROUTES, road

Box = tuple[float, float, float]  # m: a detected near face (x, y, radius), map frame


def _straight(width: float | None, limit: float | None, length: float = 160.0, route_id: str = "a-map-road") -> Route:
    s = np.arange(0.0, length + 1e-9, 2.0)
    wps = tuple(Waypoint(x=float(v), y=0.0, s=float(v), width=width, speed_limit=limit) for v in s)
    return Route(stamp=0.0, seq=0, route_id=route_id, waypoints=wps)


def test_the_view_carries_the_map_data_per_point() -> None:
    wps = (
        Waypoint(x=0.0, y=0.0, s=0.0, width=8.0, speed_limit=20.0),
        Waypoint(x=10.0, y=0.0, s=10.0, width=8.0, speed_limit=20.0),
        Waypoint(x=10.0, y=0.0, s=10.0, width=8.0, speed_limit=20.0),  # repeated: the path drops it
        Waypoint(x=20.0, y=0.0, s=20.0, width=4.0, speed_limit=10.0),
    )
    view = route_view(Route(stamp=0.0, seq=0, route_id="r", waypoints=wps))
    assert view.width is not None and view.speed_limit is not None
    assert len(view.width) == len(view.path.s) == 3
    np.testing.assert_allclose(view.width_at([0.0, 10.0, 15.0, 20.0, 99.0]), [8.0, 8.0, 6.0, 4.0, 4.0])
    assert view.lowest_speed_limit(0.0, 10.0) == 20.0
    assert view.lowest_speed_limit(0.0, 15.0) == pytest.approx(15.0)  # linear between the points
    assert view.lowest_speed_limit(12.0, 30.0) == 10.0


def test_a_view_without_map_data_knows_none() -> None:
    view = route_view(_straight(None, None))
    assert view.width is None and view.speed_limit is None
    assert view.lowest_speed_limit(0.0, 50.0) is None
    with pytest.raises(ValueError, match="carries no road width"):
        view.width_at(3.0)


def test_map_data_of_the_wrong_length_or_sign_is_refused() -> None:
    pts = np.array([(0.0, 0.0), (5.0, 0.0), (9.0, 0.0)])
    with pytest.raises(ValueError, match="2 values for 3 points"):
        RouteView.from_points("r", pts, width=[7.0, 7.0])
    with pytest.raises(ValueError, match="finite and positive"):
        RouteView.from_points("r", pts, speed_limit=[10.0, 0.0, 10.0])


@pytest.mark.parametrize("name", ["straight", "narrowing", "circle"])
def test_the_simulated_vehicle_sends_its_roads_width_and_limit(name: str) -> None:
    rd, defn = road(name), ROUTES[name]
    msg = route_message(rd, PASSENGER_CAR, 1.0, 0)
    s = np.array([w.s for w in msg.waypoints])
    np.testing.assert_allclose([w.width for w in msg.waypoints], rd.width_at(s))
    assert {w.speed_limit for w in msg.waypoints} == {defn.speed_limit}
    view = route_view(msg)
    assert view.width is not None
    np.testing.assert_allclose(view.width_at(view.path.s), rd.width_at(s), atol=1e-9)


def _detector(box: Box) -> Callable[[Image, tuple[float, float, float]], FloatArray]:
    """The box's near face as a detection while it is ahead within the detector's reliable 60 m."""

    def detect(image: Image, pose: tuple[float, float, float]) -> FloatArray:
        return np.array([box]) if 0.0 < box[0] - pose[0] < 60.0 else np.zeros((0, 3))

    return detect


def _drive(msg: Route, box: Box, road_width: float, seconds: float = 12.0) -> tuple[float, float, float, float]:
    """DWA-NMPC on the kinematic bicycle along `msg`, a camera frame every 0.05 s: the footprint's
    least margin to the edges of a road `road_width` wide (m, negative: off it), its least clearance
    to the box (m), the top speed (m/s) and where it got to (x, m)."""
    p = PASSENGER_CAR
    policy = DwaNmpcPolicy(p, _detector(box))
    view = route_view(msg)
    z, steer, speed = np.zeros(3), 0.0, 8.0
    edge, clearance, top = math.inf, math.inf, 0.0
    dt = 0.02  # s, the control period
    perception = None
    for k in range(int(seconds / dt)):
        yaw_rate = float(heading_rate(speed, steer_to_slip(steer, p), p.cg_to_rear))  # what odometry measures
        state = VehicleState(k * dt, float(z[0]), float(z[1]), float(z[2]), speed, yaw_rate, steer)
        if k % 5 == 0:
            perception = policy.perceive(np.zeros((1, 1, 3), np.uint8), k * dt, state, view)
        out = policy.control(state, view, perception)
        steer, speed = out.steer, out.speed
        z = step(z, (speed, float(steer_to_slip(steer, p))), dt, p.cg_to_rear)
        extent = 0.5 * p.length * abs(math.sin(z[2])) + 0.5 * p.width * abs(math.cos(z[2]))
        edge = min(edge, 0.5 * road_width - abs(float(z[1])) - extent)
        clearance = min(clearance, math.hypot(z[0] - box[0], z[1] - box[1]) - box[2] - 0.5 * p.width)
        top = max(top, speed)
    return edge, clearance, top, float(z[0])


@pytest.mark.timeout(120)
def test_dwa_nmpc_passes_within_the_messages_road_at_its_limit() -> None:
    assert "a-map-road" not in ROUTES  # only the message knows this road
    box = (50.0, 1.5, 0.9)  # m: the near face of a box on the left half of a 6 m road
    edge, clearance, top, x = _drive(_straight(width=6.0, limit=10.0), box, 6.0)
    assert x > 60.0 and clearance > 0.0  # went round it on the right
    assert edge > 0.0  # with the footprint on the road throughout
    assert top <= 10.0 + 1e-6  # at most the message's limit
    _, clearance, top, x = _drive(_straight(width=None, limit=None), box, 6.0)
    assert x > 60.0 and clearance > 0.0
    assert top > 10.0  # no limit in the message: the car's top speed is its only one


@pytest.mark.timeout(120)
def test_dwa_nmpc_stops_rather_than_leave_the_messages_narrow_road() -> None:
    box = (50.0, 1.0, 0.9)  # m: on a 4 m road, no way round it within the edges
    edge, clearance, _, x = _drive(_straight(width=4.0, limit=10.0), box, 4.0)
    assert edge > 0.0 and clearance > 0.0 and x < box[0]  # stopped before it, on the road
    edge, clearance, _, x = _drive(_straight(width=None, limit=10.0), box, 4.0)
    assert x > 60.0 and clearance > 0.0 and edge < -0.2  # no edges known: round it, off the 4 m road
