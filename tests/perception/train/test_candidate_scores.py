"""The teacher's candidate scores from the simulator's truth: round a passable box, a stop before a
wall, nothing off the road, and behind a slower car."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.candidates import Candidates, CandidateSettings, build_candidates, candidate_descriptors
from perception.free_space import FREE_STEP, HIT_MARGIN
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.train.candidate_scores import (
    CandidateScorer,
    decision_weights,
    free_distances,
    score_candidates,
    soft_target_loss,
    soft_targets,
)
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import road
from vehicle.sim.world import EVAL_SEED_START, Box, DynamicObstacle, StaticObstacle, World

P = PASSENGER_CAR
CFG = CandidateSettings()
ALLOWED = 20.0  # m/s


def _world(route: str = "straight") -> World:
    return World(road(route), P, EVAL_SEED_START)  # no obstacles until a test adds them


def _scores(world: World, s: float, speed: float, d: float = 0.0) -> tuple[np.ndarray, Candidates]:
    route_xy = world.road.pose_at(np.linspace(0.0, world.road.length, 301))[:, :2]
    pose = world.road.pose_at(s, d)
    cand = build_candidates(route_xy, pose, speed, ALLOWED, P, CFG)
    return score_candidates(world, cand, 0.0, ALLOWED, CFG.dt, CFG.brake_fraction * P.max_decel), cand


def test_an_empty_road_ranks_full_speed_in_the_lane_first() -> None:
    scores, cand = _scores(_world(), 20.0, 15.0)
    best = int(np.argmax(scores))
    assert cand.level[best] == 1.0 and cand.offset[best] == 0.0
    # slower is worse, and so is a needless sidestep
    assert scores[cand.index(1.0, 1.0)] < scores[best]
    assert scores[cand.index(0.0, 0.33)] < scores[best]


def test_a_box_in_the_lane_is_passed_on_either_side_not_hit() -> None:
    w = _world()
    w.static.append(StaticObstacle(Box(50.0, 0.0, 0.0, 1.0, 1.0, 1.0), 50.0, 0.0, False))  # 1 m box, lane centre
    scores, cand = _scores(w, 20.0, 12.0)
    centre = cand.index(0.0, 1.0)
    best = int(np.argmax(scores))
    assert abs(cand.offset[best]) >= 1.75 and cand.level[best] > 0.0
    assert scores[centre] < scores[best] - 1.0  # the hit costs more than all progress
    target = soft_targets(scores)
    assert abs(target.sum() - 1.0) < 1e-12 and target[centre] < 1e-3
    hits = scores < scores.max() - 1.0
    assert hits.sum() >= 4 and target[hits].sum() < 1e-3  # nothing on the candidates that hit it


def test_before_a_wall_the_stop_that_halts_short_scores_best() -> None:
    w = _world()
    w.static.append(StaticObstacle(Box(50.0, 0.0, 0.0, 1.0, 7.0, 1.0), 50.0, 0.0, True))  # edge to edge
    scores, cand = _scores(w, 25.0, 8.0)  # 22 m to its face; 8 m/s stops in 14 m at 2.25 m/s^2
    best = int(np.argmax(scores))
    assert cand.level[best] == 0.0
    moving = cand.level == 1.0
    assert np.all(scores[moving] < scores[best] - 1.0)


def test_a_pass_closer_than_the_margin_counts_as_a_hit() -> None:
    # a box whose inner face is 0.1 m beyond the car's side when the car holds the lane centre:
    # clear by geometry, too close for the controller to be sure of (HIT_MARGIN of the width)
    half_w = 0.5 * P.width
    assert HIT_MARGIN * P.width > 0.1
    w = _world()
    w.static.append(StaticObstacle(Box(50.0, half_w + 0.1 + 0.5, 0.0, 1.0, 1.0, 1.0), 50.0, 0.0, False))
    scores, cand = _scores(w, 20.0, 12.0)
    centre = cand.index(0.0, 1.0)
    best = int(np.argmax(scores))
    assert cand.offset[best] < 0.0  # away from the box
    assert scores[centre] < scores[best] - 1.0


def test_from_standstill_starting_beats_the_stop_by_all_the_progress() -> None:
    # progress is over the best reachable gain: at standstill the start gains little of what the
    # allowed speed would in 3 s, and still must outrank standing by far more than the temperature
    scores, cand = _scores(_world(), 20.0, 0.0)
    best = int(np.argmax(scores))
    stop = cand.index(0.0, 0.0)
    assert cand.level[best] > 0.0 and cand.offset[best] == 0.0
    assert scores[best] - scores[stop] > 0.9
    assert soft_targets(scores)[stop] < 0.05


def test_offsets_beyond_the_road_edge_are_penalised() -> None:
    w = _world("narrowing")  # 3.6 m wide near its end: half 1.8 m, the car's half width 0.92 m
    scores, cand = _scores(w, 240.0, 8.0)
    inside = cand.index(0.0, 1.0)
    outside = cand.index(2.5, 1.0)
    assert scores[outside] < scores[inside] - 0.75


def test_a_slower_car_ahead_in_the_lane_is_not_driven_into() -> None:
    w = _world()
    w.dynamic.append(DynamicObstacle(s0=45.0, lateral=0.0, speed_mps=5.0, length=4.5, width=1.8, height=1.4))
    scores, cand = _scores(w, 20.0, 15.0)
    best = int(np.argmax(scores))
    centre_fast = cand.index(0.0, 1.0)
    assert scores[centre_fast] < scores[best] - 1.0  # 15 m/s closes 25 m on a 5 m/s car within 3 s


def test_the_q_layers_learn_the_teachers_ranking_from_soft_targets() -> None:
    # a small network's route-relative Q over fixed latents, fitted to the teacher's distributions:
    # its best candidate becomes the teacher's best, for states that want different sides
    torch.manual_seed(0)
    net = LvdNet(LvdNetConfig(latent=64, reduced=32, head_hidden=16, q_hidden=32, tau_i=3, ref_points=4))
    desc = torch.as_tensor(candidate_descriptors(), dtype=torch.float32)
    k = desc.shape[0]
    rng = np.random.default_rng(0)
    latents = torch.relu(torch.as_tensor(rng.normal(size=(8, 32)), dtype=torch.float32))
    best = rng.integers(0, k, size=8)  # each state's right answer
    scores = np.full((8, k), -5.0)
    scores[np.arange(8), best] = 0.0
    targets = torch.as_tensor(np.stack([soft_targets(row) for row in scores]), dtype=torch.float32)
    opt = torch.optim.Adam([p for n, p in net.named_parameters() if n.startswith("q_")], lr=1e-2)
    first = float(soft_target_loss(net.route_values(latents, desc), targets).detach())
    for _ in range(300):
        opt.zero_grad()
        loss = soft_target_loss(net.route_values(latents, desc), targets)
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    assert net.route_values(latents, desc).argmax(dim=1).tolist() == best.tolist()


def test_soft_target_loss_is_least_at_the_targets() -> None:
    targets = torch.tensor([[0.7, 0.2, 0.1]])
    at = soft_target_loss(torch.log(targets), targets)
    entropy = float(-(targets * torch.log(targets)).sum())
    assert float(at) == pytest.approx(entropy, abs=1e-6)
    assert float(soft_target_loss(torch.tensor([[0.0, 1.0, 2.0]]), targets)) > float(at)
    with pytest.raises(ValueError, match="alike"):
        soft_target_loss(torch.zeros(1, 3), torch.zeros(1, 4))


def test_traversable_width_is_the_widest_free_corridor_over_the_road() -> None:
    w = _world()  # 7 m wide
    scorer = CandidateScorer(w, sight=60.0)
    assert scorer.width(20.0, 0.0, 30.0) == 1.0  # an empty road
    w.static.append(StaticObstacle(Box(40.0, 1.5, 0.0, 1.0, 1.0, 1.0), 40.0, 1.5, False))  # d 1.0 .. 2.0
    scorer = CandidateScorer(w, sight=60.0)
    assert scorer.width(20.0, 0.0, 30.0) == pytest.approx(4.5 / 7.0)  # -3.5 .. 1.0 is free
    assert scorer.width(20.0, 0.0, 10.0) == 1.0  # not yet within the stretch ahead
    assert CandidateScorer(w, sight=10.0).width(20.0, 0.0, 30.0) == 1.0  # beyond sight
    w.static.append(StaticObstacle(Box(41.0, -1.5, 0.0, 1.0, 4.0, 1.0), 41.0, -1.5, True))  # d -3.5 .. 0.5
    assert CandidateScorer(w, sight=60.0).width(20.0, 0.0, 30.0) == 0.0  # 0.5 m between them: closed


def test_the_teacher_does_not_rank_on_what_lies_beyond_sight() -> None:
    w = _world()
    w.static.append(StaticObstacle(Box(70.0, 0.0, 0.0, 1.0, 7.0, 1.0), 70.0, 0.0, True))  # a wall 50 m ahead
    route_xy = w.road.pose_at(np.linspace(0.0, w.road.length, 301))[:, :2]
    cand = build_candidates(route_xy, w.road.pose_at(20.0, 0.0), 20.0, ALLOWED, P, CFG)
    brake = CFG.brake_fraction * P.max_decel
    near = score_candidates(w, cand, 0.0, ALLOWED, CFG.dt, brake, sight=60.0)
    blind = score_candidates(w, cand, 0.0, ALLOWED, CFG.dt, brake, sight=30.0)
    fast = cand.index(0.0, 1.0)
    assert near[fast] < blind[fast] - 1.0  # seen: 20 m/s cannot stop short of it; unseen: no wall


def test_decision_weights_single_out_the_frames_where_the_lane_centre_is_wrong() -> None:
    scores = torch.tensor([[1.0, 0.9, 0.2], [1.0, 0.2, 0.8], [0.5, 0.5, 0.5]])  # default: candidate 1
    w = decision_weights(scores, default=1, boost=4.0)
    assert w.tolist() == [1.0, 5.0, 1.0]  # only the second: its best beats the default by 0.8 > 0.3
    per = torch.tensor([1.0, 2.0, 3.0])
    logits = torch.zeros(3, 3)
    targets = torch.softmax(scores / 0.1, dim=-1)
    weighted = soft_target_loss(logits, targets, per)
    plain = -(targets * torch.log_softmax(logits, dim=-1)).sum(dim=-1)
    assert float(weighted) == pytest.approx(float((per * plain).sum() / per.sum()))


def _free(world: World, s: float, speed: float, t: float = 0.0, d: float = 0.0) -> np.ndarray:
    route_xy = world.road.pose_at(np.linspace(0.0, world.road.length, 301))[:, :2]
    cand = build_candidates(route_xy, world.road.pose_at(s, d), speed, ALLOWED, P, CFG)
    return free_distances(world, None, cand, t, 35.0)


def test_the_free_distance_is_the_travel_to_an_obstacle_on_the_offset_and_the_sight_elsewhere() -> None:
    w = _world()
    np.testing.assert_array_equal(_free(w, 20.0, 12.0), np.full(len(CFG.offsets), 35.0))  # an empty road
    w.static.append(StaticObstacle(Box(50.0, 0.0, 0.0, 1.0, 1.0, 1.0), 50.0, 0.0, False))  # 1 m box, lane centre
    free = _free(w, 20.0, 12.0)
    centre = CFG.offsets.index(0.0)
    # the front (half a length ahead of the centre) meets the box's near face at 49.5 m
    assert abs(free[centre] - (49.5 - 0.5 * P.length - 20.0)) <= FREE_STEP
    # the widest offsets are clear of it (their ramp has moved them off the lane by then)
    assert free[0] == 35.0 and free[-1] == 35.0
    # a box beyond the sight is not seen
    assert _free(w, 0.0, 12.0)[centre] == 35.0


def test_a_lead_car_is_a_free_distance_where_it_is_now() -> None:
    w = _world()
    w.dynamic.append(DynamicObstacle(40.0, 0.0, 5.0, P.length, P.width, 1.4))
    free = _free(w, 20.0, 12.0, t=2.0)  # the lead car's centre is at 50 m then
    centre = CFG.offsets.index(0.0)
    assert abs(free[centre] - (50.0 - P.length - 20.0)) <= FREE_STEP
    later = _free(w, 20.0, 12.0, t=3.0)[centre]  # 5 m further on a second later
    assert abs(later - free[centre] - 5.0) <= FREE_STEP


def test_the_free_distance_ends_where_the_offset_leaves_the_road() -> None:
    w = World(road("narrowing"), P, EVAL_SEED_START)  # 8 m wide, narrowing to 3.6 m from 80 m on
    free = _free(w, 100.0, 10.0)  # the +-2.5 m moves (a 40 m ramp at level 1) run off it within 25 m
    assert free[0] < 25.0 and free[-1] < 25.0 and free[0] == free[-1]
    assert free[CFG.offsets.index(0.0)] == 35.0  # the centre stays on it
    assert np.all(_free(w, 20.0, 10.0) == 35.0)  # the wide part: every offset on the road
