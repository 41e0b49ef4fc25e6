"""LVD-NMPC's detector check on rendered frames: the camera obstacle detector's tracks make the
offsets that run into a box short and charge their candidates a hit (and, while it intervenes,
those that hug the road's edge), so a network that ranks the
box's side first (and whose free-distance head sees nothing) is overruled; off, nothing changes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from control.mpc.settings import MpcSettings
from control.policies.detector_check import DetectorCheck
from control.policies.factory import circle_detector
from control.policies.interface import PerceptionOutput, Sighting, VehicleState
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import CandidateSettings, build_candidates, candidate_grid
from perception.free_space import COLLISION, OFF_ROAD
from perception.inference import LvdPerception
from perception.lvd_net import LvdNet, LvdNetConfig
from replay.eval.trial_setup import route_view
from vehicle.params import PASSENGER_CAR
from vehicle.sim.render import make_camera
from vehicle.sim.routes import road
from vehicle.sim.world import Box

P = PASSENGER_CAR
CFG = CandidateSettings()
RANGE = 35.0  # m, the free-distance head's
SPEED = 10.0  # m/s
BOX = Box(95.0, -1.2, 0.0, 2.0, 1.8, 1.6)  # right of the centreline, its near face at 94 m
OFFSETS, LEVELS = candidate_grid(CFG)


def _frames(n: int = 12) -> list[tuple[float, tuple[float, float, float], np.ndarray]]:
    """(stamp, pose, rendered frame) of a car driving the straight road's centreline at SPEED
    towards BOX, at 10 Hz from x 60 m."""
    camera = make_camera(P, 1_000_001)
    rd = road("straight")
    out = []
    for i in range(n):
        pose = (60.0 + SPEED * 0.1 * i, 0.0, 0.0)
        out.append((1.0 + 0.1 * i, pose, camera.render(rd, pose, [BOX], frame=i)))
    return out


def _policy(check: bool) -> LvdNmpcPolicy:
    torch.manual_seed(0)
    net = LvdNet(LvdNetConfig()).eval()
    dc = DetectorCheck(P, circle_detector(P), RANGE) if check else None
    return LvdNmpcPolicy(P, LvdPerception(net, None, P, num_threads=1), MpcSettings(), candidates=CFG, check=dc)


def _k(offset: float) -> int:
    return int(np.flatnonzero((offset == OFFSETS) & (LEVELS == 1.0))[0])


def test_the_tracks_make_the_boxs_offsets_short_and_charge_their_candidates_a_hit() -> None:
    check = DetectorCheck(P, circle_detector(P), RANGE)
    route = route_view(road("straight"), P)
    brake = CFG.brake_fraction * P.max_decel
    for stamp, pose, image in _frames():
        state = VehicleState(stamp=stamp, x=pose[0], y=pose[1], heading=pose[2], speed=SPEED)
        cand = build_candidates(route.xy, pose, SPEED, SPEED, P, CFG)
        found = check.assess(Sighting(stamp, pose, check.detect(image, pose)), state, route, cand, brake, RANGE)
    ahead = BOX.x - 0.5 * BOX.length - pose[0]  # m from the car's centre to the box's near face
    right, left = CFG.offsets.index(-1.0), CFG.offsets.index(1.75)
    assert found.free[right] == pytest.approx(ahead - 0.5 * P.length, abs=2.5)
    assert found.free[CFG.offsets.index(0.0)] < RANGE  # the centre's footprint reaches it too
    assert math.isinf(found.free[left]) and math.isinf(found.free[-1])
    assert 0.0 < found.penalty[_k(-1.0)] <= COLLISION
    assert found.penalty[_k(1.75)] == 0.0  # round it
    # +2.5 m runs within a hit margin of the 7 m road's edge: charged that while the check intervenes
    assert 0.0 < found.penalty[_k(2.5)] < OFF_ROAD
    # the same frames without the box: nothing in the way
    check.reset()
    camera, rd = make_camera(P, 1_000_001), road("straight")
    for i, (stamp, pose, _) in enumerate(_frames()):
        state = VehicleState(stamp=stamp, x=pose[0], y=pose[1], heading=pose[2], speed=SPEED)
        cand = build_candidates(route.xy, pose, SPEED, SPEED, P, CFG)
        bare = Sighting(stamp, pose, check.detect(camera.render(rd, pose, [], frame=i), pose))
        empty = check.assess(bare, state, route, cand, brake, RANGE)
    assert np.all(np.isinf(empty.free)) and np.all(empty.penalty == 0.0)


@pytest.mark.parametrize("check", [True, False])
def test_a_network_ranking_the_boxs_side_first_is_overruled_only_with_the_check(check: bool) -> None:
    policy = _policy(check)
    route = route_view(road("straight"), P)
    scores = np.full(CFG.count, -0.6)
    scores[_k(-1.0)] = 0.0  # the network: the box's side first
    scores[_k(1.75)] = -0.5  # the clear side half a hit behind: more than the avoidance's margin
    blind = np.full(len(CFG.offsets), np.inf)  # and its head sees nothing
    for stamp, pose, image in _frames():
        state = VehicleState(stamp=stamp, x=pose[0], y=pose[1], heading=pose[2], speed=SPEED)
        sighting = Sighting(stamp, pose, policy.check.detect(image, pose)) if policy.check is not None else None
        seen = PerceptionOutput(stamp, 0.0, 0.8, 0.0, scores=scores, free=blind, sighting=sighting)
        policy.control(state, route, seen)
    assert policy.chosen is not None
    if check:
        assert OFFSETS[policy.chosen] > 1.0  # round the box's left
    else:
        assert policy.chosen == _k(-1.0)  # into it


def test_the_policy_reads_each_frames_detection_a_frame_later_and_a_reset_drops_the_one_running() -> None:
    """The detector runs on the check's thread a frame behind the network: each fresh perception
    output carries the circles a detector of its own finds in the frame before (the first output
    none), at that frame's stamp and pose; after a reset the next frame again has none."""
    policy = _policy(True)
    serial = circle_detector(P)  # the same detector run on the calling thread, frame by frame
    route = route_view(road("straight"), P)
    frames = _frames(6)
    previous = np.zeros((0, 3))
    for i, (stamp, pose, image) in enumerate(frames):
        state = VehicleState(stamp=stamp, x=pose[0], y=pose[1], heading=pose[2], speed=SPEED)
        out = policy.perceive(image, stamp, state, route)
        expected = np.asarray(serial(image, pose), dtype=float).reshape(-1, 3)
        if i == 0:
            assert out.sighting is None and out.obstacles.shape == (0, 3)
        else:
            assert out.sighting is not None and out.sighting.stamp == frames[i - 1][0]
            assert out.sighting.pose == frames[i - 1][1]
            np.testing.assert_array_equal(out.sighting.circles, previous)
            np.testing.assert_array_equal(out.obstacles, previous)
        previous = expected
    assert previous.shape[0] >= 1  # the box is found: the comparison above is not of empty sets
    policy.reset()
    stamp, pose, image = frames[0]
    state = VehicleState(stamp=stamp, x=pose[0], y=pose[1], heading=pose[2], speed=SPEED)
    assert policy.perceive(image, stamp, state, route).sighting is None
