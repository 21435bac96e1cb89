"""A training run on disk: ``RUN/run.json``, metrics, checkpoints, and the trainer loaded back.

A run directory ``RUN/`` holds::

    run.json          the TrainingRun (setting, subject, PPO and environment configuration, seed,
                      versions, progress, status), rewritten atomically after every checkpoint
    metrics.jsonl     one JSON object per PPO update (return, losses, entropy, approx KL,
                      explained variance, per agent), appended and flushed after each update
    checkpoint.pt     torch state dicts (networks, optimisers, counters, RNG); load with
                      ``torch.load(path, weights_only=True)`` (no pickled objects)
    actors.json       the exported actors (``dammrl.actors/1``, see :mod:`rl.numpy_policy`)

:mod:`rl.train` writes it; :mod:`rl.evaluate`, :mod:`rl.export` and the workbench read it.
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from rl.ppo import DualAgentPPO, PPOConfig
from rl.simulator import (
    HUMAN_OBS_NAMES,
    MACHINE_OBS_NAMES,
    N_INDICATOR_LEVELS,
    EnvConfig,
)
from submodels.errors import InputError
from submodels.io import atomic_path, read_json, require_schema, write_json_atomic
from submodels.settings import Setting
from submodels.subject import SubjectModel

RUN_SCHEMA = "dammrl.run/1"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
RUN_JSON = "run.json"
ACTORS = "actors.json"


def versions() -> dict[str, str]:
    """Versions of the interpreter and the libraries a run depends on."""
    try:
        package = importlib.metadata.version("dammrl-workbench")
    except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
        package = "unknown"
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "workbench": package, "platform": platform.platform()}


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
        ``CONTROLLERS.json`` path the sub-controllers came from, if any.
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


def clean_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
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


__all__ = ["RUN_SCHEMA", "CHECKPOINT", "METRICS", "RUN_JSON", "ACTORS", "TrainingRun", "load_trainer",
           "read_metrics", "clean_metrics", "save_checkpoint", "load_checkpoint", "versions"]
