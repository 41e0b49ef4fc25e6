"""`Sustained`: a condition counts once it has held for its window."""

from __future__ import annotations

import pytest

from bridge.runtime.sustained import Sustained


def test_it_counts_after_the_window_and_restarts_when_the_condition_breaks() -> None:
    s = Sustained(1.0)
    assert s.update(0.0, True) is None
    assert s.update(0.99, True) is None
    assert s.update(1.0, True) == pytest.approx(1.0)
    assert s.update(1.5, False) is None and s.since is None
    assert s.update(2.0, True) is None  # held again from 2.0
    assert s.update(3.0, True) == pytest.approx(1.0)
    s.reset()
    assert s.update(3.1, True) is None
    with pytest.raises(ValueError):
        Sustained(-1.0)
