"""DWA: reaches the goal on a clear path, goes round obstacles on it, stops only where no detour is free."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.dwa import Dwa, DwaSettings, RoadLimits, box_obstacle
from control.dwa_geometry import footprint_clearance
from control.mpc.solver import Mpc
from control.reference import straight
from vehicle.model import step
from vehicle.params import MODEL_CAR, PASSENGER_CAR


def _drive(
    obstacles: list[tuple[float, float, float]],
    ticks: int = 300,
    settings: DwaSettings | None = None,
    road: RoadLimits | None = None,
) -> tuple[np.ndarray, float, float, bool]:
    params = MODEL_CAR
    path = straight(8.0)
    dwa = Dwa(params, settings)
    z = np.zeros(3)
    u = np.zeros(2)
    clearance = math.inf
    deviation = 0.0
    at_goal = False
    for _ in range(ticks):
        r = dwa.plan(z, u, path, obstacles, road=road)
        assert r.desired.shape == (dwa.settings.horizon_steps, 3)
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
        deviation = max(deviation, abs(float(z[1])))
        for ox, oy, rad in obstacles:
            clearance = min(clearance, math.hypot(z[0] - ox, z[1] - oy) - rad)
        if r.at_goal and u[0] < 1e-6:
            at_goal = True
            break
    return z, clearance, deviation, at_goal


def test_reaches_the_goal_on_a_clear_path() -> None:
    z, _, deviation, at_goal = _drive([])
    assert at_goal
    assert abs(z[0] - 8.0) < 0.2
    assert deviation < 0.02


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_avoids_an_obstacle_on_the_path(side: float) -> None:
    obstacle = (4.0, side * 0.15, 0.25)  # blocks the path: path clearance 0.1 m < half the width
    z, clearance, deviation, at_goal = _drive([obstacle])
    assert clearance > 0.5 * MODEL_CAR.width  # no contact of the footprint circle
    assert deviation > 0.2  # it went round
    assert at_goal and abs(z[0] - 8.0) < 0.2


def test_plain_dwa_never_collides_with_an_obstacle_dead_ahead() -> None:
    # dead centre, without the detour: plain DWA may stop in front of it (a local minimum), but never drives into it
    _, clearance, _, _ = _drive([(4.0, 0.0, 0.3)], ticks=150, settings=DwaSettings(detour=False))
    assert clearance > 0.5 * MODEL_CAR.width


def test_goes_round_an_obstacle_dead_ahead() -> None:
    z, clearance, deviation, at_goal = _drive([(4.0, 0.0, 0.3)])
    assert clearance > 0.5 * MODEL_CAR.width
    assert deviation > 0.3 + 0.5 * MODEL_CAR.width  # it went round, not through
    assert at_goal and abs(z[0] - 8.0) < 0.2


def _box_gap(z: np.ndarray, centre: tuple[float, float], length: float, width: float) -> float:
    """Distance of the vehicle's footprint circle to an axis-aligned box, m (negative: contact)."""
    dx = max(abs(z[0] - centre[0]) - 0.5 * length, 0.0)
    dy = max(abs(z[1] - centre[1]) - 0.5 * width, 0.0)
    return math.hypot(dx, dy) - 0.5 * MODEL_CAR.width


def test_closed_loop_with_the_mpc_goes_round_a_dead_centre_box_and_back() -> None:
    # DWA -> desired trajectory -> MPC -> kinematic model, a 0.4 m box dead centre on a straight path
    params = MODEL_CAR
    path = straight(12.0)
    centre, size = (4.0, 0.0), 0.4
    obstacles = box_obstacle(centre, size, size)
    dwa = Dwa(params)
    mpc = Mpc(params)
    mpc.reset((0.0, 0.0))
    z = np.zeros(3)
    u = np.zeros(2)
    gap = math.inf
    deviation = 0.0
    slowest = math.inf
    for k in range(300):
        plan = dwa.plan(z, u, path, obstacles)
        r = mpc.step(z, plan.desired, w=0.5)
        assert not r.fallback
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
        gap = min(gap, _box_gap(z, centre, size, size))
        deviation = max(deviation, abs(float(z[1])))
        if k >= 10 and z[0] < 8.0:  # after starting, until well past the box
            slowest = min(slowest, float(u[0]))
        if plan.at_goal and r.speed < 1e-3:
            break
    assert gap > 0.03  # no contact, with a margin
    assert deviation > 0.5 * size + 0.5 * params.width  # round the box, not through it
    assert slowest > 0.3  # it never stopped in front of the box
    assert abs(z[0] - 12.0) < 0.25 and abs(z[1]) < 0.05  # back on the path, at the goal


def test_stops_in_front_when_no_detour_is_free() -> None:
    # a corridor closed by a cross wall: the only right thing is to stop before the wall, without contact
    params = MODEL_CAR
    walls = [(x, side * 0.8, 0.15) for x in np.arange(2.5, 6.0, 0.25) for side in (1.0, -1.0)]
    walls += [(4.0, y, 0.15) for y in np.arange(-0.55, 0.56, 0.275)]
    corridor = RoadLimits(lambda s: np.full_like(s, 1.6), params.max_speed)  # m: the walls' road
    z, clearance, deviation, _ = _drive(walls, ticks=120, road=corridor)
    assert clearance > 0.5 * params.width
    assert z[0] < 4.0 - 0.15 - 0.5 * params.width
    assert deviation < 0.1  # it did not try to squeeze round


def test_stop_plan_when_no_detour_is_free() -> None:
    params = MODEL_CAR
    dwa = Dwa(params)
    walls = [(x, side * 0.8, 0.15) for x in np.arange(1.5, 5.0, 0.25) for side in (1.0, -1.0)]
    walls += [(3.0, y, 0.15) for y in np.arange(-0.55, 0.56, 0.275)]
    z = np.array([2.4, 0.0, 0.0])
    u = np.zeros(2)
    for _ in range(30):  # settle in front of the wall
        r = dwa.plan(z, u, straight(8.0), walls)
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
    assert r.speed < 0.05 and not r.at_goal


def test_box_obstacle_covers_the_box() -> None:
    circles = box_obstacle((1.0, -2.0), 1.2, 0.4, heading=0.3)
    c, s = math.cos(0.3), math.sin(0.3)
    grid = np.stack(np.meshgrid(np.linspace(-0.6, 0.6, 25), np.linspace(-0.2, 0.2, 9)), axis=-1).reshape(-1, 2)
    world = np.array([1.0, -2.0]) + grid @ np.array([[c, s], [-s, c]])
    d = np.hypot(world[:, None, 0] - circles[:, 0], world[:, None, 1] - circles[:, 1]) - circles[:, 2]
    assert np.all(d.min(axis=1) <= 1e-9)  # every point of the box is inside a circle
    assert circles[:, 2].max() < 0.2 * 1.2  # and the cover is tight
    with pytest.raises(ValueError):
        box_obstacle((0.0, 0.0), 0.0, 1.0)


def test_all_samples_colliding_brakes() -> None:
    params = MODEL_CAR
    dwa = Dwa(params)
    # inside a ring of obstacles
    ring = [(0.3 * math.cos(a), 0.3 * math.sin(a), 0.12) for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
    r = dwa.plan([0.0, 0.0, 0.0], [1.0, 0.0], straight(5.0), ring)
    assert r.blocked and r.n_valid == 0
    assert r.speed < 1.0
    assert np.all(np.diff(np.hypot(*np.diff(r.desired[:, :2], axis=0).T)) <= 1e-12)  # slowing down


def test_defaults_are_dwa_local_planner_s() -> None:
    s = DwaSettings()
    assert (s.sim_time, s.vx_samples, s.vth_samples) == (1.7, 6, 20)
    assert (s.path_distance_bias, s.goal_distance_bias, s.occdist_scale) == (32.0, 24.0, 0.01)


def test_mpc_tracks_the_dwa_plan_to_the_goal() -> None:
    params = MODEL_CAR
    path = straight(8.0)
    dwa = Dwa(params)
    mpc = Mpc(params)
    mpc.reset((0.0, 0.0))
    z = np.zeros(3)
    u = np.zeros(2)
    for _ in range(200):
        plan = dwa.plan(z, u, path, [(4.0, 1.0, 0.2)])  # an obstacle beside the path
        r = mpc.step(z, plan.desired, w=0.5)
        assert not r.fallback
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
        if plan.at_goal and r.speed < 1e-3:
            break
    assert abs(z[0] - 8.0) < 0.25 and abs(z[1]) < 0.05


def test_a_track_the_car_stands_in_does_not_stall_it() -> None:
    # a false (or misplaced) track overlapping the car's left side, as the DWA-NMPC tracker can
    # hold one beside a box it passes: the car would have hit a real one. Samples that get no
    # deeper into it stay valid, so the car drives on instead of braking for good beside it.
    params = PASSENGER_CAR
    dwa = Dwa(params)
    ghost = [(0.5, 1.0, 0.3)]  # m: 0.7-1.3 m left of the centreline; the car's side is at 0.915
    r = dwa.plan([0.0, 0.0, 0.0], [5.0, 0.0], straight(60.0), ghost)
    assert not r.blocked and r.speed > 4.0
    circles = np.array([[0.5, 1.0, 0.3, 0.0, 0.0]])
    t = np.arange(r.rollout.shape[0]) * dwa.settings.sim_time / (r.rollout.shape[0] - 1)
    clear = footprint_clearance(r.rollout[None], circles, t, params.length, params.width)[0]
    assert np.all(clear >= clear[0] - 1e-9)  # never deeper into it than where it stands


def test_braking_when_every_sample_collides_steers_away_from_the_edge() -> None:
    # a wall across the road ahead, the car running towards the right edge with its wheels
    # turned right: keeping that slip while braking would carry it off the road
    params = PASSENGER_CAR
    dwa = Dwa(params)
    wall = [(14.0, y, 0.5) for y in np.linspace(-3.0, 3.0, 13)]
    road = RoadLimits(lambda s: np.full_like(s, 7.0), 20.0)
    z0, om0 = [0.0, -1.6, -0.12], -0.08
    r = dwa.plan(z0, [12.0, om0], straight(60.0), wall, road=road)
    assert r.blocked
    # turned away from the right edge, as far as the slip's rate limit lets it this step
    assert r.slip > om0
    assert r.slip == pytest.approx(float(dwa.last_scores["omega"].max()))
