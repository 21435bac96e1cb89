"""A training run on disk: ``RUN/run.json``, metrics, checkpoints, and the trainer loaded back.

A run directory ``RUN/`` holds::

    run.json          the TrainingRun (setting, subject, PPO and environment configuration, seed,
                      versions, progress, status), rewritten atomically after every checkpoint
    metrics.jsonl     one JSON object per PPO update (return, losses, entropy, approx KL,
                      explained variance, per agent), appended and flushed after each update;
                      its keys are CleanRL's TensorBoard tags (``charts/episodic_return``,
                      ``losses/human/v_loss``, ...), and :class:`MetricsLog` can write the same
                      scalars to a TensorBoard log directory beside it (``train --tensorboard DIR``)
    checkpoint.pt     torch state dicts (networks, optimisers, counters, RNG); load with
                      ``torch.load(path, weights_only=True)`` (no pickled objects)
    actors.json       the exported actors (``dammrl.actors/1``, see :mod:`rl.numpy_policy`)

:mod:`rl.training` writes it; :mod:`rl.evaluate`, :mod:`rl.export` and the workbench read it. Reading a
run (``run.json``, the metrics) needs no torch; torch is imported only to save or load a checkpoint
and to build the trainer (:func:`load_trainer`), so a core install (no ``[train]``) reports runs.
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from rl.ppo_config import PPOConfig
from rl.simulator import (
    HUMAN_OBS_NAMES,
    MACHINE_OBS_NAMES,
    N_INDICATOR_LEVELS,
    EnvConfig,
)
from submodels.errors import InputError
from submodels.io import read_json, refused_write, require_schema, write_bytes_atomic, write_json_atomic
from submodels.settings import Setting
from submodels.subject import SubjectModel

if TYPE_CHECKING:
    from rl.ppo import DualAgentPPO

RUN_SCHEMA = "dammrl.run/1"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
RUN_JSON = "run.json"
ACTORS = "actors.json"
#: The greedy evaluation of a run (``dammrl.evaluation/1``, :func:`rl.evaluate.evaluate_run`).
EVALUATION_JSON = "evaluation.json"
#: The greedy trace of a run (``workbench.report_traces.SessionTrace``), written by the pipeline.
TRACE_JSON = "trace.json"


def _distribution_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed, or no [train]
        return "unknown"


def versions() -> dict[str, str]:
    """Versions of the interpreter and the libraries a run depends on (read from the installed metadata)."""
    return {"python": platform.python_version(), "torch": _distribution_version("torch"), "numpy": np.__version__,
            "workbench": _distribution_version("dammrl-workbench"), "platform": platform.platform()}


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
    population : dict or None
        Training over a model bank: ``{"models": [SubjectModel.to_dict(), ...], "weights": [...],
        "source": "MODELBANK.json"}``, the subjects the episodes were drawn from (``subject`` is the
        first, the nominal one); None for one subject.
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
    population: dict[str, Any] | None = None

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
                "population": self.population,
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
                       status=str(data["status"]), versions=dict(data.get("versions", {})),
                       population=data.get("population"))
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

    def population_obj(self) -> tuple[tuple[SubjectModel, ...], np.ndarray]:
        """The simulated subjects and their draw weights (one subject, weight 1, without a model bank)."""
        if not self.population:
            return (self.subject_obj(),), np.ones(1)
        where = f"{Path(self.run_dir) / RUN_JSON}: population"
        try:
            models = tuple(SubjectModel.from_dict(m, where=where) for m in self.population["models"])
            weights = np.asarray(self.population["weights"], dtype=float)
        except (KeyError, TypeError) as exc:
            raise InputError(f"needs models and weights ({exc})", path=Path(self.run_dir) / RUN_JSON,
                             column="population") from None
        return models, weights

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


class MetricsLog:
    """The one writer of a run's per-update metrics: ``metrics.jsonl`` and, optionally, TensorBoard.

    Each :meth:`write` appends one JSON line (NaN and inf as null, :func:`clean_metrics`) and
    flushes it; with ``tensorboard`` every numeric metric whose key is a tag (``group/name``) is
    also a TensorBoard scalar at step ``global_step`` (``torch.utils.tensorboard.SummaryWriter``,
    the ``[tensorboard]`` extra). A context manager: the files are closed on exit.

    Parameters
    ----------
    path : path
        The ``metrics.jsonl`` to append to.
    tensorboard : path, optional
        TensorBoard log directory (created); None: JSON lines only.
    """

    def __init__(self, path: str | Path, *, tensorboard: str | Path | None = None):
        self.path = Path(path)
        self.tensorboard = None if tensorboard is None else Path(tensorboard)
        self._fh = None
        self._writer = None

    def __enter__(self) -> "MetricsLog":
        if self.tensorboard is not None:
            from torch.utils.tensorboard import SummaryWriter   # needs the tensorboard package

            self._writer = SummaryWriter(log_dir=str(self.tensorboard))
        self._fh = open(self.path, "a", encoding="utf-8")
        return self

    def write(self, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Log one update's metrics; returns the row as written to ``metrics.jsonl``.

        A refused write is a :class:`submodels.errors.WriteFailure`; a torn last line it may leave
        is skipped by :func:`read_metrics` and dropped on resume.
        """
        row = clean_metrics(metrics)
        line = json.dumps(row, allow_nan=False) + "\n"
        with refused_write(self.path, needed_bytes=len(line.encode())):
            self._fh.write(line)
            self._fh.flush()
        if self._writer is not None:
            step = int(row["global_step"])
            for key, value in row.items():
                if "/" in key and isinstance(value, (int, float)) and not isinstance(value, bool):
                    self._writer.add_scalar(key, value, global_step=step)
            self._writer.flush()
        return row

    def __exit__(self, *exc: Any) -> None:
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError:                  # the buffered rest of a refused write: already raised
                if exc[0] is None:
                    raise
        if self._writer is not None:
            self._writer.close()


def save_checkpoint(ppo: DualAgentPPO, path: str | Path) -> None:
    """Write the trainer's state dict atomically (``torch.save`` of tensors and plain values).

    The checkpoint is serialised in memory first and then written, so a refused write (disk full,
    quota, file size limit) is a :class:`submodels.errors.WriteFailure` naming the bytes needed,
    not torch's ``inline_container`` error, and the previous checkpoint stays in place.
    """
    import io

    import torch

    buf = io.BytesIO()
    torch.save(ppo.state_dict(), buf)
    write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (no arbitrary unpickling)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise InputError("checkpoint not found", path=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise InputError(f"cannot load checkpoint ({type(exc).__name__}: {exc})", path=path) from None


def load_trainer(run_dir: str | Path) -> tuple[TrainingRun, DualAgentPPO]:
    """The run and its trained agents from ``RUN/run.json`` and ``RUN/checkpoint.pt`` (needs torch)."""
    from rl.ppo import DualAgentPPO

    run = TrainingRun.load(run_dir)
    k = len(run.env_config_obj().observed_models)      # the MMAE posterior over a model bank, if observed
    obs_dims = {"human": len(HUMAN_OBS_NAMES) + k, "machine": len(MACHINE_OBS_NAMES) + k}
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


__all__ = ["RUN_SCHEMA", "CHECKPOINT", "METRICS", "RUN_JSON", "ACTORS", "EVALUATION_JSON", "TRACE_JSON", "TrainingRun", "load_trainer",
           "read_metrics", "clean_metrics", "MetricsLog", "save_checkpoint", "load_checkpoint", "versions"]
