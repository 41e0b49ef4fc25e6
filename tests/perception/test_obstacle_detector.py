"""DWA-NMPC's camera obstacle detector on rendered frames of the straight road."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.obstacle_detector import Detection, ObstacleDetector, to_obstacles
from perception.train.detector_eval import EvalConfig, Truth, evaluate, match, visible_truths
from vehicle.params import PASSENGER_CAR
from vehicle.sim.render import make_camera
from vehicle.sim.routes import road
from vehicle.sim.world import Box, World

POSE = (60.0, 0.0, 0.0)  # on the straight road's centreline, looking along it
SEEDS = (1_000_001, 1_000_002)  # two evaluation worlds' lighting
RANGES = (8.0, 15.0, 25.0, 35.0)  # m ahead of the centre of mass (the box's near face)
OFFSETS = (-1.5, 0.0, 1.5)  # m, left positive


def box_at(x: float, y: float) -> Box:
    """A 2 m long, 1.6 m wide, 1.5 m high box whose near face is x m ahead of POSE."""
    return Box(POSE[0] + x + 1.0, POSE[1] + y, 0.0, 2.0, 1.6, 1.5)


@pytest.mark.parametrize("seed", SEEDS)
def test_finds_a_box_at_known_positions(seed: int) -> None:
    camera = make_camera(PASSENGER_CAR, seed)
    detector = ObstacleDetector(camera)
    r = road("straight")
    misses = []
    for x in RANGES:
        for y in OFFSETS:
            found = detector.detect(camera.render(r, POSE, [box_at(x, y)], frame=1))
            ok = (
                len(found) == 1
                and abs(found[0].x - x) <= max(0.5, 0.08 * x)
                and abs(found[0].y - y) <= 0.5
                and 1.6 * 0.7 <= found[0].width <= 1.6 * 1.5
            )
            if not ok:
                misses.append((x, y, found))
    assert not misses


@pytest.mark.parametrize("seed", SEEDS)
def test_empty_road_gives_nothing(seed: int) -> None:
    camera = make_camera(PASSENGER_CAR, seed)
    detector = ObstacleDetector(camera)
    r = road("straight")
    for frame, s in enumerate((20.0, 60.0, 150.0)):
        pose = (s, 0.0, 0.0)
        assert detector.detect(camera.render(r, pose, [], frame)) == []


def test_near_and_far_boxes_are_told_apart() -> None:
    camera = make_camera(PASSENGER_CAR, SEEDS[0])
    found = ObstacleDetector(camera).detect(
        camera.render(road("straight"), POSE, [box_at(10.0, -1.5), box_at(30.0, 1.5)], frame=2)
    )
    assert len(found) == 2  # sorted by range
    assert (found[0].x, found[0].y) == pytest.approx((10.0, -1.5), abs=0.5)
    assert (found[1].x, found[1].y) == pytest.approx((30.0, 1.5), abs=0.08 * 30)


def test_a_wrong_frame_is_refused_and_counted() -> None:
    detector = ObstacleDetector(make_camera(PASSENGER_CAR, SEEDS[0]))
    with pytest.raises(ValueError, match="640x360"):
        detector.detect(np.zeros((180, 320, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        detector.detect(np.zeros((360, 640, 3), np.float32))
    assert (detector.rejected, detector.frames) == (2, 0)


def test_obstacles_for_dwa_touch_the_near_face() -> None:
    d = Detection(x=10.0, y=0.0, width=2.0, range=8.6, box=(0, 0, 1, 1), score=1.0)
    side = Detection(x=10.0, y=10.0, width=1.0, range=14.1, box=(0, 0, 1, 1), score=1.0)
    circles = to_obstacles([d, side])
    assert circles.shape == (2, 3)
    assert tuple(circles[0]) == pytest.approx((11.0, 0.0, 1.0))
    # behind the face along the line of sight, at the detection's half width
    assert math.hypot(circles[1, 0] - 10.0, circles[1, 1] - 10.0) == pytest.approx(0.5)
    assert circles[1, 0] > 10.0 and circles[1, 1] > 10.0
    # in the map frame of a pose: rotated and shifted
    world = to_obstacles([d], pose=(5.0, 2.0, math.pi / 2), margin=0.25)
    assert tuple(world[0]) == pytest.approx((5.0, 2.0 + 11.25, 1.25))
    assert to_obstacles([]).shape == (0, 3)


def test_truth_matching_and_a_tiny_evaluation() -> None:
    camera = make_camera(PASSENGER_CAR, SEEDS[0])
    r = road("straight")
    world = World(r, PASSENGER_CAR, SEEDS[0])
    truths = visible_truths(camera, world, POSE, 0.0, 0)
    assert truths == []  # no obstacles in this world
    d = Detection(x=20.0, y=0.5, width=1.6, range=18.6, box=(0, 0, 1, 1), score=1.0)
    far = Detection(x=40.0, y=0.0, width=1.6, range=38.6, box=(0, 0, 1, 1), score=1.0)
    t = Truth(x=20.2, y=0.4, width=1.6, range=18.8, visible_px=100)
    pairs = match([t], [far, d], gate_m=1.0, gate_frac=0.12)
    assert [(i, j) for i, j, _ in pairs] == [(0, 1)]
    reports = evaluate(
        EvalConfig(routes=("straight",), worlds_per_route=1, frames_per_world=3),
        {"adaptive": ObstacleDetector},
    )
    rep = reports["adaptive"]
    assert rep.frames == 3 and len(rep.detect_ms) == 3
    assert rep.found <= rep.truths


def test_a_car_ahead_touching_the_horizon_seam_is_found() -> None:
    # narrowing/2000001: the lead car 22 m ahead reaches above the horizon, where this world's
    # sky and grass models leave a seam of mask pixels across the frame; the blob of seam and car
    # together is wide and flat, and used to be dropped whole (the car unseen until 13 m)
    from vehicle.sim.routes import params_for
    from vehicle.sim.world import make_world

    params = params_for("narrowing")
    world = make_world(road("narrowing"), params, 2_000_001)
    t = 21.0  # s: the lead car at s = 251.5 m
    pose = tuple(float(v) for v in world.road.pose_at(229.5))
    camera = make_camera(params, 2_000_001)
    found = ObstacleDetector(camera).detect(camera.render_world(world, (pose[0], pose[1], pose[2]), t, frame=3))
    lead = [d for d in found if abs(d.y) < 1.0]
    assert len(lead) == 1
    assert lead[0].x == pytest.approx(251.5 - 2.385 - 229.5, abs=2.0)  # its rear face, ~19.6 m ahead
    assert 1.83 * 0.7 <= lead[0].width <= 1.83 * 1.5
