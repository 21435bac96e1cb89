"""Interop: TensorBoard logging of the training metrics, the batched simulator as a gymnasium
``VectorEnv``, and the PettingZoo factories, each checked with its library's own tools."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest
from packaging.version import Version
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.wrappers.vector import RecordEpisodeStatistics
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from rl.env import RehabParallelEnv, env, parallel_env
from rl.evaluate import fixed_policy
from rl.runs import read_metrics
from rl.sb3_wrapper import JointRehabEnv
from rl.simulator import BatchedRehabSim, EnvConfig
from rl.vector_env import INFO_KEYS, RehabVectorEnv
from submodels.errors import ConfigError
from workbench.cli import main

SHORT = EnvConfig(episode_s=0.5)       # 5 decisions per episode


# --------------------------------------------------------------------------------------------
# TensorBoard
# --------------------------------------------------------------------------------------------
def _tiny_train(tmp_path, *extra: str) -> int:
    return main(["train", "--setting", "2", "--out", str(tmp_path / "run"), "--env", "episode_s=3", "--steps", "240",
                 "--num-envs", "4", "--num-steps", "30", "--num-minibatches", "2", "--update-epochs", "1",
                 "--hidden-units", "16", "--no-progress", *extra])


def test_tensorboard_event_file_holds_the_metrics_of_the_jsonl(tmp_path):
    assert _tiny_train(tmp_path, "--tensorboard", str(tmp_path / "tb")) == 0
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [r["update"] for r in rows] == [1, 2]
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    numeric = {k for r in rows for k, v in r.items() if "/" in k and isinstance(v, (int, float))}
    assert tags == numeric and {"charts/episodic_return", "losses/human/v_loss", "losses/machine/entropy"} <= tags
    for tag in tags:
        logged = [(r["global_step"], r[tag]) for r in rows if r.get(tag) is not None]
        events = acc.Scalars(tag)
        assert [e.step for e in events] == [s for s, _ in logged], tag
        # TensorBoard stores scalars as float32: exactly the JSON value rounded to float32
        assert [e.value for e in events] == [float(np.float32(v)) for _, v in logged], tag


def test_tensorboard_missing_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)       # as if the package were not installed
    for name in [m for m in sys.modules if m.startswith("torch.utils.tensorboard")]:
        monkeypatch.delitem(sys.modules, name)
    assert _tiny_train(tmp_path, "--tensorboard", str(tmp_path / "tb")) == 2
    assert "pip install 'dammrl-workbench[tensorboard]'" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# gymnasium VectorEnv
# --------------------------------------------------------------------------------------------
def test_joint_env_passes_gymnasiums_checker():
    check_env(JointRehabEnv(4, seed=0, config=SHORT), skip_render_check=True)


def test_vector_env_steps_as_gymnasiums_sync_vector_env_over_the_joint_env():
    """num_envs=1: the batched VectorEnv and gymnasium's SyncVectorEnv (same-step autoreset) over the
    one-episode gymnasium env agree on a whole episode and its final observation."""
    ours = RehabVectorEnv(4, num_envs=1, seed=5, config=SHORT)
    peer = SyncVectorEnv([lambda: JointRehabEnv(4, seed=5, config=SHORT)], autoreset_mode=AutoresetMode.SAME_STEP)
    assert ours.metadata["autoreset_mode"] == peer.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert ours.observation_space == peer.observation_space and ours.action_space == peer.action_space
    assert ours.single_observation_space == peer.single_observation_space
    assert ours.single_action_space == peer.single_action_space
    obs, _ = ours.reset(seed=5)
    obs_p, _ = peer.reset(seed=5)
    np.testing.assert_array_equal(obs, obs_p)
    rng = np.random.default_rng(0)
    for t in range(5):
        a = rng.integers([0, 0], [5, 2], size=(1, 2))
        obs, r, term, trunc, info = ours.step(a)
        obs_p, r_p, term_p, trunc_p, info_p = peer.step(a)
        np.testing.assert_array_equal(r, r_p)
        np.testing.assert_array_equal(term, term_p)
        np.testing.assert_array_equal(trunc, trunc_p)
        assert ours.observation_space.contains(obs)
        if t < 4:
            np.testing.assert_array_equal(obs, obs_p)
            assert "final_obs" not in info and "final_obs" not in info_p
    assert trunc[0] and not term[0]                       # the time limit is a truncation
    np.testing.assert_array_equal(info["_final_obs"], info_p["_final_obs"])
    np.testing.assert_array_equal(info["final_obs"][0], info_p["final_obs"][0])


def test_vector_env_matches_the_simulator_over_several_episodes():
    """Observations, rewards, infos and final observations are the simulator's, episode after episode."""
    n = 3
    venv = RehabVectorEnv(4, num_envs=n, seed=2, config=SHORT)
    sim = BatchedRehabSim(4, n_envs=n, seed=2, config=SHORT)
    obs, _ = venv.reset(seed=2)
    oh, om = sim.reset(seed=2)
    np.testing.assert_array_equal(obs, np.concatenate([oh, om], axis=1).astype(np.float32))
    venv.action_space.seed(0)
    returns, ended = np.zeros(n), 0
    for t in range(11):                                     # two whole episodes and one decision
        a = venv.action_space.sample()
        obs, r, term, trunc, info = venv.step(a)
        oh, om, rr, te, tr, si = sim.step(a[:, 0], a[:, 1])
        np.testing.assert_array_equal(obs, np.concatenate([oh, om], axis=1).astype(np.float32))
        np.testing.assert_array_equal(r, rr)
        np.testing.assert_array_equal(term | trunc, si["done"])
        for key in INFO_KEYS:
            np.testing.assert_array_equal(info[key], si[key])
            assert info[f"_{key}"].all()
        returns += r
        if si["done"].any():
            done = si["done"]
            np.testing.assert_allclose(returns[done], si["episode_return"][done], rtol=1e-12)  # our sums, its sums
            returns[done], ended = 0.0, ended + int(done.sum())
            final = np.concatenate([si["final_obs_human"], si["final_obs_machine"]], axis=1).astype(np.float32)
            np.testing.assert_array_equal(info["_final_obs"], done)
            for i in range(n):
                assert (info["final_obs"][i] is None) != bool(done[i])
                if done[i]:
                    np.testing.assert_array_equal(info["final_obs"][i], final[i])
        else:
            assert "final_obs" not in info
    assert ended == 2 * n


@pytest.mark.skipif(Version(gym.__version__) < Version("1.4"),
                    reason="gymnasium's RecordEpisodeStatistics counts same-step autoreset episodes from 1.4 on")
def test_gymnasiums_episode_statistics_of_the_vector_env():
    """gymnasium's own RecordEpisodeStatistics sums our rewards to the simulator's episode returns."""
    venv = RecordEpisodeStatistics(RehabVectorEnv(4, num_envs=2, seed=3, config=SHORT))
    sim = BatchedRehabSim(4, n_envs=2, seed=3, config=SHORT)
    venv.reset(seed=3)
    sim.reset(seed=3)
    venv.action_space.seed(1)
    for t in range(10):
        a = venv.action_space.sample()
        *_, info = venv.step(a)
        *_, si = sim.step(a[:, 0], a[:, 1])
        done = si["done"]
        if done.any():
            np.testing.assert_array_equal(info["_episode"], done)
            np.testing.assert_allclose(info["episode"]["r"][done], si["episode_return"][done], rtol=1e-12)
            np.testing.assert_array_equal(info["episode"]["l"][done], si["episode_length"][done])
    assert venv.episode_count == 4


def test_machine_alone_learns_beside_a_partner_policy():
    rest = fixed_policy(2, 0)                               # the human at rest (indicator 0)
    venv = RehabVectorEnv(4, num_envs=2, seed=1, config=SHORT, agent="machine", partner=rest)
    assert venv.single_action_space == gym.spaces.Discrete(2) and venv.single_observation_space.shape == (6,)
    sim = BatchedRehabSim(4, n_envs=2, seed=1, config=SHORT)
    obs, _ = venv.reset(seed=1)
    np.testing.assert_array_equal(obs, sim.reset(seed=1)[1].astype(np.float32))
    for a_m in ([1, 0], [0, 1], [1, 1]):
        obs, r, *_ = venv.step(np.array(a_m))
        _, om, rr, *_ = sim.step(np.array([2, 2]), np.array(a_m))
        np.testing.assert_array_equal(obs, om.astype(np.float32))
        np.testing.assert_array_equal(r, rr)


def test_vector_env_bad_agent_or_partner():
    with pytest.raises(ConfigError, match="agent"):
        RehabVectorEnv(4, num_envs=2, agent="robot")
    with pytest.raises(ConfigError, match="partner"):
        RehabVectorEnv(4, num_envs=2, agent="machine")
    with pytest.raises(ConfigError, match="partner"):
        RehabVectorEnv(4, num_envs=2, partner=fixed_policy(2, 0))
    with pytest.raises(RuntimeError, match="reset"):
        RehabVectorEnv(4, num_envs=2).step(np.zeros((2, 2), dtype=int))


# --------------------------------------------------------------------------------------------
# PettingZoo factories
# --------------------------------------------------------------------------------------------
def test_pettingzoo_factories_pass_the_api_tests():
    par = parallel_env(setting=4, seed=1, config=SHORT)
    assert isinstance(par, RehabParallelEnv)
    parallel_api_test(par, num_cycles=40)
    parallel_seed_test(lambda: parallel_env(setting=4, seed=1, config=SHORT), num_cycles=20)
    api_test(env(setting=4, seed=1, config=SHORT), num_cycles=40)
