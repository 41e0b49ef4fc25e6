"""AgreeingRun: completes only on `needed` rejected items in a row that agree with each other."""

from __future__ import annotations

import pytest

from bridge.wire.agreeing_run import AgreeingRun


def test_a_run_completes_on_agreeing_items_and_restarts_on_one_that_disagrees() -> None:
    run: AgreeingRun[int] = AgreeingRun(3, lambda a, b: b == a + 1)
    assert not run.add(1) and not run.add(2)
    assert not run.add(7)  # disagrees: a new run from 7
    assert len(run) == 1
    assert not run.add(8) and run.add(9)
    assert run.completed == 1
    run.clear()
    assert len(run) == 0
    with pytest.raises(ValueError):
        AgreeingRun(0, lambda a, b: True)
