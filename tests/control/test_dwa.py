"""DWA: reaches the goal on a clear path, leaves the path around an obstacle, never collides."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.dwa import Dwa, DwaSettings
from control.mpc import Mpc
from control.reference import straight
from vehicle.model import step
from vehicle.params import MODEL_CAR


def _drive(obstacles: list[tuple[float, float, float]], ticks: int = 300) -> tuple[np.ndarray, float, float, bool]:
    params = MODEL_CAR
    path = straight(8.0)
    dwa = Dwa(params)
    z = np.zeros(3)
    u = np.zeros(2)
    clearance = math.inf
    deviation = 0.0
    at_goal = False
    for _ in range(ticks):
        r = dwa.plan(z, u, path, obstacles)
        assert r.desired.shape == (dwa.settings.horizon_steps, 3)
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
        deviation = max(deviation, abs(float(z[1])))
        for ox, oy, rad in obstacles:
            clearance = min(clearance, math.hypot(z[0] - ox, z[1] - oy) - rad)
        if r.at_goal and u[0] < 1e-6:
            at_goal = True
            break
    return z, clearance, deviation, at_goal


def test_reaches_the_goal_on_a_clear_path() -> None:
    z, _, deviation, at_goal = _drive([])
    assert at_goal
    assert abs(z[0] - 8.0) < 0.2
    assert deviation < 0.02


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_avoids_an_obstacle_on_the_path(side: float) -> None:
    obstacle = (4.0, side * 0.15, 0.25)  # blocks the path: path clearance 0.1 m < half the width
    z, clearance, deviation, at_goal = _drive([obstacle])
    assert clearance > 0.5 * MODEL_CAR.width  # no contact of the footprint circle
    assert deviation > 0.2  # it went round
    assert at_goal and abs(z[0] - 8.0) < 0.2


def test_never_collides_with_an_obstacle_dead_ahead() -> None:
    # dead centre: plain DWA may stop in front of it (a local minimum), but never drives into it
    _, clearance, _, _ = _drive([(4.0, 0.0, 0.3)], ticks=150)
    assert clearance > 0.5 * MODEL_CAR.width


def test_all_samples_colliding_brakes() -> None:
    params = MODEL_CAR
    dwa = Dwa(params)
    # inside a ring of obstacles
    ring = [(0.3 * math.cos(a), 0.3 * math.sin(a), 0.12) for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
    r = dwa.plan([0.0, 0.0, 0.0], [1.0, 0.0], straight(5.0), ring)
    assert r.blocked and r.n_valid == 0
    assert r.speed < 1.0
    assert np.all(np.diff(np.hypot(*np.diff(r.desired[:, :2], axis=0).T)) <= 1e-12)  # slowing down


def test_defaults_are_dwa_local_planner_s() -> None:
    s = DwaSettings()
    assert (s.sim_time, s.vx_samples, s.vth_samples) == (1.7, 6, 20)
    assert (s.path_distance_bias, s.goal_distance_bias, s.occdist_scale) == (32.0, 24.0, 0.01)


def test_mpc_tracks_the_dwa_plan_to_the_goal() -> None:
    params = MODEL_CAR
    path = straight(8.0)
    dwa = Dwa(params)
    mpc = Mpc(params)
    mpc.reset((0.0, 0.0))
    z = np.zeros(3)
    u = np.zeros(2)
    for _ in range(200):
        plan = dwa.plan(z, u, path, [(4.0, 1.0, 0.2)])  # an obstacle beside the path
        r = mpc.step(z, plan.desired, w=0.5)
        assert not r.fallback
        u = np.array([r.speed, r.slip])
        z = step(z, u, 0.1, params.cg_to_rear)
        if plan.at_goal and r.speed < 1e-3:
            break
    assert abs(z[0] - 8.0) < 0.25 and abs(z[1]) < 0.05
