"""Training runs: dual-agent PPO on the batched simulator, written to a run directory.

:func:`train` writes the run directory ``RUN/`` that :mod:`rl.runs` describes and reads
(``run.json``, ``metrics.jsonl`` appended and flushed after each PPO update, ``checkpoint.pt``
of plain state dicts, ``actors.json``).

Resume (``resume=True``) loads ``checkpoint.pt``, drops metric lines written after it and
carries on. Each rollout starts fresh episodes from the seed ``seed * 1_000_003 + update``
(the default rollout is one whole episode, so nothing is cut), which makes a resumed run
identical to an uninterrupted one. A warm start (``init_from=PREVIOUS_RUN``) is a new run whose
trainer starts from the previous run's checkpoint (weights, normalisers, optimisers, counters,
RNG) on a new setting, subject or environment, e.g. the retraining after a redesign.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from rl.export import export_actors
from rl.ppo import BatchedStep, DualAgentPPO, PPOConfig
from rl.runs import (
    ACTORS,
    CHECKPOINT,
    METRICS,
    RUN_JSON,
    MetricsLog,
    TrainingRun,
    load_checkpoint,
    read_metrics,
    save_checkpoint,
)
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.errors import ConfigError, InputError
from submodels.io import atomic_path
from submodels.locking import lock_directory
from submodels.model_bank import FEATURES, member_shares, perturbed_population, read_model_bank
from submodels.settings import Setting, load_controller_bank, load_setting
from submodels.subject import SubjectModel

_LOG = logging.getLogger(__name__)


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
        ``CONTROLLERS.json`` from ``workbench design`` (:func:`submodels.settings.load_controller_bank`).
        With ``setting`` also given, the bank's sub-controllers are trained under that paper
        setting's reward weights (and number); alone, under the bank file's own reward.
    """
    if bank is None:
        if setting is None:
            raise InputError("give a setting number (--setting N) or a controller bank (--controllers CONTROLLERS.json)",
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


def make_env(setting: Setting, subject: SubjectModel | Sequence[SubjectModel], num_envs: int, seed: int,
             env_config: EnvConfig | None = None, subject_weights: Sequence[float] | None = None) -> SimEnv:
    """The batched training environment for ``setting`` and ``subject`` (or a bank drawn from per episode)."""
    return SimEnv(BatchedRehabSim(setting, n_envs=num_envs, seed=seed, config=env_config, subjects=subject,
                                  subject_weights=subject_weights))


def load_population(model_bank: str | Path | tuple[Sequence[SubjectModel], Sequence[float]]
                    ) -> tuple[tuple[SubjectModel, ...], np.ndarray, str, np.ndarray]:
    """The subjects of a model bank (``MODELBANK.json`` or ``(models, weights)``), their weights, source and
    spreads on :data:`submodels.model_bank.FEATURES` (zeros for ``(models, weights)``)."""
    if isinstance(model_bank, (str, Path)):
        models, weights, spreads = read_model_bank(model_bank)
        return tuple(models), np.asarray(weights, dtype=float), str(model_bank), spreads
    models, weights = model_bank
    models, weights = tuple(models), np.asarray(weights, dtype=float)
    if not models or weights.shape != (len(models),) or np.any(weights <= 0) or not np.isfinite(weights).all():
        raise ConfigError("a model bank needs one weight > 0 per model", column="model_bank")
    return models, weights / weights.sum(), f"{len(models)} models", np.zeros((len(models), len(FEATURES)))


def with_population(env_cfg: EnvConfig, models: Sequence[SubjectModel], observe: bool) -> EnvConfig:
    """``env_cfg`` for training over ``models``: with ``observe``, the agents see the MMAE posterior over them."""
    return dataclasses.replace(env_cfg, observed_models=tuple(m.biofeedback.to_dict() for m in models)) \
        if observe else env_cfg


def rollout_seed(seed: int, update: int) -> int:
    """Environment seed of rollout ``update`` (0-based) of a run seeded ``seed``."""
    return int(seed) * 1_000_003 + int(update)


def build_trainer(run: TrainingRun, env: SimEnv) -> DualAgentPPO:
    return DualAgentPPO(env.obs_dims, env.n_actions, run.config, seed=run.seed)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
@dataclass
class _Start:
    """Where a call of :func:`train` starts: the run record, its setting, subject and environment, and the
    trainer state to load (None: fresh networks)."""

    run: TrainingRun
    setting: Setting
    subject: SubjectModel
    env_config: EnvConfig
    state: dict[str, Any] | None = None

    @property
    def population(self) -> tuple[tuple[SubjectModel, ...], np.ndarray]:
        return self.run.population_obj()


def _new_run(out: Path, set_obj: Setting, subject: SubjectModel, source: str, bank: str | Path | None,
             config: PPOConfig, env_cfg: EnvConfig, seed: int, population: dict[str, Any] | None = None
             ) -> TrainingRun:
    if (out / CHECKPOINT).exists():
        raise InputError("already holds a checkpoint; use --resume to continue or choose a new --out", path=out)
    return TrainingRun(run_dir=out, setting=set_obj.to_dict(), subject=subject.to_dict(), subject_source=source,
                       bank_source=None if bank is None else str(bank), config=config,
                       env_config=env_cfg.to_dict(), seed=int(seed), population=population)


def _fresh_start(out: Path, setting: int | Setting | None, model: str | Path | SubjectModel | None,
                 bank: str | Path | None, config: PPOConfig | None, seed: int, env_config: EnvConfig | None,
                 model_bank: Any = None, observe_bank: bool = True, perturb: int = 0,
                 member_weights: str = "cluster") -> _Start:
    set_obj = resolve_setting(setting, bank)
    population = None
    if model_bank is not None:
        if model is not None:
            raise ConfigError("give a subject model or a model bank, not both", column="model_bank")
        models, weights, source, spreads = load_population(model_bank)
        subject = models[0]
        drawn, drawn_w = perturbed_population(models, member_shares(weights, member_weights), spreads, perturb, seed)
        population = {"models": [m.to_dict() for m in drawn], "weights": drawn_w.tolist(), "source": source,
                      "bank_size": len(models), "member_weights": member_weights,
                      "perturb": {"per_member": int(perturb), "seed": int(seed), "spreads": spreads.tolist(),
                                  "features": list(FEATURES)}}
        source = f"model bank {source}"
    else:
        subject = load_subject(model)
        models = (subject,)
        source = (str(model) if isinstance(model, (str, Path)) else
                  (f"SubjectModel '{subject.subject}'" if model is not None else "default SubjectModel()"))
    # the run stores the timing it trains with (the nominal subject's) and the models it observes
    env_cfg = (env_config or EnvConfig()).resolved(subject)
    if population is not None:         # the posterior is over the bank's members, not their perturbed copies
        env_cfg = with_population(env_cfg, models, observe_bank)
    run = _new_run(out, set_obj, subject, source, bank, config or PPOConfig(), env_cfg, seed, population)
    return _Start(run, set_obj, subject, env_cfg)


def _resumed_start(out: Path, config: PPOConfig | None) -> _Start:
    """The run in ``out`` and its checkpoint (``state`` None: the run is already complete)."""
    run = TrainingRun.load(out)
    if config is not None and config != run.config:
        raise InputError("resume uses the run's own PPO configuration; drop the overrides or start a new run",
                         path=out / RUN_JSON, column="config")
    complete = run.status == "complete" and run.updates >= run.config.num_updates
    state = None if complete else load_checkpoint(out / CHECKPOINT)
    return _Start(run, run.setting_obj(), run.subject_obj(), run.env_config_obj(), state)


def _warm_start(out: Path, init_from: str | Path, setting: int | Setting | None,
                model: str | Path | SubjectModel | None, bank: str | Path | None, config: PPOConfig | None,
                seed: int, env_config: EnvConfig | None) -> _Start:
    """A new run in ``out`` whose trainer starts as ``init_from``'s last checkpoint left it.

    The checkpoint's network weights (with the observation and return normalisers), optimiser
    states, update/step counters and torch RNG state are loaded; setting, subject, environment and
    PPO configuration default to the previous run's, and the budget ``config.total_steps`` is
    counted on top of the previous run's steps (its counters carry on).
    """
    prev = TrainingRun.load(init_from)
    src = Path(init_from) / CHECKPOINT
    if not src.exists():
        raise InputError("previous run has no checkpoint to start from", path=src)
    set_obj = resolve_setting(setting, bank) if setting is not None or bank is not None else prev.setting_obj()
    n_prev = len(prev.setting_obj().machine_pid)
    if len(set_obj.machine_pid) != n_prev:
        raise ConfigError(f"the new machine bank has {len(set_obj.machine_pid)} PIDs, the previous policy "
                          f"{n_prev} actions; retrain from scratch instead", column="machine_pid")
    subject = load_subject(model) if model is not None else prev.subject_obj()
    env_cfg = (env_config if env_config is not None else prev.env_config_obj()).resolved(subject)
    cfg = config or prev.config
    cfg = dataclasses.replace(cfg, total_steps=prev.global_step + cfg.total_steps)
    run = _new_run(out, set_obj, subject, f"SubjectModel '{subject.subject}' (warm start from {init_from})", bank,
                   cfg, env_cfg, seed, prev.population if model is None else None)
    run.final_return = prev.final_return
    return _Start(run, set_obj, subject, env_cfg, load_checkpoint(src))


def _restore(ppo: DualAgentPPO, start: _Start, out: Path, resume: bool, note: Callable[[str], None]) -> None:
    """Load the start state into the trainer and prepare ``metrics.jsonl`` (kept up to the checkpoint on resume)."""
    run, metrics_path = start.run, out / METRICS
    if start.state is not None:
        try:
            ppo.load_state_dict(start.state)
        except (KeyError, RuntimeError) as exc:
            raise InputError(f"checkpoint does not match the run's networks ({exc})", path=out) from None
        run.updates, run.global_step = ppo.update_index, ppo.global_step
    if resume:
        kept = [r for r in read_metrics(metrics_path) if r.get("update", 0) <= ppo.update_index]
        with atomic_path(metrics_path) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
        note(f"{out}: resuming at update {ppo.update_index}/{run.config.num_updates}")
    else:
        metrics_path.write_text("", encoding="utf-8")


def _run_updates(ppo: DualAgentPPO, env: SimEnv, run: TrainingRun, out: Path, *, stop_at: int,
                 checkpoint_every: int, progress: bool, wall_time: Callable[[], float],
                 tensorboard: str | Path | None = None) -> None:
    """PPO updates up to ``stop_at``: one metrics line each, a checkpoint and ``run.json`` every few."""
    from tqdm import tqdm

    bar = tqdm(total=run.config.num_updates, initial=ppo.update_index, disable=not progress, unit="update",
               desc=f"setting {run.setting['number']}", file=sys.stderr, dynamic_ncols=True)
    try:
        with MetricsLog(out / METRICS, tensorboard=tensorboard) as metrics_log:
            while ppo.update_index < stop_at:
                m = ppo.train_iteration(env, reset_seed=rollout_seed(run.seed, ppo.update_index))
                metrics_log.write(m)
                run.updates, run.global_step = ppo.update_index, ppo.global_step
                if m["charts/episodic_return"] is not None:
                    run.final_return = m["charts/episodic_return"]
                run.wall_time_s = wall_time()
                bar.update(1)
                bar.set_postfix(ret=f"{run.final_return:.4g}" if run.final_return is not None else "-",
                                sps=f"{m['charts/sps']:.0f}")
                if ppo.update_index % checkpoint_every == 0 or ppo.update_index == stop_at:
                    save_checkpoint(ppo, out / CHECKPOINT)
                    run.save()
    finally:
        bar.close()


@dataclass(frozen=True)
class TrainOptions:
    """How :func:`train` draws a bank's episodes, checkpoints, stops and reports.

    Attributes
    ----------
    observe_bank : bool
        With ``model_bank``: the agents observe the MMAE posterior over the bank
        (``EnvConfig.observed_models``).
    member_weights : {"cluster", "uniform"}
        With ``model_bank``: each member's share of the training episodes, its cluster's weight
        (the share of subjects it represents) or an equal share
        (:func:`submodels.model_bank.member_shares`).
    perturb : int
        With ``model_bank``: also this many perturbations of each member within its cluster's
        spread (:func:`submodels.model_bank.perturbed_population`, seeded by the run's seed).
    checkpoint_every : int
        Write ``checkpoint.pt`` and ``run.json`` every this many updates (and at the end).
    max_updates : int, optional
        Stop after this many updates in this call (checkpointed, status ``"running"``); a
        later ``resume=True`` call carries on. None: train to ``config.total_steps``.
    progress : bool
        Show a tqdm progress bar on stderr.
    log : callable, optional
        ``log(str)`` for one-line notes (default: the ``rl.training`` logger, level INFO).
    tensorboard : path, optional
        Also write the metrics to this TensorBoard log directory (the ``[tensorboard]`` extra).
    """

    observe_bank: bool = True
    member_weights: str = "cluster"
    perturb: int = 0
    checkpoint_every: int = 5
    max_updates: int | None = None
    progress: bool = True
    log: Callable[[str], None] | None = None
    tensorboard: str | Path | None = None


def train(setting: int | Setting | None = None, out: str | Path = "run", *, model: str | Path | SubjectModel | None = None,
          bank: str | Path | None = None, model_bank: Any = None, config: PPOConfig | None = None, seed: int = 0,
          env_config: EnvConfig | None = None, resume: bool = False, init_from: str | Path | None = None,
          options: TrainOptions | None = None) -> TrainingRun:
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
        ``CONTROLLERS.json`` with designed sub-controller banks.
    config : PPOConfig, optional
    seed : int
        Seeds torch and every rollout's environment.
    env_config : EnvConfig, optional
    resume : bool
        Continue from ``out/checkpoint.pt`` (the run's own configuration is used; passing a
        different one is an error).
    init_from : path, optional
        Warm start: a new run whose trainer starts from this previous run directory's
        ``checkpoint.pt`` (loaded with ``weights_only=True``): network weights with their
        normalisers, optimiser states, update/step counters and torch RNG state. Setting,
        subject, environment and ``config`` default to the previous run's; ``config.total_steps``
        is trained on top of the previous run's steps. The action spaces must match.
    model_bank : path or (models, weights), optional
        Train over a bank (``MODELBANK.json``) instead of ``model``: each episode draws its subject
        with the cluster weights (``options.observe_bank``, ``options.perturb``).
    options : TrainOptions, optional
        Checkpoints, a stop after some updates, progress bar, notes, TensorBoard, the bank's draws.

    Returns
    -------
    TrainingRun

    Raises
    ------
    submodels.errors.BusyError
        Another process is writing ``out`` (:func:`submodels.locking.lock_directory`).
    submodels.errors.WriteFailure
        A checkpoint, ``run.json`` or the metrics could not be written (disk full, ...); the
        previous checkpoint stays, so ``resume=True`` carries on once there is space.
    """
    out = Path(out)
    opt = options or TrainOptions()
    note = opt.log or _LOG.info
    with lock_directory(out, what="training run"):    # one writer per run directory
        if opt.checkpoint_every < 1:
            raise ConfigError("must be >= 1", column="checkpoint_every")
        if resume:
            start = _resumed_start(out, config)
            if start.state is None:
                note(f"{out}: run already complete ({start.run.updates} updates)")
                return start.run
        elif init_from is not None:
            start = _warm_start(out, init_from, setting, model, bank, config, seed, env_config)
        else:
            start = _fresh_start(out, setting, model, bank, config, seed, env_config, model_bank, opt.observe_bank,
                                 opt.perturb, opt.member_weights)
        return _train_from(start, out, resume=resume, note=note, max_updates=opt.max_updates,
                           checkpoint_every=opt.checkpoint_every, progress=opt.progress, tensorboard=opt.tensorboard)


def _train_from(start: _Start, out: Path, *, resume: bool, note: Callable[[str], None], max_updates: int | None,
                checkpoint_every: int, progress: bool, tensorboard: str | Path | None) -> TrainingRun:
    """The training of :func:`train` from its start (fresh, resumed or warm), in the locked run directory."""
    run, cfg, (models, weights) = start.run, start.run.config, start.population
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(start.setting, models, cfg.num_envs, rollout_seed(run.seed, 0), start.env_config, weights)
    ppo = build_trainer(run, env)
    _restore(ppo, start, out, resume, note)
    run.status = "running"
    run.save()
    t_start, wall0 = time.perf_counter(), run.wall_time_s
    stop_at = cfg.num_updates if max_updates is None else min(cfg.num_updates, ppo.update_index + int(max_updates))
    _run_updates(ppo, env, run, out, stop_at=stop_at, checkpoint_every=checkpoint_every, progress=progress,
                 wall_time=lambda: wall0 + time.perf_counter() - t_start, tensorboard=tensorboard)
    if ppo.update_index >= cfg.num_updates:
        _complete(ppo, start, out, wall0 + time.perf_counter() - t_start)
    return run


def _complete(ppo: DualAgentPPO, start: _Start, out: Path, wall_time_s: float) -> None:
    """The trained run's deployable files (``actors.json``, ``subject.json``) and its final ``run.json``."""
    export_actors(ppo, out / ACTORS, setting=start.setting, env_config=start.env_config)
    start.subject.save(out / "subject.json")     # deploy's default subject model for this run
    start.run.status = "complete"
    start.run.wall_time_s = wall_time_s
    start.run.save()


__all__ = ["SimEnv", "TrainOptions", "train", "make_env", "load_population", "with_population", "resolve_setting", "load_subject",
           "rollout_seed", "build_trainer"]
