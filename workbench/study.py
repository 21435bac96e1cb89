"""The paper's study over subjects as one protocol (``workbench study``).

The paper trained both agents on subject 1 in simulation, tested settings 2, 4, 6 and 8 on 13
subjects, and observed that (a) under the comfort-weighted reward (settings 5-8) the subjects'
results are "quite similar", (b) under the effort-weighted reward (1-4) they vary, and (c)
subject 13, with a much stronger biofeedback reaction, could not complete setting 2, which is
what Step 3 (redesign) is for. :func:`run_study` runs that protocol on any set of recordings
(default: the bundled study) and adds the multiple-model policy trained over a bank of the
*other* subjects' sub-models:

1. **Step 0**: every subject's recordings are identified (:func:`identification.subject_fit.identify`,
   jointly when a subject has several sessions) into ``OUT/models/<subject>.json``; with the own-model
   strategy, the sub-controller banks are designed on each subject's model (:func:`design_stage`,
   ``OUT/controllers/<subject>.json``), and its own-model policies train with its human PD bank
   (:func:`own_setting`).
2. **Folds** (:func:`make_folds`): the subjects, in name order, are dealt round-robin into K
   folds; K = the number of subjects (the default) is leave-one-out. Fold k's model bank
   (:func:`fold_bank`, :func:`identification.bank.build_bank`) clusters the identified models of
   every subject *outside* fold k, so no subject is ever tested on a bank that contains it
   (``OUT/modelbanks/fold<k>.json``).
3. **Training** (:func:`rl.jobs.run_jobs`; resumable run directories): per setting and seed,
   the *single-model* policy on the reference subject's identified model (the paper's subject 1;
   ``OUT/runs/single/seed<S>/s<N>/``, one policy tested on every subject) and, per fold, the
   *multiple-model* policy over the fold's bank (each episode draws a bank member by its
   cluster weight; the agents observe the MMAE posterior over the bank;
   ``OUT/runs/fold<k>/seed<S>/s<N>/``, tested on the fold's subjects). Both get the same
   training steps.
4. **Tests** (:func:`session_task`): each policy on each of its test subjects' identified model:
   ``episodes`` greedy evaluation episodes (:class:`rl.jobs.EvaluatePart`: human action MSE,
   tracking MSE, completion, rest share) and one simulated session
   (:func:`workbench.redesign_loop.simulate_session`, the same seed for every cell) checked against
   the design specification (:func:`workbench.session_spec.check_spec`).
5. **Step 3** (:func:`redesign_task`): every failing (subject, setting, seed) of the best strategy
   (:func:`best_strategy`) goes once through :func:`workbench.redesign_loop.redesign` (re-identify
   from the session keeping the subject's plant and calibration, redesign the banks, retrain from
   the policy, re-check), each in its own workspace ``OUT/redesign/<subject>-s<N>-seed<S>/``; at most
   ``max_redesigns`` of them, the strongest subjects first.

Every stage writes its results as it goes (models, banks, run directories with checkpoints,
one JSON per test and per redesign), so an interrupted study started again with the same
arguments continues where it stopped. The statistics over subjects and the paper's observations
are the pure functions at the end of this module (:func:`across_subjects`, :func:`observations`,
:func:`compare_policies`), on the rows :func:`run_study` collects; the report is
:mod:`workbench.study_report`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from identification.bank import ModelBank, build_bank
from identification.design import design_bank
from identification.subject_fit import identify
from identification.recording import load_sidecar
from rl.jobs import EvaluatePart, Job, TrainPart, run_job, run_jobs
from rl.runs import TrainingRun
from rl.reproduction import FULL_STEPS
from rl.tables import RULES, Estimate, decide, effort_and_comfort
from submodels.errors import InputError
from submodels.model_bank import check_member_weights
from submodels.io import jsonable, read_json, write_json_atomic
from submodels.recording_file import base_name
from submodels.settings import Setting, load_controller_bank, load_setting, load_settings
from submodels.subject import SubjectModel
from workbench.redesign_loop import RetrainOptions, redesign, simulate_session
from workbench.robot.session_log import sidecar_paths
from workbench.session_spec import SessionSpec, check_spec, evaluate_session
from workbench.workspace import SubjectWorkspace, import_recordings, utc_now

STUDY_SCHEMA = "dammrl.subject-study/1"
COMMAND = "workbench study"
SINGLE, MULTIPLE, OWN, FINETUNE = "single-model", "multiple-model", "own-model", "fine-tuned"
#: The strategies for a new subject, in report order: the subject-1 policy (the paper's), the fold's bank
#: policy zero-shot, a policy trained on the subject's own identified model (the Procedure per subject),
#: and the fold's bank policy fine-tuned on the subject's model.
POLICIES = (SINGLE, MULTIPLE, OWN, FINETUNE)
#: ``--strategies`` names of the policies.
STRATEGIES = {"single": SINGLE, "bank": MULTIPLE, "own": OWN, "finetune": FINETUNE}
DEFAULT_SETTINGS = (2, 4, 6, 8)
#: Seed of every test session (the same episode conditions for every policy and subject).
SESSION_SEED = 0
#: Significance level of the test that the effort-weighted results differ between subjects.
ALPHA = 0.05
#: The per-cell quantities the statistics are taken over (evaluation means over the episodes).
QUANTITIES = ("human_action_mse_n2", "tracking_mse_deg2")


# ---------------------------------------------------------------------------------------------
# Budget and plan
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StudyBudget:
    """How much the study trains and tests.

    Attributes
    ----------
    steps : int
        Training budget of every policy [decisions summed over the parallel episodes]; the same
        for the single-model and the multiple-model policies.
    seeds : int
        Training seeds per policy (seeds ``0..seeds-1``).
    folds : int or None
        Folds of subjects (None: leave-one-out, one fold per subject).
    episodes : int
        Greedy evaluation episodes per (policy, subject).
    redesign_steps : int
        Retraining budget of each redesign (a warm start from the failing policy).
    max_redesigns : int or None
        Redesigns run at most (None: every failure of the best strategy, every seed).
    clusters : int
        Representatives per fold's model bank (fewer when the fold's bank has fewer models).
    own_steps : int or None
        Training budget of each own-model policy, per subject (None: ``steps``).
    finetune_steps : int or None
        Fine-tuning budget of each fine-tuned policy, per subject, on top of the bank policy's
        (None: a quarter of ``steps``).
    curve : tuple of int
        Further per-subject budgets [decisions] below those, at which the own-model and fine-tuned
        policies are also tested (their learning curves; each point a warm start from the previous).
    """

    steps: int
    seeds: int
    folds: int | None
    episodes: int
    redesign_steps: int
    max_redesigns: int | None
    clusters: int = 3
    own_steps: int | None = None
    finetune_steps: int | None = None
    curve: tuple[int, ...] = ()

    def per_subject_steps(self, policy: str) -> int:
        """Training decisions spent per new subject by ``policy`` (0 for the policies trained once)."""
        if policy == OWN:
            return int(self.own_steps or self.steps)
        if policy == FINETUNE:
            return int(self.finetune_steps or max(1, self.steps // 4))
        return 0

    @classmethod
    def quick(cls) -> "StudyBudget":
        """``--quick``: 48,000 steps, one seed, three folds, four episodes, at most four redesigns; own-model
        policies 48,000 and fine-tuning 12,000 decisions per subject, curve points at 4,800 and 19,200."""
        return cls(steps=48_000, seeds=1, folds=3, episodes=4, redesign_steps=19_200, max_redesigns=4,
                   own_steps=48_000, finetune_steps=12_000, curve=(4_800, 19_200))

    @classmethod
    def full(cls) -> "StudyBudget":
        """The full study: :data:`rl.reproduction.FULL_STEPS` for the policies trained once, three seeds,
        leave-one-out, every failure redesigned; own-model policies 249,600 and fine-tuning 62,400 decisions per
        subject, with curve points at 19,200, 48,000, 96,000 and 124,800."""
        return cls(steps=FULL_STEPS, seeds=3, folds=None, episodes=16, redesign_steps=48_000, max_redesigns=None,
                   own_steps=249_600, finetune_steps=62_400, curve=(19_200, 48_000, 96_000, 124_800))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class StudyProgress:
    """What :func:`run_study` reports as it goes (a no-op here; the command shows a progress bar).

    ``planned(n, stage)`` when a stage's ``n`` jobs are known (jobs already done count too);
    ``finished(label)`` as each of them ends.
    """

    def planned(self, n: int, stage: str) -> None:
        """``n`` more jobs of ``stage`` will finish."""

    def finished(self, label: str) -> None:
        """Job ``label`` finished."""


#: How a fold's bank policy draws its training episodes by default: an equal share per bank member and two
#: perturbed copies of each within its cluster's spread (the ablation in docs/study.md measured it against
#: cluster weights without copies).
BANK_TRAINING: Mapping[str, Any] = MappingProxyType({"member_weights": "uniform", "perturb": 2})


@dataclass(frozen=True)
class StudyPlan:
    """Everything :func:`run_study` does, fixed before any work (checked arguments).

    ``bank_training``: how the fold's bank policy draws its episodes, ``member_weights`` and ``perturb``
    of :class:`rl.training.TrainOptions` (missing keys: :data:`BANK_TRAINING`).
    """

    out: Path
    recordings: Mapping[str, tuple[str, ...]]
    reference: str
    settings: tuple[int, ...]
    budget: StudyBudget
    folds: tuple[tuple[str, ...], ...]
    spec: SessionSpec
    env: Mapping[str, Any] = field(default_factory=dict)
    ppo: Mapping[str, Any] = field(default_factory=dict)
    workers: int = 2
    backend: str = "local"
    rule: str = "seeds"
    strategies: tuple[str, ...] = POLICIES
    bank_training: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        opts = {**BANK_TRAINING, **dict(self.bank_training)}
        if set(opts) != {"member_weights", "perturb"}:
            raise InputError(f"unknown bank training option(s) {sorted(set(opts) - {'member_weights', 'perturb'})}",
                             column="bank_training")
        check_member_weights(opts["member_weights"], column="--member-weights")
        if not isinstance(opts["perturb"], int) or opts["perturb"] < 0:
            raise InputError(f"must be a whole number >= 0, got {opts['perturb']!r}", column="--perturb")
        object.__setattr__(self, "bank_training", opts)      # frozen: the checked, completed options

    @property
    def subjects(self) -> list[str]:
        return sorted(self.recordings)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.budget.seeds))

    def fold_of(self, subject: str) -> int:
        return next(k for k, f in enumerate(self.folds) if subject in f)


def discover_subjects(data_dir: str | Path) -> dict[str, tuple[str, ...]]:
    """The recordings (``*.csv``, ``*.csv.gz``) of ``data_dir`` grouped by subject.

    A recording's subject is its sidecar's ``subject`` (``NAME.json``), else its base name, so
    ``subject08.csv.gz`` and ``subject08_session2.csv.gz`` (both ``"subject": "subject08"``)
    are one subject identified from two sessions.

    Raises
    ------
    InputError
        No recording in ``data_dir``, or fewer than two subjects.
    """
    d = Path(data_dir)
    if not d.is_dir():
        raise InputError("not a directory", path=d)
    found: dict[str, list[str]] = {}
    for p in sorted(d.iterdir()):
        if p.is_file() and p.name.endswith((".csv", ".csv.gz")):
            name = load_sidecar(p).get("subject") or base_name(p)
            found.setdefault(str(name), []).append(str(p))
    if len(found) < 2:
        raise InputError(f"a study needs recordings of at least two subjects, found {sorted(found)}", path=d)
    return {k: tuple(v) for k, v in sorted(found.items())}


def make_folds(subjects: Sequence[str], folds: int | None = None) -> list[tuple[str, ...]]:
    """The test folds: the subjects in name order dealt round-robin into ``folds`` groups.

    Subject ``i`` (0-based, in name order) is in fold ``i mod K``; ``folds=None`` (or the number
    of subjects) is leave-one-out. Each fold is tested on a bank of the subjects outside it.

    Raises
    ------
    InputError
        Fewer than two subjects, a repeated subject, or ``folds`` outside ``2..len(subjects)``.
    """
    names = sorted(subjects)
    if len(set(names)) != len(names):
        raise InputError(f"repeated subject in {names}", column="subjects")
    k = len(names) if folds is None else int(folds)
    if len(names) < 2 or not 2 <= k <= len(names):
        raise InputError(f"needs 2 to {len(names)} folds for {len(names)} subjects, got {k}", column="--folds")
    return [tuple(names[i::k]) for i in range(k)]


def fold_bank(models: Mapping[str, SubjectModel], tested: Sequence[str], *, clusters: int = 3,
              seed: int = 0) -> ModelBank:
    """The model bank of a fold: :func:`identification.bank.build_bank` over every subject not in ``tested``.

    The bank has ``min(clusters, number of those subjects)`` representatives, labelled by subject.
    """
    train = [n for n in sorted(models) if n not in set(tested)]
    if not train:
        raise InputError(f"fold {list(tested)} leaves no subject for its bank", column="--folds")
    return build_bank([models[n] for n in train], min(int(clusters), len(train)), seed=seed, labels=train)


def plan_study(out: str | Path, recordings: Mapping[str, Sequence[str]], *, budget: StudyBudget,
               settings: Sequence[int] = DEFAULT_SETTINGS, reference: str | None = None,
               spec: SessionSpec | None = None, env: Mapping[str, Any] | None = None,
               ppo: Mapping[str, Any] | None = None, workers: int = 2, backend: str = "local",
               rule: str = "seeds", strategies: Sequence[str] = tuple(STRATEGIES)) -> StudyPlan:
    """Check the study's arguments and fix its plan (nothing is run).

    ``reference`` is the subject whose identified model trains the single-model policy
    (default: ``subject01`` when present, else the first subject in name order). More folds
    than subjects (``--quick``'s 3 on a two-subject study) is leave-one-out. ``strategies``:
    names of :data:`STRATEGIES` (``single``, ``bank``, ``own``, ``finetune``). The bank policy's training
    (:attr:`StudyPlan.bank_training`) is the default; ``dataclasses.replace(plan, bank_training=...)`` sets it.
    """
    recs = {str(k): tuple(str(p) for p in v) for k, v in recordings.items()}
    names = sorted(recs)
    ref = reference or ("subject01" if "subject01" in recs else names[0] if names else None)
    if ref not in recs:
        raise InputError(f"reference subject {ref!r} is not among the subjects {names}", column="--reference")
    known = load_settings()
    bad = [n for n in settings if n not in known]
    if bad or not settings:
        raise InputError(f"unknown setting(s) {bad} (available {sorted(known)})", column="--settings")
    if rule not in RULES:
        raise InputError(f"unknown rule {rule!r} (known: {sorted(RULES)})", column="rule")
    if budget.seeds < 1 or budget.episodes < 1 or budget.steps < 1:
        raise InputError("seeds, episodes and steps must be >= 1", column="budget")
    unknown = [k for k in strategies if k not in STRATEGIES]
    if unknown or not strategies:
        raise InputError(f"unknown strategy {unknown} (known: {', '.join(STRATEGIES)})", column="--strategies")
    chosen = tuple(p for k, p in STRATEGIES.items() if k in set(strategies))
    folds = make_folds(names, budget.folds if budget.folds is None else min(budget.folds, len(names)))
    return StudyPlan(Path(out), recs, ref, tuple(sorted(set(int(n) for n in settings))), budget, tuple(folds),
                     spec or SessionSpec.load(), dict(env or {}), dict(ppo or {}), max(1, int(workers)), backend,
                     rule, chosen)


# ---------------------------------------------------------------------------------------------
# Job functions (module level: picklable for the local workers and Ray)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IdentifyTask:
    """Step 0 of one subject: its recordings identified into ``out`` (skipped when ``out`` exists)."""

    label: str
    subject: str
    recordings: tuple[str, ...]
    out: str


def identify_task(task: IdentifyTask) -> dict[str, Any]:
    """Identify one subject (:func:`identification.subject_fit.identify`); returns ``{"subject", "model"}``."""
    out = Path(task.out)
    if not out.is_file():
        identify(list(task.recordings), subject=task.subject).save(out)
    return {"subject": task.subject, "model": SubjectModel.load(out).to_dict()}


@dataclass(frozen=True)
class DesignTask:
    """Step 0's bank design for one subject: both sub-controller banks designed on its identified model into
    ``out`` (skipped when ``out`` exists)."""

    label: str
    subject: str
    model: Mapping[str, Any]
    out: str


def design_task(task: DesignTask) -> dict[str, Any]:
    """Design one subject's banks (:func:`identification.design.design_bank`); returns ``{"subject",
    "controllers"}`` (the file's path)."""
    out = Path(task.out)
    if not out.is_file():
        model = SubjectModel.from_dict(task.model, where=f"identified model of {task.subject}")
        design_bank(model, include_presets=False, source=f"models/{task.subject}.json").save(out)
    return {"subject": task.subject, "controllers": str(out)}


@dataclass(frozen=True)
class SessionTask:
    """One test: a trained policy on one subject's identified model (see :func:`session_task`)."""

    label: str
    policy: str
    setting: int
    seed: int
    fold: int
    subject: str
    model: Mapping[str, Any]
    run_dir: str
    session_csv: str
    out: str
    episodes: int
    spec: Mapping[str, Any]
    key: PolicyKey | None = None


def session_task(task: SessionTask) -> dict[str, Any]:
    """Evaluate a policy on a subject and check one simulated session against the specification.

    Returns the study's row for the cell (and writes it to ``task.out``; an existing ``out`` is
    returned as it is, which is how an interrupted study resumes): the evaluation means over
    ``task.episodes`` greedy episodes (``human_action_mse_n2`` [N^2], ``tracking_mse_deg2``
    [deg^2], ``completion`` (share of episodes without a mechanical stop), ``rest_fraction``,
    and the per-episode values in ``episode_values``), and the session's spec quantities and
    verdict (``session_*``, ``spec_passed``, ``failing_checks``).
    """
    out = Path(task.out)
    if out.is_file():
        return dict(read_json(out))
    ev = run_job(Job(task.label, task.run_dir, evaluate=EvaluatePart(episodes=task.episodes, model=task.model)))
    ev = ev["evaluation"]
    eps = ev.get("episodes_table") or []
    check = _simulated_check(task)
    s = check.evaluation
    row = {"subject": task.subject, "setting": task.setting, "policy": task.policy, "seed": task.seed,
           "fold": task.fold, "human_action_mse_n2": ev["human_action_mse_n2"],
           "tracking_mse_deg2": ev["tracking_mse_deg2"],
           "completion": sum(1 for r in eps if not r["terminated"]) / len(eps) if eps else None,
           "rest_fraction": (ev.get("behaviour") or {}).get("rest_fraction"),
           "session_human_action_mse_n2": s.human_action_mse_n2,
           "session_human_action_rms_fraction": s.human_action_rms_fraction,
           "session_tracking_mse_deg2": s.tracking_mse_deg2, "session_completion": s.completion,
           "session_safety_trips": s.safety_trips, "spec_passed": check.passed,
           "failing_checks": check.failures, "run_dir": task.run_dir, "session": task.session_csv,
           "episode_values": {q: [r[q] for r in eps] for q in QUANTITIES}}
    write_json_atomic(out, jsonable(row))
    return row


def _simulated_check(task: SessionTask):
    """The task's session simulated afresh (a stale one from an interrupted study is replaced) and checked."""
    csv = Path(task.session_csv)
    for p in (csv, *sidecar_paths(csv)):
        p.unlink(missing_ok=True)
    csv.parent.mkdir(parents=True, exist_ok=True)
    model = SubjectModel.from_dict(task.model, where=f"{task.label}: model")
    simulate_session(Path(task.run_dir) / "actors.json", model, csv, seed=SESSION_SEED)
    spec = SessionSpec(**task.spec)
    ev = evaluate_session(csv, spec, max_pressure_difference_n=model.max_pressure_difference_n)
    return check_spec(dataclasses.replace(ev, source="simulation"), spec)


@dataclass(frozen=True)
class RedesignTask:
    """Step 3 on one failing test session (see :func:`redesign_task`)."""

    label: str
    subject: str
    setting: int
    seed: int
    policy: str
    root: str
    recordings: tuple[str, ...]
    model_path: str
    session_csv: str
    run_dir: str
    spec: Mapping[str, Any]
    steps: int
    eval_episodes: int
    out: str
    before: tuple[str, ...] = ()


def redesign_task(task: RedesignTask) -> dict[str, Any]:
    """Run :func:`workbench.redesign_loop.redesign` once on a failing session, in a workspace of its own.

    The workspace ``task.root`` gets the subject's recordings and identified model (the model
    whose plant and calibration the re-identification keeps); an unfinished one (an
    interrupted study) is started again. A redesign that cannot run (e.g. the session never
    changed the indicator, so there is nothing to re-identify from) is recorded with its reason.
    Returns (and writes to ``task.out``) the outcome: ``before``/``after`` failing checks, the
    re-identified gain, ``passed_after`` and the report's path.
    """
    out = Path(task.out)
    if out.is_file():
        return dict(read_json(out))
    root = Path(task.root)
    if root.exists():
        shutil.rmtree(root)
    ws = SubjectWorkspace(root, task.subject)
    import_recordings(ws, task.recordings, command=COMMAND)
    model = ws.add_file(task.model_path, "models", "model", command=COMMAND,
                        parameters={"identified": "Step 0 of the study"})
    data: dict[str, Any] = {"subject": task.subject, "setting": task.setting, "seed": task.seed, "policy": task.policy,
                            "session": task.session_csv,
                            "run_dir": task.run_dir, "workspace": str(ws.dir), "before": list(task.before)}
    try:
        res = redesign(task.session_csv, root=root, subject=task.subject, spec=SessionSpec(**task.spec),
                       run=task.run_dir, model=model,
                       options=RetrainOptions(steps=task.steps, eval_episodes=task.eval_episodes), command=COMMAND)
    except InputError as exc:
        data.update(outcome="not redesigned", reason=str(exc), passed_after=None)
    else:
        after = res.after
        new = SubjectModel.load(res.model) if res.model is not None else None
        data.update(outcome=("passes after redesign" if after is not None and after.passed else
                             "still fails" if after is not None else "passed before"),
                    before=res.before.failures, after=None if after is None else after.failures,
                    passed_after=None if after is None else after.passed,
                    after_tracking_mse_deg2=None if after is None else after.evaluation.tracking_mse_deg2,
                    after_human_action_rms_fraction=None if after is None else
                    after.evaluation.human_action_rms_fraction,
                    reidentified_gain_n=None if new is None else new.biofeedback.gain_n,
                    report=str(res.report), retrained_run=None if res.run is None else str(res.run))
    write_json_atomic(out, jsonable(data))
    return data


# ---------------------------------------------------------------------------------------------
# The stages
# ---------------------------------------------------------------------------------------------
def _run(plan: StudyPlan, jobs: Sequence[Any], function: Callable[[Any], Any], progress: StudyProgress,
         stage: str) -> list[Any]:
    """``jobs`` on the one job runner (:func:`rl.jobs.run_jobs`), each reported as it finishes."""
    progress.planned(len(jobs), stage)
    if not jobs:
        return []
    return run_jobs(jobs, function, workers=plan.workers, backend=plan.backend,
                    progress=lambda job, _r: progress.finished(job.label))


def identify_stage(plan: StudyPlan, progress: StudyProgress) -> dict[str, SubjectModel]:
    """Step 0 of every subject: ``OUT/models/<subject>.json``; the models by subject."""
    tasks = [IdentifyTask(f"identify/{s}", s, plan.recordings[s], str(plan.out / "models" / f"{s}.json"))
             for s in plan.subjects]
    results = _run(plan, tasks, identify_task, progress, "identify")
    return {r["subject"]: SubjectModel.from_dict(r["model"], where=f"identified model of {r['subject']}")
            for r in results}


def design_stage(plan: StudyPlan, models: Mapping[str, SubjectModel], progress: StudyProgress) -> dict[str, str]:
    """Step 0's bank design of every subject an own-model policy is trained for
    (``OUT/controllers/<subject>.json``, :func:`design_task`); the files by subject (none without ``own``)."""
    if OWN not in plan.strategies:
        return {}
    tasks = [DesignTask(f"design/{s}", s, models[s].to_dict(), str(plan.out / "controllers" / f"{s}.json"))
             for s in plan.subjects]
    return {r["subject"]: r["controllers"] for r in _run(plan, tasks, design_task, progress, "design")}


def own_setting(number: int, controllers: str | Path) -> Setting:
    """Paper setting ``number`` with its human PD bank replaced by the one designed on a subject's model
    (``controllers``, a :func:`design_stage` file): the own-model policy's setting.

    The human PD sub-controllers act through the subject's biofeedback (indicator -> pressure difference ->
    torque), so their gains follow the subject's reaction; the machine PIDs act on the pedal alone and stay the
    setting's, as in Step 3's redesign (:class:`workbench.redesign_loop.RetrainOptions` ``keep_machine_bank``),
    and so does the reward.
    """
    base = load_setting(number)
    return dataclasses.replace(base, human_pd=load_controller_bank(controllers).human_pd, paper_value=None,
                               note=f"setting {number} with the human PD bank designed on the subject's model")


def bank_stage(plan: StudyPlan, models: Mapping[str, SubjectModel]) -> list[dict[str, Any]]:
    """Every fold's model bank (``OUT/modelbanks/fold<k>.json``) of the subjects outside it."""
    banks = []
    for k, tested in enumerate(plan.folds):
        bank = fold_bank(models, tested, clusters=plan.budget.clusters, seed=0)
        path = bank.save(plan.out / "modelbanks" / f"fold{k}.json")
        banks.append({"fold": k, "tested": list(tested), "bank": str(path), "members": bank.members,
                      "representatives": bank.representatives, "weights": [float(w) for w in bank.weights],
                      "gains_n": [float(m.biofeedback.gain_n) for m in bank.models]})
    return banks


class PolicyKey(NamedTuple):
    """One trained policy of the study: strategy, fold (-1 for the single-model policy), seed, setting, and
    the subject it was trained for (None for the policies trained once and tested on several subjects)."""

    policy: str
    fold: int
    seed: int
    setting: int
    subject: str | None = None
    #: A learning-curve point below the strategy's budget: its decisions per new subject (None: the budget).
    point: int | None = None

    def relative(self) -> Path:
        """The run directory under ``OUT/runs/`` (and the sessions' and tests' directory under theirs)."""
        where = {SINGLE: Path("single"), MULTIPLE: Path(f"fold{self.fold}"), OWN: Path("own") / str(self.subject),
                 FINETUNE: Path("finetune") / str(self.subject)}[self.policy]
        rel = where / f"seed{self.seed}" / f"s{self.setting}"
        return rel if self.point is None else rel / f"d{self.point}"


def _train(plan: StudyPlan, parts: Sequence[tuple[PolicyKey, TrainPart]], progress: StudyProgress) -> None:
    jobs = [Job(f"train/{k.relative().as_posix()}", str(plan.out / "runs" / k.relative()), train=part)
            for k, part in parts]
    _run(plan, jobs, run_job, progress, "train")


def curve_points(budget: StudyBudget, policy: str) -> list[int]:
    """The per-subject budgets at which ``policy`` is trained and tested: ``budget.curve`` below its budget, then
    the budget itself (one point for the policies trained once)."""
    final = budget.per_subject_steps(policy)
    if final == 0:
        return [0]
    return sorted({int(p) for p in budget.curve if 0 < int(p) < final} | {final})


def _warm_part(prev_dir: str, model: Mapping[str, Any], steps: int) -> TrainPart:
    """A run that starts from ``prev_dir``'s last checkpoint and trains ``steps`` more on ``model``, in the
    previous run's environment (its observation, the MMAE posterior over a bank included)."""
    return TrainPart(model=model, steps=steps, init_from=prev_dir, env=TrainingRun.load(prev_dir).env_config,
                     resume=True)


def train_stage(plan: StudyPlan, models: Mapping[str, SubjectModel], banks: Sequence[Mapping[str, Any]],
                progress: StudyProgress, controllers: Mapping[str, str] | None = None) -> dict[PolicyKey, str]:
    """Train every policy of the plan's strategies (resumable); their run directories by :class:`PolicyKey`.

    An own-model policy trains on its subject's identified model with the human PD bank designed on that model
    (``controllers``, :func:`design_stage`; :func:`own_setting`); the other strategies on the setting's banks.

    Training goes in rounds, each run starting from one finished in an earlier round: first the
    single-model, bank (also when only the fine-tuned policies are tested: they start from them) and
    the own-model policies' first curve point; each further curve point of a subject's own-model or
    fine-tuned policy is a warm start (:func:`_warm_part`) from its previous point, and the first
    fine-tuned point from the fold's bank policy, so a learning curve costs its largest budget once.
    """
    rounds: list[list[tuple[PolicyKey, Callable[[], TrainPart]]]] = []

    def at(r: int) -> list[tuple[PolicyKey, Callable[[], TrainPart]]]:
        while len(rounds) <= r:
            rounds.append([])
        return rounds[r]

    def runs_dir(key: PolicyKey) -> str:
        return str(plan.out / "runs" / key.relative())

    ref = models[plan.reference].to_dict()
    common = {"ppo": plan.ppo, "env": plan.env, "resume": True}
    for seed in plan.seeds:
        for n in plan.settings:
            if SINGLE in plan.strategies:
                at(0).append((PolicyKey(SINGLE, -1, seed, n), functools.partial(
                    TrainPart, setting=n, model=ref, steps=plan.budget.steps, seed=seed, **common)))
            if MULTIPLE in plan.strategies or FINETUNE in plan.strategies:
                at(0).extend((PolicyKey(MULTIPLE, b["fold"], seed, n), functools.partial(
                    TrainPart, setting=n, model_bank=b["bank"], steps=plan.budget.steps, seed=seed,
                    **plan.bank_training, **common))
                    for b in banks)
            for policy in (OWN, FINETUNE):
                if policy not in plan.strategies:
                    continue
                points = curve_points(plan.budget, policy)
                for s in plan.subjects:
                    model, fold = models[s].to_dict(), plan.fold_of(s)
                    prev = runs_dir(PolicyKey(MULTIPLE, fold, seed, n)) if policy == FINETUNE else None
                    for i, p in enumerate(points):
                        key = PolicyKey(policy, fold, seed, n, s, None if p == points[-1] else p)
                        steps = p - (points[i - 1] if i else 0)
                        setting = own_setting(n, controllers[s]) if policy == OWN and controllers else n
                        make = (functools.partial(_warm_part, prev, model, steps) if prev is not None else
                                functools.partial(TrainPart, setting=setting, model=model, steps=steps, seed=seed,
                                                  **common))
                        at(i + (policy == FINETUNE)).append((key, make))
                        prev = runs_dir(key)
    dirs: dict[PolicyKey, str] = {}
    for jobs in rounds:
        _train(plan, [(k, make()) for k, make in jobs], progress)
        dirs.update({k: runs_dir(k) for k, _ in jobs})
    return {k: d for k, d in dirs.items() if k.policy in plan.strategies}


def sessions_stage(plan: StudyPlan, models: Mapping[str, SubjectModel],
                   runs: Mapping[PolicyKey, str], progress: StudyProgress) -> list[dict[str, Any]]:
    """Every policy on each of its test subjects (:func:`session_task`); the rows in a fixed order."""
    tasks = []
    for key, run_dir in runs.items():
        tested = (plan.subjects if key.policy == SINGLE else plan.folds[key.fold] if key.policy == MULTIPLE
                  else [key.subject])
        for s in tested:
            rel = key.relative() / s
            tasks.append(SessionTask(f"test/{rel.as_posix()}", key.policy, key.setting, key.seed, plan.fold_of(s),
                                     s, models[s].to_dict(), run_dir, str(plan.out / "sessions" / f"{rel}.csv"),
                                     str(plan.out / "tests" / f"{rel}.json"), plan.budget.episodes,
                                     plan.spec.to_dict(), key))
    rows = _run(plan, tasks, session_task, progress, "test")
    gains = {s: float(m.biofeedback.gain_n) for s, m in models.items()}
    for r, key in zip(rows, [t.key for t in tasks]):
        r["gain_n"] = gains[r["subject"]]
        r["per_subject_steps"] = plan.budget.per_subject_steps(key.policy) if key.point is None else key.point
        r["curve_point"] = key.point is not None
    return sorted(rows, key=lambda r: (r["subject"], r["setting"], POLICIES.index(r["policy"]), r["seed"],
                                       r["per_subject_steps"]))


def best_strategy(rows: Sequence[Mapping[str, Any]]) -> str:
    """The policy with the fewest failing cells over every seed (ties: the earlier in :data:`POLICIES`)."""
    present = [p for p in POLICIES if any(r["policy"] == p for r in rows)]
    if not present:
        return SINGLE
    return min(present, key=lambda p: (sum(1 for r in rows if r["policy"] == p and not r["spec_passed"]),
                                       POLICIES.index(p)))


def redesign_candidates(rows: Sequence[Mapping[str, Any]], max_redesigns: int | None, policy: str = SINGLE
                        ) -> tuple[list[Mapping[str, Any]], list[Mapping[str, Any]]]:
    """The failing cells of ``policy`` in every seed, strongest identified gain first: (run, skipped).

    ``max_redesigns`` (None: no limit) splits them into those redesigned and those left out.
    """
    failing = [r for r in rows if r["policy"] == policy and not r["spec_passed"]]
    failing.sort(key=lambda r: (-abs(r["gain_n"]), r["setting"], r["subject"], r["seed"]))
    n = len(failing) if max_redesigns is None else max(0, int(max_redesigns))
    return failing[:n], failing[n:]


def redesign_stage(plan: StudyPlan, rows: Sequence[Mapping[str, Any]], progress: StudyProgress
                   ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Step 3 on the failing cells of the best strategy (:func:`best_strategy`, :func:`redesign_candidates`);
    outcomes, and the cells left out."""
    policy = best_strategy(rows)
    chosen, skipped = redesign_candidates(rows, plan.budget.max_redesigns, policy)
    tasks = []
    for r in chosen:
        label = f"{r['subject']}-s{r['setting']}-seed{r['seed']}"
        tasks.append(RedesignTask(f"redesign/{label}", r["subject"], r["setting"], r["seed"], policy,
                                  str(plan.out / "redesign" / label), plan.recordings[r["subject"]],
                                  str(plan.out / "models" / f"{r['subject']}.json"), r["session"], r["run_dir"],
                                  plan.spec.to_dict(), plan.budget.redesign_steps, plan.budget.episodes,
                                  str(plan.out / "redesign" / f"{label}.json"), tuple(r["failing_checks"])))
    done = _run(plan, tasks, redesign_task, progress, "redesign")
    left = [{"subject": r["subject"], "setting": r["setting"], "seed": r["seed"], "policy": policy,
             "outcome": "not redesigned",
             "reason": f"over the limit of {plan.budget.max_redesigns} redesigns", "before": r["failing_checks"],
             "passed_after": None} for r in skipped]
    return done, left


def run_study(plan: StudyPlan, *, progress: StudyProgress | None = None,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the study's stages (module docstring) and return the study record (``dammrl.subject-study/1``).

    The record holds the plan, the identified models, the folds' banks, one row per (subject,
    setting, policy, seed) (:func:`session_task`), the redesign outcomes, the wall-clock time
    of each stage and the machine's load average before and after (:func:`os.getloadavg`);
    :func:`workbench.study_report.write_study_report` adds the statistics and writes the report.
    """
    say = log or (lambda _s: None)
    bar = progress or StudyProgress()
    timings: dict[str, float] = {}
    load_start, t_start = list(os.getloadavg()), time.perf_counter()

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        t = time.perf_counter()
        out = fn()
        timings[name] = time.perf_counter() - t
        say(f"{name}: {timings[name]:.0f} s")
        return out

    say(f"{len(plan.subjects)} subjects, {len(plan.folds)} folds, settings {list(plan.settings)}, "
        f"{plan.budget.seeds} seed(s), {plan.budget.steps} steps per policy")
    models = timed("identify", lambda: identify_stage(plan, bar))
    banks = timed("banks", lambda: bank_stage(plan, models))
    controllers = timed("design", lambda: design_stage(plan, models, bar))
    runs = timed("train", lambda: train_stage(plan, models, banks, bar, controllers))
    tested = timed("test", lambda: sessions_stage(plan, models, runs, bar))
    rows = [r for r in tested if not r["curve_point"]]
    curve_rows = [r for r in tested if r["curve_point"]]
    redesigns, left = timed("redesign", lambda: redesign_stage(plan, rows, bar))
    return {"schema": STUDY_SCHEMA, "created_utc": utc_now(), "command": COMMAND,
            "subjects": {s: {"recordings": list(plan.recordings[s]), "model": str(plan.out / "models" / f"{s}.json"),
                             "fold": plan.fold_of(s), "structure": models[s].biofeedback.structure,
                             "biofeedback": models[s].biofeedback.to_dict()["params"],
                             "gain_n": float(models[s].biofeedback.gain_n),
                             "max_pressure_difference_n": models[s].max_pressure_difference_n}
                         for s in plan.subjects},
            "reference": plan.reference, "settings": list(plan.settings), "seeds": plan.seeds,
            "strategies": list(plan.strategies), "bank_training": dict(plan.bank_training),
            "per_subject_steps": {p: plan.budget.per_subject_steps(p) for p in plan.strategies},
            "budget": plan.budget.to_dict(), "spec": plan.spec.to_dict(), "env": dict(plan.env),
            "ppo": dict(plan.ppo), "workers": plan.workers, "backend": plan.backend, "rule": plan.rule,
            "folds": banks, "controllers": controllers, "rows": rows, "curve_rows": curve_rows,
            "redesigns": redesigns + left,
            "timings_s": timings,
            "wall_time_s": time.perf_counter() - t_start,
            "load_average": {"start": load_start, "end": list(os.getloadavg()), "cpus": os.cpu_count()}}


# ---------------------------------------------------------------------------------------------
# Statistics over subjects (pure: unit-tested on hand-made tables)
# ---------------------------------------------------------------------------------------------
def coefficient_of_variation(values: Sequence[float]) -> float | None:
    """Sample standard deviation (``ddof=1``) over the mean; None with fewer than two values or a zero mean."""
    v = np.asarray([float(x) for x in values], dtype=float)
    if v.size < 2 or not np.all(np.isfinite(v)) or v.mean() == 0:
        return None
    return float(v.std(ddof=1) / abs(v.mean()))


def _by_seed(rows: Sequence[Mapping[str, Any]], policy: str, setting: int, quantity: str) -> dict[int, list[float]]:
    """``{seed: [value of each subject]}`` of one policy and setting (None values left out)."""
    out: dict[int, list[float]] = {}
    for r in rows:
        if r["policy"] == policy and r["setting"] == setting and r.get(quantity) is not None:
            out.setdefault(r["seed"], []).append(float(r[quantity]))
    return dict(sorted(out.items()))


def across_subjects(rows: Sequence[Mapping[str, Any]], quantity: str) -> dict[tuple[str, int], dict[str, Any]]:
    """Per (policy, setting): the across-subject mean and coefficient of variation of ``quantity``.

    Each is taken within a seed over the subjects, then summarised over seeds as an
    :class:`rl.tables.Estimate` (``mean``, ``cv``; ``cv`` None where a seed has fewer than two
    subjects); ``per_seed_cv`` lists the seeds' values and ``subjects`` the count per seed.
    """
    out: dict[tuple[str, int], dict[str, Any]] = {}
    keys = sorted({(r["policy"], r["setting"]) for r in rows}, key=lambda k: (k[1], POLICIES.index(k[0])))
    for policy, n in keys:
        seeds = _by_seed(rows, policy, n, quantity)
        if not seeds:
            continue
        cvs = [coefficient_of_variation(v) for v in seeds.values()]
        out[(policy, n)] = {"mean": Estimate.of([float(np.mean(v)) for v in seeds.values()]),
                            "cv": None if any(c is None for c in cvs) else Estimate.of(cvs),
                            "per_seed_cv": cvs, "subjects": [len(v) for v in seeds.values()]}
    return out


@dataclass(frozen=True)
class Observation:
    """One of the paper's observations as measured: its claim, verdict and the numbers behind it."""

    id: str
    claim: str
    verdict: str
    evidence: str
    paper: str = ""
    values: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def spread_observation(rows: Sequence[Mapping[str, Any]], quantity: str, groups: tuple[list[int], list[int]], *,
                       policy: str = SINGLE, rule: str = "seeds") -> Observation:
    """(a): the across-subject CV under the comfort-weighted settings is smaller than under the effort-weighted.

    Per seed, ``d = mean CV(effort settings) - mean CV(comfort settings)``; decided over seeds by
    :func:`rl.tables.decide` (``holds`` when ``d > 0``).
    """
    effort, comfort = groups
    stats = across_subjects(rows, quantity)
    claim = (f"{policy} policy, {quantity}: the spread across subjects (CV) under the comfort-weighted settings "
             f"{comfort} is smaller than under the effort-weighted settings {effort}")
    cv = {n: stats[(policy, n)]["per_seed_cv"] for n in effort + comfort if (policy, n) in stats}
    if len(cv) < len(effort + comfort) or any(c is None for v in cv.values() for c in v):
        return Observation("a", claim, "not tested", "needs two or more subjects in every setting")
    d = [float(np.mean([cv[n][i] for n in effort]) - np.mean([cv[n][i] for n in comfort]))
         for i in range(len(next(iter(cv.values()))))]
    text = "; ".join(f"setting {n}: CV {Estimate.of(cv[n]).text('.3g')}" for n in effort + comfort)
    return Observation("a", claim, decide(d, rule), f"{text}; effort minus comfort CV {Estimate.of(d).text('.3g')}",
                       paper="holds (quite similar results under 5-8)",
                       values={"cv": {str(n): cv[n] for n in cv}, "difference": d})


def subject_effect(rows: Sequence[Mapping[str, Any]], quantity: str, settings: Sequence[int], *,
                   policy: str = SINGLE) -> dict[int, list[tuple[float, float] | None]]:
    """Per setting and seed, the one-way ANOVA of the per-episode ``quantity`` across subjects: ``(F, p)``.

    The subjects are the groups and their evaluation episodes the replicates
    (:func:`scipy.stats.f_oneway`); None where a subject has fewer than two episodes or there is
    one subject. A small ``p`` says that the subjects differ by more than episode-to-episode noise.
    """
    from scipy.stats import f_oneway

    out: dict[int, list[tuple[float, float] | None]] = {}
    for n in settings:
        per_seed: dict[int, list[list[float]]] = {}
        for r in rows:
            if r["policy"] == policy and r["setting"] == n:
                per_seed.setdefault(r["seed"], []).append(list((r.get("episode_values") or {}).get(quantity, [])))
        res: list[tuple[float, float] | None] = []
        for _seed, groups in sorted(per_seed.items()):
            if len(groups) < 2 or min(len(g) for g in groups) < 2:
                res.append(None)
                continue
            if all(np.ptp(g) == 0 for g in groups):  # no episode noise at all: any difference is a subject effect
                differ = len({g[0] for g in groups}) > 1
                res.append((math.inf if differ else math.nan, 0.0 if differ else 1.0))
                continue
            f = f_oneway(*groups)
            res.append((float(f.statistic), float(f.pvalue)))
        out[n] = res
    return out


def variation_observation(rows: Sequence[Mapping[str, Any]], quantity: str, groups: tuple[list[int], list[int]],
                          *, policy: str = SINGLE, alpha: float = ALPHA) -> Observation:
    """(b): under the effort-weighted settings the subjects' results differ (ANOVA ``p < alpha`` everywhere).

    ``holds`` when every effort-weighted setting and seed has ``p < alpha``, ``reversed`` when
    none has, else ``mixed``; the comfort-weighted settings' tests are reported beside them.
    """
    effort, comfort = groups
    tests = subject_effect(rows, quantity, effort + comfort, policy=policy)
    claim = (f"{policy} policy, {quantity}: under the effort-weighted settings {effort} the subjects' results "
             f"differ by more than episode noise (one-way ANOVA over subjects, p < {alpha:g})")
    eff = [t for n in effort for t in tests.get(n, [])]
    if not eff or any(t is None for t in eff):
        return Observation("b", claim, "not tested", "needs two or more subjects and episodes per cell")
    sig = [t[1] < alpha for t in eff]
    verdict = "holds" if all(sig) else "reversed" if not any(sig) else "mixed"
    text = "; ".join(f"setting {n}: " + ", ".join("-" if t is None else f"F {t[0]:.3g}, p {t[1]:.2g}" for t in ts)
                     for n, ts in tests.items())
    return Observation("b", claim, verdict, text, paper="holds (results vary under 1-4)",
                       values={str(n): ts for n, ts in tests.items()})


def strongest_subject_observation(rows: Sequence[Mapping[str, Any]], setting: int, *, reference: str,
                                  redesigns: Sequence[Mapping[str, Any]] = ()) -> Observation:
    """(c): the subject with the largest identified gain fails ``setting`` with the single-model policy.

    Per seed +1 when its session fails the specification and -1 when it passes, decided by
    :func:`rl.tables.decide` (``holds``: fails in every seed; ``reversed``: passes in every seed);
    the evidence names the failing checks, the reference subject's verdict and the redesign.
    """
    cells = [r for r in rows if r["policy"] == SINGLE and r["setting"] == setting]
    if not cells:
        return Observation("c", f"the strongest subject fails setting {setting}", "not tested",
                           f"setting {setting} is not in the study")
    top = max(cells, key=lambda r: abs(r["gain_n"]))["subject"]
    mine = sorted((r for r in cells if r["subject"] == top), key=lambda r: r["seed"])
    ref = sorted((r for r in cells if r["subject"] == reference), key=lambda r: r["seed"])
    claim = (f"{top} (largest identified gain, {mine[0]['gain_n']:.3g} N per indicator unit) fails setting "
             f"{setting} with the policy trained on {reference}")

    def said(r: Mapping[str, Any]) -> str:
        return (f"seed {r['seed']}: " + ("passes" if r["spec_passed"] else "FAILS " + "; ".join(r["failing_checks"]))
                + f" (tracking {r['session_tracking_mse_deg2']:.3g} deg^2, effort "
                f"{r['session_human_action_rms_fraction']:.3g} of dp_max)")
    text = f"{top}: " + " | ".join(said(r) for r in mine)
    text += f". {reference}: " + " | ".join(said(r) for r in ref)
    red = [d for d in redesigns if d["subject"] == top and d["setting"] == setting]
    if red:
        text += f". Redesign: {red[0]['outcome']}" + (f" ({red[0]['reason']})" if red[0].get("reason") else "")
        if red[0].get("after") is not None:
            text += " (" + ("; ".join(red[0]["after"]) or "every check passes") + ")"
    return Observation("c", claim, decide([1.0 if not r["spec_passed"] else -1.0 for r in mine]), text,
                       paper="holds (subject 13 could not complete setting 2)",
                       values={"subject": top, "reference": reference, "setting": setting})


def observations(study: Mapping[str, Any]) -> list[Observation]:
    """The paper's observations (a)-(c) on a study record (:func:`run_study`), for both quantities."""
    rows, rule = study["rows"], study.get("rule", "seeds")
    if not any(r["policy"] == SINGLE for r in rows):
        return [Observation(k, f"observation ({k}) of the paper, on the single-model policy", "not tested",
                            "the study ran without the single-model strategy") for k in "abc"]
    settings = load_settings()
    groups = effort_and_comfort({n: settings[n] for n in study["settings"]})
    out: list[Observation] = []
    for q in QUANTITIES:
        if groups is None:
            out.append(Observation("a", f"{q}: comfort-weighted spread below effort-weighted", "not tested",
                                   "needs settings under both the effort- and the comfort-weighted reward"))
            continue
        out.append(spread_observation(rows, q, groups, rule=rule))
    for q in QUANTITIES:
        if groups is not None:
            out.append(variation_observation(rows, q, groups))
    setting = 2 if 2 in study["settings"] else (groups[0][0] if groups else study["settings"][0])
    out.append(strongest_subject_observation(rows, setting, reference=study["reference"],
                                             redesigns=study.get("redesigns", ())))
    return out


def learning_curves(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Each policy's pass rate and worst-cell tracking MSE against its training decisions per new subject.

    ``rows``: the study's rows and curve rows together (each with ``per_subject_steps``; a row without it
    counts 0). Per policy, one point per budget in increasing order: ``decisions_per_subject``, per seed the
    share of its cells passing the specification (``pass_rate``) and the largest evaluation tracking MSE
    over its cells [deg^2] (``worst_tracking_mse_deg2``), each with its :class:`rl.tables.Estimate` over seeds
    (``*_estimate``), and the cells per seed.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for p in POLICIES:
        mine = [r for r in rows if r["policy"] == p]
        points = []
        for d in sorted({int(r.get("per_subject_steps") or 0) for r in mine}):
            at = [r for r in mine if int(r.get("per_subject_steps") or 0) == d]
            seeds = sorted({r["seed"] for r in at})
            rate = [float(np.mean([bool(r["spec_passed"]) for r in at if r["seed"] == s])) for s in seeds]
            worst = [max(float(r["tracking_mse_deg2"]) for r in at if r["seed"] == s) for s in seeds]
            points.append({"decisions_per_subject": d, "seeds": seeds, "pass_rate": rate,
                           "pass_rate_estimate": Estimate.of(rate).to_dict(), "worst_tracking_mse_deg2": worst,
                           "worst_tracking_estimate": Estimate.of(worst).to_dict() if all(map(math.isfinite, worst))
                           else None, "cells_per_seed": len(at) // max(1, len(seeds))})
        if points:
            out[p] = points
    return out


def chosen_budget(points: Sequence[Mapping[str, Any]]) -> int | None:
    """Where a learning curve stops improving: the smallest budget whose mean pass rate is within one cell of
    the curve's best (None for an empty curve)."""
    if not points:
        return None
    means = [pt["pass_rate_estimate"]["mean"] for pt in points]
    cell = 1.0 / max(1, max(pt["cells_per_seed"] for pt in points))
    return next(pt["decisions_per_subject"] for pt, m in zip(points, means) if m >= max(means) - cell - 1e-12)


def compare_policies(rows: Sequence[Mapping[str, Any]], rule: str = "seeds") -> dict[str, Any]:
    """The strategies side by side: spec failures, pass rates and worst-subject tracking MSE, per setting and seed.

    ``failures``: per seed the failing sessions of each policy present over every subject and setting,
    and the verdict of "the multiple-model policy has no more failures than the single-model one"
    (``holds`` when true in every seed, ``reversed`` when false in every seed, else ``mixed``; ``not
    tested`` without both). ``pass_rate``: per policy the share of its cells passing, per seed and as an
    :class:`rl.tables.Estimate` over seeds. ``worst_tracking``: per setting, per seed the largest
    evaluation tracking MSE over the subjects [deg^2] of each policy, and the verdict of "the
    multiple-model policy's is lower" (:func:`rl.tables.decide`).
    """
    seeds = sorted({r["seed"] for r in rows})
    present = [p for p in POLICIES if any(r["policy"] == p for r in rows)]
    both = SINGLE in present and MULTIPLE in present
    fails = {p: [sum(1 for r in rows if r["policy"] == p and r["seed"] == s and not r["spec_passed"]) for s in seeds]
             for p in present}
    cells = {p: [sum(1 for r in rows if r["policy"] == p and r["seed"] == s) for s in seeds] for p in present}
    ok = [m <= s for s, m in zip(fails[SINGLE], fails[MULTIPLE])] if both else []
    verdict = ("not tested" if not both else "holds" if all(ok) else "reversed" if not any(ok) else "mixed")
    rates = {}
    for p in present:
        per = [(c - f) / c for f, c in zip(fails[p], cells[p]) if c]
        rates[p] = {"per_seed": per, "cells": cells[p], **(Estimate.of(per).to_dict() if per else {})}
    out: dict[str, Any] = {"seeds": seeds, "policies": present, "failures": {**fails, "verdict": verdict},
                           "pass_rate": rates, "worst_tracking": {}}
    for n in sorted({r["setting"] for r in rows}):
        worst = {p: [max(_by_seed(rows, p, n, "tracking_mse_deg2").get(s, [math.nan])) for s in seeds]
                 for p in present}
        per = {p: [sum(1 for r in rows if r["policy"] == p and r["setting"] == n and r["seed"] == s
                       and not r["spec_passed"]) for s in seeds] for p in present}
        d = [a - b for a, b in zip(worst[SINGLE], worst[MULTIPLE])] if both else [math.nan]
        out["worst_tracking"][n] = {**worst, "failures": per,
                                    "verdict": decide(d, rule) if all(math.isfinite(x) for x in d) else "not tested"}
    return out


__all__ = ["STUDY_SCHEMA", "SINGLE", "MULTIPLE", "OWN", "FINETUNE", "POLICIES", "STRATEGIES", "PolicyKey", "DEFAULT_SETTINGS", "QUANTITIES", "StudyBudget",
           "StudyProgress", "StudyPlan", "discover_subjects", "make_folds", "fold_bank", "plan_study",
           "IdentifyTask", "identify_task", "SessionTask", "session_task", "RedesignTask", "redesign_task",
           "identify_stage", "bank_stage", "train_stage", "sessions_stage", "best_strategy", "redesign_candidates",
           "redesign_stage",
           "run_study", "coefficient_of_variation", "across_subjects", "Observation", "spread_observation",
           "subject_effect", "variation_observation", "strongest_subject_observation", "observations",
           "curve_points", "learning_curves", "chosen_budget",
           "compare_policies"]
