"""The virtual human's timing: response time of the biofeedback model and the minimum indicator hold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rl.simulator import REST_ACTION, BatchedRehabSim, DecisionTracker, EnvConfig
from submodels.biofeedback import FOPDT, SOPDT
from submodels.errors import ConfigError
from submodels.settings import load_setting
from submodels.subject import SubjectModel


def square_wave_mean_square(gain_n: float, amplitude: float, tau_s: float, half_period_s: float) -> float:
    """Steady-state mean of y^2 for a first-order lag driven by a +-amplitude square wave (by hand).

    y oscillates between -Y and +Y with Y = K A tanh(h / 2 tau); over a half period
    y(t) = K A - (K A + Y) exp(-t / tau), whose mean square integrates in closed form.
    """
    ka, h = gain_n * amplitude, half_period_s
    y = ka * math.tanh(h / (2 * tau_s))
    return (ka ** 2 - 2 * ka * (ka + y) * tau_s / h * (1 - math.exp(-h / tau_s))
            + (ka + y) ** 2 * tau_s / (2 * h) * (1 - math.exp(-2 * h / tau_s)))


def test_fopdt_rise_time_is_tau_ln9_and_response_time_adds_the_delay():
    b = FOPDT(gain_n=20.0, time_constant_s=0.09, delay_s=0.19)
    assert b.rise_time_s() == pytest.approx(0.09 * math.log(9), abs=1.5e-3)
    assert b.response_time_s() == pytest.approx(0.19 + 0.09 * math.log(9), abs=1.5e-3)


def test_sopdt_rise_time_of_a_critically_damped_loop():
    # critically damped: y = 1 - (1 + wn t) exp(-wn t); 10 % at wn t = 0.5318, 90 % at 3.8897
    b = SOPDT(gain_n=10.0, natural_frequency_rad_s=10.0, damping_ratio=1.0, delay_s=0.0)
    assert b.rise_time_s() == pytest.approx((3.8897 - 0.5318) / 10.0, abs=1.5e-3)


@pytest.mark.parametrize("hold_s", [0.1, 0.5])
def test_indicator_held_shorter_than_the_response_moves_the_pressure_less(hold_s):
    b = SubjectModel().biofeedback
    dt = 1e-3
    n, k = int(30 / dt), int(round(hold_s / dt))
    v = np.where((np.arange(n) // k) % 2 == 0, 2.0, -2.0)
    dp = b.simulate(v, dt)[5000:]
    expected = square_wave_mean_square(b.gain_n, 2.0, b.time_constant_s, hold_s)
    assert np.mean(dp ** 2) == pytest.approx(expected, rel=0.02)


def test_short_holds_give_less_pressure_variance_than_holds_past_the_response_time():
    b = SubjectModel().biofeedback
    short = square_wave_mean_square(b.gain_n, 2.0, b.time_constant_s, 0.1)
    long = square_wave_mean_square(b.gain_n, 2.0, b.time_constant_s, b.response_time_s())
    assert short < 0.25 * long        # 146 N^2 against about 770 N^2 for the default subject


def test_hold_in_decisions_rounds_up_and_zero_is_free():
    assert EnvConfig(human_min_hold_s=0.0).human_hold_decisions == 1
    assert EnvConfig(human_min_hold_s=0.388).human_hold_decisions == 4
    assert EnvConfig(human_min_hold_s=0.4).human_hold_decisions == 4
    assert EnvConfig().with_response_hold(SubjectModel()).human_hold_decisions == 4
    with pytest.raises(ConfigError, match="human_min_hold_s"):
        EnvConfig(human_min_hold_s=-0.1)


def test_tracker_keeps_a_level_for_the_hold_then_follows():
    tracker = DecisionTracker(2, EnvConfig(human_min_hold_s=0.3), load_setting(4))
    asked = [4, 0, 0, 0, 4, 1, 1, 1]
    shown = [int(tracker.shown_human_action(np.array([a, a]))[0]) for a in asked]
    # 4 at once (rest allows a change), kept 3 decisions, then 0 for 3 (the 4 asked meanwhile is lost), then 1
    assert shown == [4, 4, 4, 0, 0, 0, 1, 1]
    tracker.reset_envs(np.array([True, False]), np.zeros(2), np.zeros(2))
    assert tracker.shown_action.tolist() == [REST_ACTION, 1]
    assert int(tracker.shown_human_action(np.array([1, 1]))[0]) == 1      # a reset episode may change at once


def test_simulator_applies_the_hold_and_reports_both_indicators():
    cfg = EnvConfig(episode_s=3.0, human_min_hold_s=0.4)
    sim = BatchedRehabSim(4, n_envs=3, seed=1, config=cfg)
    sim.reset()
    shown, asked = [], []
    for k in range(cfg.max_agent_steps):
        *_, info = sim.step(np.full(3, 4 if k % 2 else 0), np.zeros(3, dtype=int))
        shown.append(info["indicator"][0])
        asked.append(info["indicator_requested"][0])
    runs = np.diff(np.flatnonzero(np.diff(shown) != 0))
    assert runs.min() >= 4 and asked != shown
    assert set(asked) == {-2.0, 2.0}


def test_the_default_hold_is_the_simulated_subjects_response_time():
    with pytest.raises(ConfigError, match="resolved"):
        EnvConfig().human_hold_decisions
    slow = SubjectModel(biofeedback=FOPDT(gain_n=20.0, time_constant_s=0.2, delay_s=0.25))
    assert EnvConfig().resolved(SubjectModel()).human_hold_decisions == 4
    assert BatchedRehabSim(4, config=EnvConfig(), subjects=slow).config.human_hold_decisions == 7  # 0.25 + 0.44 s
    assert EnvConfig(human_min_hold_s=0.0).resolved(slow).human_min_hold_s == 0.0


def test_positions_in_the_rewards_scale_r_m_by_the_unit_squared_and_r_c_by_the_unit():
    s = load_setting(6)
    trackers = {u: DecisionTracker(1, EnvConfig(human_min_hold_s=0.0, reward_position_unit=u), s)
                for u in ("deg", "rad", "amplitude")}
    rng = np.random.default_rng(3)
    for _ in range(12):
        p, r, a = rng.normal(0, 10, 1), rng.normal(0, 10, 1), rng.integers(-2, 3, 1).astype(float)
        for t in trackers.values():
            t.push(p, r, a)
    (m_d, c_d, e_d), (m_r, c_r, e_r), (m_a, c_a, e_a) = (t.reward_terms() for t in trackers.values())
    np.testing.assert_allclose(m_r, m_d * (math.pi / 180) ** 2, rtol=1e-12)
    np.testing.assert_allclose(c_r, c_d * math.pi / 180, rtol=1e-12)
    np.testing.assert_allclose((m_a, c_a), (m_d / 15.0 ** 2, c_d / 15.0), rtol=1e-12)
    assert e_d == e_r == e_a
    with pytest.raises(ConfigError, match="reward_position_unit"):
        EnvConfig(reward_position_unit="mm")


def test_no_hold_is_the_paper_behaviour_to_the_bit():
    a = BatchedRehabSim(3, n_envs=4, seed=5, config=EnvConfig(episode_s=3.0, human_min_hold_s=0.0))
    b = BatchedRehabSim(3, n_envs=4, seed=5, config=EnvConfig(episode_s=3.0, human_min_hold_s=0.1))
    rng = np.random.default_rng(0)
    for _ in range(30):
        h, m = rng.integers(0, 5, 4), rng.integers(0, a.n_machine_actions, 4)
        ra, rb = a.step(h, m)[2], b.step(h, m)[2]
        assert np.array_equal(ra, rb)
