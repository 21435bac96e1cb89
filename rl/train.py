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
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from rl.core import HUMAN_OBS_NAMES, MACHINE_OBS_NAMES, N_INDICATOR_LEVELS, BatchedRehabSim, EnvConfig
from rl.ppo import BatchedStep, DualAgentPPO, PPOConfig
from submodels.settings import Setting, load_setting
from submodels.subject import SubjectModel
from workbench.errors import ConfigError, InputError
from workbench.io import atomic_path, read_json, write_json_atomic, require_schema

RUN_SCHEMA = "dammrl.run/1"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
RUN_JSON = "run.json"
ACTORS = "actors.json"


# --------------------------------------------------------------------------------------------
# The batched simulator as the trainer's environment
# --------------------------------------------------------------------------------------------
class SimEnv:
    """:class:`rl.core.BatchedRehabSim` behind :class:`rl.ppo.BatchedEnv` (agent-keyed dicts).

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
        ``BANK.json`` from ``workbench design`` (:func:`identification.design.load_controller_bank`).
        With ``setting`` also given, the bank's sub-controllers are trained under that paper
        setting's reward weights (and number); alone, under the bank file's own reward.
    """
    if bank is None:
        if setting is None:
            raise InputError("give a setting number (--setting N) or a controller bank (--bank BANK.json)",
                             column="setting")
        return setting if isinstance(setting, Setting) else load_setting(int(setting))
    try:
        from identification.design import load_controller_bank
    except ImportError as exc:  # pragma: no cover - depends on the identification package being present
        raise InputError(f"--bank needs identification.design.load_controller_bank ({exc})", path=bank) from None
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


def versions() -> dict[str, str]:
    """Versions of the interpreter and the libraries a run depends on."""
    import workbench

    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "workbench": getattr(workbench, "__version__", "?"), "platform": platform.platform()}


# --------------------------------------------------------------------------------------------
# The result object
# --------------------------------------------------------------------------------------------
@dataclass
class TrainingRun:
    """A training run: what was trained, how, and how far it got (``run.json``).

    Attributes
    ----------
    run_dir : Path
    setting : dict
        The :class:`Setting` as ``Setting.to_dict()``.
    subject : dict
        The simulated subject as ``SubjectModel.to_dict()``; ``subject_source`` says where from.
    subject_source : str
        ``MODEL.json`` path, or ``"default SubjectModel()"``.
    bank_source : str or None
        ``BANK.json`` path the sub-controllers came from, if any.
    config : PPOConfig
    env_config : dict
        ``EnvConfig.to_dict()``.
    seed : int
    updates : int
        PPO updates done.
    global_step : int
        Environment steps done (decisions summed over the parallel episodes).
    wall_time_s : float
        Training wall-clock time, summed over resumes [s].
    final_return : float or None
        Mean episode return of the last update's rollout [reward units].
    status : str
        ``"running"`` or ``"complete"``.
    versions : dict
    """

    run_dir: Path
    setting: dict[str, Any]
    subject: dict[str, Any]
    subject_source: str
    bank_source: str | None
    config: PPOConfig
    env_config: dict[str, Any]
    seed: int
    updates: int = 0
    global_step: int = 0
    wall_time_s: float = 0.0
    final_return: float | None = None
    status: str = "running"
    versions: dict[str, str] = field(default_factory=versions)

    @property
    def steps_per_second(self) -> float:
        """Training throughput, environment steps per wall-clock second [1/s]."""
        return self.global_step / self.wall_time_s if self.wall_time_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"schema": RUN_SCHEMA, "setting": self.setting, "subject": self.subject,
                "subject_source": self.subject_source, "bank_source": self.bank_source,
                "config": self.config.to_dict(), "env_config": self.env_config, "seed": self.seed,
                "updates": self.updates, "total_updates": self.config.num_updates, "global_step": self.global_step,
                "wall_time_s": self.wall_time_s, "steps_per_second": self.steps_per_second,
                "final_return": self.final_return, "status": self.status, "versions": self.versions,
                "files": {"metrics": METRICS, "checkpoint": CHECKPOINT, "actors": ACTORS}}

    def save(self) -> Path:
        return write_json_atomic(Path(self.run_dir) / RUN_JSON, self.to_dict())

    @classmethod
    def load(cls, run_dir: str | Path) -> "TrainingRun":
        """Read ``RUN/run.json``; errors name the file and field."""
        path = Path(run_dir) / RUN_JSON
        data = read_json(path)
        require_schema(data, RUN_SCHEMA, "a training run", path)
        try:
            return cls(run_dir=Path(run_dir), setting=data["setting"], subject=data["subject"],
                       subject_source=data["subject_source"], bank_source=data.get("bank_source"),
                       config=PPOConfig.from_dict(data["config"], where=str(path)), env_config=data["env_config"],
                       seed=int(data["seed"]), updates=int(data["updates"]), global_step=int(data["global_step"]),
                       wall_time_s=float(data["wall_time_s"]), final_return=data.get("final_return"),
                       status=str(data["status"]), versions=dict(data.get("versions", {})))
        except KeyError as exc:
            raise InputError("missing field", path=path, column=str(exc.args[0])) from None

    # -- what the run recorded -----------------------------------------------------------
    def history(self) -> list[dict[str, Any]]:
        """The per-update metrics (``metrics.jsonl``)."""
        return read_metrics(Path(self.run_dir) / METRICS)

    def setting_obj(self) -> Setting:
        return Setting.from_dict(self.setting, where=str(Path(self.run_dir) / RUN_JSON))

    def subject_obj(self) -> SubjectModel:
        return SubjectModel.from_dict(self.subject, where=str(Path(self.run_dir) / RUN_JSON))

    def env_config_obj(self) -> EnvConfig:
        return EnvConfig.from_dict(dict(self.env_config))

    def plot(self, ax=None):
        """Learning curve: mean episode return per update against environment steps."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        rows = [r for r in self.history() if r.get("charts/episodic_return") is not None]
        ax.plot([r["global_step"] for r in rows], [r["charts/episodic_return"] for r in rows], "-")
        ax.set_xlabel("environment steps [decisions]")
        ax.set_ylabel("mean episode return [reward units]")
        ax.set_title(f"setting {self.setting.get('number')}, seed {self.seed}")
        return ax


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Read a ``metrics.jsonl`` (missing file: empty); a torn last line from a crash is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise InputError("invalid JSON line", path=path, line=i + 1) from None
    return rows


def _clean(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """JSON-safe metrics: NaN and inf become null."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, float) and not np.isfinite(v):
            v = None
        out[k] = v
    return out


def save_checkpoint(ppo: DualAgentPPO, path: str | Path) -> None:
    """Write the trainer's state dict atomically (``torch.save`` of tensors and plain values)."""
    with atomic_path(path) as tmp:
        torch.save(ppo.state_dict(), tmp)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (no arbitrary unpickling)."""
    path = Path(path)
    if not path.exists():
        raise InputError("checkpoint not found", path=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise InputError(f"cannot load checkpoint ({type(exc).__name__}: {exc})", path=path) from None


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
                fh.write(json.dumps(_clean(m), allow_nan=False) + "\n")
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
    from rl.export import export_actors

    export_actors(ppo, out / ACTORS, setting=set_obj, env_config=env_cfg)
    subject.save(out / "subject.json")     # deploy's default subject model for this run
    run.status = "complete"
    run.wall_time_s = wall0 + time.perf_counter() - t_start
    run.save()
    return run


def load_trainer(run_dir: str | Path) -> tuple[TrainingRun, DualAgentPPO]:
    """The run and its trained agents from ``RUN/run.json`` and ``RUN/checkpoint.pt``."""
    run = TrainingRun.load(run_dir)
    obs_dims = {"human": len(HUMAN_OBS_NAMES), "machine": len(MACHINE_OBS_NAMES)}
    setting = run.setting_obj()
    n_actions = {"human": N_INDICATOR_LEVELS, "machine": len(setting.machine_pid)}
    ppo = DualAgentPPO(obs_dims, n_actions, run.config, seed=run.seed)
    state = load_checkpoint(Path(run_dir) / CHECKPOINT)
    try:
        ppo.load_state_dict(state)
    except (KeyError, RuntimeError) as exc:
        raise InputError(f"checkpoint does not match the run's networks ({exc})",
                         path=Path(run_dir) / CHECKPOINT) from None
    return run, ppo


__all__ = ["SimEnv", "TrainingRun", "train", "load_trainer", "make_env", "resolve_setting", "load_subject",
           "read_metrics", "save_checkpoint", "load_checkpoint", "rollout_seed", "versions"]
