"""Tests of rl.sb3_wrapper: the joint MultiDiscrete environment SB3 trains on in benchmarks/bench_ppo.py."""

from __future__ import annotations

import numpy as np
import pytest

from rl.simulator import BatchedRehabSim, EnvConfig
from rl.sb3_wrapper import OBS_DIM, JointRehabEnv, batched_joint_vec_env

SHORT = EnvConfig(episode_s=0.3)          # 3 decisions per episode


def test_joint_env_passes_the_gymnasium_checker_and_matches_the_simulator():
    from gymnasium.utils.env_checker import check_env

    env = JointRehabEnv(4, seed=0, config=SHORT)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=5)
    sim = BatchedRehabSim(4, n_envs=1, seed=5, config=SHORT)
    oh, om = sim.reset(seed=5)
    np.testing.assert_allclose(obs, np.concatenate([oh[0], om[0]]).astype(np.float32))
    for t in range(3):
        obs, r, term, trunc, _ = env.step(np.array([3, 1]))
        oh, om, rr, te, tr, info = sim.step(np.array([3]), np.array([1]))
        assert r == pytest.approx(float(rr[0]))
    assert trunc and not term                         # the time limit is a truncation
    np.testing.assert_allclose(obs, np.concatenate([info["final_obs_human"][0], info["final_obs_machine"][0]]),
                               rtol=1e-6)


def test_batched_vec_env_reports_truncation_as_sb3_expects():
    pytest.importorskip("stable_baselines3")
    venv = batched_joint_vec_env(4, n_envs=3, seed=0, config=SHORT)
    obs = venv.reset()
    assert obs.shape == (3, OBS_DIM) and venv.action_space.nvec.tolist() == [5, 2]
    for t in range(3):
        venv.step_async(np.tile([2, 0], (3, 1)))
        obs, r, done, infos = venv.step_wait()
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"].shape == (OBS_DIM,) for i in infos)
    assert not np.allclose(infos[0]["terminal_observation"], obs[0])          # obs is the next episode's first
