"""`InOrder`: the control steps' bookkeeping in the order the policy ran them."""

from __future__ import annotations

import pytest

from bridge.runtime.in_order import InOrder


def test_an_early_item_waits_for_the_one_before_it() -> None:
    order: InOrder[str] = InOrder(4)
    assert order.push(0, "a") == ["a"]
    assert order.push(2, "c") == []  # 1 not yet here
    assert order.held == 1
    assert order.push(1, "b") == ["b", "c"]
    assert order.push(3, "d") == ["d"]
    assert order.held == 0 and order.lost == 0


def test_a_number_that_never_comes_is_given_up_once_too_many_wait() -> None:
    order: InOrder[int] = InOrder(2)
    assert order.push(0, 0) == [0]
    assert order.push(2, 2) == [] and order.push(3, 3) == []  # 1 is missing
    assert order.push(4, 4) == [2, 3, 4]  # a third held: 1 is given up
    assert order.lost == 1 and order.held == 0
    assert order.push(1, 1) == []  # too late: dropped, not counted twice
    assert order.lost == 1
    assert order.push(5, 5) == [5]


def test_bad_use_is_an_error() -> None:
    with pytest.raises(ValueError, match="max_held"):
        InOrder(0)
    order: InOrder[int] = InOrder(3)
    order.push(1, 1)
    with pytest.raises(ValueError, match="pushed twice"):
        order.push(1, 1)
