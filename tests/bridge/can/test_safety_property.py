"""The safety envelope's property test: any operation sequence keeps every invariant."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.can.safety import CAP_MIN_SPEED, ActuatorRequest, SafetyEnvelope
from tests.bridge.can.envelopes import DT, TOL, S, state_of
from vehicle.params import MODEL_CAR, PASSENGER_CAR, VehicleParams

# --- property: any operation sequence keeps every invariant -------------------------------

_any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),  # includes +-1.8e308, subnormals, -0.0
    st.floats(min_value=-40.0, max_value=40.0),  # the range a real controller produces
    st.sampled_from([0.0, 1e308, -1e308, 5e-324, 0.42, 0.55, 3.0, 30.0]),
)
_request = st.one_of(st.none(), st.builds(ActuatorRequest, steer_angle=_any_float, speed=_any_float))
# a tick's elapsed time as a multiple of the period: None (one period), early, late, or garbage
_elapsed = st.one_of(
    st.none(),
    st.floats(min_value=-1.0, max_value=3.0),
    st.sampled_from([0.0, 0.3, 1.0, math.nan, math.inf, -math.inf]),
)
_operation = st.one_of(
    st.tuples(st.just("step"), _request, st.integers(min_value=1, max_value=4), _elapsed),
    st.tuples(st.just("step"), _request, st.integers(min_value=1, max_value=800), st.none()),  # to SAFE_STOP
    st.tuples(st.just("engage"), _any_float, _any_float),
    st.tuples(st.just("disengage"), st.sampled_from(["", "driver override"]), st.booleans()),
    st.tuples(st.just("degrade"), st.sampled_from(["", "stale camera"])),
    st.tuples(st.just("steer_stop"), st.one_of(st.none(), _any_float)),
)


def _clamp(x: float, low: float, high: float) -> float:
    return min(max(x, low), high)


def _cap(params: VehicleParams, v: float) -> float:
    """The steering the lateral-acceleration cap allows at v (m/s), within the lock."""
    a = params.max_lateral_accel
    if a is None or v < CAP_MIN_SPEED:
        return params.max_steer
    # v * v, the envelope's own product: v**2 (C's pow) can differ from it in the last bit
    return min(params.max_steer, math.atan(a * params.wheelbase / (v * v)))


def _steer_step(params: VehicleParams, v: float, full_step: float, period: float, frac: float) -> float:
    """The steering change a tick allows at v: the rate limit's, or the lateral-jerk cap's if lower."""
    j = params.max_lateral_jerk
    if j is None or v < CAP_MIN_SPEED:
        return full_step
    return min(full_step, j * params.wheelbase / (v * v) * period * frac)


def _finite_request(r: ActuatorRequest) -> bool:
    return math.isfinite(r.steer_angle) and math.isfinite(r.speed)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    params=st.sampled_from([MODEL_CAR, PASSENGER_CAR]),
    period=st.one_of(st.just(DT), st.floats(min_value=1e-4, max_value=0.1)),
    operations=st.lists(_operation, max_size=30),
)
def test_every_output_is_finite_within_limits_and_rate_limits(
    params: VehicleParams, period: float, operations: list[tuple[Any, ...]]
) -> None:
    env = SafetyEnvelope(params, period)
    ref_steer, ref_speed = 0.0, 0.0  # the previous output, or the measured state at an engage edge
    edge = False
    model = S.DISENGAGED  # the state the rules predict
    stop_target: float | None = None  # the stop's steering target (None: hold)

    for op in operations:
        if op[0] == "engage":
            measured_steer, measured_speed = op[1], op[2]
            allowed = (
                model in (S.DISENGAGED, S.SAFE_STOP) and math.isfinite(measured_steer) and math.isfinite(measured_speed)
            )
            assert env.engage(measured_steer, measured_speed) is allowed
            if allowed:
                model = S.ENGAGED
                ref_steer = _clamp(measured_steer, -params.max_steer, params.max_steer)
                ref_speed = _clamp(measured_speed, 0.0, params.max_speed)
                edge = True
        elif op[0] == "disengage":
            allowed = model is not S.DEGRADED or op[2]  # the minimum-risk stop: only forced
            assert env.disengage(op[1], force=op[2]) is allowed
            if allowed:
                model = S.DISENGAGED
        elif op[0] == "degrade":
            env.degrade(op[1])
            if model is S.ENGAGED:
                model = S.DEGRADED
                stop_target = None  # every stop starts holding
        elif op[0] == "steer_stop":
            env.steer_stop(op[1])
            stop_target = op[1] if op[1] is not None and math.isfinite(op[1]) else None
        else:
            request, repeats, share = op[1], op[2], op[3]
            elapsed = None if share is None else share * period
            frac = 1.0 if share is None else 0.0 if not math.isfinite(share) else _clamp(share, 0.0, 1.0)
            steer_step = params.max_steer_rate * period * frac
            accel_step = params.max_accel * period * frac
            decel_step = params.max_decel * period * frac
            for _ in range(repeats):
                was_stopping = model is S.DEGRADED  # this tick runs the stop (it may end in SAFE_STOP)
                out = env.step(request, elapsed)
                # finite, within limits, within rate limits of the reference
                assert math.isfinite(out.steer_angle) and math.isfinite(out.speed)
                assert abs(out.steer_angle) <= params.max_steer
                assert 0.0 <= out.speed <= params.max_speed
                assert abs(out.steer_angle - ref_steer) <= steer_step + TOL
                assert -decel_step - TOL <= out.speed - ref_speed <= accel_step + TOL
                # enable is False exactly when DISENGAGED
                assert out.enable is (out.state is not S.DISENGAGED)
                assert out.state is env.state
                # the state machine follows the rules
                if model is S.ENGAGED and request is not None and not _finite_request(request):
                    model = S.DEGRADED
                    stop_target = None
                if model is S.DEGRADED and out.speed == 0.0:
                    model = S.SAFE_STOP
                assert out.state is model
                # per-state behaviour
                stopping = was_stopping
                if out.state in (S.DEGRADED, S.SAFE_STOP, S.DISENGAGED):
                    assert out.speed <= ref_speed  # never speeds up
                if stopping and stop_target is not None and not edge:
                    # towards the stop's target within the caps at the speed, at most one step
                    cap = _cap(params, ref_speed)
                    target = _clamp(stop_target, -cap, cap)
                    step = _steer_step(params, ref_speed, steer_step, period, frac)
                    moved = _clamp(target, ref_steer - step, ref_steer + step)
                    assert out.steer_angle == pytest.approx(moved, abs=TOL)
                elif out.state in (S.DEGRADED, S.SAFE_STOP, S.DISENGAGED):
                    assert out.steer_angle == ref_steer  # steering held
                if out.state is S.SAFE_STOP:
                    assert out.speed == 0.0
                if out.state is S.ENGAGED and edge:
                    assert (out.steer_angle, out.speed) == (ref_steer, ref_speed)
                elif out.state is S.ENGAGED and request is not None:
                    # moves towards the clamped request (the steering within the caps at the
                    # tick's faster speed), reaching it when within one step
                    v = max(ref_speed, out.speed)
                    cap = _cap(params, v)
                    step = _steer_step(params, v, steer_step, period, frac)
                    assert abs(out.steer_angle) <= max(cap, abs(ref_steer)) + TOL  # never further past the cap
                    for value, ref, target, down, up in (
                        (
                            out.steer_angle,
                            ref_steer,
                            _clamp(_clamp(request.steer_angle, -params.max_steer, params.max_steer), -cap, cap),
                            step,
                            step,
                        ),
                        (
                            out.speed,
                            ref_speed,
                            _clamp(request.speed, 0.0, params.max_speed),
                            decel_step,
                            accel_step,
                        ),
                    ):
                        assert min(ref, target) <= value <= max(ref, target)
                        if -down <= target - ref <= up:
                            assert value == target
                elif out.state is S.ENGAGED:
                    assert (out.steer_angle, out.speed) == (ref_steer, ref_speed)  # held
                ref_steer, ref_speed = out.steer_angle, out.speed
                edge = False
        assert state_of(env) is model
