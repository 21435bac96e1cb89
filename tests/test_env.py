"""The batched core and the PettingZoo environment."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from rl import rewards
from rl.simulator import BatchedRehabSim, EnvConfig
from rl.env import RehabParallelEnv
from submodels.biofeedback import FOPDT
from submodels.settings import load_setting
from submodels.subject import SubjectModel
from submodels.errors import ConfigError


def test_pettingzoo_parallel_api():
    parallel_api_test(RehabParallelEnv(setting=4, seed=1), num_cycles=320)


def test_pettingzoo_seed_determinism():
    parallel_seed_test(lambda: RehabParallelEnv(setting=4, seed=1), num_cycles=60)


def test_spaces_and_infos():
    env = RehabParallelEnv(setting=2, seed=0)
    assert env.action_space("human").n == 5 and env.action_space("machine").n == 2
    assert env.observation_space("human").shape == (5,) and env.observation_space("machine").shape == (6,)
    env.reset()
    _, rew, _, _, infos = env.step({"human": 4, "machine": 1})
    for agent in ("human", "machine"):
        for key in ("tracking_error_deg", "human_action_n", "motor_torque_nm", "human_pd_index",
                    "machine_pid_index"):
            assert key in infos[agent]
    assert infos["human"]["indicator"] == 2.0 and infos["human"]["human_pd_index"] == 0   # |v|=2 -> PD 1
    assert infos["machine"]["machine_pid_index"] == 1
    assert rew["human"] == rew["machine"]


def test_batched_core_and_pettingzoo_env_give_the_same_trajectory():
    rng = np.random.default_rng(7)
    actions = [(int(rng.integers(5)), int(rng.integers(2))) for _ in range(80)]
    env = RehabParallelEnv(setting=4, seed=11)
    obs, _ = env.reset(seed=11)
    sim = BatchedRehabSim(4, n_envs=1, seed=11)
    oh, om = sim.reset(seed=11)
    np.testing.assert_array_equal(obs["human"], oh[0])
    for a_h, a_m in actions:
        obs, rew, term, trunc, _ = env.step({"human": a_h, "machine": a_m})
        oh, om, r, te, tr, _ = sim.step(np.array([a_h]), np.array([a_m]))
        np.testing.assert_array_equal(obs["human"], oh[0])
        np.testing.assert_array_equal(obs["machine"], om[0])
        assert rew["human"] == r[0] and term["human"] == te[0] and trunc["human"] == tr[0]


def test_time_limit_is_truncation_and_reward_follows_eq5():
    """A full episode of fixed actions: 300 decisions, truncated; the reward recomputed from the infos."""
    setting = load_setting(1)
    sim = BatchedRehabSim(setting, n_envs=1, seed=3)
    k = sim.config.reward_window
    oh, _ = sim.reset()
    pos = [oh[0, 0]] * k   # windows start filled with the initial sample (pedal at rest, as measured)
    ref = [0.0] * k
    ind = [0.0] * k
    steps = 0
    actions = [(3, 0), (1, 1), (3, 1), (2, 0)]
    while True:
        a_h, a_m = actions[steps % 4]
        oh, om, r, term, trunc, info = sim.step(np.array([a_h]), np.array([a_m]))
        steps += 1
        pos = pos[1:] + [info["angle_deg"][0]]
        ref = ref[1:] + [info["reference_deg"][0]]
        ind = ind[1:] + [info["indicator"][0]]     # the level shown (the virtual human's minimum hold)
        expected = (-1 * rewards.tracking_penalty(pos, ref) - 1 * rewards.comfort_penalty(pos)
                    + 5 * rewards.effort_reward(np.array(ind)))
        assert r[0] == pytest.approx(expected, rel=1e-12, abs=1e-9)
        if trunc[0] or term[0]:
            break
    assert steps == 300 and trunc[0] and not term[0]
    assert info["episode_length"][0] == 300
    assert "final_obs_human" in info


def test_range_of_motion_trip_is_termination_and_costs_the_remaining_episode():
    # a subject pressing the toes far harder than the calibration expects, against the weakest PID
    strong = SubjectModel(biofeedback=FOPDT(gain_n=60.0, time_constant_s=0.1, delay_s=0.15))
    env = RehabParallelEnv(setting=2, seed=0, subjects=strong)
    env.reset()
    for steps in range(1, 301):
        _, rew, term, trunc, infos = env.step({"human": 4, "machine": 1})
        if term["human"] or trunc["human"]:
            break
    assert term["human"] and not trunc["human"]
    assert env.agents == []
    info = infos["human"]
    eq5 = -info["reward_tracking"] - info["reward_comfort"] + 5 * info["reward_effort"]
    assert eq5 < 0
    assert info["trip_penalty"] == pytest.approx(eq5 * (300 - steps))
    assert rew["human"] == pytest.approx(eq5 * (301 - steps))
    # without the penalty the trip step gets eq. (5) alone
    plain = RehabParallelEnv(setting=2, seed=0, subjects=strong, config=EnvConfig(trip_penalty="none"))
    plain.reset()
    for _ in range(steps):
        _, rew_plain, term_plain, _, _ = plain.step({"human": 4, "machine": 1})
    assert term_plain["human"] and rew_plain["human"] == pytest.approx(eq5)


def test_autoreset_keeps_other_episodes_running():
    strong = SubjectModel(biofeedback=FOPDT(gain_n=60.0, time_constant_s=0.1, delay_s=0.15))
    sim = BatchedRehabSim(2, n_envs=2, seed=0, subjects=strong)
    sim.reset()
    for _ in range(100):
        _, _, _, term, _, info = sim.step(np.array([4, 2]), np.array([1, 0]))
        if term[0]:
            break
    assert term[0] and not term[1]
    assert sim.step_count[0] == 0 and sim.step_count[1] > 0         # only the ended episode restarted


def test_subject_bank_draws_per_episode():
    bank = [SubjectModel(subject="a", biofeedback=FOPDT(gain_n=10.0)),
            SubjectModel(subject="b", biofeedback=FOPDT(gain_n=30.0))]
    sim = BatchedRehabSim(4, n_envs=200, seed=5, subjects=bank, subject_weights=[0.25, 0.75])
    share_b = np.mean(sim.subject_index == 1)
    assert 0.65 < share_b < 0.85
    with pytest.raises(ConfigError, match="subject_weights"):
        BatchedRehabSim(4, n_envs=2, subjects=bank, subject_weights=[1.0])


def test_invalid_actions_and_config():
    sim = BatchedRehabSim(1, n_envs=2)
    with pytest.raises(ConfigError, match="human action must be in 0..4"):
        sim.step(np.array([5, 0]), np.array([0, 0]))
    with pytest.raises(ConfigError, match="dt_agent_s.*whole multiple"):
        EnvConfig(dt_agent_s=0.105)
    with pytest.raises(ConfigError, match="reward_window"):
        EnvConfig(reward_window=2)


def test_model_probabilities_as_optional_observation_identify_the_subject():
    """With a bank of biofeedback sub-models observed, the posterior favours the simulated subject's."""
    weak, strong = FOPDT(gain_n=8.0, time_constant_s=0.09, delay_s=0.19), FOPDT(gain_n=40.0, time_constant_s=0.09,
                                                                                 delay_s=0.19)
    env = RehabParallelEnv(setting=4, seed=2, subjects=SubjectModel(biofeedback=strong),
                           observed_model_bank=[weak, strong])
    assert env.observation_space("human").shape == (7,) and env.observation_space("machine").shape == (8,)
    obs, _ = env.reset()
    np.testing.assert_allclose(obs["human"][-2:], [0.5, 0.5])
    for i in range(30):                     # a few seconds of indicator changes excite the models
        obs, *_ = env.step({"human": [4, 2, 0, 2][i % 4], "machine": 0})
    probs = obs["machine"][-2:]
    assert probs.sum() == pytest.approx(1.0) and probs[1] > 0.95
    parallel_api_test(env, num_cycles=50)
