"""Sweeps over settings x subjects x seeds, on local processes or on a Ray cluster.

A sweep is a list of independent :class:`SweepTask` s, each run by one *task function* that
takes the task and returns a flat mapping of JSON numbers (the task's result row). The default
task function, :func:`train_and_evaluate`, trains both agents for the task's budget on the
task's subject model and setting and evaluates the greedy policies (value, human action MSE,
tracking MSE), which are the quantities of the paper's Tables 2 and 3.

The tasks run on the project's one job runner, :func:`rl.jobs.run_jobs`. Backends:

``local`` (default)
    :class:`concurrent.futures.ProcessPoolExecutor` with at most two worker processes
    (``spawn`` start method, so no worker inherits the parent's threads or RNG state).
``ray``
    One Ray remote task per sweep task: ``ray.init(address=...)`` joins an existing cluster,
    no address starts a local instance (``num_cpus`` caps it, as in the tests).

Determinism: a task's result depends only on the task (its seed included), never on the
process, the order or the backend, so the same tasks give the same table on both backends
(tested). The task function is named by an import string (``"package.module:function"``) so
that every worker, local or remote, imports the same code instead of unpickling a closure.
Timings are kept apart from the results (:attr:`SweepResult.timings`) so that tables compare
equal across backends.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import importlib
import inspect
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from rl.evaluate import fixed_policy, run_episodes
from rl.jobs import BACKENDS, EvaluatePart, Job, TrainPart, run_job, run_jobs
from rl.simulator import EnvConfig
from submodels.errors import ConfigError, InputError
from submodels.io import require_schema, write_json_atomic, write_text_atomic
from submodels.settings import load_setting
from submodels.subject import SubjectModel
from rl.evaluate import evaluation_row
from workbench.workspace import SubjectWorkspace

SCHEMA = "dammrl.sweep/1"
DEFAULT_TASK_FUNCTION = "workbench.sweep:train_and_evaluate"
#: Result columns aggregated over seeds in :meth:`SweepResult.summary_rows`.
METRIC_COLUMNS = ("value", "human_action_mse_n2", "tracking_mse_deg2", "completion")


# ---------------------------------------------------------------------------------------------
# Parsing helpers (used by the command line)
# ---------------------------------------------------------------------------------------------
def parse_int_list(text: str, *, name: str = "settings", low: int | None = None,
                   high: int | None = None) -> list[int]:
    """Parse ``"1-8"``, ``"2,4,6-8"`` into sorted unique integers; errors name ``name``.

    Parameters
    ----------
    text : str
    name : str
        Field name for error messages.
    low, high : int, optional
        Inclusive bounds.
    """
    out: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.update(range(lo, hi + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise InputError(f"cannot read {part!r}: use numbers and ranges like 1-8 or 2,4,6", column=name) from None
    if not out:
        raise InputError("empty list", column=name)
    for v in out:
        if (low is not None and v < low) or (high is not None and v > high):
            raise InputError(f"{v} is outside {low}..{high}", column=name)
    return sorted(out)


# ---------------------------------------------------------------------------------------------
# Tasks and results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepTask:
    """One training + evaluation job.

    Attributes
    ----------
    setting : int
        Setting number (the paper's Table 2 by default; see ``settings_path``).
    subject : str
        Subject label (for the table).
    seed : int
        Seed of everything random in the task (initialisation, rollouts, evaluation).
    model : dict or None
        The subject model (``dammrl.submodels/1`` mapping) to train and evaluate on; None is
        the default :class:`submodels.subject.SubjectModel`.
    train_steps : int
        Training budget [environment decisions, summed over parallel episodes].
    eval_episodes : int
        Greedy evaluation episodes.
    env : dict
        :class:`rl.simulator.EnvConfig` overrides (e.g. ``{"episode_s": 10.0}`` for short tests).
    ppo : dict
        :class:`rl.ppo.PPOConfig` overrides (``total_steps`` is set from ``train_steps``).
    settings_path : str or None
        A settings file instead of the paper's Table 2.
    """

    setting: int
    subject: str
    seed: int
    model: Mapping[str, Any] | None = None
    train_steps: int = 20_000
    eval_episodes: int = 2
    env: Mapping[str, Any] = field(default_factory=dict)
    ppo: Mapping[str, Any] = field(default_factory=dict)
    settings_path: str | None = None

    def __post_init__(self) -> None:
        for name in ("setting", "seed", "train_steps", "eval_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "seed" else 1):
                raise ConfigError(f"must be an integer >= {0 if name == 'seed' else 1}, got {v!r}",
                                  column=f"task.{name}")

    @property
    def key(self) -> tuple[int, str, int]:
        """Sort and identity key ``(setting, subject, seed)``."""
        return (self.setting, self.subject, self.seed)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["model"] = None if self.model is None else dict(self.model)
        return d


def make_tasks(settings: Iterable[int], subjects: Mapping[str, Mapping[str, Any] | None], seeds: Iterable[int],
               **common: Any) -> list[SweepTask]:
    """The full grid ``settings x subjects x seeds`` (``subjects``: label -> model mapping or None)."""
    return [SweepTask(setting=s, subject=label, seed=k, model=model, **common)
            for s in settings for label, model in subjects.items() for k in seeds]


def resolve_subjects(spec: str, *, workspace: str | Path | None = None) -> dict[str, dict[str, Any] | None]:
    """Subject label -> model mapping for a comma-separated ``--subjects`` value.

    Each item is ``default`` (the default :class:`~submodels.subject.SubjectModel`, mapped to
    None), a model file (``*.json``, ``dammrl.submodels/1``; label = its ``subject``), or a
    subject id whose newest model is taken from ``workspace`` (``ROOT/subjects/ID/models``).
    The models are read once here, in the parent, and travel with the tasks.
    """

    out: dict[str, dict[str, Any] | None] = {}
    for item in (x.strip() for x in str(spec).split(",")):
        if not item:
            continue
        if item == "default":
            out["default"] = None
            continue
        p = Path(item)
        if p.suffix == ".json" or p.is_file():
            m = SubjectModel.load(p)
            out[m.subject] = m.to_dict()
            continue
        if workspace is None:
            raise InputError(f"subject {item!r} is neither 'default' nor a model file; give --workspace ROOT to "
                             "use a subject id", column="--subjects")

        ws = SubjectWorkspace(workspace, item, create=False)
        latest = ws.latest("models", suffix=".json")
        if latest is None:
            raise InputError("the subject has no identified model yet (run workbench demo or identify)",
                             path=ws.kind_dir("models"))
        out[item] = SubjectModel.load(latest).to_dict()
    if not out:
        raise InputError("no subjects given", column="--subjects")
    return out


@dataclass(frozen=True)
class SweepResult:
    """The rows of a finished sweep.

    Attributes
    ----------
    rows : tuple of dict
        One per task, sorted by ``(setting, subject, seed)``: the task's key columns plus the
        task function's result.
    backend : str
    task_function : str
    timings : dict
        ``wall_s`` of the whole sweep and ``task_s`` per task key (not part of the table).
    """

    rows: tuple[Mapping[str, Any], ...]
    backend: str
    task_function: str
    tasks: tuple[SweepTask, ...] = ()
    timings: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def table(self) -> list[dict[str, Any]]:
        """The result rows (no timings): identical across backends for the same tasks."""
        return [dict(r) for r in self.rows]

    def summary_rows(self) -> list[dict[str, Any]]:
        """Mean and sample standard deviation of :data:`METRIC_COLUMNS` over seeds, per (setting, subject)."""
        groups: dict[tuple[int, str], list[Mapping[str, Any]]] = {}
        for r in self.rows:
            groups.setdefault((r["setting"], r["subject"]), []).append(r)
        out = []
        for (setting, subject), rs in sorted(groups.items()):
            row: dict[str, Any] = {"setting": setting, "subject": subject, "n_seeds": len(rs)}
            for col in METRIC_COLUMNS:
                vals = [float(r[col]) for r in rs if isinstance(r.get(col), (int, float))]
                if not vals:
                    continue
                mean = sum(vals) / len(vals)
                row[f"{col}_mean"] = mean
                row[f"{col}_std"] = (math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
                                     if len(vals) > 1 else 0.0)
            out.append(row)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "backend": self.backend, "task_function": self.task_function,
                "tasks": [t.to_dict() for t in self.tasks], "rows": self.table(),
                "summary": self.summary_rows(), "timings": dict(self.timings)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "SweepResult":
        require_schema(data, SCHEMA, "a sweep result", where)
        rows = data.get("rows")
        if not isinstance(rows, list) or not all(isinstance(r, Mapping) for r in rows):
            raise InputError("'rows' must be a list of objects", path=where, column="rows")
        tasks = tuple(SweepTask(**t) for t in data.get("tasks", []))
        return cls(rows=tuple(dict(r) for r in rows), backend=str(data.get("backend", "")),
                   task_function=str(data.get("task_function", "")), tasks=tasks,
                   timings=dict(data.get("timings", {})))

    def save(self, out_dir: str | Path) -> dict[str, Path]:
        """Write ``sweep.json``, ``sweep.csv`` (rows) and ``sweep-summary.csv`` atomically."""

        out_dir = Path(out_dir)
        paths = {"json": write_json_atomic(out_dir / "sweep.json", self.to_dict()),
                 "csv": write_text_atomic(out_dir / "sweep.csv", rows_to_csv(self.table())),
                 "summary_csv": write_text_atomic(out_dir / "sweep-summary.csv", rows_to_csv(self.summary_rows()))}
        return paths


def rows_to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """CSV text of ``rows`` (union of keys, first-seen order; floats with 10 significant digits)."""

    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else (f"{r[c]:.10g}" if isinstance(r[c], float) else r[c]) for c in cols])
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------
def resolve_task_function(name: str) -> Callable[[SweepTask], Mapping[str, Any]]:
    """Import ``"package.module:function"``."""
    if ":" not in name:
        raise ConfigError(f"task function must be 'module:function', got {name!r}", column="task_function")
    mod, _, attr = name.partition(":")
    try:
        fn = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"cannot import task function {name!r}: {exc}", column="task_function") from None
    if not callable(fn):
        raise ConfigError(f"{name!r} is not callable", column="task_function")
    return fn


def _takes_progress(fn: Callable[..., Any]) -> bool:
    try:
        return "progress" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _run_one(task_function: str, progress_bars: bool, task: SweepTask) -> tuple[dict[str, Any], float]:
    """Worker entry point (module level, so both backends can import it).

    ``progress_bars``: passed as ``progress=True`` to a task function that takes a ``progress`` keyword.
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    fn = resolve_task_function(task_function)
    result = dict(fn(task, progress=True) if progress_bars and _takes_progress(fn) else fn(task))
    row: dict[str, Any] = {"setting": task.setting, "subject": task.subject, "seed": task.seed}
    for k, v in result.items():
        if k in row:
            raise ConfigError(f"task function returned reserved column {k!r}", column="task_function")
        row[k] = v
    return row, time.perf_counter() - t0


def run_sweep(tasks: Sequence[SweepTask], *, backend: str = "local", task_function: str = DEFAULT_TASK_FUNCTION,
              max_workers: int = 2, address: str | None = None, num_cpus: int | None = None,
              progress: Callable[[str], None] | None = None, progress_bars: bool = False) -> SweepResult:
    """Run every task and gather the rows.

    Parameters
    ----------
    tasks : sequence of SweepTask
        Keys ``(setting, subject, seed)`` must be unique.
    backend : {"local", "ray"}
    task_function : str
        ``"module:function"`` taking a :class:`SweepTask` and returning a mapping.
    max_workers : int
        Local worker processes, at most one per task (1 runs in this process); the ``ray``
        backend does not use it (the cluster runs each task on one of its CPUs).
    address : str, optional
        Ray cluster address (``ray://host:10001`` or ``auto``); None starts a local Ray.
    num_cpus : int, optional
        CPUs of a local Ray instance (ignored with ``address``).
    progress : callable, optional
        Called with one line per finished task.
    progress_bars : bool
        The trainers' progress bars from the workers (a task function taking a ``progress`` keyword).

    Returns
    -------
    SweepResult
    """
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (expected one of {list(BACKENDS)})", column="backend")
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise InputError("duplicate (setting, subject, seed) tasks in the sweep", column="tasks")
    if not tasks:
        raise InputError("the sweep has no tasks", column="tasks")
    if isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1:
        raise InputError(f"must be an integer >= 1, got {max_workers!r}", column="max_workers")
    resolve_task_function(task_function)  # fail fast, before starting workers
    say = progress or (lambda _line: None)
    t0 = time.perf_counter()
    pairs = run_jobs(tasks, functools.partial(_run_one, task_function, bool(progress_bars)), backend=backend,
                     workers=max_workers, address=address, num_cpus=num_cpus,
                     progress=lambda task, pair: say(_describe(task, pair[1])))
    wall = time.perf_counter() - t0
    order = sorted(range(len(tasks)), key=lambda i: tasks[i].key)
    rows = tuple(pairs[i][0] for i in order)
    timings = {"wall_s": wall, "task_s": {f"{t.setting}/{t.subject}/{t.seed}": pairs[i][1]
                                          for i, t in enumerate(tasks)}}
    return SweepResult(rows=rows, backend=backend, task_function=task_function,
                       tasks=tuple(tasks[i] for i in order), timings=timings)


def _describe(task: SweepTask, seconds: float) -> str:
    return f"setting {task.setting} subject {task.subject} seed {task.seed}: done in {seconds:.1f} s"


# ---------------------------------------------------------------------------------------------
# Task functions
# ---------------------------------------------------------------------------------------------
def train_and_evaluate(task: SweepTask, *, progress: bool = False) -> dict[str, Any]:
    """Default task: train both agents on the task's model and setting, evaluate greedily.

    Returns ``value`` (mean greedy episode return in reward units), ``human_action_mse_n2``
    (mean squared pressure difference [N^2]), ``tracking_mse_deg2`` (mean squared tracking
    error [deg^2]) and ``completion`` (fraction of evaluation episodes that reached the time
    limit without a mechanical stop): one :func:`rl.jobs.run_job` in a temporary run directory,
    its evaluation as :func:`rl.evaluate.evaluation_row` reads it. ``progress``: the
    trainer's progress bar on stderr.
    """
    job = Job(f"{task.setting}/{task.subject}/{task.seed}", train=TrainPart(
        setting=task.setting, settings_path=task.settings_path, model=task.model, steps=task.train_steps,
        seed=task.seed, env=task.env, ppo=task.ppo, progress=progress),
        evaluate=EvaluatePart(episodes=task.eval_episodes, seed=task.seed, model=task.model))
    ev = evaluation_row(run_job(job)["evaluation"])
    return {k: ev[k] for k in METRIC_COLUMNS}


def fixed_policy_evaluation(task: SweepTask) -> dict[str, Any]:
    """Task without training: the fixed pair (human rest, machine PID 1) simulated on the task's model.

    A cheap, still seeded and model-dependent task for checking the sweep machinery and for
    baselines: :func:`rl.evaluate.run_episodes` of that pair for ``eval_episodes`` full episodes
    (one batch seeded with the task's seed).
    """
    setting = load_setting(task.setting, task.settings_path)
    model = SubjectModel() if task.model is None else SubjectModel.from_dict(task.model, where="task.model")
    st = run_episodes(fixed_policy(2, 0), setting, subject=model, env_config=EnvConfig.from_dict(dict(task.env)),
                      episodes=task.eval_episodes, seed=task.seed, batch=task.eval_episodes)
    return {"value": float(st.returns.mean()), "human_action_mse_n2": float(st.human_action_mse_n2.mean()),
            "tracking_mse_deg2": float(st.tracking_mse_deg2.mean()), "completion": float((~st.terminated).mean())}


__all__ = ["SCHEMA", "BACKENDS", "SweepTask", "SweepResult", "make_tasks", "run_sweep", "parse_int_list",
           "resolve_task_function", "resolve_subjects", "train_and_evaluate", "fixed_policy_evaluation", "rows_to_csv"]
