"""PilotNet's control law: it follows the speed the network asks for, stops when it asks for none,
and steers towards the network's angle in fixed increments (real PilotNet networks whose last layer
is set to give chosen outputs on every image)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from control.policies.interface import RouteView, VehicleState
from control.policies.pilotnet import STOP_FRACTION, PilotNetPolicy
from perception.inference import PilotNetPerception
from perception.pilotnet import PilotNet, PilotNetConfig
from vehicle.params import PASSENGER_CAR

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/perception/conftest.py
P = PASSENGER_CAR
IMAGE = np.full((360, 640, 3), 100, np.uint8)
ROUTE = RouteView.from_points("straight", np.array([[0.0, 0.0], [500.0, 0.0]]))


def _net(steer: float, speed: float | None) -> PilotNet:
    """A PilotNet that outputs (steer, speed) whatever it sees: its last layer's weights zeroed and
    its bias set to the pre-activations of those outputs."""
    net = PilotNet(PilotNetConfig(steer_scale=P.max_steer, speed=speed is not None)).eval()
    last = net.regressor[-1]
    assert isinstance(last, torch.nn.Linear)
    bias = [math.atanh(steer / P.max_steer)] + ([] if speed is None else [math.log(speed / (1.0 - speed))])
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(bias))
    return net


def _drive(policy: PilotNetPolicy, seconds: float, speed0: float = 0.0) -> list[tuple[float, float]]:
    """(steer, speed) commands over `seconds` of 50 Hz control, the car following them at once."""
    out, v = [], speed0
    for k in range(int(seconds / 0.02)):
        state = VehicleState(stamp=k * 0.02, x=0.0, y=0.0, heading=0.0, speed=v)
        seen = policy.perceive(IMAGE, state.stamp, state, ROUTE)
        cmd = policy.control(state, ROUTE, seen)
        out.append((cmd.steer, cmd.speed))
        v = cmd.speed
    return out


def test_it_drives_the_speed_the_network_asks_for() -> None:
    policy = PilotNetPolicy(P, PilotNetPerception(_net(0.0, 0.4), num_threads=None))
    cmds = _drive(policy, 20.0)
    assert cmds[-1][1] == pytest.approx(0.4 * P.max_speed, rel=1e-3)  # 12 m/s, not the 15 m/s cruise
    assert np.all(np.diff([c[1] for c in cmds]) <= P.max_accel * 0.02 + 1e-9)  # no jump


def test_it_stops_when_the_network_asks_for_no_speed() -> None:
    policy = PilotNetPolicy(P, PilotNetPerception(_net(0.0, STOP_FRACTION / 2), num_threads=None))
    cmds = _drive(policy, 1.0, speed0=15.0)
    assert cmds[-1][1] == 0.0


def test_it_steers_towards_the_network_in_increments() -> None:
    policy = PilotNetPolicy(P, PilotNetPerception(_net(0.2, 0.3), num_threads=None))
    steers = [c[0] for c in _drive(policy, 1.0)]
    assert steers[0] == pytest.approx(policy.steer_increment)
    assert steers[-1] == pytest.approx(0.2, abs=1e-6)  # 0.2 rad in 23 steps of 0.5 deg


def test_a_steering_only_network_drives_at_the_cruise_speed() -> None:
    policy = PilotNetPolicy(P, PilotNetPerception(_net(0.0, None), num_threads=None), cruise_fraction=0.5)
    assert _drive(policy, 20.0)[-1][1] == pytest.approx(0.5 * P.max_speed, rel=1e-3)
