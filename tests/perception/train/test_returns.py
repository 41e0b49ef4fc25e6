"""n-step returns on toy chains whose values are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from perception.train.returns import n_step_targets


def _chain_values(length: int, gamma: float, reward: float) -> np.ndarray:
    """A chain s_0 -> ... -> s_{L-1} -> end with one reward on the last step: V(s_t) = gamma^(L-1-t) r."""
    return reward * gamma ** np.arange(length - 1, -1, -1, dtype=float)


@pytest.mark.parametrize("n", [1, 3, 10, 50])
def test_the_true_values_are_a_fixed_point(n: int) -> None:
    gamma, length = 0.98, 20
    v = _chain_values(length, gamma, -10.0)  # a collision at the end of the chain
    rewards = np.zeros(length)
    rewards[-1] = -10.0
    dones = np.zeros(length)
    dones[-1] = 1.0
    next_values = np.append(v[1:], 0.0)
    np.testing.assert_allclose(n_step_targets(rewards, dones, next_values, gamma, n), v, atol=1e-12)


def test_the_end_reaches_back_n_steps_in_one_update() -> None:
    # every value starts at 0: a one-step target sees the collision only on the last step, an
    # n-step one n steps back, discounted
    gamma, length, n = 0.98, 30, 10
    rewards = np.zeros(length)
    rewards[-1] = -1.0
    dones = np.zeros(length)
    dones[-1] = 1.0
    zero = np.zeros(length)
    one = n_step_targets(rewards, dones, zero, gamma, 1)
    assert np.count_nonzero(one) == 1 and one[-1] == -1.0
    g = n_step_targets(rewards, dones, zero, gamma, n)
    hit = np.nonzero(g)[0]
    assert hit[0] == length - n
    np.testing.assert_allclose(g[hit], -(gamma ** np.arange(n - 1, -1, -1)), atol=1e-12)


def test_iterated_n_step_evaluation_converges_to_the_chain_values() -> None:
    # tabular evaluation of a chain with a progress reward per step and a bonus at the goal
    gamma, length, n = 0.99, 25, 5
    rewards = np.full(length, 0.1)
    rewards[-1] += 5.0
    dones = np.zeros(length)
    dones[-1] = 1.0
    want = np.array([sum(gamma**k * rewards[t + k] for k in range(length - t)) for t in range(length)])
    v = np.zeros(length)
    for _ in range(length // n + 2):
        v = n_step_targets(rewards, dones, np.append(v[1:], 0.0), gamma, n)
    np.testing.assert_allclose(v, want, atol=1e-9)


def test_a_truncated_record_bootstraps_its_last_step() -> None:
    g = n_step_targets([1.0, 1.0], [0.0, 0.0], [0.0, 7.0], 0.5, 4)
    assert g[1] == pytest.approx(1.0 + 0.5 * 7.0)
    assert g[0] == pytest.approx(1.0 + 0.5 * 1.0 + 0.25 * 7.0)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="one length"):
        n_step_targets([0.0], [0.0, 1.0], [0.0], 0.9, 1)
    with pytest.raises(ValueError, match="n must"):
        n_step_targets([0.0], [1.0], [0.0], 0.9, 0)
    with pytest.raises(ValueError, match="gamma"):
        n_step_targets([0.0], [1.0], [0.0], 1.5, 1)
    with pytest.raises(ValueError, match="terminal"):
        n_step_targets([0.0, 0.0], [1.0, 0.0], [0.0, 0.0], 0.9, 1)
