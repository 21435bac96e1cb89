"""Rewards eqs. (1)-(5) on hand-computed cases."""

import numpy as np
import pytest

from rl import rewards


def test_tracking_penalty_eq2():
    # (1-0)^2 + (2-0)^2 + (3-1)^2 = 1 + 4 + 4
    assert rewards.tracking_penalty([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]) == pytest.approx(9.0)


def test_comfort_penalty_eq3():
    # second differences of 0, 1, 4, 9: (4 + 0 - 2) = 2 and (9 + 1 - 8) = 2
    assert rewards.comfort_penalty([0.0, 1.0, 4.0, 9.0]) == pytest.approx(4.0)
    # a straight line is perfectly comfortable
    assert rewards.comfort_penalty([0.0, 1.0, 2.0, 3.0, 4.0]) == pytest.approx(0.0)


@pytest.mark.parametrize("actions, expected", [
    ([0, 1, 2], 1.0),                      # E=1, mean 1: ((0-1)^2 + (1-1)^2) / 1
    ([2, 0, -2, 0, 2], 8.64 / 3.0),        # E=1, mean 0.4: (1.6^2 + 0.4^2 + 2.4^2 + 0.4^2) / 3
    ([1, -1, 2, 2], 0.0),                  # last action unchanged: E = 0
    ([1, 1, 1, 1], 0.0),
])
def test_effort_reward_eq4(actions, expected):
    assert rewards.effort_reward(np.array(actions, dtype=float)) == pytest.approx(expected)


def test_effort_reward_batched_and_window_check():
    a = np.array([[0, 1, 2], [1, 1, 1]], dtype=float)
    np.testing.assert_allclose(rewards.effort_reward(a), [1.0, 0.0])
    with pytest.raises(ValueError, match="at least 3"):
        rewards.effort_reward([1.0, 2.0])


def test_machine_reward_eq1():
    # sigma (1 + 4) + beta omega = 2 * 5 + 0.5 * 4
    assert rewards.machine_reward([1.0, 2.0], [0.0, 0.0], 4.0, sigma=2.0, beta=0.5) == pytest.approx(12.0)


def test_combined_reward_eq5_signs():
    # -mu r_m - kappa r_c + rho r_e with the paper's setting 1 weights (1, 1, 5)
    assert rewards.combined_reward(10.0, 2.0, 1.5, 1.0, 1.0, 5.0) == pytest.approx(-10 - 2 + 7.5)
    # speed term is a penalty on |omega|
    assert rewards.combined_reward(0.0, 0.0, 0.0, 1, 1, 1, speed_deg_s=-3.0, beta=2.0) == pytest.approx(-6.0)
