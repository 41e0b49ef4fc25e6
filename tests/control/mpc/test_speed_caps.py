"""The MPC's slip bounds carry the safety envelope's speed caps (vehicle.steer_caps), real OSQP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.can.safety import ActuatorRequest, SafetyEnvelope
from control.mpc import cap_kernels
from control.mpc.result import MpcResult
from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.reference import Path, arc, straight
from vehicle.model import max_slip, slip_to_steer, steer_to_slip, step
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams
from vehicle.steer_caps import angle_cap, lateral_limits, rate_cap

P = PASSENGER_CAR
DT = 0.1  # s, MpcSettings' default step (and control period)
# the plan meets its bounds to OSQP's tolerance, or to the residual RTI accepts when it cuts a solve
# short (rti_max_residual, rad of slip): front-wheel rad, with d(delta)/d(omega) <= L / l_r ~ 1.7
TOL = 2.0 * MpcSettings().rti_max_residual


def _no_caps(params: VehicleParams) -> VehicleParams:
    return params.model_copy(update={"max_lateral_accel": None, "max_lateral_jerk": None})


def _caps(params: VehicleParams, v: float) -> tuple[float, float]:
    """(angle cap rad, rate cap rad/s) of the envelope at v (m/s)."""
    a, j = lateral_limits(params)
    return angle_cap(v, params.max_steer, params.wheelbase, a), rate_cap(v, params.max_steer_rate, params.wheelbase, j)


def _step_speeds(r: MpcResult, v_last: float) -> np.ndarray:
    """The speed each planned step's caps apply at: the faster end of the step (the envelope's rule)."""
    v = r.inputs[:, 0]
    return np.maximum(v, np.concatenate(([v_last], v[:-1])))


def _offset_return(params: VehicleParams, v: float, ticks: int, settings: MpcSettings | None = None) -> list[MpcResult]:
    """The car 1.5 m left of a straight path at speed v, asked back onto it (w = 1: tight)."""
    mpc = Mpc(params, settings)
    mpc.reset((v, 0.0))
    path = straight(200.0 * v, start=(-5.0, 0.0))
    z = np.array([0.0, 1.5, 0.0])
    out = []
    for _ in range(ticks):
        r = mpc.step(z, path.desired_trajectory(z, v, mpc.n_h, DT, cg_to_rear=params.cg_to_rear), w=1.0)
        out.append(r)
        z = step(z, [r.speed, r.slip], DT, params.cg_to_rear)
    return out


def test_at_speed_the_plan_steers_within_the_envelopes_caps_at_every_step() -> None:
    # 25 m/s: 6 m/s^2 allow 0.027 rad of steering, 40 m/s^3 0.18 rad/s; without the caps the same
    # return steers to ~0.05 rad at the full 0.5 rad/s
    v = 25.0
    cap, rate = _caps(P, v)
    assert cap < 0.03 and rate < 0.2
    uncapped = _offset_return(_no_caps(P), v, 20)
    assert max(abs(r.steer) for r in uncapped) > 1.5 * cap
    results = _offset_return(P, v, 20)
    # the envelope in front of CAN, fed the MPC's commands, has nothing to cut
    env = SafetyEnvelope(P, DT)
    assert env.engage(0.0, v)
    env.step(None)
    v_last, steer_last = v, 0.0
    capped_ticks = 0
    for r in results:
        assert not r.fallback, r.stats.status
        out = env.step(ActuatorRequest(r.steer, r.speed))
        assert out.steer_angle == pytest.approx(r.steer, abs=1e-12) and out.speed == r.speed
        # the applied input: within the caps at the faster of the last and this speed, exactly
        cap0, rate0 = _caps(P, max(v_last, r.speed))
        assert abs(r.steer) <= cap0 + 1e-12
        assert abs(r.steer - steer_last) <= rate0 * DT + 1e-12
        v_last, steer_last = r.speed, r.steer
        if r.stats.caps_relaxed:
            continue  # the QP with the caps ran past caps_max_iter: only the applied input is capped
        capped_ticks += 1
        speeds = _step_speeds(r, r.speed)
        steer = slip_to_steer(r.inputs[:, 1], P)
        caps = np.array([_caps(P, s) for s in speeds])
        assert np.all(np.abs(steer) <= caps[:, 0] + TOL)
        assert np.all(np.abs(np.diff(steer)) <= caps[1:, 1] * DT + TOL)  # the jerk cap's rate
    # the first few ticks' QPs with the caps run past caps_max_iter (a 1.5 m jump at 25 m/s): relaxed
    assert capped_ticks >= 12, capped_ticks
    # (the envelope may still count a cut of an ulp: slip to steer and back rounds; 1e-12 above)
    assert env.counters["rate_limited_steer"] == 0
    # without the caps the plans' steering rate goes past the jerk cap's (to the actuator's 0.5 rad/s)
    assert max(np.max(np.abs(np.diff(slip_to_steer(r.inputs[:, 1], P))))
               for r in uncapped) > 1.5 * rate * DT  # fmt: skip


def test_at_low_speed_the_same_request_is_bounded_by_the_lock_only() -> None:
    # 4 m/s: atan(6 L / v^2) = 0.81 rad is past the 0.55 rad lock, 40 L / v^2 = 7 rad/s past the
    # 0.5 rad/s: the bounds are the fixed ones exactly, so the plans are those without caps, bit for bit
    v = 4.0
    assert _caps(P, v) == (P.max_steer, P.max_steer_rate)
    for capped, free in zip(_offset_return(P, v, 10), _offset_return(_no_caps(P), v, 10), strict=True):
        assert not capped.fallback and not capped.stats.caps_relaxed
        assert np.array_equal(capped.inputs, free.inputs) and np.array_equal(capped.states, free.states)
    mpc = Mpc(P)
    mpc.reset((v, 0.0))
    path = arc(6.0, 3.0)  # tighter than the lock: the plan steers at it
    z = np.zeros(3)
    r = mpc.step(z, path.desired_trajectory(z, v, mpc.n_h, DT, cg_to_rear=P.cg_to_rear), w=1.0)
    assert np.all(mpc._bound_hi[:, 1] == max_slip(P)) and np.all(mpc._bound_lo[:, 1] == -max_slip(P))
    assert np.max(slip_to_steer(r.inputs[:, 1], P)) > P.max_steer - TOL


@pytest.mark.parametrize("params", [MODEL_CAR, PASSENGER_CAR], ids=lambda p: p.name)
@pytest.mark.parametrize("mode", ["rti", "converged"])
def test_caps_that_never_bind_leave_the_plans_bit_for_bit(params: VehicleParams, mode: str) -> None:
    # the capped path (cap_kernels.cap_bounds, first_slip_bounds) with caps past the lock everywhere
    # reproduces the fixed bounds exactly: the same plans as without caps, on a curve at the lock
    huge = params.model_copy(update={"max_lateral_accel": 1e9, "max_lateral_jerk": 1e9})
    v = 1.5 if params is MODEL_CAR else 12.0
    path = arc(3.0 if params is MODEL_CAR else 25.0, 3.0)
    runs = []
    for p in (huge, _no_caps(params)):
        mpc = Mpc(p, MpcSettings(mode=mode))
        mpc.reset((v, 0.0))
        z = np.zeros(3)
        plans = []
        for _ in range(8):
            r = mpc.step(z, path.desired_trajectory(z, v, mpc.n_h, DT, cg_to_rear=p.cg_to_rear), w=0.5)
            plans.append((r.inputs, r.states, r.speed, r.slip))
            z = step(z, [r.speed, r.slip], DT, p.cg_to_rear)
        runs.append(plans)
    for (ui, zi, vi, oi), (uj, zj, vj, oj) in zip(*runs, strict=True):
        assert np.array_equal(ui, uj) and np.array_equal(zi, zj) and (vi, oi) == (vj, oj)


# The plans of presets without caps, pinned from main before the caps reached the MPC (8 ticks on an
# arc from rest on the path; w = 0.5): speed, slip, planned slip at step 10, last predicted y
PINNED = {
    ("passenger-car", "rti"): (24.99800145369861, 0.020870889531236978, 0.020877309728973018, 47.77355378775494),
    ("passenger-car", "converged"): (24.99796511246737, 0.02087085086446693, 0.020877353182839425, 47.77358453286484),
    ("model-car", "rti"): (2.384587235147571, 0.07570741754435026, 0.07332259084102057, 3.989283435648228),
    ("model-car", "converged"): (2.484099964942933, 0.07543009905898523, 0.07348412107910368, 3.987570940549066),
}


@pytest.mark.parametrize(("name", "mode"), list(PINNED))
def test_plans_without_caps_are_todays(name: str, mode: str) -> None:
    params = _no_caps(PASSENGER_CAR if name == "passenger-car" else MODEL_CAR)
    v, radius = (25.0, 80.0) if name == "passenger-car" else (2.5, 2.0)
    mpc = Mpc(params, MpcSettings(mode=mode))
    mpc.reset((v, 0.0))
    z = np.zeros(3)
    path = arc(radius, 3.0)
    for _ in range(8):
        r = mpc.step(z, path.desired_trajectory(z, v, 30, DT, cg_to_rear=params.cg_to_rear), w=0.5)
        z = step(z, [r.speed, r.slip], DT, params.cg_to_rear)
    assert not r.fallback
    got = (r.speed, r.slip, float(r.inputs[10, 1]), float(r.states[-1, 1]))
    # bit for bit on this machine (the figures were printed from main's code); 1e-12 for another CPU
    assert got == pytest.approx(PINNED[(name, mode)], rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("left", [True, False], ids=["left", "right"])
def test_steering_beyond_the_cap_returns_at_the_rate_limit_and_still_solves(left: bool) -> None:
    # the car at 25 m/s with 0.1 rad of steering (the speed rose under it, or an engage picked it up):
    # 4x the cap. Bounding step 0 by the cap would be infeasible (it is 0.07 rad away, 0.018 a tick);
    # the plan instead returns at the rate limit, as the envelope moves such an angle
    v, sign = 25.0, 1.0 if left else -1.0
    cap, rate = _caps(P, v)
    steer0 = sign * 0.1
    assert abs(steer0) - rate * DT > cap
    mpc = Mpc(P)
    slip_last = float(steer_to_slip(steer0, P))
    mpc.reset((v, slip_last))
    path: Path = arc(60.0, 3.0, left=left)  # the reference even asks for more (10 m/s^2)
    z = np.zeros(3)
    for _ in range(12):
        r = mpc.step(z, path.desired_trajectory(z, v, mpc.n_h, DT, cg_to_rear=P.cg_to_rear), w=1.0)
        assert not r.fallback, r.stats.status
        cap_v, rate_v = _caps(P, max(v, r.speed))  # the envelope's, at the faster end of the tick
        s_cap = float(steer_to_slip(cap_v, P))
        slip_rate = rate_v * P.cg_to_rear / P.wheelbase  # rad/s: the jerk cap's, in slip
        if abs(slip_last) - slip_rate * DT > s_cap:
            # still beyond: moved back by the full rate (the applied input is projected exactly)
            assert sign * r.slip == pytest.approx(abs(slip_last) - slip_rate * DT, abs=1e-9)
            if not r.stats.caps_relaxed:  # (the first tick's QP takes ~850 iterations: relaxed)
                # the plan goes on back at the rate until within the cap, never further out
                assert np.all(np.diff(sign * r.inputs[:, 1]) <= TOL)
        else:
            assert abs(r.slip) <= s_cap + 1e-12
        slip_last = r.slip
        z = step(z, [r.speed, r.slip], DT, P.cg_to_rear)
        v = r.speed
    assert abs(slip_last) <= float(steer_to_slip(_caps(P, v)[0], P)) + 1e-12  # back within by now


def test_cap_bounds_per_step_and_the_return_funnel() -> None:
    """cap_kernels.cap_bounds against vehicle.steer_caps: each step's slip range and rate at the faster
    end of the step, widened to a return at the rate from a slip beyond the cap."""
    mpc = Mpc(P)
    caps = mpc._caps
    assert caps is not None
    n = 7
    speeds = np.array([20.0, 22.0, 24.0, 26.0, 24.0, 0.05, 0.05])  # m/s: speeding up, slowing, standstill
    ubar = np.column_stack((speeds, np.zeros(n)))
    lo = np.zeros((n, 4))
    hi = np.zeros((n, 4))
    first = caps[cap_kernels.CAP_FIRST]
    ratio = P.cg_to_rear / P.wheelbase
    for slip_last in (0.0, 0.2, -0.2):
        cap_kernels.cap_bounds(ubar, np.array([18.0, slip_last]), caps, lo, hi)
        v_prev, hi_prev, lo_prev = 18.0, slip_last, slip_last
        for k in range(n):
            v = max(v_prev, speeds[k])
            steer, rate = _caps(P, v)
            slip = math.atan(ratio * math.tan(steer))
            d = rate * ratio * (first if k == 0 else DT)
            assert hi[k, 3] == pytest.approx(d, rel=1e-12) and lo[k, 3] == -hi[k, 3]
            assert hi[k, 1] == pytest.approx(min(max_slip(P), max(slip, hi_prev - d)), rel=1e-12)
            assert lo[k, 1] == pytest.approx(max(-max_slip(P), min(-slip, lo_prev + d)), rel=1e-12)
            # feasible: the previous step's range is within one rate step of this one's
            assert hi[k, 1] >= hi_prev - d - 1e-15 and lo[k, 1] <= lo_prev + d + 1e-15
            v_prev, hi_prev, lo_prev = speeds[k], hi[k, 1], lo[k, 1]
        assert hi[-1, 1] == max_slip(P)  # standstill: the lock
    assert not cap_kernels.caps_stale()


def test_a_fallback_is_capped_too() -> None:
    # a late solve (deadline 0) gives the shifted plan, here the last command held: at 25 m/s with
    # 0.1 rad of steering it still moves back towards the cap at the rate limit
    v = 25.0
    mpc = Mpc(P, MpcSettings(deadline_s=0.0))
    slip_last = float(steer_to_slip(0.1, P))
    mpc.reset((v, slip_last))
    z = np.zeros(3)
    r = mpc.step(z, straight(500.0).desired_trajectory(z, v, mpc.n_h, DT, cg_to_rear=P.cg_to_rear))
    assert r.fallback and "deadline" in (r.stats.fallback_reason or "")
    slip_rate = _caps(P, v)[1] * P.cg_to_rear / P.wheelbase
    assert r.slip == pytest.approx(slip_last - slip_rate * DT, abs=1e-12)
    assert r.speed == v
