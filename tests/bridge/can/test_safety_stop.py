"""The safety envelope's DEGRADED and SAFE_STOP states (the minimum-risk stop) and disengaging."""

from __future__ import annotations

import math

import pytest

from bridge.can.safety import EngagementState, EnvelopeOutput
from tests.bridge.can.envelopes import DT, TOL, S, delta, engaged, make, req, snapshot, state_of
from vehicle.params import MODEL_CAR

# --- DEGRADED and SAFE_STOP ---------------------------------------------------------------


def test_degrade_ramps_speed_down_with_steering_held_then_safe_stop() -> None:
    env = engaged(-0.2, 1.0)
    before = snapshot(env)
    env.degrade("stale odometry")
    assert state_of(env) is S.DEGRADED
    step = MODEL_CAR.stop_decel * DT
    expected_ticks = math.ceil(1.0 / step - 1e-9)  # 50 ticks at 2 m/s^2 from 1 m/s
    previous = 1.0
    outputs = [env.step(req(0.4, 3.0)) for _ in range(expected_ticks)]
    for out in outputs[:-1]:
        assert (out.enable, out.state, out.steer_angle, out.reason) == (
            True,
            S.DEGRADED,
            -0.2,
            "stale odometry",
        )
        assert out.speed == pytest.approx(previous - step)
        previous = out.speed
    last = outputs[-1]
    assert (last.state, last.speed, last.steer_angle) == (S.SAFE_STOP, 0.0, -0.2)
    assert last.reason == "standstill (stale odometry)"
    assert state_of(env) is S.SAFE_STOP
    assert delta(env, before) == {
        "degrades": 1,
        "safe_stops": 1,
        "ignored_requests": expected_ticks,
        "ticks": expected_ticks,
    }


def test_degrade_at_standstill_reaches_safe_stop_on_the_next_tick() -> None:
    env = engaged(0.05, 0.0)
    env.degrade("camera stale")
    out = env.step(None)
    assert (out.state, out.speed, out.steer_angle, out.enable) == (S.SAFE_STOP, 0.0, 0.05, True)


def test_degrade_without_a_reason_gets_one() -> None:
    env = engaged(0.0, 1.0)
    env.degrade("")
    assert env.step(None).reason == "degrade requested"


def test_safe_stop_holds_until_engage_or_disengage() -> None:
    env = engaged(0.3, 0.0)
    env.degrade("x")
    env.step(None)
    before = snapshot(env)
    for r in (None, req(0.0, 3.0), req(math.nan, math.nan)):
        out = env.step(r)
        assert (out.state, out.speed, out.steer_angle, out.enable) == (S.SAFE_STOP, 0.0, 0.3, True)
    env.degrade("again")
    assert state_of(env) is S.SAFE_STOP
    assert delta(env, before) == {"ignored_requests": 2, "degrade_ignored": 1, "ticks": 3}


def test_engage_recovers_from_safe_stop() -> None:
    env = engaged(0.1, 0.5)
    env.degrade("x")
    for _ in range(100):
        env.step(None)
    assert state_of(env) is S.SAFE_STOP
    assert env.engage(0.2, 0.3) is True
    out = env.step(req(0.0, 0.0))
    assert (out.state, out.steer_angle, out.speed, out.reason) == (S.ENGAGED, 0.2, 0.3, "engaged")
    assert env.counters["engages"] == 2


def test_engage_during_the_minimum_risk_stop_is_refused_and_the_stop_goes_on() -> None:
    env = engaged(0.1, 0.5)
    env.degrade("x")
    speed = env.step(None).speed
    before = snapshot(env)
    assert env.engage(0.2, 0.3) is False
    out = env.step(req(0.0, 3.0))
    assert (out.state, out.steer_angle, out.reason, env.reason) == (S.DEGRADED, 0.1, "x", "x")
    assert out.speed == pytest.approx(speed - MODEL_CAR.stop_decel * DT)
    assert delta(env, before) == {"engage_refused": 1, "ignored_requests": 1, "ticks": 1}


@pytest.mark.parametrize("state", [S.DISENGAGED, S.DEGRADED, S.SAFE_STOP])
def test_degrade_outside_engaged_is_only_counted(state: EngagementState) -> None:
    env = engaged(0.0, 1.0)
    if state is S.DISENGAGED:
        env.disengage("off")
    else:
        env.degrade("first")
        if state is S.SAFE_STOP:
            for _ in range(100):
                env.step(None)
    assert state_of(env) is state
    reason = env.step(None).reason
    before = snapshot(env)
    env.degrade("second")
    assert state_of(env) is state
    assert env.step(None).reason == reason
    assert delta(env, before) == {"degrade_ignored": 1, "ticks": 1}


# --- disengage and DISENGAGED -------------------------------------------------------------


@pytest.mark.parametrize(("state", "force"), [(S.ENGAGED, False), (S.DEGRADED, True), (S.SAFE_STOP, False)])
def test_disengage_from_any_engaged_state(state: EngagementState, force: bool) -> None:
    """From ENGAGED and SAFE_STOP; from the minimum-risk stop only forced (the shutdown)."""
    env = engaged(0.25, 0.1)
    if state is not S.ENGAGED:
        env.degrade("x")
        env.step(None)
        if state is S.SAFE_STOP:
            for _ in range(10):
                env.step(None)
    assert state_of(env) is state
    last = env.step(None)
    before = snapshot(env)
    assert env.disengage("driver override", force=force) is True
    assert state_of(env) is S.DISENGAGED
    out = env.step(req(0.0, 3.0))
    assert (out.enable, out.state, out.reason, out.steer_angle) == (
        False,
        S.DISENGAGED,
        "driver override",
        0.25,
    )
    assert out.speed == pytest.approx(max(0.0, last.speed - MODEL_CAR.max_decel * DT))
    assert delta(env, before) == {"disengages": 1, "ignored_requests": 1, "ticks": 1}


def test_disengage_during_the_minimum_risk_stop_is_refused_and_the_stop_reaches_standstill() -> None:
    """Enable=0 mid-stop would leave the ECUs holding their speed: the stop runs on to SAFE_STOP."""
    env = engaged(0.25, 1.0)
    env.degrade("camera stale")
    before = snapshot(env)
    outputs = []
    for _ in range(200):
        assert env.disengage("operator") is False
        outputs.append(env.step(None))
        if outputs[-1].state is S.SAFE_STOP:
            break
    assert all(o.enable and o.steer_angle == 0.25 for o in outputs)
    assert all(o.state is S.DEGRADED for o in outputs[:-1])
    assert (outputs[-1].state, outputs[-1].speed) == (S.SAFE_STOP, 0.0)
    assert len(outputs) == math.ceil(1.0 / (MODEL_CAR.stop_decel * DT) - 1e-9)
    assert delta(env, before)["disengage_refused"] == len(outputs)
    assert env.disengage("operator") is True  # at standstill it is allowed
    assert state_of(env) is S.DISENGAGED


def test_disengaged_output_ramps_to_zero_within_the_rate_limit() -> None:
    env = engaged(-0.1, 2.0)
    env.disengage()
    speeds = []
    for _ in range(60):
        out = env.step(None)
        assert (out.enable, out.steer_angle, out.reason) == (False, -0.1, "disengage requested")
        speeds.append(out.speed)
    step = MODEL_CAR.max_decel * DT
    assert speeds[0] == pytest.approx(2.0 - step)
    assert all(0.0 <= b <= a and a - b <= step + TOL for a, b in zip([2.0, *speeds], speeds, strict=False))
    assert speeds[-1] == 0.0


def test_disengage_when_disengaged_is_a_no_op() -> None:
    env = engaged(0.0, 0.0)
    env.disengage("first")
    before = snapshot(env)
    env.disengage("second")
    assert env.step(None).reason == "first"
    assert delta(env, before) == {"ticks": 1}


def test_disengaged_ignores_requests() -> None:
    env = make()
    before = snapshot(env)
    out = env.step(req(0.3, 2.0))
    assert out == EnvelopeOutput(False, 0.0, 0.0, S.DISENGAGED, "")
    out = env.step(req(math.nan, math.inf))
    assert out == EnvelopeOutput(False, 0.0, 0.0, S.DISENGAGED, "")
    assert delta(env, before) == {"ignored_requests": 2, "ticks": 2}


def test_the_stop_steers_to_its_target_at_the_rate_limit_and_holds_without_one() -> None:
    env = engaged(0.3, 1.0)  # turning left into a bend
    env.degrade("stale camera")
    held = env.step(None)
    assert held.steer_angle == 0.3  # no target yet: held
    env.steer_stop(0.0)  # the route runs straight on
    step = MODEL_CAR.max_steer_rate * DT
    out = env.step(None)
    assert out.steer_angle == pytest.approx(0.3 - step)
    for _ in range(20):  # 0.3 rad at 0.04 rad a tick: there in 8; the stop from 1 m/s takes 50
        out = env.step(req(-0.4, 3.0))  # requests are still ignored
    assert out.state is S.DEGRADED and out.steer_angle == 0.0
    assert env.counters["stop_steered"] == 8
    env2 = engaged(0.3, 1.0)
    env2.degrade("x")
    env2.steer_stop(math.nan)  # a non-finite target: held
    assert env2.step(None).steer_angle == 0.3
    env2.steer_stop(5.0)  # beyond the lock: towards the clamped target
    assert env2.step(None).steer_angle == pytest.approx(min(MODEL_CAR.max_steer, 0.3 + step))


def test_every_stop_starts_holding_whatever_an_earlier_stop_steered_to() -> None:
    env = engaged(0.2, 0.5)
    env.degrade("first")
    env.steer_stop(-0.4)
    while env.step(None).state is S.DEGRADED:
        pass
    assert env.engage(env.step(None).steer_angle, 0.5)
    env.step(None)  # the engage edge
    env.step(req(0.1, 0.5))
    env.degrade("second")
    before = env.step(None).steer_angle
    assert env.step(None).steer_angle == before  # the old target is gone


def test_a_stop_right_after_an_engage_holds_the_measured_angle() -> None:
    env = make()
    assert env.engage(0.25, 1.0)
    env.degrade("at once")
    env.steer_stop(0.0)
    assert env.step(None).steer_angle == 0.25  # the engage edge: the measured state itself
