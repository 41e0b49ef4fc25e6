"""The safety envelope: its types and construction, the engage edge, the ENGAGED limits, and the
elapsed time of event-triggered sends. Stopping and disengaging: test_safety_stop.py; the property
test over operation sequences: test_safety_property.py."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction
from typing import Any, cast

import pytest

from bridge.can.safety import COUNTER_NAMES, EnvelopeOutput, SafetyEnvelope
from tests.bridge.can.envelopes import DT, S, delta, engaged, make, req, snapshot, state_of
from vehicle.params import MODEL_CAR, PASSENGER_CAR

# --- types and construction ---------------------------------------------------------------


def test_state_values_are_the_can_encoding() -> None:
    assert [(s.name, int(s)) for s in S] == [
        ("DISENGAGED", 0),
        ("ENGAGED", 1),
        ("DEGRADED", 2),
        ("SAFE_STOP", 3),
    ]


def test_request_and_output_are_frozen() -> None:
    r = req(0.1, 1.0)
    out = make().step(None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.speed = 2.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.enable = True  # type: ignore[misc]
    assert isinstance(out, EnvelopeOutput)


@pytest.mark.parametrize("period", [0.0, -0.01, math.nan, math.inf, -math.inf, "0.01", None])
def test_rejects_bad_period(period: object) -> None:
    with pytest.raises(ValueError, match="period"):
        SafetyEnvelope(MODEL_CAR, cast(float, period))


def test_exposes_params_and_period() -> None:
    env = SafetyEnvelope(PASSENGER_CAR, 1)
    assert env.params is PASSENGER_CAR
    assert env.period == 1.0 and isinstance(env.period, float)


def test_starts_disengaged_at_rest() -> None:
    env = make()
    assert state_of(env) is S.DISENGAGED
    assert dict(env.counters) == dict.fromkeys(COUNTER_NAMES, 0)
    assert env.step(None) == EnvelopeOutput(enable=False, steer_angle=0.0, speed=0.0, state=S.DISENGAGED, reason="")
    assert env.counters["ticks"] == 1


def test_counters_are_a_read_only_snapshot() -> None:
    env = make()
    counters = env.counters
    with pytest.raises(TypeError):
        cast(Any, counters)["ticks"] = 5
    env.step(None)
    assert counters["ticks"] == 0
    assert env.counters["ticks"] == 1


# --- engage -------------------------------------------------------------------------------


def test_engage_starts_from_the_measured_state() -> None:
    env = make()
    env.step(None)
    before = snapshot(env)
    assert env.engage(0.2, 2.5) is True
    assert state_of(env) is S.ENGAGED
    # The first output is the measured state, whatever the request asks (a jump from the
    # DISENGAGED output, but none for the actuators, which are there already).
    out = env.step(req(-0.4, 0.0))
    assert out == EnvelopeOutput(enable=True, steer_angle=0.2, speed=2.5, state=S.ENGAGED, reason="engaged")
    assert delta(env, before) == {"engages": 1, "ticks": 1}
    # From the next tick on, the request is rate-limited against that output.
    out = env.step(req(-0.4, 0.0))
    assert out.steer_angle == pytest.approx(0.2 - MODEL_CAR.max_steer_rate * DT)
    assert out.speed == pytest.approx(2.5 - MODEL_CAR.max_decel * DT)


@pytest.mark.parametrize(
    ("steer", "speed", "expected", "clamps"),
    [
        (1.0, 1.0, (MODEL_CAR.max_steer, 1.0), {"clamped_steer": 1}),
        (-1e308, 1.0, (-MODEL_CAR.max_steer, 1.0), {"clamped_steer": 1}),
        (0.1, -0.5, (0.1, 0.0), {"clamped_speed": 1}),
        (0.1, 1e9, (0.1, MODEL_CAR.max_speed), {"clamped_speed": 1}),
        (2.0, -2.0, (MODEL_CAR.max_steer, 0.0), {"clamped_steer": 1, "clamped_speed": 1}),
    ],
)
def test_engage_clamps_the_measured_state(
    steer: float, speed: float, expected: tuple[float, float], clamps: dict[str, int]
) -> None:
    env = make()
    assert env.engage(steer, speed)
    out = env.step(None)
    assert (out.steer_angle, out.speed) == expected
    assert {k: v for k, v in env.counters.items() if k.startswith("clamped")} == {
        "clamped_steer": 0,
        "clamped_speed": 0,
        **clamps,
    }


@pytest.mark.parametrize(
    ("steer", "speed"),
    [
        (math.nan, 0.0),
        (0.0, math.nan),
        (math.inf, 0.0),
        (0.0, -math.inf),
        (10**400, 0.0),
        (0.0, Fraction(10**400)),
        (cast(float, "0.1"), 0.0),
        (0.0, cast(float, None)),
    ],
)
def test_engage_refuses_non_finite_measurements(steer: float, speed: float) -> None:
    env = make()
    env.step(None)
    before = snapshot(env)
    assert env.engage(steer, speed) is False
    assert state_of(env) is S.DISENGAGED
    assert delta(env, before) == {"engage_refused": 1}
    assert env.step(None) == EnvelopeOutput(False, 0.0, 0.0, S.DISENGAGED, "")


def test_engage_refused_in_degraded_keeps_the_stop_going() -> None:
    env = engaged(0.1, 2.0)
    env.degrade("stale camera")
    assert env.engage(math.nan, 0.0) is False
    assert state_of(env) is S.DEGRADED
    out = env.step(None)
    assert (out.state, out.steer_angle) == (S.DEGRADED, 0.1)
    assert out.speed == pytest.approx(2.0 - MODEL_CAR.stop_decel * DT)


def test_engage_while_engaged_is_refused_and_does_not_reseed() -> None:
    env = engaged(0.1, 1.0)
    before = snapshot(env)
    assert env.engage(-0.4, 3.0) is False
    assert state_of(env) is S.ENGAGED
    out = env.step(None)
    assert (out.steer_angle, out.speed, out.reason) == (0.1, 1.0, "engaged")
    assert delta(env, before) == {"engage_refused": 1, "held_no_request": 1, "ticks": 1}


def test_engage_edge_rejects_a_non_finite_request() -> None:
    env = make()
    assert env.engage(0.1, 1.0)
    out = env.step(req(math.nan, 1.0))
    assert out.state is S.DEGRADED
    assert out.steer_angle == 0.1
    assert out.speed == pytest.approx(1.0 - MODEL_CAR.stop_decel * DT)
    assert env.counters["rejected_nonfinite"] == 1


def test_engage_then_degrade_before_a_tick_stops_from_the_measured_state() -> None:
    env = make()
    assert env.engage(-0.3, 2.0)
    env.degrade("heartbeat lost")
    out = env.step(None)
    assert (out.state, out.steer_angle, out.reason) == (S.DEGRADED, -0.3, "heartbeat lost")
    assert out.speed == pytest.approx(2.0 - MODEL_CAR.stop_decel * DT)


def test_engage_then_disengage_before_a_tick_ramps_from_the_measured_state() -> None:
    env = make()
    assert env.engage(-0.3, 2.0)
    env.disengage("driver took over")
    out = env.step(None)
    assert (out.enable, out.state, out.steer_angle) == (False, S.DISENGAGED, -0.3)
    assert out.speed == pytest.approx(2.0 - MODEL_CAR.max_decel * DT)


# --- ENGAGED ------------------------------------------------------------------------------


def test_engaged_passes_a_request_within_limits_unchanged() -> None:
    env = engaged(0.1, 1.0)
    before = snapshot(env)
    out = env.step(req(0.12, 1.01))
    assert (out.enable, out.steer_angle, out.speed, out.state) == (True, 0.12, 1.01, S.ENGAGED)
    assert delta(env, before) == {"ticks": 1}


def test_negative_zero_speed_is_emitted_as_zero() -> None:
    env = engaged(0.0, 0.0)
    out = env.step(req(-0.0, -0.0))
    assert math.copysign(1.0, out.speed) == 1.0
    assert out.steer_angle == 0.0
    assert env.counters["clamped_speed"] == 0


def test_engaged_outputs_builtin_floats() -> None:
    env = engaged(0.0, 0.0)
    out = env.step(req(cast(float, 0), cast(float, 0)))
    assert type(out.steer_angle) is float and type(out.speed) is float
    assert type(out.enable) is bool


def test_engaged_holds_the_last_output_without_a_request() -> None:
    env = engaged(0.1, 1.0)
    env.step(req(0.13, 1.02))
    before = snapshot(env)
    for _ in range(3):
        out = env.step(None)
        assert (out.steer_angle, out.speed, out.state) == (0.13, 1.02, S.ENGAGED)
    assert delta(env, before) == {"held_no_request": 3, "ticks": 3}


@pytest.mark.parametrize(
    ("request_steer", "expected"),
    [(0.3, 0.1 + 4.0 * DT), (-0.3, 0.1 - 4.0 * DT)],
)
def test_engaged_rate_limits_steering(request_steer: float, expected: float) -> None:
    env = engaged(0.1, 1.0)
    before = snapshot(env)
    out = env.step(req(request_steer, 1.0))
    assert out.steer_angle == pytest.approx(expected)
    assert out.speed == 1.0
    assert delta(env, before) == {"rate_limited_steer": 1, "ticks": 1}


@pytest.mark.parametrize(
    ("request_speed", "expected"),
    [(3.0, 1.0 + MODEL_CAR.max_accel * DT), (0.0, 1.0 - MODEL_CAR.max_decel * DT)],
)
def test_engaged_rate_limits_speed(request_speed: float, expected: float) -> None:
    env = engaged(0.1, 1.0)
    before = snapshot(env)
    out = env.step(req(0.1, request_speed))
    assert out.speed == pytest.approx(expected)
    assert delta(env, before) == {"rate_limited_speed": 1, "ticks": 1}


def test_engaged_clamps_steering_to_the_end_stops() -> None:
    env = engaged(0.4, 1.0)
    before = snapshot(env)
    out = env.step(req(5.0, 1.0))
    assert out.steer_angle == MODEL_CAR.max_steer
    assert delta(env, before) == {"clamped_steer": 1, "ticks": 1}
    out = env.step(req(-1e308, 1.0))
    assert out.steer_angle == pytest.approx(MODEL_CAR.max_steer - MODEL_CAR.max_steer_rate * DT)
    assert delta(env, before) == {"clamped_steer": 2, "rate_limited_steer": 1, "ticks": 2}


def test_engaged_clamps_speed_to_zero_and_max() -> None:
    env = engaged(0.0, 2.99)
    before = snapshot(env)
    assert env.step(req(0.0, 1e300)).speed == MODEL_CAR.max_speed
    assert delta(env, before) == {"clamped_speed": 1, "ticks": 1}
    env = engaged(0.0, 0.01)
    before = snapshot(env)
    assert env.step(req(0.0, -3.0)).speed == 0.0  # no reverse
    assert delta(env, before) == {"clamped_speed": 1, "ticks": 1}


def test_engaged_passenger_car_limits() -> None:
    env = engaged(0.0, 5.0, params=PASSENGER_CAR)
    out = env.step(req(0.55, 30.0))
    assert out.steer_angle == pytest.approx(PASSENGER_CAR.max_steer_rate * DT)  # 0.005 rad
    assert out.speed == pytest.approx(5.0 + PASSENGER_CAR.max_accel * DT)


def test_at_speed_the_steering_is_capped_by_lateral_acceleration_and_jerk() -> None:
    p = PASSENGER_CAR
    assert p.max_lateral_accel is not None and p.max_lateral_jerk is not None
    v = 20.0
    env = engaged(0.0, v, params=p)
    out = env.step(req(0.55, v))
    rate = p.max_lateral_jerk * p.wheelbase / v**2  # rad/s: 0.28, under the 0.5 of the actuator
    assert out.steer_angle == pytest.approx(rate * DT)
    for _ in range(200):
        out = env.step(req(0.55, v))
    cap = math.atan(p.max_lateral_accel * p.wheelbase / v**2)  # 0.042 rad: 6 m/s^2 at 20 m/s
    assert out.steer_angle == pytest.approx(cap)
    assert v**2 * math.tan(out.steer_angle) / p.wheelbase == pytest.approx(p.max_lateral_accel)
    assert env.counters["speed_limited_steer"] > 0
    slow = engaged(0.0, 2.0, params=p)  # at 2 m/s neither cap binds: the actuator's rate and lock
    for _ in range(200):
        out = slow.step(req(0.55, 2.0))
    assert out.steer_angle == pytest.approx(p.max_steer)
    assert slow.counters["speed_limited_steer"] == 0


def test_an_angle_beyond_the_cap_is_brought_back_at_the_rate_limit_not_jumped() -> None:
    p = PASSENGER_CAR
    env = engaged(0.3, 15.0, params=p)  # picked up turning hard at 15 m/s
    out = env.step(req(0.3, 15.0))
    rate = min(p.max_steer_rate, p.max_lateral_jerk * p.wheelbase / 15.0**2)  # type: ignore[operator]
    assert out.steer_angle == pytest.approx(0.3 - rate * DT)


@pytest.mark.parametrize(
    ("steer", "speed"),
    [
        (math.nan, 1.0),
        (0.1, math.nan),
        (math.inf, 1.0),
        (0.1, -math.inf),
        (10**400, 1.0),
        (cast(float, "0.1"), 1.0),
    ],
)
def test_engaged_non_finite_request_is_rejected_and_degrades(steer: float, speed: float) -> None:
    env = engaged(0.1, 1.0)
    before = snapshot(env)
    out = env.step(req(steer, speed))
    assert out.state is S.DEGRADED and state_of(env) is S.DEGRADED
    assert out.enable is True
    assert out.steer_angle == 0.1  # held, the bad value never leaves
    assert out.speed == pytest.approx(1.0 - MODEL_CAR.stop_decel * DT)  # the stop starts this tick
    assert out.reason.startswith("non-finite request")
    assert delta(env, before) == {"rejected_nonfinite": 1, "degrades": 1, "ticks": 1}


# --- elapsed time: event-triggered sends between cyclic ticks ------------------------------


def test_an_early_tick_moves_only_as_far_as_its_elapsed_time() -> None:
    env = engaged()
    p = MODEL_CAR
    out = env.step(req(0.4, 3.0), elapsed=0.3 * DT)  # 3 ms after the last output
    assert out.steer_angle == pytest.approx(p.max_steer_rate * 0.3 * DT)
    assert out.speed == pytest.approx(p.max_accel * 0.3 * DT)
    full = env.step(req(0.4, 3.0))  # a cyclic tick: a full period's step from there
    assert full.steer_angle == pytest.approx(p.max_steer_rate * 1.3 * DT)


@pytest.mark.parametrize("elapsed", [5 * DT, 1e9])
def test_a_late_tick_never_catches_up(elapsed: float) -> None:
    env = engaged()
    out = env.step(req(0.4, 3.0), elapsed=elapsed)
    assert out.steer_angle == pytest.approx(MODEL_CAR.max_steer_rate * DT)


@pytest.mark.parametrize("elapsed", [0.0, -DT, math.nan, math.inf, -math.inf])
def test_no_or_bad_elapsed_time_changes_nothing(elapsed: float) -> None:
    env = engaged(0.1, 1.0)
    out = env.step(req(0.4, 3.0), elapsed=elapsed)
    assert (out.steer_angle, out.speed, out.state) == (0.1, 1.0, S.ENGAGED)
    env.degrade("test")
    assert env.step(None, elapsed=elapsed).speed == 1.0  # the stop ramp waits for time to pass too
    assert env.step(None, elapsed=DT).speed == pytest.approx(1.0 - MODEL_CAR.stop_decel * DT)
