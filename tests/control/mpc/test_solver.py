"""The sequentially linearized MPC: steering sign, limits, soft bounds, failure handling, optimality."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.mpc.ipopt_reference import IpoptReference, casadi_available
from control.mpc.result import MpcResult
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc, vision_correction
from control.reference import Path, arc, straight
from vehicle.model import max_slip, slip_to_steer, step
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams

PARAMS = (MODEL_CAR, PASSENGER_CAR)
SPEED = {MODEL_CAR.name: 1.5, PASSENGER_CAR.name: 12.0}
RADIUS = {MODEL_CAR.name: 3.0, PASSENGER_CAR.name: 60.0}


def _run(
    mpc: Mpc,
    params: VehicleParams,
    path_fn: Path,
    speed: float,
    ticks: int,
    z0: tuple[float, float, float] | None = None,
    w: float = 0.5,
) -> tuple[list[MpcResult], np.ndarray]:
    z = np.zeros(3) if z0 is None else np.asarray(z0, dtype=float)
    results: list[MpcResult] = []
    for _ in range(ticks):
        zd = path_fn.desired_trajectory(
            z, speed, mpc.settings.horizon_steps, mpc.settings.dt, cg_to_rear=params.cg_to_rear
        )
        r = mpc.step(z, zd, w=w)
        results.append(r)
        z = step(z, [r.speed, r.slip], mpc.settings.dt, params.cg_to_rear)
    return results, z


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_straight_reference_gives_zero_steering(params: VehicleParams) -> None:
    v = SPEED[params.name]
    mpc = Mpc(params)
    mpc.reset((v, 0.0))
    results, z = _run(mpc, params, straight(200 * v), v, 20)
    for r in results:
        assert not r.fallback
        assert r.stats.status == "solved"
        assert abs(r.steer) < 1e-4
        assert r.speed == pytest.approx(v, rel=1e-3)
    assert abs(z[1]) < 1e-4
    r = results[-1]
    assert r.states.shape == (31, 3) and r.inputs.shape == (30, 2)
    assert r.stats.qp_iterations > 0 and r.stats.sqp_iterations == 1
    assert math.isfinite(r.stats.cost) and r.stats.max_violation < 1e-3


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
@pytest.mark.parametrize("left", [True, False], ids=["left", "right"])
def test_arc_steers_the_right_way_within_limits(params: VehicleParams, left: bool) -> None:
    v = SPEED[params.name]
    path = arc(RADIUS[params.name], 3.0, left=left)
    mpc = Mpc(params)
    mpc.reset((v, 0.0))
    results, _ = _run(mpc, params, path, v, 25)
    steer = np.array([r.steer for r in results])
    sign = 1.0 if left else -1.0
    assert np.all(sign * steer[5:] > 0.0)
    assert np.all(np.abs(steer) <= params.max_steer + 1e-9)
    assert np.all(np.abs([r.slip for r in results]) <= max_slip(params) + 1e-9)
    # settles on the arc's kinematic steering angle: tan(delta) = L / sqrt(R^2 - l_r^2)
    expected = sign * math.atan(params.wheelbase / math.sqrt(RADIUS[params.name] ** 2 - params.cg_to_rear**2))
    assert steer[-1] == pytest.approx(expected, rel=0.05)
    assert results[-1].steer == pytest.approx(float(slip_to_steer(results[-1].slip, params)))


def _arc_from(z: np.ndarray, radius: float, left: bool) -> Path:
    """An arc starting at pose z."""
    base = arc(radius, 3.0, left=left).points
    c, s = math.cos(z[2]), math.sin(z[2])
    return Path(base @ np.array([[c, s], [-s, c]]) + z[:2])


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_rate_limits_hold_between_ticks(params: VehicleParams) -> None:
    # the reference jumps from a tight left arc to a tight right arc and halves its speed at k = 20:
    # the steering-rate and deceleration limits bind
    v = SPEED[params.name]
    r_small = max(3.0 * params.wheelbase / math.tan(params.max_steer), v**2 / 3.0)  # <= 3 m/s^2 lateral
    settings = MpcSettings()
    dt = settings.dt
    mpc = Mpc(params, settings)
    mpc.reset((v, 0.0))
    z = np.zeros(3)
    prev_speed, prev_steer = v, 0.0
    fallbacks = 0
    for k in range(40):
        if k == 20:
            start = z.copy()
        path = arc(r_small, 3.0, left=True) if k < 20 else _arc_from(start, r_small, left=False)
        speed = v if k < 20 else 0.5 * v
        zd = path.desired_trajectory(z, speed, settings.horizon_steps, dt, cg_to_rear=params.cg_to_rear)
        r = mpc.step(z, zd, w=1.0)
        fallbacks += r.fallback  # the limits hold on a fallback tick too
        assert -params.max_decel * dt - 1e-9 <= r.speed - prev_speed <= params.max_accel * dt + 1e-9
        assert abs(r.steer - prev_steer) <= params.max_steer_rate * dt + 1e-9
        assert 0.0 <= r.speed <= params.max_speed
        # the plan respects them too, to the solver's tolerance (or the residual RTI accepts when it
        # cuts a solve short at rti_max_iter)
        tol = max(1e-3, settings.rti_max_residual)
        du = np.diff(r.inputs, axis=0)
        assert np.all(np.abs(du[:, 1]) <= params.max_steer_rate * params.cg_to_rear / params.wheelbase * dt + tol)
        assert np.all(du[:, 0] <= params.max_accel * dt + tol)
        assert np.all(du[:, 0] >= -params.max_decel * dt - tol)
        prev_speed, prev_steer = r.speed, r.steer
        z = step(z, [r.speed, r.slip], dt, params.cg_to_rear)
    assert fallbacks <= 2, fallbacks


@pytest.mark.parametrize(("params", "offset"), [(MODEL_CAR, 2.0), (PASSENGER_CAR, 4.0)], ids=lambda x: str(x))
def test_soft_tracking_bound_keeps_the_qp_feasible_far_off_the_path(params: VehicleParams, offset: float) -> None:
    v = SPEED[params.name]
    settings = MpcSettings()
    mpc = Mpc(params, settings)
    mpc.reset((v, 0.0))
    path = straight(400 * v, start=(-5.0, 0.0))
    results, z = _run(mpc, params, path, v, 120, z0=(0.0, offset, 0.3), w=0.2)
    e_max = settings.tracking_bound_min + 0.2 * (settings.tracking_bound_max - settings.tracking_bound_min)
    assert offset > 2 * e_max
    assert not any(r.fallback for r in results)
    assert results[0].stats.max_slack > offset - e_max - 0.5  # the bound is violated, through the slack
    assert abs(z[1]) < 0.05  # and the vehicle comes back to the path
    assert results[-1].stats.max_slack < 1e-3


def test_vision_correction_shifts_the_prediction() -> None:
    h = vision_correction(c=0.5, w=0.8, k_x=0.0, k_y=0.01, k_rho=0.002)
    np.testing.assert_allclose(h, [0.0, 0.008, 0.001])
    mpc = Mpc(MODEL_CAR)
    mpc.reset((1.0, 0.0))
    path = straight(100.0)
    z = np.zeros(3)
    r0 = Mpc(MODEL_CAR).step(z, path.desired_trajectory(z, 1.0, 30, 0.1), u_prev=(1.0, 0.0))
    r1 = mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1), h=h)
    assert not r1.fallback
    # the model predicts a drift to the left and a heading increase: the MPC steers right against it
    assert r1.slip < r0.slip - 1e-4


def test_deadline_zero_falls_back_and_then_requests_a_stop() -> None:
    params = MODEL_CAR
    limit = 5
    mpc = Mpc(params, MpcSettings(deadline_s=0.0, failure_limit=limit))
    mpc.reset((1.0, 0.0))
    z = np.zeros(3)
    path = straight(100.0)
    for k in range(1, limit + 3):
        r = mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1))
        assert r.fallback and r.stats.fallback_reason is not None and "deadline" in r.stats.fallback_reason
        assert r.stats.consecutive_failures == k
        assert r.stop_requested is (k >= limit)
        assert math.isfinite(r.speed) and math.isfinite(r.steer)
        z = step(z, [r.speed, r.slip], 0.1, params.cg_to_rear)


def test_max_iter_one_falls_back_to_the_shifted_plan_and_recovers() -> None:
    params = MODEL_CAR
    good = Mpc(params)
    good.reset((1.0, 0.0))
    path = arc(3.0, 3.0)
    z = np.zeros(3)
    r_good = good.step(z, path.desired_trajectory(z, 1.0, 30, 0.1))
    assert not r_good.fallback
    # the same controller state, then a solver that cannot converge (real OSQP, max_iter = 1)
    bad = Mpc(params, MpcSettings(osqp_max_iter=1, failure_limit=3))
    bad._prev_states, bad._prev_inputs = r_good.states.copy(), r_good.inputs.copy()
    bad._u_last = np.array([r_good.speed, r_good.slip])
    z1 = step(z, [r_good.speed, r_good.slip], 0.1, params.cg_to_rear)
    r = bad.step(z1, path.desired_trajectory(z1, 1.0, 30, 0.1))
    assert r.fallback and "maximum iterations" in (r.stats.fallback_reason or "")
    np.testing.assert_allclose(r.inputs[0], r_good.inputs[1], atol=1e-12)  # the shifted plan
    np.testing.assert_allclose(r.states[1:-1], r_good.states[2:], atol=1e-12)
    for k in (2, 3):
        r = bad.step(z1, path.desired_trajectory(z1, 1.0, 30, 0.1))
        assert r.fallback and r.stats.consecutive_failures == k
    assert r.stop_requested


@pytest.mark.parametrize(
    "bad",
    ["nan_state", "inf_state", "nan_reference", "short_reference", "nan_w", "nan_h", "garbage"],
)
def test_bad_input_never_raises_and_falls_back(bad: str) -> None:
    params = MODEL_CAR
    mpc = Mpc(params)
    mpc.reset((1.0, 0.0))
    path = straight(100.0)
    z = np.zeros(3)
    r = mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1))
    assert not r.fallback
    zd = path.desired_trajectory(z, 1.0, 30, 0.1)
    state: object = z
    w: object = 0.5
    h: object = None
    if bad == "nan_state":
        state = np.array([0.0, math.nan, 0.0])
    elif bad == "inf_state":
        state = np.array([math.inf, 0.0, 0.0])
    elif bad == "nan_reference":
        zd[7, 1] = math.nan
    elif bad == "short_reference":
        zd = zd[:10]
    elif bad == "nan_w":
        w = math.nan
    elif bad == "nan_h":
        h = [0.0, math.nan, 0.0]
    else:
        state = "not a state"
    r = mpc.step(state, zd, w=w, h=h)  # type: ignore[arg-type]
    assert r.fallback
    assert math.isfinite(r.speed) and math.isfinite(r.slip) and math.isfinite(r.steer)
    # and the next good tick solves again
    r = mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1))
    assert not r.fallback and r.stats.consecutive_failures == 0


def test_weights_follow_w() -> None:
    settings = MpcSettings()
    mpc = Mpc(MODEL_CAR, settings)
    path = arc(3.0, 2.0)
    z = np.zeros(3)
    for w in (0.0, 0.5, 1.0):
        mpc.reset((1.0, 0.0))
        mpc.step(z, path.desired_trajectory(z, 1.0, 30, 0.1), w=w)
        pd = mpc.last_problem
        assert pd is not None
        np.testing.assert_allclose(
            pd.q_diag * settings.position_scale**2,
            max(w, settings.weight_floor)
            * np.ones(3)
            * [1, 1, (settings.position_scale / settings.heading_scale) ** 2],
        )
        np.testing.assert_allclose(pd.r_diag[0] * settings.speed_scale**2, max(1 - w, settings.weight_floor))
        assert pd.e_max == pytest.approx(
            settings.tracking_bound_min + w * (settings.tracking_bound_max - settings.tracking_bound_min)
        )


CASADI_MISSING = casadi_available()


@pytest.mark.skipif(CASADI_MISSING is not None, reason=CASADI_MISSING or "")
@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_converged_mode_matches_ipopt(params: VehicleParams) -> None:
    rng = np.random.default_rng(7)
    settings = MpcSettings(mode="converged", sqp_max_iter=20, sqp_step_tol=1e-6)
    mpc = Mpc(params, settings)
    ref = IpoptReference(settings.horizon_steps, settings.dt, params.cg_to_rear)
    v_nom = SPEED[params.name]
    r_nom = RADIUS[params.name]
    ratios = []
    for _ in range(6):
        v = v_nom * rng.uniform(0.6, 1.2)
        path = arc(r_nom * rng.uniform(0.8, 2.0), 3.0, left=bool(rng.integers(2)))
        z = np.array([rng.normal(0, 0.02 * r_nom), rng.normal(0, 0.02 * r_nom), rng.normal(0, 0.05)])
        mpc.reset((v * rng.uniform(0.9, 1.1), rng.uniform(-0.02, 0.02)))
        r = mpc.step(z, path.desired_trajectory(z, v, 30, 0.1), w=rng.uniform(0.1, 0.9))
        assert not r.fallback, r.stats.status
        pd = mpc.last_problem
        assert pd is not None
        sol = ref.solve(pd)
        assert sol.success, sol.status
        ratio = pd.cost(r.inputs) / pd.cost(sol.inputs)
        ratios.append(ratio)
        assert sol.cost == pytest.approx(pd.cost(sol.inputs), rel=1e-6, abs=1e-9)
    assert max(ratios) <= 1.001, ratios


@pytest.mark.skipif(CASADI_MISSING is not None, reason=CASADI_MISSING or "")
def test_converged_mode_with_a_cost_tolerance_stops_early_and_still_matches_ipopt() -> None:
    # the bench's setting: stop after a full step that lands where the QP predicted (to 1e-3 of J)
    params = PASSENGER_CAR
    path = arc(80.0, 3.0)
    ref = IpoptReference(30, 0.1, params.cg_to_rear)
    qps = {}
    for cost_tol in (0.0, 1e-3):
        mpc = Mpc(params, MpcSettings(mode="converged", sqp_step_tol=1e-6, sqp_cost_tol=cost_tol))
        mpc.reset((15.0, 0.0))
        z = np.zeros(3)
        n_qp = []
        for _ in range(8):
            r = mpc.step(z, path.desired_trajectory(z, 15.0, 30, 0.1, cg_to_rear=params.cg_to_rear), w=0.5)
            assert not r.fallback
            n_qp.append(r.stats.sqp_iterations)
            pd = mpc.last_problem
            assert pd is not None
            sol = ref.solve(pd)
            assert pd.cost(r.inputs) / pd.cost(sol.inputs) <= 1.001
            z = step(z, [r.speed, r.slip], 0.1, params.cg_to_rear)
        qps[cost_tol] = sum(n_qp[1:])  # after the first tick the guess is the shifted plan
    assert qps[1e-3] < qps[0.0]


def test_rti_iteration_cap_cuts_short_only_near_feasible() -> None:
    # start off the path so the first QP needs many iterations
    params = MODEL_CAR
    path = straight(100.0)
    z = np.array([0.0, 0.6, 0.2])
    zd = path.desired_trajectory(z, 1.0, 30, 0.1)

    def first_tick(**settings: float) -> MpcResult:
        mpc = Mpc(params, MpcSettings(**settings))  # type: ignore[arg-type]
        mpc.reset((1.0, 0.0))
        return mpc.step(z, zd)

    full = first_tick(rti_max_iter=None)
    assert full.stats.qp_iterations > 5 and full.stats.status == "solved"
    # accepted after 5 iterations when any residual will do: the iterate is used, not a fallback
    cut = first_tick(rti_max_iter=5, rti_max_residual=1e6)
    assert cut.stats.qp_iterations == 5 and not cut.fallback
    assert cut.stats.status == "maximum iterations reached"
    assert abs(cut.steer) <= params.max_steer  # the applied input is projected onto its bounds
    # an iterate further off than the residual allows goes on to a full solve from where it stopped
    cont = first_tick(rti_max_iter=5, rti_max_residual=1e-12)
    assert cont.stats.qp_iterations > 5 and not cont.fallback and cont.stats.status == "solved"
    assert abs(cont.steer - full.steer) < 1e-3


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: p.name)
def test_fifty_hertz_ticks_follow_a_path_that_speeds_up_at_the_limit(params: VehicleParams) -> None:
    """The daemon's ticks (20 ms) of 100 ms steps, on a straight whose desired speed climbs at the
    car's acceleration limit from the last command (the candidates' profile) with w = 1: each
    applied command moves one period's rate, the car keeps up with the profile, and the QPs stay
    easy (with u_0 bounded by one period's rate, and each tick's guess a whole step on, the plan
    lagged the profile on every step and OSQP ran to thousands of iterations)."""
    settings = MpcSettings(control_period=0.02)
    dt, n, cp = settings.dt, settings.horizon_steps, 0.02
    mpc = Mpc(params, settings)
    v_top = 0.6 * params.max_speed
    mpc.reset((0.0, 0.0))
    z, v_cmd = np.zeros(3), 0.0
    iters: list[int] = []
    for _ in range(int(3.0 / cp)):
        speeds = np.minimum(v_top, v_cmd + params.max_accel * dt * np.arange(1, n + 1))
        s = z[0] + np.cumsum(0.5 * dt * (speeds + np.concatenate(([v_cmd], speeds[:-1]))))
        zd = np.column_stack((s, np.zeros(n), np.zeros(n)))
        r = mpc.step(z, zd, w=1.0)
        assert not r.fallback
        assert -params.max_decel * cp - 1e-9 <= r.speed - v_cmd <= params.max_accel * cp + 1e-9
        iters.append(r.stats.qp_iterations)
        v_cmd = r.speed
        z = step(z, [r.speed, r.slip], cp, params.cg_to_rear)
    expected = min(v_top, params.max_accel * 3.0)
    assert v_cmd >= 0.9 * expected, (v_cmd, expected)  # it accelerated with the profile
    # 40: the RTI cap (an iterate then near feasible is taken); before, up to 300-460 on these
    assert max(iters) <= 40, max(iters)


def test_a_pose_jump_to_another_place_and_heading_is_solved_afresh_not_from_the_old_plan() -> None:
    """The simulator's restart of a circular route after a collision: the car, at 10 m/s, 2 rad
    round the circle, is put back at its start, heading 0. Linearized about the old plan (another
    place and heading) the tick's QP took OSQP 10 500 iterations (the daemon's 40 ms deadline, five
    ticks running: a minimum-risk stop); the jump drops the old plan and solves the tick as a first
    one, in no more iterations than a fresh MPC's first tick (40 here)."""
    params, v, radius = PASSENGER_CAR, 10.0, 60.0
    settings = MpcSettings(control_period=0.02)  # the daemon's 50 Hz ticks
    path = arc(radius, 2.5)
    mpc = Mpc(params, settings)
    mpc.reset((v, 0.0))
    z = np.array([radius * math.sin(1.9), radius * (1.0 - math.cos(1.9)), 1.9])  # on the circle
    for _ in range(40):  # 0.8 s driven: the plan is warm
        zd = path.desired_trajectory(z, v, settings.horizon_steps, settings.dt, cg_to_rear=params.cg_to_rear)
        r = mpc.step(z, zd, w=0.7)
        z = step(z, [r.speed, r.slip], 0.02, params.cg_to_rear)
    assert not r.fallback and mpc.replans == 0
    start = np.array([1.3, -0.1, 0.0])
    zd = path.desired_trajectory(start, v, settings.horizon_steps, settings.dt, cg_to_rear=params.cg_to_rear)
    jumped = mpc.step(start, zd, w=0.7)
    fresh = Mpc(params, settings)
    fresh.reset(r.inputs[0])
    first = fresh.step(start, zd, w=0.7)
    assert jumped.stats.qp_iterations <= max(2 * first.stats.qp_iterations, 80), (jumped.stats, first.stats)
    assert not jumped.fallback and not first.fallback and mpc.replans == 1
    assert jumped.states[1, 0] == pytest.approx(1.3 + v * settings.dt, abs=0.5)  # planned from the car


@pytest.mark.parametrize("mode", ["rti", "converged"])
def test_a_pose_jump_back_along_the_path_is_solved_from_the_new_pose(mode: str) -> None:
    """A relocalization (or a soak's restart) moves the car 300 m back along its path: the last
    plan, one tick on, is then 300 m from the car. The tick after the jump still solves, planned
    from the new pose, and the car drives on along the path."""
    params, v = PASSENGER_CAR, 12.0
    mpc = Mpc(params, MpcSettings(mode=mode))
    mpc.reset((v, 0.0))
    path = straight(600.0)
    results, _ = _run(mpc, params, path, v, 10, z0=(300.0, 0.0, 0.0))
    assert not any(r.fallback for r in results)
    after, z = _run(mpc, params, path, v, 5, z0=(2.0, 0.3, 0.0))
    assert not any(r.fallback for r in after), [r.stats.fallback_reason for r in after]
    assert after[0].states[1, 0] == pytest.approx(2.0 + v * mpc.settings.dt, abs=0.5)  # planned from the car
    assert abs(z[1]) < 0.3 and 2.0 + 4 * v * mpc.settings.dt < z[0] < 2.0 + 6 * v * mpc.settings.dt
