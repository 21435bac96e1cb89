"""PettingZoo ``ParallelEnv`` of the dual-agent rehabilitation task, one episode at a time.

It is a thin wrapper over :class:`rl.simulator.BatchedRehabSim` with one episode, so it runs the
very same simulation code as the batched trainer (a test checks the trajectories agree).

Agents
------
``"human"``   (agent 0, the virtual human): ``Discrete(5)``, action ``i`` shows indicator ``i - 2``.
``"machine"`` (agent 1): ``Discrete(N)``, the index of the machine PID sub-controller.

Both receive the same reward (eq. 5). Reaching ``episode_s`` is a truncation; hitting a
range-of-motion stop a termination.

Factories, as PettingZoo's own environments have them: :func:`parallel_env` (this environment)
and :func:`env` (its AEC form through ``pettingzoo.utils.parallel_to_aec``); both take the
arguments of :class:`RehabParallelEnv`. For a single-agent learner on many episodes at once see
:class:`rl.vector_env.RehabVectorEnv` (gymnasium ``VectorEnv``).
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from rl.simulator import BatchedRehabSim, EnvConfig
from rl.vector_env import INFO_KEYS
from submodels.biofeedback import BiofeedbackModel
from submodels.settings import AGENTS, Setting
from submodels.subject import SubjectModel

class RehabParallelEnv(ParallelEnv):
    """The DAMMRL co-adaptation game as a PettingZoo parallel environment.

    Parameters
    ----------
    setting : int or Setting, default 1
        One of the paper's settings (Table 2) or a user setting / designed bank.
    seed : int, default 0
        Seed of the simulation's random generator; ``reset(seed=...)`` re-seeds it.
    config : EnvConfig, optional
    subjects : SubjectModel or sequence of SubjectModel, optional
        The simulated subject or a bank to draw from at each reset.
    subject_weights : sequence of float, optional
    observed_model_bank : sequence of FOPDT or SOPDT, optional
        Append the posterior probabilities of these biofeedback sub-models (multiple-model
        estimation) to both agents' observations.
    render_mode : None
        No rendering; reports plot logged episodes instead.
    """

    metadata = {"name": "dammrl_rehab_v0", "render_modes": []}

    def __init__(self, setting: int | Setting = 1, seed: int = 0, config: EnvConfig | None = None,
                 subjects: SubjectModel | Sequence[SubjectModel] | None = None,
                 subject_weights: Sequence[float] | None = None,
                 observed_model_bank: Sequence[BiofeedbackModel] | None = None, render_mode: str | None = None):
        self.sim = BatchedRehabSim(setting, n_envs=1, seed=seed, config=config, subjects=subjects,
                                   subject_weights=subject_weights, observed_model_bank=observed_model_bank)
        self.render_mode = render_mode
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self._obs_spaces = dict(zip(AGENTS, (
            spaces.Box(-np.inf, np.inf, shape=(self.sim.obs_dim_human,), dtype=np.float64),
            spaces.Box(-np.inf, np.inf, shape=(self.sim.obs_dim_machine,), dtype=np.float64))))
        self._act_spaces = dict(zip(AGENTS, (spaces.Discrete(self.sim.n_human_actions),
                                             spaces.Discrete(self.sim.n_machine_actions))))
        self._pending_reset = True

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs_h, obs_m = self.sim.reset(seed=seed)
        self.agents = list(AGENTS)
        obs = dict(zip(AGENTS, (obs_h[0].copy(), obs_m[0].copy())))
        return obs, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"missing action(s) for agent(s) {missing}")
        obs_h, obs_m, reward, terminated, truncated, info = self.sim.step(
            *(np.array([int(actions[a])]) for a in AGENTS))
        if info["done"][0]:
            obs_h, obs_m = info["final_obs_human"], info["final_obs_machine"]
        obs = dict(zip(AGENTS, (obs_h[0].copy(), obs_m[0].copy())))
        r = float(reward[0])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        common = {k: float(info[k][0]) for k in INFO_KEYS}
        common["human_pd_index"] = int(info["human_pd_index"][0])   # the sub-controllers applied
        common["machine_pid_index"] = int(info["machine_pid_index"][0])
        infos = {a: dict(common) for a in self.agents}
        rewards = {a: r for a in self.agents}
        terms = {a: term for a in self.agents}
        truncs = {a: trunc for a in self.agents}
        if term or trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> RehabParallelEnv:
    """The PettingZoo parallel environment (PettingZoo's factory name); arguments of :class:`RehabParallelEnv`."""
    return RehabParallelEnv(**kwargs)


def env(**kwargs: Any):
    """The AEC (agent-by-agent) form of :func:`parallel_env` (``pettingzoo.utils.parallel_to_aec``)."""
    return parallel_to_aec(parallel_env(**kwargs))


__all__ = ["RehabParallelEnv", "parallel_env", "env"]
