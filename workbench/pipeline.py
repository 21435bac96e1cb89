"""The per-subject pipeline: recordings -> identify -> design -> train -> evaluate -> report.

Every step reads the previous step's artifact from the subject workspace
(:mod:`workbench.workspace`) and commits its own as a new version, with its inputs, parameters
and seed in the manifest. The steps call the project's packages and hold no science of their own:

=========  ==================================================================  =============================
step       does                                                                artifact
=========  ==================================================================  =============================
import     copies the recordings (and their metadata sidecars) in              ``recordings/rec-vNNN.csv.gz``
identify   :func:`identification.subject_fit.identify` (CasADi fits)             ``models/model-vNNN.json`` (+ ``.png``)
design     :func:`identification.design.design_bank` on the identified model  ``controllers/controllers-vNNN.json``
train      :func:`rl.jobs.run_jobs`: :func:`rl.training.train` per setting       ``runs/run-<label>-vNNN/``
evaluate   :func:`rl.evaluate.evaluate_run` + a greedy trace (same job)        inside the run directory
report     :mod:`workbench.report_sections` from the artifacts above           ``reports/report-vNNN/``
=========  ==================================================================  =============================

Training runs are independent jobs of :func:`rl.jobs.run_jobs`, in up to two worker processes
(``spawn``; each sets ``torch.set_num_threads(1)``). Each job trains, evaluates and records the
greedy trace of its run in the run's staging directory (``trace.json`` is written there as each
job returns), so a run directory is complete before it is committed and never written to
afterwards (its checksum in the manifest stays valid).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from identification.design import DesignSpec, design_bank
from identification.subject_fit import identify
from rl.jobs import EvaluatePart, Job, TracePart, TrainPart, run_jobs
from rl.runs import TRACE_JSON
from submodels.errors import ConfigError, InputError
from submodels.io import write_json_atomic
from submodels.settings import load_setting
from submodels.subject import ModelFile
from workbench.report_build import report_step
from workbench.report_traces import trace_from_record
from workbench.workspace import SubjectWorkspace, commit_model, import_recordings

#: The bundled study in a source checkout (editable install or ``PYTHONPATH=.``); a wheel ships
#: the same files as the package data ``workbench._data`` (pyproject.toml maps ``data/`` there).
CHECKOUT_DATA_DIR = Path(__file__).resolve().parent.parent / "data"


def _say(progress: Callable[[str], None] | None, text: str) -> None:
    if progress is not None:
        progress(text)


# ---------------------------------------------------------------------------------------------
# Training and evaluation (adapters over rl.training / rl.evaluate)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainSpec:
    """One training job of the pipeline.

    Attributes
    ----------
    label : str
        ``"s2"`` for paper setting 2, ``"controllers"`` for the designed controller bank (run directory stem
        ``run-<label>``).
    setting : int, Setting or None
        Paper setting number (with ``bank``: its reward weights and number are used), or a
        ready :class:`submodels.settings.Setting` (without ``bank``).
    bank : str or None
        ``CONTROLLERS.json`` path.
    extra_inputs : tuple of str
        Further files the run depends on (recorded in the manifest).
    """

    label: str
    setting: Any = None
    bank: str | None = None
    extra_inputs: tuple[str, ...] = ()


# ---------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PipelineConfig:
    """What :func:`run_pipeline` does.

    Attributes
    ----------
    subject : str
        Workspace subject id.
    recordings : tuple of str
        Recording CSV files to import and identify from.
    settings : tuple of int
        Paper settings to train on the identified model (Table 2/3 analogues).
    train_bank : bool
        Also train the designed bank (under ``bank_reward_setting``'s reward).
    bank_reward_setting : int
        Paper setting whose reward weights the designed bank is trained with.
    steps : int
        Training budget per run [decisions summed over parallel episodes].
    seed : int
    eval_episodes : int
    workers : int
        Parallel training processes (at most one per run).
    env, ppo : dict
        :class:`rl.simulator.EnvConfig` / :class:`rl.ppo.PPOConfig` overrides.
    design : dict
        :class:`identification.design.DesignSpec` overrides.
    """

    subject: str
    recordings: tuple[str, ...]
    settings: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    train_bank: bool = True
    bank_reward_setting: int = 2
    steps: int = 48_000
    seed: int = 0
    eval_episodes: int = 4
    workers: int = 2
    env: Mapping[str, Any] = field(default_factory=dict)
    ppo: Mapping[str, Any] = field(default_factory=dict)
    design: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["recordings"] = list(self.recordings)
        d["settings"] = list(self.settings)
        return d


@dataclass
class PipelineResult:
    """Paths of what one pipeline run committed (all inside the subject workspace)."""

    workspace: SubjectWorkspace
    recordings: list[Path]
    model: Path
    bank: Path
    runs: dict[str, Path]
    report: Path
    timings_s: dict[str, float]

    @property
    def report_html(self) -> Path:
        return self.report / "report.html"

    def to_dict(self) -> dict[str, Any]:
        return {"subject": self.workspace.subject, "recordings": [str(p) for p in self.recordings],
                "model": str(self.model), "bank": str(self.bank), "runs": {k: str(v) for k, v in self.runs.items()},
                "report": str(self.report), "timings_s": self.timings_s}


def identify_step(ws: SubjectWorkspace, recordings: Sequence[Path], *, command: str = "identify",
                  progress: Callable[[str], None] | None = None) -> Path:
    """Identify the subject's sub-models; commits ``models/model-vNNN.json`` and its fit plot ``.png``."""

    result = identify([str(p) for p in recordings], subject=ws.subject,
                      progress=(lambda s: _say(progress, "    " + s)) if progress else None)
    return commit_model(ws, result, recordings, parameters={"structures": ["fopdt", "sopdt"]}, command=command)


def design_step(ws: SubjectWorkspace, model: ModelFile, *, reward_setting: int | None = None,
                reward: Any = None, options: Mapping[str, Any] | None = None, command: str = "design") -> Path:
    """Design both banks on the identified model; commits ``controllers/controllers-vNNN.json``.

    The bank trains under ``reward`` (:class:`submodels.settings.RewardWeights`) or the reward
    of paper setting ``reward_setting``. ``options`` are
    :class:`identification.design.DesignSpec` fields (e.g. ``bank_size``).
    """

    if reward is None and reward_setting is not None:
        reward = load_setting(reward_setting).reward
    opts = dict(options or {})
    for key in ("human_levels", "human_torque_fractions", "human_torque_range_nm", "torque_budgets_nm",
                "max_gains"):
        if isinstance(opts.get(key), list):
            opts[key] = tuple(opts[key])
    try:
        spec = DesignSpec(**opts)
    except TypeError as exc:
        raise ConfigError(f"unknown bank design option: {exc}", column="design") from None
    design = design_bank(model.model, design=spec, reward=reward, source=ws.relative(model.path))
    with ws.new_artifact("controllers", "controllers", ".json", inputs=[model.path], command=command,
                         parameters={"reward_setting": reward_setting, "design": spec.to_dict(),
                                     "reward": None if reward is None else dataclasses.asdict(reward)}) as st:
        design.save(st.path)
    return st.final_path


@dataclass(frozen=True)
class TrainBudget:
    """How each run of :func:`train_step` trains and is evaluated.

    Attributes
    ----------
    steps : int
        Training budget per run [decisions summed over parallel episodes].
    seed : int
    eval_episodes : int
        Greedy evaluation episodes per run.
    env, ppo : mapping, optional
        :class:`rl.simulator.EnvConfig` / PPO configuration overrides.
    """

    steps: int
    seed: int = 0
    eval_episodes: int = 4
    env: Mapping[str, Any] | None = None
    ppo: Mapping[str, Any] | None = None


def train_step(ws: SubjectWorkspace, specs: Sequence[TrainSpec], model: ModelFile, budget: TrainBudget, *,
               workers: int = 2, init_from: Mapping[str, Path] | None = None, command: str = "train",
               progress: Callable[[str], None] | None = None, progress_bars: bool = False) -> dict[str, Path]:
    """Train, evaluate and trace every spec in parallel; commits ``runs/run-<label>-vNNN/`` each.

    ``init_from`` maps a spec's label to a previous run directory its training starts from (a
    warm start, :func:`rl.training.train` ``init_from``; that run's PPO hyper-parameters and seed
    carry on, ``budget.steps`` further steps). ``progress_bars``: the trainers' bars from the workers.
    """

    steps, seed, eval_episodes, env, ppo = budget.steps, budget.seed, budget.eval_episodes, budget.env, budget.ppo
    with contextlib.ExitStack() as stack:
        staged = {}
        jobs = []
        for sp in specs:
            inputs = [model.path] + ([Path(sp.bank)] if sp.bank else []) + [Path(p) for p in sp.extra_inputs]
            prev = (init_from or {}).get(sp.label)
            if prev is not None:
                inputs.append(Path(prev))
            st = stack.enter_context(ws.new_artifact(
                "runs", f"run-{sp.label}", directory=True, inputs=inputs, seed=seed, command=command,
                parameters={"setting": sp.setting if isinstance(sp.setting, (int, type(None)))
                            else sp.setting.to_dict(), "bank": sp.bank, "steps": steps, "eval_episodes": eval_episodes,
                            "env": dict(env or {}), "ppo": dict(ppo or {}),
                            "init_from": None if prev is None else ws.relative(prev)}))
            staged[sp.label] = st
            jobs.append(Job(sp.label, str(st.path), train=TrainPart(
                setting=sp.setting, bank=sp.bank, model=model.model, steps=steps, seed=seed, env=dict(env or {}),
                ppo=dict(ppo or {}), init_from=None if prev is None else str(prev), progress=progress_bars),
                evaluate=EvaluatePart(episodes=eval_episodes), trace=TracePart(seed=seed, model=model.model)))
        n_workers = max(1, min(int(workers), len(jobs)))           # run_jobs starts no more than one per job
        _say(progress, f"  {len(jobs)} run(s) of {steps} steps each, {n_workers} worker(s)")
        results = run_jobs(jobs, workers=n_workers,
                           progress=lambda job, r: _say(progress, f"  trained {job.label} in {r['seconds']:.0f} s"))
        for job, r in zip(jobs, results):
            label = job.label[1:] if job.label.startswith("s") and job.label[1:].isdigit() else job.label
            trace = trace_from_record(r["trace"], subject=ws.subject, setting_label=label)
            write_json_atomic(Path(job.run_dir) / TRACE_JSON, trace.to_dict())
    return {label: st.final_path for label, st in staged.items()}


def run_pipeline(root: str | Path, cfg: PipelineConfig, *, progress: Callable[[str], None] | None = None,
                 command: str = "pipeline", progress_bars: bool = False) -> PipelineResult:
    """Run every step for one subject and return what was committed (``progress_bars``: the trainers')."""
    ws = SubjectWorkspace(root, cfg.subject)
    timings: dict[str, float] = {}
    n_steps = 6

    def step(i: int, name: str) -> float:
        _say(progress, f"[{i}/{n_steps}] {name}")
        return time.perf_counter()

    t = step(1, f"import {len(cfg.recordings)} recording(s) into {ws.dir}")
    recs = import_recordings(ws, cfg.recordings, command=command)
    timings["import"] = time.perf_counter() - t
    t = step(2, "identify the biofeedback and plant sub-models (CasADi)")
    model = ModelFile.read(identify_step(ws, recs, command=command, progress=progress))
    timings["identify"] = time.perf_counter() - t
    _say(progress, f"    -> {model.path}")
    t = step(3, "design the machine PID and human PD banks")
    bank = design_step(ws, model, reward_setting=cfg.bank_reward_setting, options=cfg.design, command=command)
    timings["design"] = time.perf_counter() - t
    _say(progress, f"    -> {bank}")
    specs = [TrainSpec(f"s{s}", setting=s) for s in cfg.settings]
    if cfg.train_bank:
        specs.insert(0, TrainSpec("controllers", setting=cfg.bank_reward_setting, bank=str(bank)))
    t = step(4, f"train and evaluate {len(specs)} run(s): {', '.join(s.label for s in specs)}")
    runs = train_step(ws, specs, model, TrainBudget(cfg.steps, cfg.seed, cfg.eval_episodes, cfg.env, cfg.ppo),
                      workers=cfg.workers, command=command, progress=progress,
                      progress_bars=progress_bars)
    timings["train_evaluate"] = time.perf_counter() - t
    step(5, "evaluation done inside each run (evaluation.json, trace.json)")
    t = step(6, "render the report")
    note = (f"Training budget: {cfg.steps} decisions per run (a short demo budget; the paper trains to "
            f"convergence), seed {cfg.seed}, {cfg.eval_episodes} greedy evaluation episodes.")
    report = report_step(ws, model=model, bank=bank, runs=runs, command=command, budget_note=note)
    timings["report"] = time.perf_counter() - t
    return PipelineResult(ws, recs, model.path, bank, runs, report, timings)


def bundled_data_dir() -> Path:
    """The directory of the bundled study (``data/`` of the repository).

    Found through :mod:`importlib.resources` as the package data ``workbench._data`` (a
    data-only namespace package), so an installed wheel finds it from any working directory. In a
    checkout (an editable install, whose finder does not map a namespace package below a regular
    one, or ``PYTHONPATH=.``) the package is not importable and the checkout's ``data/`` is used.
    """
    try:
        root = resources.files("workbench._data")
    except ModuleNotFoundError:
        return CHECKOUT_DATA_DIR
    return Path(str(root / "README.md")).parent


def bundled_recordings(subject: str = "subject01", data_dir: str | Path | None = None) -> list[Path]:
    """The bundled recording(s) of ``subject`` (``subject01.csv.gz`` etc.).

    ``data_dir`` overrides the directory (default: :func:`bundled_data_dir`).
    """
    d = Path(data_dir) if data_dir is not None else bundled_data_dir()
    found = sorted(p for p in d.glob(f"{subject}*.csv*") if p.name.endswith((".csv", ".csv.gz")))
    if not found:
        raise InputError(f"no bundled recording for {subject!r} (looked for {subject}*.csv[.gz])", path=d)
    return found


__all__ = ["TrainSpec", "TrainBudget", "PipelineConfig", "PipelineResult", "import_recordings", "identify_step", "commit_model", "design_step", "train_step",
           "run_pipeline", "bundled_data_dir", "bundled_recordings"]
