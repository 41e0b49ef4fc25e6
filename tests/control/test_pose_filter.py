"""The pose filter against the simulator's plant and its odometry noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.policies.interface import VehicleState
from control.policies.pose_filter import PoseFilter, PoseFilterSettings
from vehicle.params import PASSENGER_CAR
from vehicle.sim.plant import Plant
from vehicle.sim.step import odometry_noise

PERIOD = 0.02  # s, the odometry rate of the simulator (50 Hz)


def _drive(steer: float, speed: float, seconds: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(raw error, filtered error) [n, 3] of x, y, heading over a drive at a constant command."""
    params = PASSENGER_CAR
    plant = Plant(params, noise=odometry_noise(params), seed=seed)
    filt = PoseFilter(params)
    raw, smooth = [], []
    for _ in range(int(seconds / PERIOD)):
        odo = plant.step(steer, speed, PERIOD)
        fix = VehicleState(odo.t, odo.x, odo.y, odo.heading, odo.speed, odo.yaw_rate, steer)
        est = filt.update(fix)
        truth = np.array(plant.pose)
        raw.append(np.array(fix.pose) - truth)
        smooth.append(np.array(est.pose) - truth)
    return np.array(raw)[50:], np.array(smooth)[50:]  # after the first second


@pytest.mark.parametrize("steer", [0.0, 0.15])  # straight, and a circle of ~20 m radius
def test_the_filter_cuts_the_position_noise_without_a_bias(steer: float) -> None:
    raw, smooth = _drive(steer, 12.0, 20.0)
    raw_rms = float(np.sqrt((raw[:, :2] ** 2).mean()))
    smooth_rms = float(np.sqrt((smooth[:, :2] ** 2).mean()))
    assert raw_rms > 0.08  # the passenger car's 9 cm
    assert smooth_rms < 0.4 * raw_rms
    # no lag on the circle: dead reckoning with the steering's slip, not a low-pass of the fixes
    assert np.all(np.abs(smooth[:, :2].mean(axis=0)) < 0.02)
    assert float(np.abs(smooth[:, 2]).max()) < 0.02


def test_a_jump_a_gap_or_a_stamp_backwards_restarts_at_the_fix() -> None:
    filt = PoseFilter(PASSENGER_CAR, PoseFilterSettings(reset_distance=2.0, max_gap_s=0.5))
    for k in range(1, 20):  # settle on a straight drive at 10 m/s
        out = filt.update(VehicleState(k * PERIOD, 10.0 * k * PERIOD, 0.0, 0.0, 10.0))
    assert out.x == pytest.approx(10.0 * 19 * PERIOD, abs=1e-6)
    jumped = VehicleState(20 * PERIOD, 50.0, 3.0, 0.0, 10.0)
    assert filt.update(jumped) == jumped  # a relocalization is believed at once
    late = VehicleState(20 * PERIOD + 1.0, 60.0, 3.1, 0.0, 10.0)
    assert filt.update(late) == late  # a second without fixes
    back = VehicleState(0.5, 60.2, 3.1, 0.0, 10.0)
    assert filt.update(back) == back
    assert filt.restarts == 3
    assert filt.update(back) == back  # the same fix twice: the same estimate


def test_a_small_offset_is_followed_within_a_few_time_constants() -> None:
    tau = 0.2
    filt = PoseFilter(PASSENGER_CAR, PoseFilterSettings(position_tau_s=tau))
    filt.update(VehicleState(0.0, 0.0, 0.0, 0.0, 0.0))
    out = None
    for k in range(1, int(5 * tau / PERIOD) + 1):  # the car really is 0.5 m to the left now
        out = filt.update(VehicleState(k * PERIOD, 0.0, 0.5, 0.0, 0.0))
    assert out is not None
    assert out.y == pytest.approx(0.5 * (1.0 - math.exp(-5.0)), abs=1e-3)


def test_heading_follows_the_fix_across_the_wrap() -> None:
    filt = PoseFilter(PASSENGER_CAR)
    filt.update(VehicleState(0.0, 0.0, 0.0, math.pi - 0.01, 0.0))
    out = filt.update(VehicleState(PERIOD, 0.0, 0.0, -math.pi + 0.01, 0.0))
    # between the two (0.02 rad apart across +-pi), on the fix's side of the wrap
    assert -math.pi - 0.01 < out.heading < -math.pi + 0.01


def test_off_returns_the_raw_fix_and_a_non_finite_fix_passes_through() -> None:
    off = PoseFilter(PASSENGER_CAR, PoseFilterSettings(position_tau_s=None))
    fix = VehicleState(0.0, 1.0, 2.0, 0.3, 4.0)
    assert off.update(fix) is fix
    on = PoseFilter(PASSENGER_CAR)
    bad = VehicleState(0.0, math.nan, 2.0, 0.3, 4.0)
    assert on.update(bad) is bad  # the policy's own check reports it
