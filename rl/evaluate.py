"""Evaluation of trained policies (and of baselines) on fresh simulated episodes.

The quantities of the paper's Tables 2 and 3, per episode and averaged:

* **value**: the episode return ``sum_t r_t`` of eq. (5) [reward units] (mean over episodes);
  beside it the discounted return ``sum_t gamma^t r_t`` and the critics' ``V(s_0)``, which
  estimates the discounted return (so the two can be compared directly);
* **human action MSE** [N^2]: mean over the episode's servo samples of the measured pressure
  difference squared, ``mean(dp^2)`` (the human's action about rest, ``dp = 0``);
* **tracking error MSE** [deg^2]: mean over the servo samples of ``(theta_ref - theta_meas)^2``.

Every episode runs the full time limit unless it terminates at a range-of-motion stop.
All policies compared on one setting see the same seeded episodes (common random numbers).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from rl.runs import load_trainer
from rl.rollout import BEHAVIOUR_COLUMNS, Behaviour, Policy, Rollout
from rl.simulator import EnvConfig
from submodels.errors import ConfigError
from submodels.io import atomic_open, write_json_atomic
from submodels.settings import Setting
from submodels.subject import SubjectModel

if TYPE_CHECKING:  # torch only where a trainer is evaluated
    from rl.ppo import DualAgentPPO

DEFAULT_EVAL_SEED = 20_240_228
EPISODE_COLUMNS = ("episode", "return", "discounted_return", "critic_v0_human", "critic_v0_machine",
                   "human_action_mse_n2", "tracking_mse_deg2", "length_decisions", "terminated") + BEHAVIOUR_COLUMNS


@dataclass
class EpisodeStats:
    """Per-episode arrays from :func:`run_episodes` (each of shape (episodes,)).

    ``behaviour`` holds the :data:`BEHAVIOUR_COLUMNS` (see :class:`Behaviour`).
    """

    returns: np.ndarray
    discounted_returns: np.ndarray
    human_action_mse_n2: np.ndarray
    tracking_mse_deg2: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    first_obs: dict[str, np.ndarray]
    behaviour: dict[str, np.ndarray] = field(default_factory=dict)


def run_episodes(policy: Policy, setting: Setting, *, subject: SubjectModel | Sequence[SubjectModel] | None = None,
                 env_config: EnvConfig | None = None, episodes: int = 16, seed: int = DEFAULT_EVAL_SEED,
                 gamma: float = 0.99, batch: int = 64, subject_weights: Sequence[float] | None = None
                 ) -> EpisodeStats:
    """Run ``episodes`` complete episodes of ``policy`` (batched) and measure each.

    Parameters
    ----------
    policy : callable
        ``policy({"human": (n, 5), "machine": (n, 6)}) -> {"human": (n,), "machine": (n,)}``.
    setting : Setting
    subject : SubjectModel or sequence of SubjectModel, optional
        The simulated subject, or a bank drawn from per episode with ``subject_weights``.
    env_config : EnvConfig, optional
    episodes : int
    seed : int
        Seed of the evaluation episodes; batch ``b`` uses ``seed + b``.
    gamma : float
        Discount of the reported discounted return (match the critics' gamma).
    batch : int
        Episodes simulated at once.
    """
    if episodes < 1:
        raise ConfigError(f"must be >= 1, got {episodes}", column="episodes")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("ret", "disc", "ha", "tr", "len", "term", "oh", "om")
                                         + BEHAVIOUR_COLUMNS}
    for b, start in enumerate(range(0, episodes, batch)):
        n = min(batch, episodes - start)
        ro = Rollout(policy, setting, subjects=subject, env_config=env_config, episodes=n, seed=seed + b,
                     subject_weights=subject_weights)
        cols["oh"].append(ro.first_obs["human"])
        cols["om"].append(ro.first_obs["machine"])
        ret, disc, ha, tr = (np.zeros(n) for _ in range(4))
        response_s = np.array([s.biofeedback.response_time_s() for s in ro.sim.subjects])
        behaviour = Behaviour(n, response_s[ro.sim.subject_index], ro.sim.config.dt_agent_s)
        for step in ro:
            w = step.alive.astype(float)
            ret += w * step.reward
            disc += w * gamma ** step.index * step.reward
            ha += w * step.info["human_action_sq_n2"]
            tr += w * step.info["tracking_sq_error_deg2"]
            behaviour.add(step.index, step.info, step.alive)
        for k, v in (("ret", ret), ("disc", disc), ("ha", ha / ro.lengths), ("tr", tr / ro.lengths),
                     ("len", ro.lengths), ("term", ro.terminated), *behaviour.columns(ro.lengths).items()):
            cols[k].append(v)
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return EpisodeStats(cat["ret"], cat["disc"], cat["ha"], cat["tr"], cat["len"], cat["term"],
                        {"human": cat["oh"], "machine": cat["om"]}, {k: cat[k] for k in BEHAVIOUR_COLUMNS})


def ppo_policy(ppo: DualAgentPPO, greedy: bool = True) -> Policy:
    """The trained pair as a policy: most probable actions (deployment) or sampled."""
    return lambda obs: ppo.act(obs, greedy=greedy)


def fixed_policy(human_action: int, machine_action: int) -> Policy:
    """Both agents always take the same action (a fixed sub-controller pair)."""
    def policy(obs):
        n = obs["human"].shape[0]
        return {"human": np.full(n, human_action), "machine": np.full(n, machine_action)}
    return policy


def random_policy(n_machine_actions: int, seed: int = 0, n_human_actions: int = 5) -> Policy:
    """Uniformly random actions for both agents."""
    rng = np.random.default_rng(seed)

    def policy(obs):
        n = obs["human"].shape[0]
        return {"human": rng.integers(0, n_human_actions, n), "machine": rng.integers(0, n_machine_actions, n)}
    return policy


def compare_policies(policies: Mapping[str, Policy], setting: Setting, *, subject: SubjectModel | None = None,
                     env_config: EnvConfig | None = None, episodes: int = 4, seed: int = DEFAULT_EVAL_SEED,
                     gamma: float = 0.99) -> dict[str, EpisodeStats]:
    """Run every policy for ``episodes`` episodes in one simulator batch (block ``i`` of rows per policy).

    Cheaper than one :func:`run_episodes` per policy: the simulator's cost per step hardly
    depends on the batch size. Returns ``{name: EpisodeStats}``.
    """
    names = list(policies)
    k = int(episodes)

    def joint(obs):
        out = {"human": [], "machine": []}
        for i, name in enumerate(names):
            act = policies[name]({a: o[i * k:(i + 1) * k] for a, o in obs.items()})
            for a in out:
                out[a].append(np.asarray(act[a]).reshape(k))
        return {a: np.concatenate(v) for a, v in out.items()}

    st = run_episodes(joint, setting, subject=subject, env_config=env_config, episodes=k * len(names), seed=seed,
                      gamma=gamma, batch=k * len(names))
    res = {}
    for i, name in enumerate(names):
        sl = slice(i * k, (i + 1) * k)
        res[name] = EpisodeStats(st.returns[sl], st.discounted_returns[sl], st.human_action_mse_n2[sl],
                                 st.tracking_mse_deg2[sl], st.lengths[sl], st.terminated[sl],
                                 {a: o[sl] for a, o in st.first_obs.items()})
    return res


def baseline_policies(n_machine_actions: int, seed: int = 0, n_human_actions: int = 5) -> dict[str, Policy]:
    """Uniformly random actions and every fixed action pair ``"fixed h=i m=j"``."""
    out: dict[str, Policy] = {"random": random_policy(n_machine_actions, seed, n_human_actions)}
    for h in range(n_human_actions):
        for m in range(n_machine_actions):
            out[f"fixed h={h} m={m}"] = fixed_policy(h, m)
    return out


@dataclass
class Evaluation:
    """Evaluation of a training run: the paper's table quantities and per-episode rows.

    Attributes
    ----------
    setting : int
    episodes : int
    seed : int
    policy : str
        ``"greedy"`` (most probable actions, as deployed) or ``"sample"``.
    value : float
        Mean episode return [reward units].
    value_std : float
        Standard deviation of the episode return over episodes [reward units].
    discounted_return : float
        Mean ``sum_t gamma^t r_t`` [reward units].
    critic_value_s0 : dict
        Mean critic value ``V(s_0)`` of the episodes' first observations, per agent [reward units].
        The critics estimate the discounted return of the *sampling* policy they were trained
        with, so compare them with ``discounted_return_sampled``.
    value_sampled, discounted_return_sampled : float
        Mean episode return and discounted return of the same episodes with sampled actions.
    human_action_mse_n2 : float
        Mean over episodes of ``mean(dp^2)`` [N^2].
    tracking_mse_deg2 : float
        Mean over episodes of ``mean((theta_ref - theta)^2)`` [deg^2].
    behaviour : dict
        Mean over episodes of each of :data:`BEHAVIOUR_COLUMNS` (:class:`Behaviour`; the followed
        fraction over the episodes with indicator changes, None if none had any).
    rows : list of dict
        One per episode (columns :data:`EPISODE_COLUMNS`).
    run_dir : str or None
    """

    setting: int
    episodes: int
    seed: int
    policy: str
    value: float
    value_std: float
    discounted_return: float
    critic_value_s0: dict[str, float]
    human_action_mse_n2: float
    tracking_mse_deg2: float
    value_sampled: float | None = None
    discounted_return_sampled: float | None = None
    behaviour: dict[str, float | None] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)
    run_dir: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.evaluation/1", "run_dir": self.run_dir, "setting": self.setting,
                "episodes": self.episodes, "seed": self.seed, "policy": self.policy,
                "value": self.value, "value_std": self.value_std, "discounted_return": self.discounted_return,
                "critic_value_s0": self.critic_value_s0, "value_sampled": self.value_sampled,
                "discounted_return_sampled": self.discounted_return_sampled,
                "human_action_mse_n2": self.human_action_mse_n2,
                "tracking_mse_deg2": self.tracking_mse_deg2, "behaviour": self.behaviour,
                "units": {"value": "reward units (eq. 5, -mu r_m - kappa r_c + rho r_e summed over the episode)",
                          "human_action_mse_n2": "N^2", "tracking_mse_deg2": "deg^2",
                          "behaviour": "reward term sums per episode (eqs. 2-4, unweighted), indicator changes "
                                       "per second, fractions of changes followed / of decisions at rest"},
                "episodes_table": self.rows}

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(EPISODE_COLUMNS), lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        return buf.getvalue()

    def save(self, out_dir: str | Path, stem: str = "evaluation") -> dict[str, Path]:
        """Write ``<stem>.json`` and ``<stem>.csv`` (one row per episode) atomically."""
        out_dir = Path(out_dir)
        js = write_json_atomic(out_dir / f"{stem}.json", self.to_dict())
        with atomic_open(out_dir / f"{stem}.csv", "w", encoding="utf-8", newline="") as fh:
            fh.write(self.to_csv())
        return {"json": js, "csv": out_dir / f"{stem}.csv"}

    def plot(self, ax=None):
        """Episode returns (one dot per episode) with their mean."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(5, 3))
        r = [row["return"] for row in self.rows]
        ax.plot(range(len(r)), r, "o")
        ax.axhline(self.value, color="k", lw=1, label=f"mean {self.value:.4g}")
        ax.set_xlabel("episode")
        ax.set_ylabel("episode return [reward units]")
        ax.legend()
        return ax


def evaluate_trainer(ppo: DualAgentPPO, setting: Setting, *, subject: SubjectModel | Sequence[SubjectModel] | None = None,
                     env_config: EnvConfig | None = None, episodes: int = 16, seed: int = DEFAULT_EVAL_SEED,
                     greedy: bool = True, run_dir: str | None = None,
                     subject_weights: Sequence[float] | None = None) -> Evaluation:
    """Evaluate trained agents (policy and critics) on ``episodes`` fresh episodes.

    The table quantities come from the ``greedy`` (or sampled) policy; the same episodes are
    also run with sampled actions (torch seeded with ``seed``) for the critics' comparison.
    """
    import torch

    stats = run_episodes(ppo_policy(ppo, greedy), setting, subject=subject, env_config=env_config,
                         episodes=episodes, seed=seed, gamma=ppo.config.gamma, subject_weights=subject_weights)
    rng_state = torch.get_rng_state()
    torch.manual_seed(seed)
    sampled = stats if not greedy else run_episodes(ppo_policy(ppo, False), setting, subject=subject,
                                                    env_config=env_config, episodes=episodes, seed=seed,
                                                    gamma=ppo.config.gamma, subject_weights=subject_weights)
    torch.set_rng_state(rng_state)
    v0 = ppo.values(stats.first_obs)
    rows = [{"episode": i, "return": float(stats.returns[i]), "discounted_return": float(stats.discounted_returns[i]),
             "critic_v0_human": float(v0["human"][i]), "critic_v0_machine": float(v0["machine"][i]),
             "human_action_mse_n2": float(stats.human_action_mse_n2[i]),
             "tracking_mse_deg2": float(stats.tracking_mse_deg2[i]), "length_decisions": int(stats.lengths[i]),
             "terminated": bool(stats.terminated[i]),
             **{k: float(v[i]) if np.isfinite(v[i]) else None for k, v in stats.behaviour.items()}}
            for i in range(episodes)]
    return Evaluation(setting=setting.number, episodes=episodes, seed=seed, policy="greedy" if greedy else "sample",
                      value=float(stats.returns.mean()), value_std=float(stats.returns.std()),
                      discounted_return=float(stats.discounted_returns.mean()),
                      critic_value_s0={a: float(v.mean()) for a, v in v0.items()},
                      human_action_mse_n2=float(stats.human_action_mse_n2.mean()),
                      tracking_mse_deg2=float(stats.tracking_mse_deg2.mean()),
                      value_sampled=float(sampled.returns.mean()),
                      discounted_return_sampled=float(sampled.discounted_returns.mean()),
                      behaviour=behaviour_means(stats.behaviour), rows=rows, run_dir=run_dir)


def behaviour_means(behaviour: Mapping[str, np.ndarray]) -> dict[str, float | None]:
    """Means over episodes of :class:`Behaviour` columns (NaN entries left out; None where all are NaN)."""
    out: dict[str, float | None] = {}
    for k, v in behaviour.items():
        v = np.asarray(v, dtype=float)
        out[k] = float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else None
    return out


def evaluate_run(run_dir: str | Path, *, episodes: int = 16, seed: int = DEFAULT_EVAL_SEED, greedy: bool = True,
                 out: str | Path | None = None) -> Evaluation:
    """Evaluate the run in ``run_dir`` and write ``evaluation.json`` / ``evaluation.csv``.

    Parameters
    ----------
    run_dir : path
        A run directory from :func:`rl.training.train` (``run.json`` and ``checkpoint.pt``).
    episodes : int
    seed : int
    greedy : bool
        Most probable actions (as deployed) rather than sampled ones.
    out : path, optional
        Output directory (default ``run_dir``).
    """

    run, ppo = load_trainer(run_dir)
    models, weights = run.population_obj()      # the run's subject, or the bank it was trained over
    ev = evaluate_trainer(ppo, run.setting_obj(), subject=models, env_config=run.env_config_obj(),
                          episodes=episodes, seed=seed, greedy=greedy, run_dir=str(run_dir), subject_weights=weights)
    ev.save(Path(out) if out is not None else Path(run_dir))
    return ev


def evaluation_row(ev: Mapping[str, Any]) -> dict[str, Any]:
    """The table row (value, MSEs, completion, behaviour) of an ``evaluation.json`` (``dammrl.evaluation/1``)."""
    eps = ev.get("episodes_table") or []
    completion = (sum(1 for r in eps if not r.get("terminated")) / len(eps)) if eps else None
    return {"value": ev["value"], "value_std": ev.get("value_std"), "human_action_mse_n2": ev["human_action_mse_n2"],
            "tracking_mse_deg2": ev["tracking_mse_deg2"], "completion": completion, "episodes": ev.get("episodes"),
            **{k: v for k, v in (ev.get("behaviour") or {}).items() if k in BEHAVIOUR_COLUMNS}}


__all__ = ["evaluation_row", "behaviour_means", "EpisodeStats", "Evaluation", "run_episodes", "compare_policies", "baseline_policies", "ppo_policy", "fixed_policy", "random_policy",
           "evaluate_trainer", "evaluate_run", "DEFAULT_EVAL_SEED", "EPISODE_COLUMNS"]
