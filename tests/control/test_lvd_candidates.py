"""LVD-NMPC driving the route-relative candidates: the candidate the scores rank first is the
desired trajectory, built by the same functions as the training labels; w below the stop width
drives that offset's stop; scores that are missing or not finite stop the car."""

from __future__ import annotations

import numpy as np
import torch

from control.mpc.settings import MpcSettings
from control.policies.interface import PerceptionOutput, RouteView, VehicleState
from control.policies.lvd_nmpc import CREEP_CAP, STOP_WIDTH, LvdNmpcPolicy
from perception.candidates import CandidateSettings, allowed_speed, build_candidates, candidate_grid, free_speed_cap
from perception.inference import LvdPerception
from perception.lvd_net import LvdNet, LvdNetConfig
from vehicle.params import PASSENGER_CAR

P = PASSENGER_CAR
CFG = CandidateSettings()
XY = np.stack((np.linspace(0.0, 400.0, 201), np.zeros(201)), axis=1)
ROUTE = RouteView.from_points("straight", XY, width=np.full(201, 7.0), speed_limit=np.full(201, 25.0))
STATE = VehicleState(stamp=1.0, x=50.0, y=0.0, heading=0.0, speed=12.0)


def _policy() -> LvdNmpcPolicy:
    torch.manual_seed(0)
    net = LvdNet(LvdNetConfig()).eval()
    return LvdNmpcPolicy(P, LvdPerception(net, None, P, num_threads=1), MpcSettings(), candidates=CFG)


def _scores(best: int) -> np.ndarray:
    out = np.zeros(CFG.count)
    out[best] = 1.0
    return out


def _perception(scores: np.ndarray | None, w: float = 0.8) -> PerceptionOutput:
    return PerceptionOutput(0.9, 0.0, w, 0.0, scores=scores)


def test_the_top_scored_candidate_is_the_desired_trajectory_the_training_labels_use() -> None:
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    out = policy.control(STATE, ROUTE, _perception(_scores(k)))
    assert policy.chosen == k and not out.stop_requested
    # the training labels' candidates from the same pose and speed (the policy starts the profile at
    # the speed last commanded, the measured one on its first step)
    top = allowed_speed(XY, STATE.pose, STATE.speed, 25.0, P, CFG)
    same = build_candidates(XY, STATE.pose, STATE.speed, top, P, CFG)
    np.testing.assert_allclose(out.desired, same.path[k], atol=1e-9)
    assert out.desired[-1, 1] > 1.0  # moving left towards +1.75 m
    assert out.steer > 0.0  # and steering left


def test_hysteresis_keeps_the_side_it_chose() -> None:
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    left = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    right = int(np.flatnonzero((offsets == -1.75) & (levels == 1.0))[0])
    policy.control(STATE, ROUTE, _perception(_scores(left)))
    close = _scores(left)
    close[right] = 1.1  # better, but by less than the side margin
    policy.control(STATE, ROUTE, _perception(close))
    assert policy.chosen == left


def test_a_closed_way_drives_the_stop() -> None:
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    out = policy.control(STATE, ROUTE, _perception(_scores(k), w=0.5 * STOP_WIDTH))
    assert policy.chosen is not None and levels[policy.chosen] == 0.0 and offsets[policy.chosen] == 0.0
    step = np.hypot(*np.diff(out.desired[:, :2], axis=0).T) / CFG.dt  # m/s along the desired path
    brake = CFG.brake_fraction * P.max_decel  # m/s^2, the candidates' planning deceleration
    assert np.all(np.diff(step) < 0.0)  # slowing all the way: 12 m/s less 2.25 m/s^2 for 3 s
    assert abs(step[-1] - (STATE.speed - brake * CFG.horizon)) < 0.2 and out.speed < STATE.speed


def test_missing_or_non_finite_scores_stop_the_car() -> None:
    policy = _policy()
    assert policy.control(STATE, ROUTE, _perception(None)).stop_requested
    bad = _scores(0)
    bad[3] = np.nan
    assert policy.control(STATE, ROUTE, _perception(bad)).stop_requested


def test_a_lateral_move_keeps_its_start_while_its_target_holds() -> None:
    """Tick 2, 5 m on and part of the way over: the desired path is the first tick's plan (the same
    lateral offset at the same arc length), not a ramp started afresh (flat at the car)."""
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    first = policy.control(STATE, ROUTE, _perception(_scores(k))).desired
    y_at = float(np.interp(55.0, first[:, 0], first[:, 1]))  # the plan's offset 5 m on
    moved = VehicleState(stamp=1.4, x=55.0, y=y_at, heading=0.0, speed=12.0)
    second = policy.control(moved, ROUTE, _perception(_scores(k))).desired
    np.testing.assert_allclose(second[:, 1], np.interp(second[:, 0], first[:, 0], first[:, 1]), atol=0.02)
    fresh = build_candidates(XY, moved.pose, 12.0, 20.0, P, CFG)  # what a restarted move would ask
    assert abs(fresh.lateral[k, 5] - y_at) < abs(second[5, 1] - y_at)  # flatter at the car than the plan


def test_a_new_route_starts_the_lateral_move_afresh_at_the_car() -> None:
    """The route swapped under a car that has just started a move to +1.75 m: the new route starts
    200 m further back, so the car's arc length on it is 500 m where the move began at 300 m on the
    old one. Kept, the move's start would lie 200 m behind the car on the new route, the move long
    over: the desired path would jump to the target at once instead of ramping from the car."""
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    at = VehicleState(stamp=1.0, x=300.0, y=0.0, heading=0.0, speed=12.0)
    policy.control(at, ROUTE, _perception(_scores(k)))
    xy2 = np.stack((np.linspace(-200.0, 700.0, 451), np.zeros(451)), axis=1)
    route2 = RouteView.from_points("replanned", xy2, width=np.full(451, 7.0), speed_limit=np.full(451, 25.0))
    on = VehicleState(stamp=1.02, x=300.24, y=0.0, heading=0.0, speed=12.0)
    out = policy.control(on, route2, _perception(_scores(k)))
    assert abs(out.desired[0, 1]) < 0.2  # the ramp starts at the car, flat
    assert out.desired[-1, 1] > 1.0  # towards the target


def test_a_pose_jump_back_along_the_route_is_projected_afresh_at_once() -> None:
    """A soak restarting the route (or a relocalization) moves the car 340 m back: the next step
    looks up the speed limits ahead of where the car now is, not ahead of the edge of the search
    window round its last projection (120 m from it, in a slow zone the car is not near)."""
    limit = np.where((XY[:, 0] >= 215.0) & (XY[:, 0] <= 260.0), 5.0, 25.0)  # m/s, a slow zone mid-route
    route = RouteView.from_points("slow-zone", XY, width=np.full(201, 7.0), speed_limit=limit)
    policy = _policy()
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    for i in range(3):
        state = VehicleState(stamp=1.0 + 0.1 * i, x=350.0 + 1.2 * i, y=0.0, heading=0.0, speed=12.0)
        policy.control(state, route, PerceptionOutput(1.0 + 0.1 * i, 0.0, 0.8, 0.0, scores=_scores(k)))
    start = VehicleState(stamp=1.5, x=10.0, y=0.5, heading=0.0, speed=12.0)
    out = policy.control(start, route, PerceptionOutput(1.5, 0.0, 0.8, 0.0, scores=_scores(k)))
    assert policy.last_drive is not None
    assert policy.last_drive.allowed == allowed_speed(XY, start.pose, start.speed, 25.0, P, CFG)
    assert not out.stop_requested


def _free(distance: float) -> np.ndarray:
    return np.full(len(CFG.offsets), distance)


def test_a_short_free_distance_on_the_chosen_offset_caps_the_speed_and_brakes_harder() -> None:
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    clear = _policy().control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=_scores(k), free=_free(np.inf)))
    policy = _policy()
    out = policy.control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=_scores(k), free=_free(20.0)))
    assert policy.chosen == k and policy.last_drive is not None
    cap, fraction = free_speed_cap(20.0, STATE.speed, P, CFG)
    assert cap < STATE.speed and fraction > CFG.brake_fraction  # 12 m/s is too fast to stop in 20 m
    assert policy.last_drive.allowed == cap
    step = np.hypot(*np.diff(out.desired[:, :2], axis=0).T) / CFG.dt  # m/s along the desired path
    step_clear = np.hypot(*np.diff(clear.desired[:, :2], axis=0).T) / CFG.dt
    assert step[-1] < step_clear[-1] - 3.0  # slowing where the clear road keeps its speed
    # braking at more than the planning deceleration (the profile's first second)
    assert (step[0] - step[9]) / 0.9 > CFG.brake_fraction * P.max_decel + 0.2
    # only the chosen offset's free distance counts: another offset blocked changes nothing
    free = _free(np.inf)
    free[0] = 5.0
    other = _policy().control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=_scores(k), free=free))
    np.testing.assert_allclose(other.desired, clear.desired, atol=1e-9)


def test_the_free_speed_cap_stops_short_of_the_obstacle_at_the_sight_deceleration() -> None:
    assert free_speed_cap(np.inf, 10.0, P, CFG) == (np.inf, CFG.brake_fraction)
    cap, fraction = free_speed_cap(30.0, 0.0, P, CFG)
    gap = 30.0 - CFG.standoff * P.length
    assert cap == np.sqrt(2.0 * CFG.sight_decel * P.max_decel * gap) and fraction == CFG.brake_fraction
    # closer than the standoff: no speed at all; too fast for the gap: the whole deceleration
    assert free_speed_cap(0.5 * P.length, 0.0, P, CFG)[0] == 0.0
    assert free_speed_cap(8.0, 15.0, P, CFG)[1] == 1.0


def test_a_blocked_offset_is_swapped_for_a_free_one_scored_nearly_as_high() -> None:
    offsets, levels = candidate_grid(CFG)
    centre = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    left = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    free = _free(np.inf)
    free[CFG.offsets.index(0.0)] = 15.0  # 12 m/s cannot stop short of it
    scores = _scores(centre)
    scores[left] = 0.8  # a near tie: 0.2 below the blocked centre
    policy = _policy()
    policy.control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=free))
    assert policy.chosen == left
    # far behind the blocked one (more than the avoid margin): the ranking stands, and the cap brakes
    scores[left] = 0.2
    policy = _policy()
    policy.control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=free))
    assert policy.chosen == centre and policy.last_drive is not None and policy.last_drive.allowed < STATE.speed
    # far enough to stop short of: nothing to avoid
    free[CFG.offsets.index(0.0)] = 60.0
    scores[left] = 0.8
    policy = _policy()
    policy.control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=free))
    assert policy.chosen == centre


def test_standing_on_a_stop_with_room_ahead_creeps_until_the_room_ends() -> None:
    offsets, levels = candidate_grid(CFG)
    stop = int(np.flatnonzero((offsets == 0.0) & (levels == 0.0))[0])
    creep = int(np.flatnonzero((offsets == 0.0) & (levels == min(lv for lv in CFG.levels if lv > 0.0)))[0])
    policy = _policy()
    standing = VehicleState(stamp=1.0, x=50.0, y=0.0, heading=0.0, speed=0.0)
    # the scores rank the stop first, w says the way is open and the head sees 15 m free: creep on
    out = policy.control(standing, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=_scores(stop), free=_free(15.0)))
    assert policy.chosen == creep and out.speed > 0.0
    assert free_speed_cap(15.0, 0.0, P, CFG)[0] >= CREEP_CAP
    # moving now, still on: the creep holds until the head's room ends
    rolling = VehicleState(stamp=1.1, x=50.1, y=0.0, heading=0.0, speed=1.0)
    policy.control(rolling, ROUTE, PerceptionOutput(1.0, 0.0, 0.8, 0.0, scores=_scores(stop), free=_free(15.0)))
    assert policy.chosen == creep
    short = CFG.standoff * P.length + 0.05  # just beyond the standoff: the cap allows less than CREEP_CAP
    assert free_speed_cap(short, 0.0, P, CFG)[0] < CREEP_CAP
    policy.control(rolling, ROUTE, PerceptionOutput(1.1, 0.0, 0.8, 0.0, scores=_scores(stop), free=_free(short)))
    assert policy.chosen == stop


def test_a_stop_ranked_first_at_speed_or_a_closed_way_is_driven_as_a_stop() -> None:
    offsets, levels = candidate_grid(CFG)
    stop = int(np.flatnonzero((offsets == 0.0) & (levels == 0.0))[0])
    policy = _policy()  # at 12 m/s the stop brakes: nothing to creep from yet
    policy.control(STATE, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=_scores(stop), free=_free(np.inf)))
    assert policy.chosen == stop
    policy = _policy()  # standing where w says no corridor admits the car: no creep, whatever the head says
    standing = VehicleState(stamp=1.0, x=50.0, y=0.0, heading=0.0, speed=0.0)
    low = 0.5 * STOP_WIDTH
    policy.control(standing, ROUTE, PerceptionOutput(0.9, 0.0, low, 0.0, scores=_scores(stop), free=_free(30.0)))
    assert policy.chosen == stop
