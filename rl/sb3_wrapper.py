"""The rehabilitation task for Stable-Baselines3: both agents as one ``MultiDiscrete`` agent.

Used by ``benchmarks/bench_ppo.py`` to run SB3's PPO on the same simulation as ours:

* :class:`JointRehabEnv`: a gymnasium ``Env`` over one episode of :class:`rl.simulator.BatchedRehabSim`
  (the standard way to give SB3 an environment; SB3 wraps many in a ``DummyVecEnv``);
* :class:`BatchedJointVecEnv`: an SB3 ``VecEnv`` over one batched simulator with ``n`` episodes,
  so SB3 steps all its episodes in one numpy call, as our trainer does (it is
  :class:`rl.vector_env.RehabVectorEnv`, gymnasium's ``VectorEnv`` of the same joint agent,
  with SB3's conventions for infos).

Observation: ``concat(obs_human (5), obs_machine (6))``; action ``[indicator index 0..4, PID index]``.
A joint controller sees more than either of our decentralised agents, so at equal training
it is, if anything, the stronger learner. Time-limit truncation is reported as SB3 expects
(``TimeLimit.truncated`` and ``terminal_observation``), so SB3 bootstraps it too.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from rl.simulator import HUMAN_OBS_NAMES, MACHINE_OBS_NAMES, BatchedRehabSim, EnvConfig
from rl.vector_env import RehabVectorEnv, joint_observation, single_spaces
from submodels.settings import Setting
from submodels.subject import SubjectModel

OBS_DIM = len(HUMAN_OBS_NAMES) + len(MACHINE_OBS_NAMES)


class JointRehabEnv(gym.Env):
    """One episode of the task as a gymnasium environment with a joint ``MultiDiscrete`` action.

    Parameters
    ----------
    setting : int or Setting
    seed : int
    config : EnvConfig, optional
    subjects : SubjectModel or sequence, optional
    """

    metadata = {"render_modes": []}
    render_mode = None

    def __init__(self, setting: int | Setting = 1, seed: int = 0, config: EnvConfig | None = None,
                 subjects: SubjectModel | Sequence[SubjectModel] | None = None):
        super().__init__()
        self.sim = BatchedRehabSim(setting, n_envs=1, seed=seed, config=config, subjects=subjects)
        self.observation_space, self.action_space = single_spaces(self.sim, "joint")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs_h, obs_m = self.sim.reset(seed=seed)
        return joint_observation(obs_h[0], obs_m[0]), {}

    def step(self, action):
        a = np.asarray(action).reshape(2)
        obs_h, obs_m, r, term, trunc, info = self.sim.step(a[:1], a[1:])
        if info["done"][0]:                       # the simulator auto-resets; gymnasium wants the last observation
            obs_h, obs_m = info["final_obs_human"], info["final_obs_machine"]
        return joint_observation(obs_h[0], obs_m[0]), float(r[0]), bool(term[0]), bool(trunc[0]), {}


def batched_joint_vec_env(setting: int | Setting, n_envs: int, seed: int = 0, config: EnvConfig | None = None,
                          subjects: SubjectModel | Sequence[SubjectModel] | None = None):
    """An SB3 ``VecEnv`` stepping ``n_envs`` episodes in one :class:`BatchedRehabSim` (imports SB3 lazily)."""
    from stable_baselines3.common.vec_env import VecEnv

    class BatchedJointVecEnv(VecEnv):
        """SB3 ``VecEnv`` over one batched simulator (auto-reset, terminal observations in the infos)."""

        render_mode = None

        def __init__(self):
            self.venv = RehabVectorEnv(setting, num_envs=n_envs, seed=seed, config=config, subjects=subjects)
            self.sim = self.venv.sim
            super().__init__(n_envs, self.venv.single_observation_space, self.venv.single_action_space)
            self._actions = None

        def reset(self):
            obs, _ = self.venv.reset(seed=self._seeds[0] if getattr(self, "_seeds", None) else None)
            self._seeds = None
            return obs

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            obs, r, term, trunc, info = self.venv.step(self._actions)
            done = term | trunc
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            return obs, r.astype(np.float32), done, infos

        def seed(self, seed=None):
            self._seeds = [seed]
            return [seed]

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * len(self._idx(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            return [None] * len(self._idx(indices))

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._idx(indices))

        def _idx(self, indices):
            if indices is None:
                return list(range(self.num_envs))
            return [indices] if isinstance(indices, int) else list(indices)

    return BatchedJointVecEnv()


__all__ = ["JointRehabEnv", "batched_joint_vec_env", "OBS_DIM"]
