"""The batched simulator as a gymnasium ``VectorEnv``, for single-agent learners.

:class:`RehabVectorEnv` steps ``num_envs`` episodes in one :class:`rl.simulator.BatchedRehabSim`
(one numpy call per decision for all episodes, as our own trainer does) behind gymnasium's vector
API, so that an outside learner (CleanRL, a gymnasium vector wrapper, ...) gets the fast path
instead of ``SyncVectorEnv`` over one-episode environments.

Who learns (``agent``)
----------------------
``"joint"`` (default)
    One agent chooses both actions. Observation ``concat(obs_human, obs_machine)`` (float32),
    action ``MultiDiscrete([5, N])``: the indicator index (indicator = index - 2) and the machine
    PID index. One episode of it is :class:`rl.sb3_wrapper.JointRehabEnv` (a test checks that this
    environment with ``num_envs=1`` steps exactly as gymnasium's ``SyncVectorEnv`` over that one).
``"machine"`` or ``"human"``
    That agent alone learns; the other follows ``partner``, a policy in the sense of
    :data:`rl.rollout.Policy` (``{"human": obs (n, 5), "machine": obs (n, 6)}`` -> actions), e.g.
    :func:`rl.evaluate.fixed_policy` (a fixed indicator or PID) or :func:`rl.rollout.actors_policy`
    of an exported pair. Observation: the learner's own, action ``Discrete``.

The shared reward of eq. (5) is the reward in every mode. A range-of-motion stop is a
termination, the time limit a truncation.

Autoreset and infos
-------------------
Same-step autoreset (``metadata["autoreset_mode"]`` is gymnasium's ``AutoresetMode.SAME_STEP``):
an episode that ends is restarted within the same :meth:`RehabVectorEnv.step`, whose observation
row is then the new episode's first; the last observation of the ended one is in
``infos["final_obs"]`` (an object array, ``None`` for running episodes; mask ``infos["_final_obs"]``),
as gymnasium's ``SyncVectorEnv`` puts it in same-step mode. The per-decision signals of
:data:`INFO_KEYS` (tracking error, torques, indicator, ...) are arrays of shape ``(num_envs,)``
with an all-true mask ``"_" + key``, gymnasium's layout for vector infos; for an episode that
ended they are those of its last decision. Episode returns and lengths come from gymnasium's
own wrapper, ``gymnasium.wrappers.vector.RecordEpisodeStatistics`` (a test checks them against
the simulator's own sums).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from rl.rollout import Policy
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.biofeedback import BiofeedbackModel
from submodels.errors import ConfigError
from submodels.settings import Setting
from submodels.subject import SubjectModel

#: The simulator's per-decision signals passed on in the infos of the environments (:mod:`rl.env` too).
INFO_KEYS = ("trip_penalty", "time_s", "reference_deg", "angle_deg", "tracking_error_deg", "human_action_n",
             "indicator", "motor_torque_nm", "machine_torque_nm", "human_pd_torque_nm", "peak_motor_torque_nm",
             "tracking_sq_error_deg2", "human_action_sq_n2", "reward_tracking", "reward_comfort", "reward_effort")
#: Who learns: both agents as one (``"joint"``) or one agent beside a partner policy.
AGENT_MODES = ("joint", "human", "machine")


def joint_observation(obs_human: np.ndarray, obs_machine: np.ndarray) -> np.ndarray:
    """``concat(obs_human, obs_machine)`` along the last axis, as float32 (the joint agent's observation)."""
    return np.concatenate([obs_human, obs_machine], axis=-1).astype(np.float32)


def single_spaces(sim: BatchedRehabSim, agent: str = "joint") -> tuple[spaces.Box, spaces.Space]:
    """Observation and action space of one episode for the learner ``agent`` (see :data:`AGENT_MODES`)."""
    if agent == "joint":
        dim = sim.obs_dim_human + sim.obs_dim_machine
        action: spaces.Space = spaces.MultiDiscrete([sim.n_human_actions, sim.n_machine_actions])
    elif agent == "human":
        dim, action = sim.obs_dim_human, spaces.Discrete(sim.n_human_actions)
    elif agent == "machine":
        dim, action = sim.obs_dim_machine, spaces.Discrete(sim.n_machine_actions)
    else:
        raise ConfigError(f"must be one of {AGENT_MODES}, got {agent!r}", column="agent")
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32), action


def _all_rows(values: Mapping[str, np.ndarray], n: int) -> dict[str, Any]:
    """Vector infos in gymnasium's layout: each key with its mask ``_key`` (here every row has it)."""
    out: dict[str, Any] = {}
    for key, v in values.items():
        out[key] = np.asarray(v)
        out[f"_{key}"] = np.ones(n, dtype=bool)
    return out


class RehabVectorEnv(VectorEnv):
    """``num_envs`` episodes of the co-adaptation task as one gymnasium ``VectorEnv`` (same-step autoreset).

    Parameters
    ----------
    setting : int or Setting, default 1
        A paper setting (Table 2), a user setting or a designed bank.
    num_envs : int, default 8
        Episodes stepped together.
    seed : int, default 0
        Seed of the simulator's one generator; ``reset(seed=...)`` re-seeds it.
    config : EnvConfig, optional
    subjects : SubjectModel or sequence of SubjectModel, optional
        The simulated subject, or a bank drawn from at each episode start.
    subject_weights : sequence of float, optional
    observed_model_bank : sequence of FOPDT or SOPDT, optional
        Append the posterior probabilities of these biofeedback sub-models to the observations.
    agent : {"joint", "human", "machine"}, default "joint"
        Who learns (see the module docstring).
    partner : Policy, optional
        The other agent's policy; required with ``agent="human"`` or ``"machine"``, not allowed with ``"joint"``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, setting: int | Setting = 1, num_envs: int = 8, seed: int = 0, config: EnvConfig | None = None,
                 subjects: SubjectModel | Sequence[SubjectModel] | None = None,
                 subject_weights: Sequence[float] | None = None,
                 observed_model_bank: Sequence[BiofeedbackModel] | None = None, *, agent: str = "joint",
                 partner: Policy | None = None):
        if agent not in AGENT_MODES:
            raise ConfigError(f"must be one of {AGENT_MODES}, got {agent!r}", column="agent")
        if (agent == "joint") != (partner is None):
            raise ConfigError("a partner policy goes with agent='human' or 'machine' (the other agent), "
                              "and with neither for agent='joint'", column="partner")
        self.sim = BatchedRehabSim(setting, n_envs=num_envs, seed=seed, config=config, subjects=subjects,
                                   subject_weights=subject_weights, observed_model_bank=observed_model_bank)
        self.num_envs = self.sim.n
        self.agent, self.partner = agent, partner
        self.single_observation_space, self.single_action_space = single_spaces(self.sim, agent)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs: dict[str, np.ndarray] | None = None      # both agents' last observations (the partner's input)

    def _view(self, obs_human: np.ndarray, obs_machine: np.ndarray) -> np.ndarray:
        if self.agent == "joint":
            return joint_observation(obs_human, obs_machine)
        return (obs_human if self.agent == "human" else obs_machine).astype(np.float32)

    def _both_actions(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(actions)
        if self.agent == "joint":
            a = a.reshape(self.num_envs, 2)
            return a[:, 0], a[:, 1]
        other = "machine" if self.agent == "human" else "human"
        theirs = np.asarray(self.partner(self._obs)[other]).reshape(self.num_envs)
        mine = a.reshape(self.num_envs)
        return (mine, theirs) if self.agent == "human" else (theirs, mine)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every episode afresh (``options`` are not used); returns the observations and empty infos."""
        super().reset(seed=seed)
        obs_h, obs_m = self.sim.reset(seed=seed)
        self._obs = {"human": obs_h, "machine": obs_m}
        return self._view(obs_h, obs_m), {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One decision of every episode: observations, rewards, terminations, truncations, infos."""
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        obs_h, obs_m, reward, terminated, truncated, info = self.sim.step(*self._both_actions(actions))
        self._obs = {"human": obs_h, "machine": obs_m}
        infos = _all_rows({k: info[k] for k in INFO_KEYS}, self.num_envs)
        done = np.asarray(info["done"], dtype=bool)
        if done.any():
            last = self._view(info["final_obs_human"], info["final_obs_machine"])
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = last[i]
            infos.update(final_obs=final_obs, _final_obs=done.copy())
        return self._view(obs_h, obs_m), reward, terminated, truncated, infos


__all__ = ["RehabVectorEnv", "INFO_KEYS", "AGENT_MODES", "joint_observation", "single_spaces"]
