"""The standstill end rules both trial modes share: STOPPED before a block, a stall elsewhere."""

from __future__ import annotations

import pytest

from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import road
from vehicle.sim.standstill import STALL_S, STILL_S, StandstillJudge, blocked_ahead
from vehicle.sim.world import EVAL_SEED_START, Box, Cause, StaticObstacle, World

P = PASSENGER_CAR
DT = 0.01  # s, the ECU tick


def _world() -> World:
    w = World(road("straight"), P, EVAL_SEED_START)
    w.static.append(StaticObstacle(Box(30.0, 2.5, 0.0, 1.0, 1.0, 1.0), 30.0, 2.5, False))  # passable
    w.static.append(StaticObstacle(Box(100.0, 0.0, 0.0, 1.0, 8.0, 1.0), 100.0, 0.0, True))  # a wall
    return w


def _stand(judge: StandstillJudge, s: float, seconds: float, speed: float = 0.0) -> tuple[Cause | None, float]:
    """(the first cause named, when) over `seconds` at `speed` and arc length s."""
    for k in range(1, round(seconds / DT) + 1):
        cause = judge.update(speed, s, DT)
        if cause is not None:
            return cause, k * DT
    return None, seconds


def test_standing_before_a_wall_is_stopped_after_still_s() -> None:
    w = _world()
    near = 100.0 - 0.5  # the wall's near face: 1 m deep along the road (8 m across it)
    assert blocked_ahead(w, near - 10.0) and not blocked_ahead(w, near - 5.0 * P.length - 0.1)
    assert not blocked_ahead(w, near + 0.1)  # past the near end: not ahead any more
    cause, t = _stand(StandstillJudge(w), near - 10.0, 20.0)
    assert cause is Cause.STOPPED_BEFORE_BLOCK and t == pytest.approx(STILL_S, abs=1.5 * DT)


def test_standing_with_nothing_blocking_is_a_stall_after_stall_s() -> None:
    cause, t = _stand(StandstillJudge(_world()), 25.0, 20.0)  # before the passable box only
    assert cause is Cause.STALL and t == pytest.approx(STALL_S, abs=1.5 * DT)


def test_moving_resets_the_clock() -> None:
    judge = StandstillJudge(_world())
    assert _stand(judge, 25.0, STALL_S - 1.0) == (None, STALL_S - 1.0)
    judge.update(0.02 * P.max_speed, 25.0, DT)  # above standing speed for one tick
    assert judge.still_s == 0.0
    cause, t = _stand(judge, 25.0, 20.0)
    assert cause is Cause.STALL and t == pytest.approx(STALL_S, abs=1.5 * DT)
    assert _stand(StandstillJudge(_world()), 25.0, 20.0, speed=0.02 * P.max_speed) == (None, 20.0)
