"""The camera-limited expert: it knows only what the camera has shown it, and never drives faster
than it can stop within what it sees."""

from __future__ import annotations

import math

import numpy as np

from vehicle.camera import SIGHT_RANGE
from vehicle.params import PASSENGER_CAR
from vehicle.sim.expert import Expert, run_episode
from vehicle.sim.limited_expert import LimitedExpert
from vehicle.sim.routes import road
from vehicle.sim.world import Box, DynamicObstacle, Outcome, StaticObstacle, World, evaluation_seeds, make_world

P = PASSENGER_CAR


def _wall(x: float) -> StaticObstacle:
    """A blocking wall across the straight road at x (m)."""
    return StaticObstacle(Box(x, 0.0, 0.0, 1.0, 8.0, 1.0), x, 0.0, True)


def _camera_range(expert: LimitedExpert, box: Box, pose: tuple[float, float, float]) -> float:
    """m from the camera to the box's nearest corner."""
    cam = expert.camera
    assert cam is not None
    veh = cam.world_to_vehicle(box.corners(), pose)
    return float(np.min(np.hypot(veh[:, 0] - cam.mount.forward, veh[:, 1])))


def test_an_obstacle_is_unknown_until_it_comes_within_sight() -> None:
    wall = _wall(150.0)
    world = World(road("straight"), P, 0, static=[wall])
    expert = LimitedExpert(world)
    assert expert.sight_range == SIGHT_RANGE
    assert expert.blocking == [] and expert.known_static == set()  # nothing seen yet, nothing planned
    first_seen = None
    for x in np.arange(0.0, 140.0, 1.0):
        pose = (float(x), 0.0, 0.0)
        expert.observe(pose, 0.0)
        if expert.known_static:
            first_seen = float(x)
            break
        assert expert.blocking == []
        # while unseen it does not brake for the wall: the same speed limit as on the empty road
        empty = LimitedExpert(World(world.road, P, 0))
        empty.sight = expert.sight = 200.0
        assert expert.speed_limit(float(x), 20.0, 0.0) == empty.speed_limit(float(x), 20.0, 0.0)
    assert first_seen is not None
    rng = _camera_range(expert, wall.box, (first_seen, 0.0, 0.0))
    assert SIGHT_RANGE - 1.5 < rng <= SIGHT_RANGE  # seen at the first pose within range (1 m steps)
    assert len(expert.blocking) == 1  # now it plans the stop
    expert.observe((first_seen + 200.0, 0.0, math.pi), 1.0)  # looking away: remembered
    assert expert.known_static == {0}


def test_an_obstacle_outside_the_field_of_view_is_never_known() -> None:
    # 10 m ahead of the camera but 30 m to the left: 72 deg off the axis, the image spans +-40 deg
    beside = StaticObstacle(Box(12.0, 30.0, 0.0, 1.0, 1.0, 1.0), 12.0, 30.0, False)
    behind = StaticObstacle(Box(-20.0, 0.0, 0.0, 1.0, 3.0, 1.0), 0.0, 0.0, False)
    world = World(road("straight"), P, 0, static=[beside, behind])
    expert = LimitedExpert(world)
    for t in np.arange(0.0, 2.0, 0.05):
        expert.observe((0.0, 0.0, 0.0), float(t))
    assert expert.known_static == set()
    assert expert.passable == [] and expert.blocking == []
    expert.observe((0.0, 0.0, math.atan2(30.0, 11.0)), 2.0)  # turned towards it: now in view
    assert expert.known_static == {0}


def test_a_car_out_of_view_is_not_followed() -> None:
    car = DynamicObstacle(90.0, 0.0, 5.0, P.length, P.width, 1.4)  # 90 m ahead: beyond sight
    world = World(road("straight"), P, 0, dynamic=[car])
    expert = LimitedExpert(world)
    expert.observe((0.0, 0.0, 0.0), 0.0)
    assert expert.others(0.0) == []
    assert len(Expert(world).others(0.0)) == 1  # the privileged expert knows it
    t = 10.0  # the car at 140 m, the vehicle at 90 m: 50 m
    expert.observe((90.0, 0.0, 0.0), t)
    (other,) = expert.others(t)
    assert other.s == car.s_at(t) and other.speed == car.speed_mps
    expert.observe((90.0, 0.0, math.pi), t + 1.0)  # looking away: extrapolated at its last speed
    (other,) = expert.others(t + 2.0)
    assert other.s == car.s_at(t) + 2.0 * car.speed_mps


def test_speed_lets_it_stop_within_the_distance_it_sees() -> None:
    expert = LimitedExpert(World(road("straight"), P, 0))
    stand = expert.config.standoff * P.length
    for sight in (10.0, 30.0, 60.0):
        expert.sight = sight
        for speed in (0.0, 10.0, 20.0, 25.0):
            v = expert.speed_limit(50.0, speed, 0.0)
            assert v * v / (2 * 0.8 * P.max_decel) + speed * P.speed_time_constant + stand <= sight + 1e-6 or v == 0.0
    expert.sight = 60.0
    assert expert.speed_limit(50.0, 18.0, 0.0) > 15.0  # not needlessly slow: ~18.6 m/s at 60 m


def test_the_sight_is_shortened_where_the_road_leaves_the_view() -> None:
    straight = LimitedExpert(World(road("straight"), P, 0))
    assert straight.sight_distance((50.0, 0.0, 0.0), 50.0) >= SIGHT_RANGE - 2.0
    r = road("arc-left-r30")  # 80 m straight, then the quarter turn of radius 30 m
    arc = LimitedExpert(World(r, P, 0))
    s = 95.0  # on the arc
    pose = tuple(float(v) for v in r.pose_at(s))
    sight = arc.sight_distance((pose[0], pose[1], pose[2]), s)
    # a chord at bearing theta spans 2 R theta of arc: 2 * 30 m * 40 deg = 42 m from the camera
    assert 25.0 < sight < 45.0


def test_without_the_sight_cap_a_wall_that_comes_into_view_is_hit() -> None:
    r = road("arc-left-r300")  # long enough to reach the 25 m/s limit before the wall
    s = 250.0
    x, y, heading = (float(v) for v in r.pose_at(s))
    world = World(r, P, 0, static=[StaticObstacle(Box(x, y, heading, 1.0, 8.0, 1.0), s, 0.0, True)])
    capped = run_episode(world, expert=LimitedExpert(world))
    assert capped.outcome is Outcome.STOPPED
    assert float(capped.speed.max()) < 19.0  # ~18.6 m/s: a stop at 0.8 x 5 m/s^2 within 60 m
    uncapped = run_episode(world, expert=LimitedExpert(world, cap_speed=False))
    assert float(uncapped.speed.max()) > 24.0
    assert uncapped.outcome is Outcome.COLLISION  # 25 m/s, seen at 60 m: the stop needs ~62 m
    assert Expert(world).blocking  # the privileged expert plans the stop from the start
    assert run_episode(world).outcome is Outcome.STOPPED


def test_solves_seeded_evaluation_worlds() -> None:
    outcomes = []
    for name in ("straight", "s-bend", "arc-right-r30", "narrowing"):
        for seed in evaluation_seeds(3):
            world = make_world(road(name), P, seed)
            outcomes.append((name, seed, run_episode(world, dt=0.04, expert=LimitedExpert(world)).outcome))
    assert all(o in (Outcome.GOAL, Outcome.STOPPED) for _, _, o in outcomes), outcomes


def test_run_episode_refuses_an_expert_of_another_world() -> None:
    a, b = World(road("straight"), P, 0), World(road("straight"), P, 1)
    try:
        run_episode(a, expert=LimitedExpert(b))
    except ValueError as exc:
        assert "another world" in str(exc)
    else:
        raise AssertionError("no error")
