"""The MPC's compiled kernels against plain reference code (vehicle.model, ProblemData, numpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.mpc import kernels as kern
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.reference import arc
from vehicle.model import step
from vehicle.params import MODEL_CAR, PASSENGER_CAR


def _inputs(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack((rng.uniform(0.0, 20.0, n), rng.uniform(-0.3, 0.3, n)))


def test_rollout_is_the_models_euler_steps_plus_h() -> None:
    rng = np.random.default_rng(3)
    u = _inputs(rng, 25)
    z0 = np.array([1.0, -2.0, 0.4])
    h = np.array([0.01, -0.02, 0.003])
    lr = PASSENGER_CAR.cg_to_rear
    ref = [z0]
    for k in range(25):
        ref.append(step(ref[-1], u[k], 0.1, lr) + h)
    np.testing.assert_allclose(kern.rollout(z0, u, h, 0.1, lr), np.array(ref), rtol=0, atol=1e-12)


def test_merit_and_slack_agree_with_the_problems_cost() -> None:
    """merit = ProblemData.cost (numpy, independent) on a rollout, the slack at its optimal value."""
    mpc = Mpc(MODEL_CAR, MpcSettings(horizon_steps=12))
    path = arc(3.0, 2.0)
    z = np.array([0.1, 0.3, 0.05])  # off the path: some slack is active at e_max = 0.2 + 0.1 * 0.8
    mpc.reset((1.0, 0.0))
    r = mpc.step(z, path.desired_trajectory(z, 1.0, 12, 0.1), w=0.1)
    pd = mpc.last_problem
    assert pd is not None and not r.fallback
    rng = np.random.default_rng(4)
    sin_cos = np.stack((-pd.normals[:, 0], pd.normals[:, 1]))
    for _ in range(5):
        u = r.inputs + rng.normal(scale=0.2, size=r.inputs.shape)
        zs = kern.rollout(pd.z0, u, pd.h, pd.dt, pd.cg_to_rear)
        zd, ud = pd.z_desired, pd.u_desired
        j = kern.merit(zs, u, zd, ud, pd.q_diag, pd.r_diag, sin_cos, pd.e_max, pd.slack_l1, pd.slack_l2)
        assert j == pytest.approx(pd.cost(u), rel=1e-12)
        e = np.abs(np.sum(pd.normals * (zs[1:, :2] - pd.z_desired[:, :2]), axis=1))
        assert kern.max_slack(zs, pd.z_desired, sin_cos, pd.e_max) == pytest.approx((e - pd.e_max).max(), rel=1e-12)
    assert kern.max_slack(zs, pd.z_desired, sin_cos, pd.e_max) > 0.0  # the bound was exercised


def test_line_search_halves_the_step_until_the_cost_does_not_increase() -> None:
    mpc = Mpc(MODEL_CAR, MpcSettings(horizon_steps=12))
    path = arc(3.0, 2.0)
    z = np.array([0.1, 0.3, 0.05])
    mpc.reset((1.0, 0.0))
    r = mpc.step(z, path.desired_trajectory(z, 1.0, 12, 0.1), w=0.5)
    pd = mpc.last_problem
    assert pd is not None and not r.fallback
    sin_cos = np.stack((-pd.normals[:, 0], pd.normals[:, 1]))
    args = (pd.h, pd.z_desired, pd.u_desired, pd.q_diag, pd.r_diag, sin_cos, pd.e_max, pd.slack_l1, pd.slack_l2)
    ubar = r.inputs.copy()
    j0 = pd.cost(ubar)
    # a direction that overshoots: the full step raises J, a small multiple of it lowers J
    rng = np.random.default_rng(6)
    target = r.inputs + rng.normal(scale=0.05, size=r.inputs.shape)
    worse = ubar + 0.5 * (target - ubar)  # from a point halfway: the way back to ubar is descent
    direction = 8.0 * (ubar - worse).ravel()
    j_worse = pd.cost(worse)
    u, zs, j, alpha, d_max, found = kern.line_search(pd.z0, worse, direction, j_worse, *args, pd.dt, pd.cg_to_rear, 10)
    assert found and alpha < 1.0 and j <= j_worse and j == pytest.approx(pd.cost(u), rel=1e-12)
    np.testing.assert_allclose(u, worse + alpha * direction.reshape(-1, 2), atol=1e-15)
    np.testing.assert_allclose(zs, kern.rollout(pd.z0, u, pd.h, pd.dt, pd.cg_to_rear), atol=1e-12)
    assert d_max == np.abs(direction).max()
    # the plan is optimal: no multiple of a random direction lowers J, and line search says so
    _, _, _, alpha, _, found = kern.line_search(
        pd.z0, ubar, rng.normal(size=ubar.size), j0 * (1 - 1e-6), *args, pd.dt, pd.cg_to_rear, 3
    )
    assert not found and alpha == 0.25


def test_feed_forward_speed_from_spacing_slip_from_heading_change() -> None:
    lr, dt = PASSENGER_CAR.cg_to_rear, 0.1
    radius, v = 40.0, 10.0
    s = v * dt * np.arange(8)
    # points on a circle, headings of the body: course minus asin(lr / R)
    zd = np.column_stack((radius * np.sin(s / radius), radius * (1 - np.cos(s / radius)), s / radius))
    u_min, u_max = np.array([0.0, -0.5]), np.array([30.0, 0.5])
    ud = kern.feed_forward(zd, dt, lr, u_min, u_max)
    chord = 2 * radius * math.sin(v * dt / (2 * radius)) / dt
    np.testing.assert_allclose(ud[:, 0], chord, rtol=1e-12)
    np.testing.assert_allclose(ud[:, 1], math.asin(lr * (v / radius) / chord), rtol=1e-9)
    # clipped to the input range
    assert kern.feed_forward(zd * 100.0, dt, lr, u_min, u_max)[:, 0].max() == 30.0


def test_shift_plan_and_rebase() -> None:
    rng = np.random.default_rng(5)
    zp = rng.normal(size=(6, 3))
    up = _inputs(rng, 5)
    zb, ub = kern.shift_plan(zp, up, 0.1, 1.5)
    np.testing.assert_array_equal(ub[:-1], up[1:])
    np.testing.assert_array_equal(ub[-1], up[-1])
    np.testing.assert_array_equal(zb[:-1], zp[1:])
    np.testing.assert_allclose(zb[-1], step(zp[-1], up[-1], 0.1, 1.5), atol=1e-12)
    z0 = np.array([9.0, 8.0, zb[0, 2] + 4 * math.pi + 0.1])  # two turns on: the plan's headings follow
    before = zb[1:, 2].copy()
    kern.rebase(zb, z0)
    np.testing.assert_array_equal(zb[0], z0)
    np.testing.assert_allclose(zb[1:, 2], before + 4 * math.pi)


def test_shift_plan_by_a_tick_shorter_than_a_step() -> None:
    """A 20 ms tick of 100 ms steps starts the guess a fifth of the way to the next step."""
    rng = np.random.default_rng(6)
    zp = rng.normal(size=(6, 3))
    up = _inputs(rng, 5)
    zb, ub = kern.shift_plan(zp, up, 0.1, 1.5, 0.2)
    np.testing.assert_allclose(ub[:-1], 0.8 * up[:-1] + 0.2 * up[1:], atol=1e-12)
    np.testing.assert_array_equal(ub[-1], up[-1])
    np.testing.assert_allclose(zb[:-1], 0.8 * zp[:-1] + 0.2 * zp[1:], atol=1e-12)
    np.testing.assert_allclose(zb[-1], step(zp[-1], up[-1], 0.02, 1.5), atol=1e-12)


def test_all_finite_and_alignment() -> None:
    a = np.arange(6.0).reshape(2, 3)
    assert kern.all_finite(a) and kern.all_finite(a[:, ::2])  # any layout
    for bad in (math.nan, math.inf, -math.inf):
        b = a.copy()
        b[1, 2] = bad
        assert not kern.all_finite(b)
    unwrapped = np.linspace(3.0, 3.5, 10)
    wrapped = np.where(unwrapped > math.pi, unwrapped - 2 * math.pi, unwrapped)
    assert not kern.needs_alignment(unwrapped) and kern.needs_alignment(wrapped)


def test_take_solution_unscales_and_gathers_the_shifted_dual() -> None:
    sx, d = np.array([1.0, 2.0, 3.0]), np.array([2.0, 0.5, 1.0])
    sy = np.array([10.0, 20.0, 30.0, 40.0])
    shift, fac = np.array([1, 2, 3, 3]), np.array([1.0, 2.0, 1.0, 0.5])
    y_next = np.zeros(4)
    x, finite = kern.take_solution(sx, sy, d, shift, fac, y_next, True)
    assert finite
    np.testing.assert_array_equal(x, [2.0, 1.0, 3.0])
    np.testing.assert_array_equal(y_next, [20.0, 60.0, 40.0, 20.0])
    y_next[:] = -1.0
    _, finite = kern.take_solution(np.array([1.0, math.nan, 0.0]), sy, d, shift, fac, y_next, True)
    assert not finite and np.all(y_next == -1.0)  # a non-finite solution leaves the warm start alone


def _compiled() -> dict[str, int]:
    """Compiled signatures per kernel (numba adds one for each new argument type it sees)."""
    return {name: len(f.signatures) for name, f in vars(kern).items() if hasattr(f, "signatures")}


def test_the_first_mpc_compiles_every_kernel_a_tick_uses() -> None:
    """Making an Mpc compiles (or loads) the kernels; real ticks afterwards compile nothing new."""
    Mpc(PASSENGER_CAR, MpcSettings())  # this process's first Mpc, or a later one: loaded either way
    before = _compiled()
    used = ("tick_setup", "fill_qp", "take_solution", "apply_step", "trial_step", "line_search", "max_slack")
    assert all(before[name] >= 1 for name in used), before
    path = arc(80.0, 2.0)
    for mode in ("rti", "converged"):
        mpc = Mpc(PASSENGER_CAR, MpcSettings(mode=mode))
        mpc.reset((10.0, 0.0))
        z = path.sample(0.0)
        for k in range(3):
            zd = path.desired_trajectory(z, 10.0, mpc.n_h, 0.1)
            r = mpc.step(z, zd, w=0.4 + 0.1 * k, u_prev=(10.0, 0.0))
            assert not r.fallback
            z = r.states[1]
        assert mpc.step(z, np.full_like(zd, math.nan), w=0.5).fallback
        ud = np.tile([10.0, 0.0], (mpc.n_h, 1))
        assert not mpc.step(z, path.desired_trajectory(z, 10.0, mpc.n_h, 0.1), w=0.5, u_desired=ud).fallback
    assert _compiled() == before
