"""ControlLiveness: a hung control step or a silent control task, bad outputs in a row, a stale
request; with the real CommandSender (its request age) and the control thread's `Shared` mark."""

from __future__ import annotations

import time

from bridge.can.bus import CanSettings
from bridge.can.link import CanLink
from bridge.can.safety import ActuatorRequest, SafetyEnvelope
from bridge.can.sender import CommandSender
from bridge.daemon.liveness import ControlLiveness
from bridge.runtime.handoff import Shared
from vehicle.params import PASSENGER_CAR

TIMEOUT = 0.2  # s


def _liveness() -> tuple[ControlLiveness, Shared[float | None], CommandSender]:
    link = CanLink(CanSettings(interface="virtual", channel="liveness-unused"), lambda _msg: None)
    sender = CommandSender(link, SafetyEnvelope(PASSENGER_CAR, 0.01))
    busy: Shared[float | None] = Shared("busy since", None)
    return ControlLiveness(TIMEOUT, 3, busy, sender), busy, sender


def test_a_step_running_past_the_timeout_is_hung_and_an_idle_one_is_not() -> None:
    live, busy, _ = _liveness()
    now = time.monotonic()
    assert live.hung(now) is None and live.alive(now)  # idle, the task not started yet
    busy.set(now)
    assert live.hung(now + TIMEOUT - 0.01) is None
    hung = live.hung(now + TIMEOUT + 0.01)
    assert hung is not None and hung.startswith("control step running for 210 ms")
    assert not live.alive(now + TIMEOUT + 0.01)
    busy.set(None)
    assert live.alive(now + TIMEOUT + 0.01)


def test_a_control_task_that_stops_coming_round_is_hung() -> None:
    live, _, _ = _liveness()
    live.task_round()
    seen = live.task_alive_at
    assert seen is not None
    assert live.hung(seen + TIMEOUT - 0.01) is None
    assert (live.hung(seen + 1.0) or "").startswith("control task silent for 1000 ms")


def test_bad_outputs_in_a_row_reach_the_limit_and_a_good_one_resets_them() -> None:
    live, _, _ = _liveness()
    assert [live.on_step(False, "nan") for _ in range(4)] == [False, False, True, True]
    assert live.invalid() == "4 bad control output(s) in a row (limit 3): nan"
    assert live.on_step(True) is False and live.invalid() is None
    assert live.on_step(False, "nan") is False  # counting starts again


def test_the_request_age_is_the_senders() -> None:
    live, _, sender = _liveness()
    assert live.stale() == "no control request yet"
    sender.request = ActuatorRequest(0.0, 1.0)
    now = time.monotonic()
    assert live.stale(now) is None
    assert (live.stale(now + 1.0) or "").startswith("control request 10")
    sender.hold()  # a held output does not make the request younger
    assert live.stale(now + 1.0) is not None
