"""Obstacles, seed split, collision / off-road / goal checks."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle.params import MODEL_CAR, PASSENGER_CAR, preset
from vehicle.sim.routes import road, route_names
from vehicle.sim.world import (
    EVAL_SEED_START,
    VALIDATION_SEED_START,
    Box,
    DynamicObstacle,
    SeedSet,
    StaticObstacle,
    World,
    boxes_overlap,
    evaluation_seeds,
    make_world,
    seed_split,
    training_seeds,
    validation_seeds,
)


def test_seed_split() -> None:
    assert (VALIDATION_SEED_START, EVAL_SEED_START) == (900_000, 1_000_000)
    assert seed_split(0) is SeedSet.TRAINING
    assert seed_split(899_999) is SeedSet.TRAINING
    assert seed_split(900_000) is SeedSet.VALIDATION
    assert seed_split(999_999) is SeedSet.VALIDATION
    assert seed_split(1_000_000) is SeedSet.EVALUATION
    assert all(seed_split(s) is SeedSet.TRAINING for s in training_seeds(100))
    assert all(seed_split(s) is SeedSet.VALIDATION for s in validation_seeds(100))
    assert all(seed_split(s) is SeedSet.EVALUATION for s in evaluation_seeds(100))
    assert validation_seeds(2, start=99_998) == [999_998, 999_999]
    assert not set(training_seeds(1000)) & set(evaluation_seeds(1000))
    with pytest.raises(ValueError):
        training_seeds(10, start=VALIDATION_SEED_START - 5)
    with pytest.raises(ValueError):
        validation_seeds(3, start=99_998)  # the third would be an evaluation seed
    with pytest.raises(ValueError):
        seed_split(-1)


def test_placement_is_seeded() -> None:
    r = road("rural-road")
    a = make_world(r, PASSENGER_CAR, 7)
    b = make_world(r, PASSENGER_CAR, 7)
    c = make_world(r, PASSENGER_CAR, 8)
    assert a.static == b.static and a.dynamic == b.dynamic
    assert (a.static, a.dynamic) != (c.static, c.dynamic)


@pytest.mark.parametrize("name", route_names())
def test_passable_obstacles_leave_a_gap(name: str) -> None:
    r = road(name)
    p = preset(r.preset)
    kinds = set()
    for seed in range(20):
        w = make_world(r, p, seed)
        for ob in w.static:
            kinds.add(ob.blocking)
            c = ob.box.corners()
            proj = r.project(c[:, 0], c[:, 1])
            half = 0.5 * float(r.width_at(ob.s))
            if ob.blocking:
                assert proj.lateral.min() <= -half and proj.lateral.max() >= half
            else:
                gap = max(proj.lateral.min() + half, half - proj.lateral.max())
                assert gap >= 1.5 * p.width
        for d in w.dynamic:
            assert d.speed_mps < r.speed_limit
    assert len(kinds) >= 1


def test_some_worlds_block_and_some_have_traffic() -> None:
    r = road("straight")
    worlds = [make_world(r, PASSENGER_CAR, s) for s in range(40)]
    assert any(any(o.blocking for o in w.static) for w in worlds)
    assert any(not o.blocking for w in worlds for o in w.static)
    speeds = {d.speed_mps for w in worlds for d in w.dynamic}
    assert len(speeds) > 5


def test_box_overlap() -> None:
    a = Box(0, 0, 0, 2, 1, 1).corners()
    assert boxes_overlap(a, Box(1.5, 0.0, 0.3, 2, 1, 1).corners())
    assert not boxes_overlap(a, Box(3.0, 0.0, 0.0, 2, 1, 1).corners())
    # Rotated 45 degrees: a corner-to-corner near miss that axis-aligned tests get wrong.
    assert not boxes_overlap(a, Box(1.0 + 0.5 + 0.75, 0.5 + 0.75, np.pi / 4, 1, 1, 1).corners())


def test_collision_off_road_goal() -> None:
    r = road("straight")
    w = World(r, PASSENGER_CAR, 0)
    w.static.append(StaticObstacle(Box(50.0, 0.0, 0.0, 1.0, 1.0, 1.0), 50.0, 0.0, False))
    assert not w.collides(40.0, 0.0, 0.0, 0.0)
    assert w.collides(50.0 - 0.5 - PASSENGER_CAR.length / 2 + 0.05, 0.0, 0.0, 0.0)
    assert not w.collides(50.0 - 0.5 - PASSENGER_CAR.length / 2 - 0.05, 0.0, 0.0, 0.0)
    half = 3.5
    assert not w.off_road(20.0, half - PASSENGER_CAR.width / 2 - 0.01, 0.0)
    assert w.off_road(20.0, half - PASSENGER_CAR.width / 2 + 0.01, 0.0)
    assert w.off_road(20.0, -half, 0.0)
    assert not w.at_goal(200.0)
    assert w.at_goal(r.length - 0.5 * PASSENGER_CAR.length)


def test_dynamic_obstacles_move_along_the_road() -> None:
    r = road("arc-left-r100")
    car = DynamicObstacle(s0=20.0, lateral=1.0, speed_mps=10.0, length=4.0, width=1.8, height=1.4)
    w = World(r, PASSENGER_CAR, 0, dynamic=[car])
    box = w.boxes(5.0)[0]
    expect = r.pose_at(70.0, 1.0)
    assert (box.x, box.y, box.heading) == pytest.approx(tuple(expect))
    assert w.collides(box.x, box.y, box.heading, 5.0)
    assert not w.collides(box.x, box.y, box.heading, 0.0)
    assert w.boxes(100.0) == []  # left the road at its end


def test_model_car_worlds_are_scaled() -> None:
    r = road("indoor-loop")
    for seed in range(10):
        w = make_world(r, MODEL_CAR, seed)
        for ob in w.static:
            assert ob.box.length < 1.0


@pytest.mark.parametrize("name", ["straight", "s-bend", "narrowing", "indoor-loop", "rural-road"])
def test_other_vehicles_go_around_passable_obstacles_and_stop_before_blocking_ones(name: str) -> None:
    r = road(name)
    p = preset(r.preset)
    moved = 0
    for seed in range(12):
        w = make_world(r, p, seed)
        statics = World(r, p, seed, static=w.static)
        for car in w.dynamic:
            t_end = (r.length - car.s0) / car.speed_mps + 5.0
            for t in np.arange(0.0, t_end, 0.25):
                if not car.active(r, float(t)):
                    break
                box = car.box_on(r, float(t))
                assert not statics.collides(box.x, box.y, box.heading, float(t)), (seed, t)
                assert not statics.off_road(box.x, box.y, box.heading)
            if car.stop_s is not None:
                assert car.speed_at(t_end) == 0.0 and car.s_at(t_end) == pytest.approx(car.stop_s)
            moved += 1
    assert moved > 2


def test_braking_profile_is_continuous() -> None:
    car = DynamicObstacle(0.0, 0.0, 10.0, 4.0, 1.8, 1.4, stop_s=100.0, decel=2.0)
    ts = np.arange(0.0, 20.0, 0.01)
    s = np.array([car.s_at(float(t)) for t in ts])
    v = np.array([car.speed_at(float(t)) for t in ts])
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(100.0)
    np.testing.assert_allclose(np.diff(s) / 0.01, 0.5 * (v[1:] + v[:-1]), atol=0.02)
