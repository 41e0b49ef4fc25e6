"""The free-distance head's memory: a box seen and then lost for a few frames still limits the
car, by where it was seen less what the car has driven since; what the head reads now wins; a
reading is forgotten after the hold time or once the car is past it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from control.mpc.settings import MpcSettings
from control.policies.free_memory import HOLD, FreeMemory
from control.policies.interface import PerceptionOutput, RouteView, VehicleState
from control.policies.lvd_nmpc import LvdNmpcPolicy
from perception.candidates import CandidateSettings, candidate_grid, free_speed_cap
from perception.inference import LvdPerception
from perception.lvd_net import LvdNet, LvdNetConfig
from vehicle.params import PASSENGER_CAR

INF = np.inf
CFG = CandidateSettings()
XY = np.stack((np.linspace(0.0, 400.0, 201), np.zeros(201)), axis=1)
ROUTE = RouteView.from_points("straight", XY, width=np.full(201, 7.0), speed_limit=np.full(201, 25.0))
FIRST = VehicleState(stamp=1.0, x=50.0, y=0.0, heading=0.0, speed=12.0)
LATER = VehicleState(stamp=1.1, x=51.2, y=0.0, heading=0.0, speed=12.0)  # one frame, 1.2 m on


def _policy() -> LvdNmpcPolicy:
    torch.manual_seed(0)
    perception = LvdPerception(LvdNet(LvdNetConfig()).eval(), None, PASSENGER_CAR, num_threads=1)
    return LvdNmpcPolicy(PASSENGER_CAR, perception, MpcSettings(), candidates=CFG)


def test_a_lost_reading_is_recalled_less_the_distance_driven() -> None:
    memory = FreeMemory()
    first = memory.update(1.0, 100.0, np.array([20.0, INF, INF]))
    np.testing.assert_array_equal(first, [20.0, INF, INF])
    # 0.3 s and 3.6 m later the head reads clear everywhere: the box is 16.4 m ahead, the rest stays clear
    np.testing.assert_allclose(memory.update(1.3, 103.6, np.full(3, INF)), [16.4, INF, INF])
    assert memory.filled == 1


def test_what_the_head_reads_now_wins_over_what_it_remembers() -> None:
    memory = FreeMemory()
    memory.update(1.0, 100.0, np.array([15.0, 15.0]))
    # a lead car keeping its 15 m gap while the car drove 10 m: not the 5 m its old start would give
    np.testing.assert_array_equal(memory.update(1.8, 110.0, np.array([15.0, INF])), [15.0, 5.0])
    # the latest reading counts: lost at 1.9 s, the lead car is where it was seen at 1.8 s, not at 1.0 s
    out = memory.update(1.9, 111.0, np.full(2, INF))
    np.testing.assert_allclose(out, [14.0, 4.0])


def test_a_reading_is_forgotten_after_the_hold_time_or_once_passed() -> None:
    memory = FreeMemory()
    memory.update(1.0, 100.0, np.array([20.0, 5.0]))
    # 0.5 s, 6 m on: the 5 m box is behind the car, the 20 m one 14 m ahead
    np.testing.assert_allclose(memory.update(1.5, 106.0, np.full(2, INF)), [14.0, INF])
    # past the hold time: nothing is left to recall
    assert np.isinf(memory.update(1.0 + HOLD + 0.01, 108.0, np.full(2, INF))).all()


def test_a_frame_given_again_gets_its_answer_and_an_earlier_stamp_clears_the_memory() -> None:
    memory = FreeMemory()
    memory.update(1.0, 100.0, np.array([20.0]))
    lost = memory.update(1.1, 101.0, np.array([INF]))
    # the policy ticks twice per frame: the same answer, though the car moved on
    np.testing.assert_array_equal(memory.update(1.1, 101.5, np.array([INF])), lost)
    assert memory.filled == 1
    # a replay restarting at 0 s: the old readings belong to another drive
    assert np.isinf(memory.update(0.0, 0.0, np.array([INF]))).all()
    memory.update(0.1, 1.0, np.array([10.0]))
    memory.reset()
    assert np.isinf(memory.update(0.2, 2.0, np.array([INF]))).all()
    with pytest.raises(ValueError, match="hold"):
        FreeMemory(hold=-1.0)


def test_the_policy_brakes_for_a_box_the_head_lost() -> None:
    """LVD-NMPC's speed cap holds for a box seen 20 m ahead on the chosen offset and read as clear
    at the next frame; a policy that never saw it drives on at the road's speed."""
    offsets, levels = candidate_grid(CFG)
    k = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    scores = np.zeros(CFG.count)
    scores[k] = 1.0
    free = np.full(len(CFG.offsets), INF)
    seen = free.copy()
    seen[CFG.offsets.index(0.0)] = 20.0

    remembering = _policy()
    remembering.control(FIRST, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=seen))
    remembering.control(LATER, ROUTE, PerceptionOutput(1.0, 0.0, 0.8, 0.0, scores=scores, free=free))
    fresh = _policy()
    fresh.control(LATER, ROUTE, PerceptionOutput(1.0, 0.0, 0.8, 0.0, scores=scores, free=free))
    assert remembering.last_drive is not None and fresh.last_drive is not None
    travelled = remembering.last_drive.allowed
    assert travelled < fresh.last_drive.allowed - 3.0  # braking where the blind policy keeps its speed
    # the cap of a box about 20 m less the 1.2 m driven: the smoothed pose moves a little less
    near, far = (free_speed_cap(d, 12.0, PASSENGER_CAR, CFG)[0] for d in (18.8, 20.0))
    assert near <= travelled <= far


def test_the_arc_length_running_back_or_another_offset_count_clears_the_memory() -> None:
    memory = FreeMemory()
    memory.update(1.0, 240.0, np.array([20.0, INF]))
    # a loop's wrap: the car is at 2 m of the next lap, the box was seen at 260 m of the last one
    assert np.isinf(memory.update(1.1, 2.0, np.full(2, INF))).all()
    memory.update(1.2, 3.0, np.array([20.0, INF]))
    assert np.isinf(memory.update(1.3, 4.0, np.full(3, INF))).all()  # other weights: another grid


def test_a_reading_counts_only_near_the_lateral_offset_it_was_read_from() -> None:
    memory = FreeMemory(max_shift=0.5)
    memory.update(1.0, 100.0, np.array([20.0, 20.0]), d0=0.0)
    # 0.3 m to the left: both still recalled
    np.testing.assert_allclose(memory.update(1.1, 101.0, np.full(2, INF), d0=0.3), [19.0, 19.0])
    # a sidestep of 1 m: each offset's path now starts elsewhere, what it ran into is no guide
    assert np.isinf(memory.update(1.2, 102.0, np.full(2, INF), d0=1.0)).all()


def test_a_remembered_box_brakes_but_does_not_swap_the_candidate() -> None:
    """The swap to a free offset goes by what the head reads now; a box it lost only caps the speed.
    (A remembered reading may be a flicker at the edge of the head's range: steering for it can
    leave the road.)"""
    offsets, levels = candidate_grid(CFG)
    centre = int(np.flatnonzero((offsets == 0.0) & (levels == 1.0))[0])
    left = int(np.flatnonzero((offsets == 1.75) & (levels == 1.0))[0])
    scores = np.zeros(CFG.count)
    scores[centre], scores[left] = 1.0, 0.2  # left far behind: no swap at the first frame
    near_tie = scores.copy()
    near_tie[left] = 0.8
    box = np.full(len(CFG.offsets), INF)
    box[CFG.offsets.index(0.0)] = 20.0  # 12 m/s cannot stop short of it: the centre is blocked

    lost = _policy()
    lost.control(FIRST, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=box))
    assert lost.chosen == centre
    lost.control(
        LATER, ROUTE, PerceptionOutput(1.0, 0.0, 0.8, 0.0, scores=near_tie, free=np.full(len(CFG.offsets), INF))
    )
    assert lost.chosen == centre and lost.last_drive is not None and lost.last_drive.allowed < 12.0
    seen = _policy()  # the same box read now: swapped for the free left offset
    seen.control(FIRST, ROUTE, PerceptionOutput(0.9, 0.0, 0.8, 0.0, scores=scores, free=box))
    box[CFG.offsets.index(0.0)] = 18.8
    seen.control(LATER, ROUTE, PerceptionOutput(1.0, 0.0, 0.8, 0.0, scores=near_tie, free=box))
    assert seen.chosen == left
