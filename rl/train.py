"""Training runs: dual-agent PPO on the batched simulator, written to a run directory.

A run directory ``RUN/`` holds::

    run.json          the TrainingRun (setting, subject, PPO and environment configuration, seed,
                      versions, progress, status), rewritten atomically after every checkpoint
    metrics.jsonl     one JSON object per PPO update (return, losses, entropy, approx KL,
                      explained variance, per agent), appended and flushed after each update
    checkpoint.pt     torch state dicts (networks, optimisers, counters, RNG); load with
                      ``torch.load(path, weights_only=True)`` (no pickled objects)
    actors.json       the exported actors (``dammrl.actors/1``, see :mod:`rl.numpy_policy`)

Resume (``resume=True``) loads ``checkpoint.pt``, drops metric lines written after it and
carries on. Each rollout starts fresh episodes from the seed ``seed * 1_000_003 + update``
(the default rollout is one whole episode, so nothing is cut), which makes a resumed run
identical to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from rl.export import export_actors
from rl.ppo import BatchedStep, DualAgentPPO, PPOConfig
from rl.runs import (
    ACTORS,
    CHECKPOINT,
    METRICS,
    RUN_JSON,
    TrainingRun,
    clean_metrics,
    load_checkpoint,
    read_metrics,
    save_checkpoint,
)
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.errors import ConfigError, InputError
from submodels.io import atomic_path
from submodels.settings import Setting, load_controller_bank, load_setting
from submodels.subject import SubjectModel


# --------------------------------------------------------------------------------------------
# The batched simulator as the trainer's environment
# --------------------------------------------------------------------------------------------
class SimEnv:
    """:class:`rl.simulator.BatchedRehabSim` behind :class:`rl.ppo.BatchedEnv` (agent-keyed dicts).

    Parameters
    ----------
    sim : BatchedRehabSim
    """

    def __init__(self, sim: BatchedRehabSim):
        self.sim = sim
        self.num_envs = sim.n
        self.obs_dims = {"human": sim.obs_dim_human, "machine": sim.obs_dim_machine}
        self.n_actions = {"human": sim.n_human_actions, "machine": sim.n_machine_actions}

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        obs_h, obs_m = self.sim.reset(seed=seed)
        return {"human": obs_h, "machine": obs_m}

    def step(self, actions: Mapping[str, np.ndarray]) -> BatchedStep:
        obs_h, obs_m, reward, terminated, truncated, info = self.sim.step(actions["human"], actions["machine"])
        final = {"human": info.get("final_obs_human", obs_h), "machine": info.get("final_obs_machine", obs_m)}
        return BatchedStep({"human": obs_h, "machine": obs_m}, reward, terminated, truncated, final, info)


def resolve_setting(setting: int | Setting | None = None, bank: str | Path | None = None) -> Setting:
    """The training setting: a paper setting, a designed bank, or a bank with a paper setting's reward.

    Parameters
    ----------
    setting : int or Setting, optional
        Paper setting number (Table 2) or a ready :class:`Setting`.
    bank : path, optional
        ``BANK.json`` from ``workbench design`` (:func:`submodels.settings.load_controller_bank`).
        With ``setting`` also given, the bank's sub-controllers are trained under that paper
        setting's reward weights (and number); alone, under the bank file's own reward.
    """
    if bank is None:
        if setting is None:
            raise InputError("give a setting number (--setting N) or a controller bank (--bank BANK.json)",
                             column="setting")
        return setting if isinstance(setting, Setting) else load_setting(int(setting))
    banked = load_controller_bank(bank)
    if setting is None:
        return banked
    base = setting if isinstance(setting, Setting) else load_setting(int(setting))
    return dataclasses.replace(banked, number=base.number, reward=base.reward, paper_value=None,
                               note=f"{banked.note}; reward of setting {base.number}")


def load_subject(model: str | Path | SubjectModel | None) -> SubjectModel:
    """The simulated subject: a ``MODEL.json`` (``dammrl.submodels/1``) or the default subject."""
    if model is None:
        return SubjectModel()
    if isinstance(model, SubjectModel):
        return model
    return SubjectModel.load(model)


def make_env(setting: Setting, subject: SubjectModel, num_envs: int, seed: int,
             env_config: EnvConfig | None = None) -> SimEnv:
    """The batched training environment for ``setting`` and ``subject``."""
    return SimEnv(BatchedRehabSim(setting, n_envs=num_envs, seed=seed, config=env_config, subjects=subject))


def rollout_seed(seed: int, update: int) -> int:
    """Environment seed of rollout ``update`` (0-based) of a run seeded ``seed``."""
    return int(seed) * 1_000_003 + int(update)


def build_trainer(run: TrainingRun, env: SimEnv) -> DualAgentPPO:
    return DualAgentPPO(env.obs_dims, env.n_actions, run.config, seed=run.seed)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def train(setting: int | Setting | None = None, out: str | Path = "run", *, model: str | Path | SubjectModel | None = None,
          bank: str | Path | None = None, config: PPOConfig | None = None, seed: int = 0,
          env_config: EnvConfig | None = None, resume: bool = False, checkpoint_every: int = 5,
          max_updates: int | None = None, progress: bool = True, log=None) -> TrainingRun:
    """Train both agents on one setting and write the run directory ``out``.

    Parameters
    ----------
    setting : int or Setting, optional
        Paper setting number or a :class:`Setting` (see :func:`resolve_setting` with ``bank``).
    out : path
        Run directory (created).
    model : path or SubjectModel, optional
        The simulated subject (``MODEL.json``); default ``SubjectModel()``.
    bank : path, optional
        ``BANK.json`` with designed sub-controller banks.
    config : PPOConfig, optional
    seed : int
        Seeds torch and every rollout's environment.
    env_config : EnvConfig, optional
    resume : bool
        Continue from ``out/checkpoint.pt`` (the run's own configuration is used; passing a
        different one is an error).
    checkpoint_every : int
        Write ``checkpoint.pt`` and ``run.json`` every this many updates (and at the end).
    max_updates : int, optional
        Stop after this many updates in this call (checkpointed, status ``"running"``); a
        later ``resume=True`` call carries on. None: train to ``config.total_steps``.
    progress : bool
        Show a tqdm progress bar on stderr.
    log : callable, optional
        ``log(str)`` for one-line notes (default: print to stderr).

    Returns
    -------
    TrainingRun
    """
    out = Path(out)
    note = log or (lambda s: print(s, file=sys.stderr))
    if checkpoint_every < 1:
        raise ConfigError("must be >= 1", column="checkpoint_every")
    if resume:
        run = TrainingRun.load(out)
        if config is not None and config != run.config:
            raise InputError("resume uses the run's own PPO configuration; drop the overrides or start a new run",
                             path=out / RUN_JSON, column="config")
        if run.status == "complete" and run.updates >= run.config.num_updates:
            note(f"{out}: run already complete ({run.updates} updates)")
            return run
        subject = run.subject_obj()
        set_obj = run.setting_obj()
        env_cfg = run.env_config_obj()
    else:
        set_obj = resolve_setting(setting, bank)
        subject = load_subject(model)
        env_cfg = env_config or EnvConfig()
        config = config or PPOConfig()
        if (out / CHECKPOINT).exists():
            raise InputError("already holds a checkpoint; use --resume to continue or choose a new --out",
                             path=out)
        run = TrainingRun(run_dir=out, setting=set_obj.to_dict(), subject=subject.to_dict(),
                          subject_source=str(model) if isinstance(model, (str, Path)) else
                          (f"SubjectModel '{subject.subject}'" if model is not None else "default SubjectModel()"),
                          bank_source=None if bank is None else str(bank), config=config,
                          env_config=env_cfg.to_dict(), seed=int(seed))
    out.mkdir(parents=True, exist_ok=True)
    cfg = run.config
    env = make_env(set_obj, subject, cfg.num_envs, rollout_seed(run.seed, 0), env_cfg)
    ppo = build_trainer(run, env)
    metrics_path = out / METRICS
    if resume:
        ppo.load_state_dict(load_checkpoint(out / CHECKPOINT))
        kept = [r for r in read_metrics(metrics_path) if r.get("update", 0) <= ppo.update_index]
        with atomic_path(metrics_path) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
        run.updates, run.global_step = ppo.update_index, ppo.global_step
        note(f"{out}: resuming at update {ppo.update_index}/{cfg.num_updates}")
    else:
        metrics_path.write_text("", encoding="utf-8")
    run.status = "running"
    run.save()

    from tqdm import tqdm

    bar = tqdm(total=cfg.num_updates, initial=ppo.update_index, disable=not progress, unit="update",
               desc=f"setting {set_obj.number}", file=sys.stderr, dynamic_ncols=True)
    t_start = time.perf_counter()
    wall0 = run.wall_time_s
    try:
        with open(metrics_path, "a", encoding="utf-8") as fh:
            stop_at = cfg.num_updates if max_updates is None else min(cfg.num_updates,
                                                                       ppo.update_index + int(max_updates))
            while ppo.update_index < stop_at:
                m = ppo.train_iteration(env, reset_seed=rollout_seed(run.seed, ppo.update_index))
                fh.write(json.dumps(clean_metrics(m), allow_nan=False) + "\n")
                fh.flush()
                run.updates, run.global_step = ppo.update_index, ppo.global_step
                if m["charts/episodic_return"] is not None:
                    run.final_return = m["charts/episodic_return"]
                run.wall_time_s = wall0 + time.perf_counter() - t_start
                bar.update(1)
                bar.set_postfix(ret=f"{run.final_return:.4g}" if run.final_return is not None else "-",
                                sps=f"{m['charts/sps']:.0f}")
                if ppo.update_index % checkpoint_every == 0 or ppo.update_index == stop_at:
                    save_checkpoint(ppo, out / CHECKPOINT)
                    run.save()
    finally:
        bar.close()
    if ppo.update_index < cfg.num_updates:
        return run

    export_actors(ppo, out / ACTORS, setting=set_obj, env_config=env_cfg)
    subject.save(out / "subject.json")     # deploy's default subject model for this run
    run.status = "complete"
    run.wall_time_s = wall0 + time.perf_counter() - t_start
    run.save()
    return run


__all__ = ["SimEnv", "train", "make_env", "resolve_setting", "load_subject", "rollout_seed", "build_trainer"]
