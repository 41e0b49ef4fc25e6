"""The augmented memory and the reference window."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from perception.lvd_net import LvdNetConfig
from perception.memory import AugmentedMemory, history_indices, memory_inputs, reference_window

CFG = LvdNetConfig(tau_i=3, ref_points=5, ref_back_s=1.0, ref_ahead_s=4.0)


def _feat(k: float, n: int = 4) -> torch.Tensor:
    return torch.full((n,), float(k))


def test_pads_by_repeating_the_oldest_until_ready() -> None:
    mem = AugmentedMemory(CFG, max_speed=1.0)
    route = np.array([[0.0, 0.0], [100.0, 0.0]])
    mem.push(0.0, _feat(1), (0.0, 0.0, 0.0, 1.0, 0.0))
    assert not mem.ready and len(mem) == 1
    feats, states, ref = mem.inputs(route)
    assert feats.shape == (1, 3, 4) and states.shape == (1, 3, 5) and ref.shape == (1, 5, 2)
    assert torch.all(feats == 1.0)
    mem.push(0.1, _feat(2), (0.1, 0.0, 0.0, 1.0, 0.0))
    feats, _, _ = mem.inputs(route)
    assert feats[0, :, 0].tolist() == [1.0, 1.0, 2.0]


def test_keeps_the_last_tau_i_in_order_and_clears() -> None:
    mem = AugmentedMemory(CFG, max_speed=1.0)
    route = np.array([[0.0, 0.0], [100.0, 0.0]])
    for k in range(5):
        mem.push(0.1 * k, _feat(k), (float(k), 0.0, 0.0, 1.0, 0.0))
    assert mem.ready and mem.stamps == pytest.approx([0.2, 0.3, 0.4])
    feats, states, _ = mem.inputs(route)
    assert feats[0, :, 0].tolist() == [2.0, 3.0, 4.0]
    # States in the newest state's frame: x = 2, 3, 4 relative to 4.
    assert states[0, :, 0].tolist() == pytest.approx([-2.0, -1.0, 0.0])
    mem.clear()
    assert len(mem) == 0 and not mem.ready
    with pytest.raises(ValueError, match="empty"):
        mem.inputs(route)


def test_states_are_in_the_current_vehicle_frame() -> None:
    mem = AugmentedMemory(CFG, max_speed=1.0)
    route = np.array([[0.0, 0.0], [0.0, 100.0]])
    mem.push(0.0, _feat(0), (0.0, 0.0, math.pi / 2, 2.0, 0.1))
    mem.push(0.1, _feat(1), (0.0, 1.0, math.pi / 2, 2.5, -0.1))
    _, states, _ = mem.inputs(route)
    s = states[0].numpy()
    # Heading north: the previous position, 1 m behind, is at x = -1 in the vehicle frame.
    assert s[1].tolist() == pytest.approx([-1.0, 0.0, 0.0, 2.0, 0.1], abs=1e-6)
    assert s[2].tolist() == pytest.approx([0.0, 0.0, 0.0, 2.5, -0.1], abs=1e-6)


def test_push_rejects_bad_input_and_keeps_the_memory() -> None:
    mem = AugmentedMemory(CFG, max_speed=1.0)
    mem.push(1.0, _feat(0), (0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="not after"):
        mem.push(1.0, _feat(1), (0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        mem.push(2.0, _feat(1), (0.0, float("nan"), 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="size"):
        mem.push(2.0, _feat(1, n=5), (0.0, 0.0, 0.0, 0.0, 0.0))
    assert len(mem) == 1


def test_a_long_gap_empties_the_memory() -> None:
    mem = AugmentedMemory(CFG, max_speed=1.0, max_gap_s=0.5)
    mem.push(0.0, _feat(0), (0.0, 0.0, 0.0, 0.0, 0.0))
    mem.push(0.1, _feat(1), (0.0, 0.0, 0.0, 0.0, 0.0))
    mem.push(2.0, _feat(2), (0.0, 0.0, 0.0, 0.0, 0.0))
    assert mem.stamps == [2.0]


def test_reference_window_on_a_straight_route() -> None:
    route = np.column_stack((np.linspace(0.0, 50.0, 51), np.full(51, 2.0)))
    ref = reference_window(route, (10.0, 0.0, 0.0), back_m=2.0, ahead_m=8.0, n=6)
    assert ref[:, 0] == pytest.approx(np.linspace(-2.0, 8.0, 6))
    assert ref[:, 1] == pytest.approx(np.full(6, 2.0))  # route 2 m to the left
    # Beyond the start the route is extended straight.
    ref0 = reference_window(route, (0.0, 2.0, 0.0), back_m=3.0, ahead_m=3.0, n=3)
    assert ref0[:, 0] == pytest.approx([-3.0, 0.0, 3.0])


def test_reference_window_on_an_arc_follows_the_circle() -> None:
    r = 20.0
    phi = np.linspace(0.0, math.pi, 400)
    route = np.column_stack((r * np.sin(phi), r * (1 - np.cos(phi))))  # left turn from the origin heading +x
    ref = reference_window(route, (0.0, 0.0, 0.0), back_m=0.0, ahead_m=10.0, n=5)
    s = np.linspace(0.0, 10.0, 5)
    assert ref[:, 0] == pytest.approx(r * np.sin(s / r), abs=1e-3)
    assert ref[:, 1] == pytest.approx(r * (1 - np.cos(s / r)), abs=1e-3)
    # From a pose on the arc, heading along it, the window looks the same (rotation invariance).
    p = (r * math.sin(0.5), r * (1 - math.cos(0.5)), 0.5)
    ref2 = reference_window(route, p, back_m=0.0, ahead_m=10.0, n=5)
    assert ref2 == pytest.approx(ref, abs=1e-3)


def test_reference_window_wraps_on_a_loop() -> None:
    r = 10.0
    phi = np.linspace(0.0, 2 * math.pi, 200)  # closed: the last point is the first
    route = np.column_stack((r * np.sin(phi), r * (1 - np.cos(phi))))
    end = (route[-2, 0], route[-2, 1], phi[-2])  # just before the seam
    ref = reference_window(route, end, back_m=1.0, ahead_m=5.0, n=7)
    # Still on the circle ahead (not extended straight past the seam).
    world = np.column_stack((np.cos(end[2]) * ref[:, 0] - np.sin(end[2]) * ref[:, 1] + end[0],
                             np.sin(end[2]) * ref[:, 0] + np.cos(end[2]) * ref[:, 1] + end[1]))  # fmt: skip
    assert np.hypot(world[:, 0], world[:, 1] - r) == pytest.approx(np.full(7, r), abs=0.01)


def test_memory_inputs_and_history_indices_match_the_live_memory() -> None:
    route = np.array([[0.0, 0.0], [100.0, 5.0]])
    states = np.array([[float(k), 0.05 * k, 0.05, 1.0 + k, 0.0] for k in range(6)])
    mem = AugmentedMemory(CFG, max_speed=2.0)
    for k in range(4):
        mem.push(float(k), _feat(k), states[k])
    _, st_live, ref_live = mem.inputs(route)
    idx = history_indices(3, CFG.tau_i)
    assert idx.tolist() == [1, 2, 3]
    st, ref = memory_inputs(states[idx], route, CFG, 2.0)
    assert np.allclose(st_live[0].numpy(), st, atol=1e-5) and np.allclose(ref_live[0].numpy(), ref, atol=1e-5)
    assert history_indices(0, 3).tolist() == [0, 0, 0]
    assert history_indices(5, 3, stride=2).tolist() == [1, 3, 5]


def test_bad_routes_raise() -> None:
    with pytest.raises(ValueError):
        reference_window(np.zeros((1, 2)), (0.0, 0.0, 0.0), 1.0, 1.0, 4)
    with pytest.raises(ValueError):
        reference_window(np.array([[0.0, 0.0], [np.nan, 1.0]]), (0.0, 0.0, 0.0), 1.0, 1.0, 4)


def test_a_changed_route_is_not_served_from_the_cache() -> None:
    a = np.array([[0.0, 0.0], [100.0, 0.0]])
    b = a + np.array([0.0, 3.0])
    pose = (10.0, 0.0, 0.0)
    assert reference_window(a, pose, 1.0, 5.0, 3)[:, 1] == pytest.approx(0.0)
    assert reference_window(b, pose, 1.0, 5.0, 3)[:, 1] == pytest.approx(3.0)
    b[:, 1] = -2.0  # mutated in place: a new key
    assert reference_window(b, pose, 1.0, 5.0, 3)[:, 1] == pytest.approx(-2.0)
