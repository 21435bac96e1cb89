"""The one job runner: train, evaluate and trace jobs, inline, in spawned local processes, or on Ray.

A :class:`Job` names a run directory and up to three parts, which :func:`run_job` does in this
order (every part is optional):

=========  ==================================================================================
train      :func:`rl.training.train`: a new run, a resumed one (``resume`` and a checkpoint in the
           run directory) or a warm start from another run (``init_from``)
evaluate   greedy evaluation (:mod:`rl.evaluate`) on the run's own subject, written into the run
           directory (``evaluation.json``/``.csv``), or on another model (nothing written);
           optionally the random and every fixed-pair baseline on the same kind of episodes
trace      one greedy episode of the run's exported actors (:func:`rl.rollout.greedy_trace`)
=========  ==================================================================================

:func:`run_jobs` runs :func:`run_job`, or any other picklable one-argument function (the
sweep's task functions), over a list of jobs: inline (one worker or one job), in a pool of
``spawn`` worker processes (none inherits the parent's threads or RNG state), or as one Ray
task per job (``backend="ray"``; ray is imported only then, it is heavy). Results come back in
job order; the progress callback sees each as it finishes. Every worker sets
``torch.set_num_threads(1)`` and a job's result depends only on the job, never on the process,
the order or the backend.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import multiprocessing
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

from rl.evaluate import DEFAULT_EVAL_SEED, baseline_policies, compare_policies, evaluate_run, evaluate_trainer
from rl.ppo_config import PPOConfig
from rl.rollout import greedy_trace
from rl.runs import ACTORS, CHECKPOINT, RUN_JSON, TrainingRun, load_trainer
from rl.simulator import EnvConfig
from submodels.errors import InputError
from submodels.settings import load_setting
from submodels.subject import SubjectModel

BACKENDS = ("local", "ray")
J = TypeVar("J")
R = TypeVar("R")


@dataclass(frozen=True)
class TrainPart:
    """How to train a job's run (:func:`rl.training.train`).

    Attributes
    ----------
    setting : int, Setting or None
        Paper setting number (with ``bank``: the setting whose reward and number are used),
        a ready :class:`submodels.settings.Setting`, or None (``bank`` alone, or ``init_from``).
    bank : str or None
        ``CONTROLLERS.json`` with designed sub-controller banks.
    settings_path : str or None
        Settings file for an int ``setting`` (default: the paper's Table 2).
    model : mapping, SubjectModel, path or None
        The simulated subject (None: the default subject).
    steps : int or None
        Training budget [decisions summed over the parallel episodes]; None: ``ppo``'s
        ``total_steps``.
    ppo, env : mapping
        :class:`rl.ppo.PPOConfig` / :class:`rl.simulator.EnvConfig` fields.
    seed : int
    init_from : str or None
        Warm start from this run directory (``train(init_from=...)``). The retraining keeps
        that run's PPO hyper-parameters and seed (``ppo`` and ``seed`` are not used) and
        trains ``steps`` further steps.
    resume : bool
        Continue the run already in the run directory when it holds a checkpoint.
    progress : bool
        Show the trainer's progress bar.
    model_bank : str, mapping or None
        Train over a model bank instead of ``model``: a ``MODELBANK.json`` path or ``{"models":
        [model mappings], "weights": [...]}`` (:func:`rl.training.train`'s ``model_bank``); the agents
        observe the MMAE posterior over it.
    member_weights : str
        With ``model_bank``: the members' shares of the episodes (:class:`rl.training.TrainOptions`).
    perturb : int
        With ``model_bank``: perturbed copies per member (:class:`rl.training.TrainOptions`).
    """

    setting: Any = None
    bank: str | None = None
    settings_path: str | None = None
    model: Any = None
    steps: int | None = None
    ppo: Mapping[str, Any] = field(default_factory=dict)
    env: Mapping[str, Any] = field(default_factory=dict)
    seed: int = 0
    init_from: str | None = None
    resume: bool = False
    progress: bool = False
    model_bank: Any = None
    member_weights: str = "cluster"
    perturb: int = 0


@dataclass(frozen=True)
class EvaluatePart:
    """How to evaluate a job's run: ``episodes`` greedy episodes seeded ``seed`` (None: the default).

    ``model`` (a subject model or its mapping) evaluates on that subject and writes nothing; None
    evaluates on the run's own subject and writes ``evaluation.json``/``.csv`` into the run.
    ``baseline_episodes`` > 0 also runs the random and every fixed-pair policy that many episodes.
    """

    episodes: int = 4
    seed: int | None = None
    model: Any = None
    baseline_episodes: int = 0


@dataclass(frozen=True)
class TracePart:
    """Record one greedy episode of the run's actors on ``model`` (None: the default subject)."""

    seed: int = 0
    model: Any = None
    config_overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Job:
    """One job: its label (progress lines, results), run directory (None: a temporary one) and parts."""

    label: str
    run_dir: str | None = None
    train: TrainPart | None = None
    evaluate: EvaluatePart | None = None
    trace: TracePart | None = None


def _subject(model: Any) -> SubjectModel | None:
    if isinstance(model, Mapping):
        return SubjectModel.from_dict(model, where="model")
    if isinstance(model, (str, Path)):
        return SubjectModel.load(model)
    return model


def _train(part: TrainPart, run_dir: Path) -> None:
    from rl.training import TrainOptions, train   # torch: only a worker that trains imports it

    setting = part.setting
    if isinstance(setting, int) and part.settings_path is not None:
        setting = load_setting(setting, part.settings_path)
    resume = part.resume and (run_dir / CHECKPOINT).exists() and (run_dir / RUN_JSON).exists()
    if part.init_from is not None:
        prev = TrainingRun.load(part.init_from)
        config, seed = dataclasses.replace(prev.config, total_steps=int(part.steps)), prev.seed
    else:
        steps = {} if part.steps is None else {"total_steps": int(part.steps)}
        config, seed = PPOConfig.from_dict({**dict(part.ppo), **steps}), part.seed
    bank_models = part.model_bank
    if isinstance(bank_models, Mapping):
        bank_models = ([_subject(m) for m in bank_models["models"]], bank_models["weights"])
    train(setting, run_dir, model=_subject(part.model), bank=part.bank, config=None if resume else config,
          model_bank=None if resume else bank_models,
          seed=seed, env_config=EnvConfig.from_dict(dict(part.env)), resume=resume, init_from=part.init_from,
          options=TrainOptions(progress=part.progress, log=lambda _s: None, member_weights=part.member_weights,
                               perturb=part.perturb))


def _evaluate(part: EvaluatePart, run_dir: Path) -> dict[str, Any]:
    seed = DEFAULT_EVAL_SEED if part.seed is None else int(part.seed)
    if part.model is None:
        ev = evaluate_run(run_dir, episodes=part.episodes, seed=seed)
        run, subject = TrainingRun.load(run_dir), None
    else:
        run, ppo = load_trainer(run_dir)
        subject = _subject(part.model)
        ev = evaluate_trainer(ppo, run.setting_obj(), subject=subject, env_config=run.env_config_obj(),
                              episodes=part.episodes, seed=seed, run_dir=str(run_dir))
    out: dict[str, Any] = {"evaluation": ev.to_dict()}
    if part.baseline_episodes > 0:
        setting = run.setting_obj()
        base = compare_policies(baseline_policies(len(setting.machine_pid)), setting,
                                subject=subject or run.subject_obj(), env_config=run.env_config_obj(),
                                episodes=part.baseline_episodes)
        out["baselines"] = {name: float(st.returns.mean()) for name, st in base.items()}
    return out


def run_job(job: Job) -> dict[str, Any]:
    """Do the job's parts in its run directory (worker).

    Returns
    -------
    dict
        ``label``, ``run_dir`` (None for a temporary one), ``run`` (``run.json`` as a dict),
        ``evaluation`` (``dammrl.evaluation/1`` dict) and ``baselines`` (policy name -> mean
        return) with an evaluate part, ``trace`` (:func:`rl.rollout.greedy_trace`) with a
        trace part, and ``seconds`` (wall-clock time of the job).
    """
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"label": job.label, "run_dir": job.run_dir}
    with contextlib.ExitStack() as stack:
        run_dir = (Path(job.run_dir) if job.run_dir is not None else
                   Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="job-"))) / "run")
        if job.train is not None:
            _train(job.train, run_dir)
        if job.evaluate is not None:
            out.update(_evaluate(job.evaluate, run_dir))
        if job.trace is not None:
            out["trace"] = greedy_trace(run_dir / ACTORS, model=job.trace.model, seed=job.trace.seed,
                                        config_overrides=job.trace.config_overrides)
        out["run"] = TrainingRun.load(run_dir).to_dict()
    out["seconds"] = time.perf_counter() - t0
    return out


def run_jobs(jobs: Sequence[J], function: Callable[[J], R] = run_job, *, workers: int = 1,
             backend: str = "local", address: str | None = None, num_cpus: int | None = None,
             progress: Callable[[J, R], None] | None = None) -> list[R]:
    """Run ``function(job)`` for every job; results in job order.

    Parameters
    ----------
    jobs : sequence
        :class:`Job` s for :func:`run_job`, or whatever ``function`` takes (picklable).
    function : callable
        A module-level function (or a :func:`functools.partial` of one), so that every worker
        imports the same code.
    workers : int
        Local worker processes (1, or a single job: inline in this process).
    backend : {"local", "ray"}
    address : str, optional
        Ray cluster address (``ray://host:10001`` or ``auto``); None starts a local Ray.
    num_cpus : int, optional
        CPUs of a local Ray instance (ignored with ``address``).
    progress : callable, optional
        ``progress(job, result)`` as each job finishes (in the order they finish).
    """
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (expected one of {list(BACKENDS)})", column="backend")
    say = progress or (lambda _job, _result: None)
    if backend == "ray":
        return _run_ray(jobs, function, address, num_cpus, say)
    out: list[Any] = [None] * len(jobs)
    workers = max(1, min(int(workers), len(jobs)))
    if workers == 1:
        for i, job in enumerate(jobs):
            out[i] = function(job)
            say(job, out[i])
        return out
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(function, job): i for i, job in enumerate(jobs)}
        for fut in cf.as_completed(futures):
            i = futures[fut]
            out[i] = fut.result()
            say(jobs[i], out[i])
    return out


def _call(function: Callable[[J], R], job: J) -> R:
    """Ray task entry point (``ray.remote`` takes a plain function, not a partial)."""
    return function(job)


def _run_ray(jobs: Sequence[J], function: Callable[[J], R], address: str | None, num_cpus: int | None,
             say: Callable[[J, R], None]) -> list[R]:
    try:
        import ray
    except ImportError:  # pragma: no cover - ray is a test dependency of the project
        raise InputError("the ray backend needs the 'ray' package (pip install ray)", column="backend") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        elif num_cpus:
            kwargs["num_cpus"] = int(num_cpus)
        # workers import this project from the same environment; no runtime_env upload needed
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_call)
        refs = {remote.remote(function, job): i for i, job in enumerate(jobs)}
        out: list[Any] = [None] * len(jobs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = refs[ref]
                out[i] = ray.get(ref)
                say(jobs[i], out[i])
        return out
    finally:
        if started:
            ray.shutdown()


__all__ = ["BACKENDS", "Job", "TrainPart", "EvaluatePart", "TracePart", "run_job", "run_jobs"]
