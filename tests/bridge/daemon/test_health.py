"""Input health (alive, freq_ok) and latched faults, with time passed in: no sleeping."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

import pytest

from bridge.daemon.health import (
    CAN_LOST,
    ECU_FAULT,
    MPC_FAILING,
    HealthMonitor,
    InputMonitor,
    SubscriberCounts,
)
from bridge.wire.messages import InputHealth, Status


def feed(monitor: InputMonitor, hz: float, start: float, duration: float) -> float:
    """Messages at `hz` from `start` for `duration` s; the time of the last one."""
    n = round(duration * hz)
    for i in range(n):
        monitor.on_message(start + i / hz)
    return start + (n - 1) / hz


def test_never_received_is_neither_alive_nor_ok() -> None:
    state = InputMonitor("odometry", 100.0).check(5.0)
    assert not state.alive and not state.freq_ok
    assert state.age_s is None and state.rate_hz == 0.0 and state.received == 0
    assert state.problems() == ["odometry: no valid message yet"]


def test_steady_stream_is_alive_with_its_rate() -> None:
    monitor = InputMonitor("odometry", 100.0)
    last = feed(monitor, 100.0, 10.0, 3.0)
    state = monitor.check(last + 0.005)
    assert state.alive and state.freq_ok and state.healthy
    assert state.rate_hz == pytest.approx(100.0, rel=0.02)
    assert state.age_s == pytest.approx(0.005)
    assert state.received == 300
    assert state.problems() == []


def test_stale_after_stale_periods() -> None:
    monitor = InputMonitor("odometry", 100.0, stale_periods=10)  # 0.1 s
    last = feed(monitor, 100.0, 0.0, 2.0)
    assert monitor.check(last + 0.099).alive
    state = monitor.check(last + 0.101)
    assert not state.alive and not state.freq_ok
    assert state.problems() == ["odometry: stale (0.101 s since the last valid, limit 0.100 s)"]
    monitor.on_message(last + 0.2)  # fresh again
    assert monitor.check(last + 0.2).alive


def test_camera_is_stale_after_a_few_frames() -> None:
    camera = InputMonitor("camera", 20.0, stale_periods=4)  # 0.2 s
    last = feed(camera, 20.0, 0.0, 2.0)
    assert camera.check(last + 0.15).alive
    assert not camera.check(last + 0.25).alive


def test_slow_stream_is_alive_but_not_freq_ok() -> None:
    monitor = InputMonitor("camera", 20.0, stale_periods=10, min_rate_fraction=0.8)  # stale after 0.5 s
    last = feed(monitor, 20.0, 0.0, 2.0)
    last = feed(monitor, 10.0, last + 0.1, 2.0)  # half the rate: still fresh enough, too slow
    state = monitor.check(last + 0.01)
    assert state.alive and not state.freq_ok
    assert state.rate_hz == pytest.approx(10.0, rel=0.15)
    assert state.problems() == [f"camera: rate {state.rate_hz:.1f} Hz, expected 20 Hz"]
    last = feed(monitor, 20.0, last + 0.05, 2.0)  # recovers once the window holds the fast stamps only
    assert monitor.check(last + 0.01).freq_ok


def test_rate_just_above_the_threshold_is_ok() -> None:
    monitor = InputMonitor("odometry", 100.0, min_rate_fraction=0.8)
    last = feed(monitor, 85.0, 0.0, 3.0)
    state = monitor.check(last + 0.001)
    assert state.freq_ok and state.rate_hz == pytest.approx(85.0, rel=0.03)


def test_rate_decays_when_the_stream_stops() -> None:
    monitor = InputMonitor("odometry", 100.0, window_s=1.0)
    last = feed(monitor, 100.0, 0.0, 2.0)
    assert monitor.rate_hz(last + 0.5) == pytest.approx(50.0, abs=2.0)
    assert monitor.rate_hz(last + 1.5) == 0.0


def test_warm_up_needs_a_few_messages_then_measures_intervals() -> None:
    monitor = InputMonitor("camera", 20.0)
    monitor.on_message(0.0)
    state = monitor.check(0.01)
    assert state.alive and not state.freq_ok and state.warming_up
    assert state.problems() == ["camera: rate not measured yet (1 message(s))"]
    monitor.on_message(0.05)
    monitor.on_message(0.10)
    state = monitor.check(0.11)
    assert state.freq_ok and not state.warming_up
    assert state.rate_hz == pytest.approx(20.0)


def test_memory_is_bounded_and_a_flood_is_still_measured() -> None:
    monitor = InputMonitor("odometry", 100.0, window_s=1.0)
    last = feed(monitor, 2000.0, 0.0, 3.0)  # 20x the expected rate
    assert len(monitor._stamps) <= 400  # MAX_RATE_FACTOR x 100 Hz x 1 s
    assert monitor.rate_hz(last) == pytest.approx(2000.0, rel=0.01)


def test_invalid_messages_are_counted_by_reason_and_do_not_refresh() -> None:
    monitor = InputMonitor("camera", 20.0, stale_periods=4)
    monitor.on_message(0.0)
    for t in (0.1, 0.2, 0.3):
        monitor.on_message(t, valid=False)
    monitor.on_invalid("bad_magic")
    monitor.on_invalid("truncated", 2)
    monitor.on_dropped(3)
    state = monitor.check(0.3)
    assert not state.alive  # 0.3 s after the only valid frame
    assert state.received == 1
    assert state.invalid == 6
    assert state.invalid_by_reason == {"invalid": 3, "bad_magic": 1, "truncated": 2}
    assert state.dropped == 3


def test_backwards_stamp_is_taken_as_the_newest() -> None:
    monitor = InputMonitor("odometry", 100.0)
    monitor.on_message(1.0)
    monitor.on_message(0.5)  # a caller's clock going back must not break the window
    assert monitor.newest_stamp == 1.0
    assert monitor.check(1.01).age_s == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"expected_hz": 0.0}, "expected_hz"),
        ({"expected_hz": math.nan}, "expected_hz"),
        ({"expected_hz": 10.0, "stale_periods": 0.0}, "stale_periods"),
        ({"expected_hz": 10.0, "min_rate_fraction": 1.5}, "min_rate_fraction"),
        ({"expected_hz": 10.0, "window_s": -1.0}, "window_s"),
        ({"expected_hz": None, "stale_after_s": math.inf}, "stale_after_s"),
    ],
)
def test_bad_settings_are_clear_errors(kwargs: dict[str, float | None], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        InputMonitor("x", **kwargs)  # type: ignore[arg-type]


def test_bad_input_is_an_error_not_a_crash_later() -> None:
    monitor = InputMonitor("odometry", 100.0)
    with pytest.raises(ValueError, match="finite"):
        monitor.on_message(math.nan)
    with pytest.raises(ValueError, match="negative"):
        monitor.on_dropped(-1)
    assert monitor.check(0.0).received == 0


def test_on_change_input_never_goes_stale_unless_told() -> None:
    route = InputMonitor("route", None)
    assert not route.check(0.0).alive
    route.on_message(1.0)
    assert route.check(1000.0).alive and route.check(1000.0).freq_ok
    timed = InputMonitor("route", None, stale_after_s=5.0)
    timed.on_message(1.0)
    assert timed.check(5.9).alive
    assert not timed.check(6.1).alive


def make_health() -> HealthMonitor:
    return HealthMonitor(
        [
            InputMonitor("camera", 20.0, stale_periods=5),
            InputMonitor("odometry", 100.0),
            InputMonitor("route", None, stale_after_s=5.0),
        ]
    )


def feed_all(health: HealthMonitor, start: float, duration: float) -> float:
    feed(health["camera"], 20.0, start, duration)
    feed(health["route"], 1.0, start, duration)
    return feed(health["odometry"], 100.0, start, duration)


def test_healthy_when_every_input_is_fresh_and_no_fault() -> None:
    health = make_health()
    assert health.degraded_reasons(0.0) == [
        "camera: no valid message yet",
        "odometry: no valid message yet",
        "route: no valid message yet",
    ]
    last = feed_all(health, 0.0, 2.0)
    assert health.degraded_reasons(last) == []
    assert health.healthy(last)


def test_a_stale_input_degrades() -> None:
    health = make_health()
    last = feed_all(health, 0.0, 2.0)
    feed(health["odometry"], 100.0, last + 0.01, 0.5)  # the camera stops, odometry goes on
    reasons = health.degraded_reasons(last + 0.5)
    assert len(reasons) == 1 and reasons[0].startswith("camera: stale (")


def test_faults_latch_until_cleared() -> None:
    health = make_health()
    last = feed_all(health, 0.0, 2.0)
    health.raise_fault(MPC_FAILING, last, "5 solves failed in a row")
    health.raise_fault(ECU_FAULT, last, "EPS SafeState (WrongCrc)")
    health.raise_fault(MPC_FAILING, last, "6 solves failed in a row")
    later = feed_all(health, last + 0.01, 1.0)  # inputs stay fresh: the faults stay latched
    assert health.degraded_reasons(later) == [
        "mpc_failing: 6 solves failed in a row (x2)",
        "ecu_fault: EPS SafeState (WrongCrc)",
    ]
    assert set(health.faults) == {MPC_FAILING, ECU_FAULT}
    assert health.clear_fault(MPC_FAILING)
    assert not health.clear_fault(CAN_LOST)
    assert health.degraded_reasons(later) == ["ecu_fault: EPS SafeState (WrongCrc)"]
    health.clear_faults()
    assert health.healthy(later)
    assert health.fault_counts == {MPC_FAILING: 2, ECU_FAULT: 1}  # the history stays


def test_clear_resolved_keeps_only_the_faults_whose_cause_is_present() -> None:
    health = make_health()
    last = feed_all(health, 0.0, 2.0)
    for name in (MPC_FAILING, ECU_FAULT, CAN_LOST):
        health.raise_fault(name, last, "seen")
    bus_up = False
    remaining = health.clear_resolved(
        {CAN_LOST: lambda: None if bus_up else "CAN bus not connected", ECU_FAULT: lambda: None}
    )
    # ECU_FAULT's cause is gone, MPC_FAILING has no cause to check: both cleared
    assert remaining == {CAN_LOST: "CAN bus not connected"}
    assert set(health.faults) == {CAN_LOST}
    assert health.degraded_reasons(last) == ["can_lost: still present: CAN bus not connected"]
    bus_up = True
    assert health.clear_resolved({CAN_LOST: lambda: None if bus_up else "down"}) == {}
    assert health.healthy(last)


def test_duplicate_inputs_and_unnamed_faults_are_refused() -> None:
    health = make_health()
    with pytest.raises(ValueError, match="already"):
        health.add(InputMonitor("camera", 30.0))
    with pytest.raises(ValueError, match="name"):
        health.raise_fault("", 0.0)


def test_status_inputs_and_counters_build_a_valid_status() -> None:
    health = make_health()
    last = feed_all(health, 0.0, 2.0)
    health["camera"].on_invalid("bad_magic", 2)
    health["camera"].on_dropped(4)
    health.raise_fault(CAN_LOST, last, "bus went away")
    now = last + 0.3  # camera (0.25 s) and odometry (0.1 s) stale, route (5 s) fresh
    inputs = health.to_status_inputs(now)
    assert set(inputs) == {"camera", "odometry", "route"}
    camera = inputs["camera"]
    assert isinstance(camera, InputHealth)
    assert not camera.alive and camera.rejected == 2 and camera.dropped == 4
    assert camera.age_s == pytest.approx(now - 1.95)  # the last frame of 2 s at 20 Hz
    assert inputs["route"].alive
    counters = health.status_counters()
    assert counters["camera.invalid.bad_magic"] == 2
    assert counters["odometry.received"] == 200
    assert counters["fault.can_lost"] == 1 and counters["fault.can_lost.latched"] == 1
    status = Status(stamp=1.0e9, seq=0, state="degraded", inputs=inputs, counters=counters)
    assert status.inputs["camera"].rate_hz == pytest.approx(14.0)  # frames 1.30..1.95 s in the 1 s window
    never = HealthMonitor([InputMonitor("camera", 20.0)]).to_status_inputs(0.0)["camera"]
    assert never.age_s is None and not never.alive


@dataclass
class Counts:
    """Cumulative counters as a subscriber keeps them."""

    received: int = 0
    last_receive_time: float | None = None
    rejected: dict[str, int] = field(default_factory=dict)
    dropped: int = 0


def test_sync_takes_the_deltas_of_cumulative_counters() -> None:
    monitor = InputMonitor("odometry", 100.0)
    counts = Counts()
    t = 0.0
    for _ in range(200):  # 2 s at 100 Hz, synced at 50 Hz: two messages per sync
        t += 0.02
        counts.received += 2
        counts.last_receive_time = t
        monitor.sync(counts)
    counts.rejected = {"bad_magic": 3}
    counts.dropped = 5
    monitor.sync(counts)
    monitor.sync(counts)  # nothing new
    state = monitor.check(t + 0.001)
    assert state.received == 400 and state.freq_ok
    assert state.rate_hz == pytest.approx(100.0, rel=0.03)
    assert state.invalid_by_reason == {"bad_magic": 3} and state.dropped == 5
    monitor.sync(Counts(received=1, last_receive_time=t + 0.5))  # a new subscriber starts from 0
    assert monitor.check(t + 0.5).received == 401


async def test_sync_from_a_real_subscriber() -> None:
    from bridge.wire.messages import Odometry, key_expr
    from bridge.zenoh.pubsub import LatestSubscriber, Publisher
    from bridge.zenoh.session import ZenohSettings, open_session

    monitor = InputMonitor("odometry", 100.0)
    with open_session(ZenohSettings()) as session, Publisher(session, "health", Odometry) as pub:
        async with LatestSubscriber(session, "health", Odometry) as sub:
            counts: SubscriberCounts = sub  # the subscriber has what `sync` needs (checked by mypy)
            for seq in range(20):
                pub.publish(Odometry(stamp=1.0 + seq, seq=seq, x=0.0, y=0.0, heading=0.0, speed=0.0, yaw_rate=0.0))
                await asyncio.sleep(0.005)  # let the loop take it (at most 8 payloads wait for it)
            session.put(key_expr("health", Odometry), b"garbage")
            async with asyncio.timeout(5.0):
                while sub.received + sub.overflowed < 20 or not sub.rejected:
                    await asyncio.sleep(0.01)
            monitor.sync(counts)
            received, last = sub.received, sub.last_receive_time
    assert last is not None
    state = monitor.check(last + 0.01)
    assert state.received == received > 0 and state.alive and state.age_s == pytest.approx(0.01)
    assert state.invalid_by_reason == {"bad_magic": 1}
