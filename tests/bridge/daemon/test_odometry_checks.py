"""Odometry plausibility: no reverse, no teleport (a relocalization followed after a run that
agrees), and its speed against the powertrain ECU's."""

from __future__ import annotations

from bridge.daemon.odometry_checks import MISMATCH_S, REBASE_AFTER, OdometryChecks, SpeedCrossCheck
from bridge.wire.messages import Odometry


def _odo(seq: int, stamp: float, x: float, speed: float = 10.0) -> Odometry:
    return Odometry(stamp=stamp, seq=seq, x=x, y=0.0, heading=0.0, speed=speed, yaw_rate=0.0)


def test_a_drive_at_speed_passes_and_a_reverse_speed_does_not() -> None:
    checks = OdometryChecks()
    for k in range(100):
        assert checks.check(_odo(k, 0.01 * k, 0.1 * k)) is None  # 10 m/s at 100 Hz
    assert checks.check(_odo(100, 1.0, 10.0, speed=-0.5)) is None  # noise at standstill
    assert checks.check(_odo(101, 1.01, 10.0, speed=-3.0)) == "reverse"


def test_a_teleport_is_refused_and_the_real_stream_goes_on() -> None:
    checks = OdometryChecks()
    assert checks.check(_odo(0, 0.0, 0.0)) is None
    assert checks.check(_odo(1, 0.01, 500.0)) == "teleport"  # 500 m in 10 ms
    assert checks.check(_odo(2, 0.02, 0.2)) is None  # the localization itself, where the car is
    for k in range(3, 3 + 3 * REBASE_AFTER):  # a forger interleaved with it: never followed
        forged = checks.check(_odo(k, 0.01 * k, 500.0 + 0.1 * k))
        assert forged == "teleport"
        assert checks.check(_odo(k, 0.01 * k + 0.001, 0.1 * k)) is None
    assert checks.rebased == 0


def test_a_relocalization_is_followed_after_a_run_that_agrees() -> None:
    checks = OdometryChecks()
    assert checks.check(_odo(0, 0.0, 0.0)) is None
    results = [checks.check(_odo(k, 0.01 * k, 30.0 + 0.1 * k)) for k in range(1, REBASE_AFTER + 1)]
    assert results[:-1] == ["teleport"] * (REBASE_AFTER - 1) and results[-1] is None
    assert checks.rebased == 1
    assert checks.check(_odo(REBASE_AFTER + 1, 0.01 * (REBASE_AFTER + 1), 30.0 + 0.1 * (REBASE_AFTER + 1))) is None


def test_the_speeds_disagreeing_for_a_second_is_a_fault_and_a_moment_is_not() -> None:
    check = SpeedCrossCheck()
    assert check.update(0.0, 10.0, 10.5) is None
    assert check.update(0.1, 10.0, 4.0) is None  # a moment (the powertrain lags a step)
    assert check.update(0.2, 10.0, 9.0) is None  # agreeing again: the clock restarts
    assert check.update(0.3, 10.0, 4.0) is None
    assert check.update(0.3 + MISMATCH_S - 0.01, 10.0, 4.0) is None
    detail = check.update(0.3 + MISMATCH_S, 10.0, 4.0)
    assert detail is not None and "powertrain 4.00" in detail
    assert check.update(2.0, 10.0, None) is None  # the ECU not reporting: nothing to compare
    assert check.update(2.1, 25.0, 21.0) is None  # within 20 % at speed
