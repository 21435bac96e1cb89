"""The one episode rollout: a policy driving :class:`rl.simulator.BatchedRehabSim` to the end of its episodes.

Every caller that runs a policy on simulated episodes (evaluation, fixed-pair baselines, the
greedy traces of the reports, simulated robot sessions) uses :class:`Rollout`:

* a **policy** is any callable from observations to actions (:data:`Policy`):
  ``policy({"human": (n, 5), "machine": (n, 6)}) -> {"human": (n,), "machine": (n,)}``:
  trained agents (``rl.evaluate.ppo_policy``), exported greedy actors (:func:`actors_policy`),
  a fixed pair or random actions (``rl.evaluate.fixed_policy``, ``random_policy``);
* a **batch** is ``episodes`` parallel episodes of one setting, drawn from one subject model
  or a bank of them, seeded with ``seed`` (the simulator is re-seeded at the reset);
* iterating a rollout yields one :class:`DecisionStep` per decision, with the simulator's
  per-decision ``info`` (:meth:`rl.simulator.BatchedRehabSim.step`: the signals at the decision
  instant and the means over the servo period just simulated) and the mask of episodes still in
  their first episode. The simulator reports nothing finer than one decision period (its 1 kHz
  servo and 100 Hz sensor samples are reduced to period means inside ``step``), so the traces of
  the reports and the simulated session logs are recorded from ``info`` at the decision rate
  (:meth:`Rollout.record`); the measured state before the first decision is on ``rollout.sim``.

A rollout ends when every episode of the batch has ended once (the simulator resets an ended
episode at once; its later steps are not counted) or after the episode's decision limit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from rl.numpy_policy import ActorsFile, NumpyActor
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.errors import ConfigError
from submodels.settings import Setting
from submodels.subject import SubjectModel

Policy = Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]]
#: The signals of a greedy trace (:func:`greedy_trace`), one value per decision.
TRACE_SIGNALS = ("time_s", "reference_deg", "angle_deg", "human_action_n", "indicator", "machine_pid_index")
#: What each policy does, per episode (:class:`Behaviour`): the episode sums of the three reward
#: terms of eqs. (2)-(4) as they enter eq. (5) (unweighted), how often the indicator changes, the
#: share of its changes the human had time to follow, and the share of the session kept at rest.
BEHAVIOUR_COLUMNS = ("reward_tracking_sum", "reward_comfort_sum", "reward_effort_sum", "indicator_changes_per_s",
                     "followed_fraction", "rest_fraction")


@dataclass(frozen=True)
class DecisionStep:
    """One decision of every episode of a batch.

    Attributes
    ----------
    index : int
        Decision number, from 0.
    actions : mapping
        The policy's actions ``{"human": (n,), "machine": (n,)}``, as it returned them.
    reward : ndarray, (n,)
    terminated, truncated : ndarray of bool, (n,)
        A range-of-motion stop was hit / the time limit was reached at this step.
    info : mapping of ndarray
        The simulator's per-decision signals (see :meth:`rl.simulator.BatchedRehabSim.step`).
    alive : ndarray of bool, (n,)
        Episodes still in their first episode when this decision was taken (rows that are
        False belong to an episode the simulator restarted; leave them out of statistics).
    """

    index: int
    actions: Mapping[str, np.ndarray]
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: Mapping[str, np.ndarray]
    alive: np.ndarray


class Rollout:
    """``policy`` on ``episodes`` fresh episodes of ``setting``; iterate it for the decisions.

    Parameters
    ----------
    policy : Policy
    setting : Setting
    subjects : SubjectModel or sequence of SubjectModel, optional
        The simulated subject (default ``SubjectModel()``), or a bank drawn from per episode.
    subject_weights : sequence of float, optional
        Draw weights of a bank (default uniform).
    env_config : EnvConfig, optional
    episodes : int
        Parallel episodes.
    seed : int
        Seed of the simulator (noise, subject draws, initial states).

    Attributes
    ----------
    sim : BatchedRehabSim
    first_obs : dict of ndarray
        The episodes' first observations (copies).
    lengths : ndarray of int, (episodes,)
        Decisions of each episode so far.
    terminated, truncated : ndarray of bool, (episodes,)
        The episode ended at a range-of-motion stop / at its time limit.
    """

    def __init__(self, policy: Policy, setting: Setting, *,
                 subjects: SubjectModel | Sequence[SubjectModel] | None = None,
                 env_config: EnvConfig | None = None, episodes: int = 1, seed: int = 0,
                 subject_weights: Sequence[float] | None = None):
        self.policy = policy
        self.sim = BatchedRehabSim(setting, n_envs=episodes, seed=seed, config=env_config, subjects=subjects,
                                   subject_weights=subject_weights)
        obs_h, obs_m = self.sim.reset(seed=seed)
        self.first_obs = {"human": obs_h.copy(), "machine": obs_m.copy()}
        self._obs = {"human": obs_h, "machine": obs_m}
        n = self.sim.n
        self.alive = np.ones(n, dtype=bool)
        self.lengths = np.zeros(n, dtype=np.int64)
        self.terminated = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)

    def __iter__(self) -> Iterator[DecisionStep]:
        for t in range(self.sim.config.max_agent_steps):
            act = self.policy(self._obs)
            obs_h, obs_m, reward, term, trunc, info = self.sim.step(act["human"], act["machine"])
            self._obs = {"human": obs_h, "machine": obs_m}
            step = DecisionStep(t, act, reward, term, trunc, info, self.alive.copy())
            self.lengths += self.alive
            self.terminated |= self.alive & term
            self.truncated |= self.alive & trunc
            self.alive &= ~(term | trunc)
            yield step
            if not self.alive.any():
                return

    def record(self, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Run to the end and return ``info[key]`` of every decision, each of shape (decisions, episodes).

        Rows of episodes that already ended hold the restarted episode's values (see
        :attr:`DecisionStep.alive`); with one episode every row is its own.
        """
        cols: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        for step in self:
            for k in keys:
                cols[k].append(np.asarray(step.info[k]))
        return {k: np.stack(v) if v else np.zeros((0, self.sim.n)) for k, v in cols.items()}


class Behaviour:
    """Why a policy scores what it scores: per-episode behaviour of the indicator and the reward terms.

    Fed one decision at a time (:meth:`add`, the rows still in their first episode), it keeps per
    episode: the sums of ``r_m``, ``r_c`` and ``r_e`` (eqs. 2-4, in the reward's position unit,
    unweighted); the indicator changes per second; the **followed fraction**, the share of indicator
    changes after which the new level stayed on show at least the subject's response time
    (``BiofeedbackModel.response_time_s()``: visual delay plus force rise), i.e. that a person
    could have followed (NaN for an episode without changes); and the **rest fraction**, the
    share of decisions that showed the rest indicator (0).

    Parameters
    ----------
    n : int
        Episodes.
    response_time_s : ndarray, (n,)
        Each episode's subject response time [s].
    dt_agent_s : float
        Decision period [s].
    """

    def __init__(self, n: int, response_time_s: np.ndarray, dt_agent_s: float):
        self.response_decisions = np.asarray(response_time_s, dtype=float) / dt_agent_s
        self.dt_agent_s = dt_agent_s
        self.sums = np.zeros((3, n))
        self.shown = np.zeros(n)                    # level on show before the first decision: rest
        self.last_change = np.full(n, -1, dtype=np.int64)
        self.changes = np.zeros(n)
        self.followed = np.zeros(n)
        self.rest = np.zeros(n)

    def add(self, index: int, info: Mapping[str, np.ndarray], alive: np.ndarray) -> None:
        """Account decision ``index`` (``info`` of :meth:`rl.simulator.BatchedRehabSim.step`) for ``alive`` rows."""
        w = alive.astype(float)
        for i, key in enumerate(("reward_tracking", "reward_comfort", "reward_effort")):
            self.sums[i] += w * info[key]
        v = np.asarray(info["indicator"], dtype=float)
        changed = alive & (v != self.shown)
        self._close(changed, index)
        self.last_change = np.where(changed, index, self.last_change)
        self.changes += changed
        self.shown = np.where(alive, v, self.shown)
        self.rest += w * (v == 0)

    def _close(self, mask: np.ndarray, index: np.ndarray | int) -> None:
        """The changes still open in ``mask`` ended at decision ``index``: were they held long enough?"""
        open_ = mask & (self.last_change >= 0)
        held = np.asarray(index) - self.last_change
        self.followed += open_ & (held >= self.response_decisions - 1e-9)

    def columns(self, lengths: np.ndarray) -> dict[str, np.ndarray]:
        """The :data:`BEHAVIOUR_COLUMNS` per episode, given each episode's length in decisions."""
        self._close(np.ones_like(self.changes, dtype=bool), lengths)
        self.last_change[:] = -1
        with np.errstate(invalid="ignore", divide="ignore"):
            followed = np.where(self.changes > 0, self.followed / self.changes, np.nan)
        length = np.maximum(lengths, 1)
        return {"reward_tracking_sum": self.sums[0], "reward_comfort_sum": self.sums[1],
                "reward_effort_sum": self.sums[2], "indicator_changes_per_s": self.changes / (length * self.dt_agent_s),
                "followed_fraction": followed, "rest_fraction": self.rest / length}


def actors_policy(actors: Mapping[str, NumpyActor]) -> Policy:
    """Exported actors (:mod:`rl.numpy_policy`) as a policy: both agents' most probable actions."""
    return lambda obs: {a: np.atleast_1d(actors[a].act(obs[a])) for a in ("human", "machine")}


def actors_rollout(actors_path: str | Path, model: Any = None, *, seed: int = 0, setting: Setting | None = None,
                   config_overrides: Mapping[str, Any] | None = None) -> Rollout:
    """One episode of the greedy actors of an ``actors.json`` on a subject model.

    Parameters
    ----------
    actors_path : path
        ``actors.json`` (``dammrl.actors/1``); it carries the setting and the environment
        configuration the actors were trained with.
    model : SubjectModel, mapping or None
        The simulated subject (None: the default subject).
    seed : int
    setting : Setting, optional
        Banks and reward instead of the actors' own (same action-space sizes required).
    config_overrides : mapping, optional
        :class:`rl.simulator.EnvConfig` fields to change (e.g. a shorter episode).
    """
    actors = ActorsFile.load(actors_path)
    if setting is None:
        setting = Setting.from_dict(actors.setting, where=f"{actors_path}: setting")
    cfg = EnvConfig.from_dict({**dict(actors.env_config), **dict(config_overrides or {})})
    if model is None:
        model = SubjectModel()
    elif isinstance(model, Mapping):
        model = SubjectModel.from_dict(model, where="model")
    machine = actors.actors["machine"]
    if machine.n_actions != len(setting.machine_pid):
        raise ConfigError(f"the machine actor has {machine.n_actions} actions, the setting's bank "
                          f"{len(setting.machine_pid)} PIDs", column="machine_pid")
    return Rollout(actors_policy(actors.actors), setting, subjects=model, env_config=cfg, seed=seed)


def greedy_trace(actors_path: str | Path, *, model: Any = None, seed: int = 0,
                 config_overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The signals of one greedy episode of exported actors (:func:`actors_rollout`), at the decision rate.

    Returns
    -------
    dict
        ``signals`` (:data:`TRACE_SIGNALS` -> list of float, one per decision), ``completed``
        (the episode reached its time limit without a mechanical stop), ``subject`` (the model's
        name), ``setting`` (number), ``n_machine_pid``, ``seed``, ``actors`` (the path).
    """
    ro = actors_rollout(actors_path, model, seed=seed, config_overrides=config_overrides)
    rec = ro.record(TRACE_SIGNALS)
    return {"signals": {k: [float(v) for v in rec[k][:, 0]] for k in TRACE_SIGNALS},
            "completed": bool(ro.truncated[0]) and not bool(ro.terminated[0]),
            "subject": ro.sim.subjects[0].subject, "setting": ro.sim.setting.number,
            "n_machine_pid": len(ro.sim.setting.machine_pid), "seed": seed, "actors": str(actors_path)}


__all__ = ["Policy", "DecisionStep", "Rollout", "Behaviour", "BEHAVIOUR_COLUMNS", "TRACE_SIGNALS", "actors_policy", "actors_rollout", "greedy_trace"]
