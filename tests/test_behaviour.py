"""rl.rollout.Behaviour: why a policy scores what it scores, counted by hand on small cases."""

from __future__ import annotations

import numpy as np
import pytest

from rl.evaluate import behaviour_means, fixed_policy, run_episodes
from rl.rollout import BEHAVIOUR_COLUMNS, Behaviour
from rl.simulator import EnvConfig
from submodels.settings import load_setting


def feed(indicators, alive=None, response_s=0.35, dt_s=0.1):
    v = np.asarray(indicators, dtype=float)
    n = v.shape[1]
    b = Behaviour(n, np.full(n, response_s), dt_s)
    for t, row in enumerate(v):
        info = {"indicator": row, "reward_tracking": np.ones(n), "reward_comfort": np.full(n, 0.5),
                "reward_effort": (row != 0).astype(float)}
        b.add(t, info, np.ones(n, dtype=bool) if alive is None else np.asarray(alive[t]))
    return b


def test_changes_followed_and_rest_by_hand():
    # one episode: 0 -> 2 at t=1 held 4 decisions (>= 3.5: followed), -> -1 at t=5 held 1, -> 0 at t=6 held 2
    b = feed([[0], [2], [2], [2], [2], [-1], [0], [0]])
    col = b.columns(np.array([8]))
    assert set(col) == set(BEHAVIOUR_COLUMNS)
    assert col["followed_fraction"][0] == pytest.approx(1 / 3)
    assert col["rest_fraction"][0] == pytest.approx(3 / 8)
    assert col["indicator_changes_per_s"][0] == pytest.approx(3 / 0.8)
    assert (col["reward_tracking_sum"][0], col["reward_comfort_sum"][0], col["reward_effort_sum"][0]) == (8, 4, 5)


def test_a_level_held_exactly_the_response_time_counts_and_ended_episodes_stop_counting():
    # episode 0 changes at t=0 and t=4 (held 4 >= 3.5) then ends at t=6; episode 1 never changes
    alive = [[True, True]] * 6 + [[False, True]] * 2
    b = feed([[1, 0], [1, 0], [1, 0], [1, 0], [2, 0], [2, 0], [-2, 0], [-2, 0]], alive=alive)
    col = b.columns(np.array([6, 8]))
    assert col["followed_fraction"][0] == pytest.approx(1 / 2)    # the last change was held 2 of 3.5
    assert np.isnan(col["followed_fraction"][1]) and col["rest_fraction"][1] == 1.0
    assert col["reward_tracking_sum"].tolist() == [6, 8]
    assert behaviour_means(col)["followed_fraction"] == pytest.approx(0.5)   # NaN left out of the mean


def test_a_fixed_indicator_changes_once_and_is_never_at_rest():
    cfg = EnvConfig(episode_s=3.0)
    st = run_episodes(fixed_policy(4, 0), load_setting(4), env_config=cfg, episodes=2, seed=3)
    assert st.behaviour["indicator_changes_per_s"].tolist() == pytest.approx([1 / 3.0, 1 / 3.0])
    assert st.behaviour["followed_fraction"].tolist() == [1.0, 1.0]
    assert st.behaviour["rest_fraction"].tolist() == [0.0, 0.0]
    rest = run_episodes(fixed_policy(2, 0), load_setting(4), env_config=cfg, episodes=1, seed=3)
    assert rest.behaviour["rest_fraction"][0] == 1.0 and rest.behaviour["reward_effort_sum"][0] == 0.0
