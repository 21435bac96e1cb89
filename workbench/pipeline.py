"""The per-subject pipeline: recordings -> identify -> design -> train -> evaluate -> report.

Every step reads the previous step's artifact from the subject workspace
(:mod:`workbench.workspace`) and commits its own as a new version, with its inputs, parameters
and seed in the manifest. The steps call the project's packages and hold no science of their own:

=========  ==================================================================  =============================
step       does                                                                artifact
=========  ==================================================================  =============================
import     copies the recordings (and their metadata sidecars) in              ``recordings/rec-vNNN.csv.gz``
identify   :func:`identification.identify.identify` (CasADi fits)             ``models/model-vNNN.json`` (+ ``.png``)
design     :func:`identification.design.design_bank` on the identified model  ``banks/bank-vNNN.json``
train      :func:`rl.train.train` per setting (designed bank and/or paper)    ``runs/run-<label>-vNNN/``
evaluate   :func:`rl.evaluate.evaluate_run` + a greedy trace                   inside the run directory
report     :mod:`workbench.report_sections` from the artifacts above           ``reports/report-vNNN/``
=========  ==================================================================  =============================

Training runs are independent and run in up to two worker processes (``spawn``; each sets
``torch.set_num_threads(1)``). Each worker trains, evaluates and records the greedy trace in the
run's staging directory, so a run directory is complete before it is committed and never
written to afterwards (its checksum in the manifest stays valid).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import multiprocessing
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from identification.design import DesignSpec, design_bank
from identification.identify import identify
from identification.recording import sidecar_path
from rl.evaluate import DEFAULT_EVAL_SEED, evaluate_run, evaluate_trainer
from rl.ppo import PPOConfig
from rl.runs import CHECKPOINT, TrainingRun, load_trainer, read_metrics
from rl.simulator import EnvConfig
from rl.train import load_subject, resolve_setting, train
from submodels.errors import ConfigError, InputError
from submodels.io import read_json, write_json_atomic
from submodels.settings import load_setting
from submodels.subject import SubjectModel
from workbench.report import Figure, Report
from workbench.report_sections import (
    bank_section,
    comparison_section,
    fit_replays,
    identification_section,
    provenance_section,
    tables_section,
    training_section,
)
from workbench.report_traces import SessionTrace, simulate_trace
from workbench.workspace import SubjectWorkspace, package_versions, sha256_file

#: Files a run directory holds after :func:`train_policy` (the trainer's files plus ours).
EVALUATION_JSON = "evaluation.json"
TRACE_JSON = "trace.json"
DEFAULT_DATA_DIR = Path(__file__).resolve().parent.parent / "data"


def _say(progress: Callable[[str], None] | None, text: str) -> None:
    if progress is not None:
        progress(text)


# ---------------------------------------------------------------------------------------------
# Training and evaluation (adapters over rl.train / rl.evaluate)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainSpec:
    """One training job of the pipeline.

    Attributes
    ----------
    label : str
        ``"s2"`` for paper setting 2, ``"bank"`` for the designed bank (run directory stem
        ``run-<label>``).
    setting : int, Setting or None
        Paper setting number (with ``bank``: its reward weights and number are used), or a
        ready :class:`submodels.settings.Setting` (without ``bank``).
    bank : str or None
        ``BANK.json`` path.
    extra_inputs : tuple of str
        Further files the run depends on (recorded in the manifest).
    """

    label: str
    setting: Any = None
    bank: str | None = None
    extra_inputs: tuple[str, ...] = ()


def train_policy(*, setting: int | None = None, bank: str | Path | None = None, model: Any = None,
                 out_dir: str | Path, steps: int, seed: int = 0, env: Mapping[str, Any] | None = None,
                 ppo: Mapping[str, Any] | None = None, settings_path: str | None = None,
                 init_from: str | Path | None = None) -> Path:
    """Train both agents into ``out_dir`` (:func:`rl.train.train`); returns the run directory.

    Parameters
    ----------
    setting : int, optional
        Paper setting number (Table 2), or with ``bank`` the setting whose reward is used.
    bank : path, optional
        Designed ``BANK.json``.
    model : SubjectModel, mapping, path or None
        The simulated subject.
    out_dir : path
        New run directory.
    steps : int
        Training budget [decisions summed over the parallel episodes].
    seed : int
    env, ppo : mapping, optional
        :class:`rl.simulator.EnvConfig` / :class:`rl.ppo.PPOConfig` overrides.
    settings_path : str, optional
        Settings file for ``setting`` (default: the paper's Table 2).
    init_from : path, optional
        A previous run directory whose trained networks (``checkpoint.pt``) start this run
        (:func:`warm_start_run`), e.g. retraining after a redesign.
    """
    import torch


    torch.set_num_threads(1)
    if isinstance(model, Mapping):
        model = SubjectModel.from_dict(model, where="model")
    elif isinstance(model, (str, Path)):
        model = SubjectModel.load(model)
    set_arg: Any = setting
    if isinstance(setting, int) and settings_path is not None:
        set_arg = load_setting(int(setting), settings_path)
    cfg = PPOConfig.from_dict({**dict(ppo or {}), "total_steps": int(steps)})
    env_cfg = EnvConfig.from_dict(dict(env or {}))
    out_dir = Path(out_dir)
    if init_from is not None:
        warm_start_run(init_from, out_dir, setting=set_arg, bank=bank, model=model, extra_steps=int(steps),
                       env_config=env_cfg)
        train(out=out_dir, resume=True, progress=False, log=lambda _s: None)
    else:
        train(set_arg, out_dir, model=model, bank=bank, config=cfg, seed=seed, env_config=env_cfg,
              progress=False, log=lambda _s: None)
    return out_dir


def warm_start_run(previous: str | Path, out_dir: str | Path, *, setting: Any = None, bank: str | Path | None = None,
                   model: Any = None, extra_steps: int, env_config: Any = None) -> None:
    """Prepare ``out_dir`` to continue training ``previous``'s networks on a new setting and subject.

    ADAPTER (workbench, issue 6): :func:`rl.train.train` has no "initialise from another run"
    option, so this uses its resume path: it copies ``previous/checkpoint.pt`` (networks,
    optimisers, observation and return normalisers, counters) into ``out_dir`` and writes a
    ``run.json`` (:class:`rl.train.TrainingRun`) that names the *new* setting and subject
    model, the previous PPO configuration with ``total_steps`` raised by ``extra_steps``, and
    the previous counters; ``train(out=out_dir, resume=True)`` then carries on from there.
    The action spaces must match (same bank sizes), which this checks.
    """


    prev = TrainingRun.load(previous)
    src = Path(previous) / CHECKPOINT
    if not src.exists():
        raise InputError("previous run has no checkpoint to start from", path=src)
    new_setting = (resolve_setting(setting, bank) if setting is not None or bank is not None
                   else prev.setting_obj())
    old_setting = prev.setting_obj()
    if len(new_setting.machine_pid) != len(old_setting.machine_pid):
        raise ConfigError(f"the new machine bank has {len(new_setting.machine_pid)} PIDs, the previous policy "
                          f"{len(old_setting.machine_pid)} actions; retrain from scratch instead",
                          column="machine_pid")
    subject = load_subject(model) if model is not None else prev.subject_obj()
    env_cfg = env_config if env_config is not None else EnvConfig.from_dict(dict(prev.env_config))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, out_dir / CHECKPOINT)
    cfg = dataclasses.replace(prev.config, total_steps=prev.global_step + int(extra_steps))
    TrainingRun(run_dir=out_dir, setting=new_setting.to_dict(), subject=subject.to_dict(),
                subject_source=f"SubjectModel '{subject.subject}' (warm start from {previous})",
                bank_source=None if bank is None else str(bank), config=cfg, env_config=env_cfg.to_dict(),
                seed=prev.seed, updates=prev.updates, global_step=prev.global_step, wall_time_s=0.0,
                final_return=prev.final_return, status="running").save()


def evaluate_policy(run_dir: str | Path, *, model: Any = None, episodes: int = 4, seed: int | None = None,
                    env: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate a run greedily (:mod:`rl.evaluate`); returns the table row.

    With ``model`` None the run's own subject is used and ``evaluation.json`` is written into
    the run directory (:func:`rl.evaluate.evaluate_run`); with another model the run is
    evaluated on it and nothing is written.

    Returns
    -------
    dict
        ``value`` (mean greedy episode return [reward units]), ``value_std``,
        ``human_action_mse_n2``, ``tracking_mse_deg2``, ``completion`` (fraction of episodes
        that reached the time limit without a range-of-motion stop), ``episodes``.
    """

    seed = DEFAULT_EVAL_SEED if seed is None else int(seed)
    if model is None:
        ev = evaluate_run(run_dir, episodes=episodes, seed=seed)
    else:
        run, ppo = load_trainer(run_dir)
        sm = SubjectModel.from_dict(model, where="model") if isinstance(model, Mapping) else model
        ev = evaluate_trainer(ppo, run.setting_obj(), subject=sm, env_config=run.env_config_obj(),
                              episodes=episodes, seed=seed, run_dir=str(run_dir))
    return evaluation_row(ev.to_dict())


def evaluation_row(ev: Mapping[str, Any]) -> dict[str, Any]:
    """The table row of an ``evaluation.json`` (``dammrl.evaluation/1``)."""
    eps = ev.get("episodes_table") or []
    completion = (sum(1 for r in eps if not r.get("terminated")) / len(eps)) if eps else None
    return {"value": ev["value"], "value_std": ev.get("value_std"), "human_action_mse_n2": ev["human_action_mse_n2"],
            "tracking_mse_deg2": ev["tracking_mse_deg2"], "completion": completion, "episodes": ev.get("episodes")}


def _train_job(job: Mapping[str, Any]) -> dict[str, Any]:
    """Worker: train, evaluate and record a greedy trace in the staging directory ``job['out']``."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out = Path(job["out"])
    train_policy(setting=job.get("setting"), bank=job.get("bank"), model=job.get("model"), out_dir=out,
                 steps=job["steps"], seed=job["seed"], env=job.get("env"), ppo=job.get("ppo"),
                 init_from=job.get("init_from"))
    row = evaluate_policy(out, episodes=job["episodes"])

    label = job["label"]
    if label.startswith("s") and label[1:].isdigit():
        label = label[1:]
    tr = simulate_trace(out / "actors.json", model=job.get("model"), subject=job.get("subject", ""),
                        setting_label=label, seed=job["seed"])
    write_json_atomic(out / TRACE_JSON, tr.to_dict())
    return {"label": job["label"], "row": row, "seconds": time.perf_counter() - t0}


def run_training_jobs(jobs: Sequence[Mapping[str, Any]], *, workers: int = 2,
                      progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Run :func:`_train_job` for every job, in up to two spawned worker processes."""
    workers = max(1, min(int(workers), 2))
    results: list[Any] = [None] * len(jobs)
    if workers == 1 or len(jobs) == 1:
        for i, j in enumerate(jobs):
            results[i] = _train_job(j)
            _say(progress, f"  trained {j['label']} in {results[i]['seconds']:.0f} s")
        return results
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futs = {pool.submit(_train_job, dict(j)): i for i, j in enumerate(jobs)}
        for fut in cf.as_completed(futs):
            i = futs[fut]
            results[i] = fut.result()
            _say(progress, f"  trained {jobs[i]['label']} in {results[i]['seconds']:.0f} s")
    return results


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
        Parallel training processes (1-2).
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


def import_recordings(ws: SubjectWorkspace, paths: Sequence[str | Path], *, command: str = "import") -> list[Path]:
    """Copy recordings into ``recordings/`` (with their sidecars); an identical file already there is reused."""

    out = []
    known = {a.sha256: ws.dir / a.path for a in ws.artifacts("recordings")}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise InputError("recording not found", path=p)
        digest = sha256_file(p)
        if digest in known:
            out.append(known[digest])
            continue
        side = sidecar_path(p)
        stem = "rec"
        out.append(ws.add_file(p, "recordings", stem, command=command, parameters={"source": str(p)},
                               sidecars={".json": side} if side.is_file() else None))
    return out


def identify_step(ws: SubjectWorkspace, recordings: Sequence[Path], *, command: str = "identify",
                  progress: Callable[[str], None] | None = None) -> Path:
    """Identify the subject's sub-models; commits ``models/model-vNNN.json`` and its fit plot ``.png``."""

    result = identify([str(p) for p in recordings], subject=ws.subject,
                      progress=(lambda s: _say(progress, "    " + s)) if progress else None)
    with ws.new_artifact("models", "model", ".json", inputs=list(recordings), command=command,
                         parameters={"structures": ["fopdt", "sopdt"]}) as st:
        result.save(st.path)
        png = st.path.with_suffix(".png")
        try:
            result.plot(png)
            st.companions[".png"] = png
        except BaseException:
            png.unlink(missing_ok=True)
            raise
    png.unlink(missing_ok=True)
    return st.final_path


def design_step(ws: SubjectWorkspace, model_path: Path, *, reward_setting: int | None = None,
                reward: Any = None, options: Mapping[str, Any] | None = None, command: str = "design") -> Path:
    """Design both banks on the identified model; commits ``banks/bank-vNNN.json``.

    The bank trains under ``reward`` (:class:`submodels.settings.RewardWeights`) or the reward
    of paper setting ``reward_setting``. ``options`` are
    :class:`identification.design.DesignSpec` fields (e.g. ``bank_size``).
    """

    model = SubjectModel.load(model_path)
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
    design = design_bank(model, design=spec, reward=reward, source=ws.relative(model_path))
    with ws.new_artifact("banks", "bank", ".json", inputs=[model_path], command=command,
                         parameters={"reward_setting": reward_setting, "design": spec.to_dict(),
                                     "reward": None if reward is None else dataclasses.asdict(reward)}) as st:
        design.save(st.path)
    return st.final_path


def train_step(ws: SubjectWorkspace, specs: Sequence[TrainSpec], model_path: Path, *, steps: int, seed: int,
               eval_episodes: int, workers: int = 2, env: Mapping[str, Any] | None = None,
               ppo: Mapping[str, Any] | None = None, init_from: Mapping[str, Path] | None = None,
               command: str = "train", progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Train, evaluate and trace every spec in parallel; commits ``runs/run-<label>-vNNN/`` each."""

    model = SubjectModel.load(model_path).to_dict()
    with contextlib.ExitStack() as stack:
        staged = {}
        jobs = []
        for sp in specs:
            inputs = [model_path] + ([Path(sp.bank)] if sp.bank else []) + [Path(p) for p in sp.extra_inputs]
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
            jobs.append({"label": sp.label, "setting": sp.setting, "bank": sp.bank, "model": model,
                         "subject": ws.subject, "out": str(st.path), "steps": steps, "seed": seed,
                         "episodes": eval_episodes, "env": dict(env or {}), "ppo": dict(ppo or {}),
                         "init_from": None if prev is None else str(prev)})
        _say(progress, f"  {len(jobs)} run(s) of {steps} steps each, {min(workers, 2)} worker(s)")
        run_training_jobs(jobs, workers=workers, progress=progress)
    return {label: st.final_path for label, st in staged.items()}


def report_step(ws: SubjectWorkspace, *, model: Path | None, bank: Path | None, runs: Mapping[str, Path],
                title: str | None = None, command: str = "report", extra_sections: Sequence[Any] = (),
                budget_note: str = "") -> Path:
    """Render the report from the artifacts; commits ``reports/report-vNNN/``."""
    report = build_report(ws, model=model, bank=bank, runs=runs, title=title, extra_sections=extra_sections,
                          budget_note=budget_note)
    inputs = [p for p in [model, bank, *runs.values()] if p is not None]
    with ws.new_artifact("reports", "report", directory=True, inputs=inputs, command=command,
                         parameters={"runs": sorted(runs)}) as st:
        report.write(st.path)
    return st.final_path


def build_report(ws: SubjectWorkspace, *, model: Path | None, bank: Path | None, runs: Mapping[str, Path],
                 title: str | None = None, extra_sections: Sequence[Any] = (), budget_note: str = ""):
    """The :class:`workbench.report.Report` of a subject's artifacts (nothing is written)."""

    sections = []
    if model is not None:
        mdata = read_json(model)
        png = model.with_suffix(".png")
        sec = identification_section(mdata, model_label=ws.relative(model))
        if png.is_file():
            sec = dataclasses.replace(sec, figures=(Figure("identification-fits", "Measured vs simulated",
                                                           png.read_bytes(), "the identification result's own "
                                                           "plot: every experiment, validation part shaded"),))
        else:

            recs = [ws.dir / i["path"] for i in ws.artifact(model).inputs]
            sec = identification_section(mdata, fit_replays(mdata, recs), model_label=ws.relative(model))
        sections.append(sec)
    if bank is not None:
        sections.append(bank_section(read_json(bank)))
    metrics: dict[str, list] = {}
    rows, settings, traces = [], {}, []
    for label, rd in runs.items():
        run = TrainingRun.load(rd)
        metrics[f"{label} ({ws.relative(rd)})"] = read_metrics(Path(rd) / "metrics.jsonl")
        key = run.setting.get("number") if label.startswith("s") and label[1:].isdigit() else label
        settings[key] = run.setting
        ev_path = Path(rd) / EVALUATION_JSON
        if ev_path.is_file():
            rows.append({"setting": key, **evaluation_row(read_json(ev_path))})
        tr_path = Path(rd) / TRACE_JSON
        if tr_path.is_file():
            traces.append(SessionTrace.from_dict(read_json(tr_path), where=str(tr_path)))
    if metrics:
        sections.append(training_section(metrics))
    if rows:
        sections.append(tables_section(rows, settings, subject=ws.subject, budget_note=budget_note))
    if traces:
        sections.append(comparison_section(traces))
    sections.extend(extra_sections)
    used = [p for p in [model, bank, *runs.values()] if p is not None]
    arts = [ws.artifact(p).to_dict() for p in used]
    for p in used:
        for inp in ws.artifact(p).inputs:
            if not any(a["path"] == inp["path"] for a in arts):
                with contextlib.suppress(InputError):
                    arts.insert(0, ws.artifact(ws.dir / inp["path"]).to_dict())
    sections.append(provenance_section(arts, versions=package_versions(),
                                       notes=(f"Subject workspace {ws.dir}.",)))
    return Report(title or f"DAMMRL workbench report: subject {ws.subject}", tuple(sections),
                  meta={"subject": ws.subject, "artifacts": arts})


def run_pipeline(root: str | Path, cfg: PipelineConfig, *, progress: Callable[[str], None] | None = None,
                 command: str = "pipeline") -> PipelineResult:
    """Run every step for one subject and return what was committed."""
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
    model = identify_step(ws, recs, command=command, progress=progress)
    timings["identify"] = time.perf_counter() - t
    _say(progress, f"    -> {model}")
    t = step(3, "design the machine PID and human PD banks")
    bank = design_step(ws, model, reward_setting=cfg.bank_reward_setting, options=cfg.design, command=command)
    timings["design"] = time.perf_counter() - t
    _say(progress, f"    -> {bank}")
    specs = [TrainSpec(f"s{s}", setting=s) for s in cfg.settings]
    if cfg.train_bank:
        specs.insert(0, TrainSpec("bank", setting=cfg.bank_reward_setting, bank=str(bank)))
    t = step(4, f"train and evaluate {len(specs)} run(s): {', '.join(s.label for s in specs)}")
    runs = train_step(ws, specs, model, steps=cfg.steps, seed=cfg.seed, eval_episodes=cfg.eval_episodes,
                      workers=cfg.workers, env=cfg.env, ppo=cfg.ppo, command=command, progress=progress)
    timings["train_evaluate"] = time.perf_counter() - t
    step(5, "evaluation done inside each run (evaluation.json, trace.json)")
    t = step(6, "render the report")
    note = (f"Training budget: {cfg.steps} decisions per run (a short demo budget; the paper trains to "
            f"convergence), seed {cfg.seed}, {cfg.eval_episodes} greedy evaluation episodes.")
    report = report_step(ws, model=model, bank=bank, runs=runs, command=command, budget_note=note)
    timings["report"] = time.perf_counter() - t
    return PipelineResult(ws, recs, model, bank, runs, report, timings)


def bundled_recordings(subject: str = "subject01", data_dir: str | Path | None = None) -> list[Path]:
    """The bundled recording(s) of ``subject`` in ``data/`` (``subject01.csv.gz`` etc.)."""
    d = Path(data_dir) if data_dir is not None else DEFAULT_DATA_DIR
    found = sorted(p for p in d.glob(f"{subject}*.csv*") if p.name.endswith((".csv", ".csv.gz")))
    if not found:
        raise InputError(f"no bundled recording for {subject!r} (looked for {subject}*.csv[.gz])", path=d)
    return found


__all__ = ["TrainSpec", "PipelineConfig", "PipelineResult", "train_policy", "warm_start_run", "evaluate_policy",
           "evaluation_row", "run_training_jobs", "import_recordings", "identify_step", "design_step", "train_step",
           "report_step", "build_report", "run_pipeline", "bundled_recordings"]
