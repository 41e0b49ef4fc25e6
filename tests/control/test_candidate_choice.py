"""The candidate choice: the best score, kept with hysteresis, a side change only for a clear gain."""

from __future__ import annotations

import math

import pytest

from control.policies.candidate_choice import CandidateChooser, ChoiceSettings

OFFSETS = [-2.0, -1.0, 0.0, 1.0, 2.0]


def test_the_first_choice_is_the_best_score() -> None:
    chooser = CandidateChooser(OFFSETS)
    assert chooser.choose([0.1, 0.2, 0.9, 0.3, 0.0]) == 2


def test_near_ties_do_not_flip_sides() -> None:
    chooser = CandidateChooser(OFFSETS, ChoiceSettings(switch_margin=0.05, side_margin=0.3))
    assert chooser.choose([0.50, 0.0, -1.0, 0.0, 0.49]) == 0  # round on the right
    assert chooser.choose([0.48, 0.0, -1.0, 0.0, 0.52]) == 0  # the left edges ahead: kept
    assert chooser.choose([0.40, 0.0, -1.0, 0.0, 0.65]) == 0  # 0.25 better: still under the side margin
    assert chooser.choose([0.30, 0.0, -1.0, 0.0, 0.65]) == 4  # 0.35 better: switch


def test_same_side_switches_need_only_the_small_margin() -> None:
    chooser = CandidateChooser(OFFSETS, ChoiceSettings(switch_margin=0.05, side_margin=0.3))
    assert chooser.choose([0.5, 0.48, -1.0, 0.0, 0.0]) == 0
    assert chooser.choose([0.5, 0.53, -1.0, 0.0, 0.0]) == 0  # within the margin
    assert chooser.choose([0.5, 0.56, -1.0, 0.0, 0.0]) == 1


def test_a_kept_candidate_that_now_hits_is_dropped_at_once() -> None:
    chooser = CandidateChooser(OFFSETS, ChoiceSettings(switch_margin=0.05, side_margin=0.3))
    assert chooser.choose([0.5, 0.0, 0.0, 0.0, 0.45]) == 0
    assert chooser.choose([-1.6, -0.9, -0.9, -0.9, -0.4]) == 4  # a hit's cost below the best: the best
    assert chooser.choose([math.nan, 0.0, 0.1, 0.0, -0.4]) == 2  # a non-finite score drops it too


def test_bad_scores_are_refused() -> None:
    chooser = CandidateChooser(OFFSETS)
    with pytest.raises(ValueError, match="5 candidates"):
        chooser.choose([0.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        chooser.choose([math.nan] * 5)
    chooser.choose([0.0, 0.0, 1.0, 0.0, 0.0])
    chooser.reset()
    assert chooser.kept is None
