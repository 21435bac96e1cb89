"""A new patient after Step 0: recording -> identify -> fine-tune a stored bank policy -> check -> deployable.

The multiple-model design pays off when a new patient needs little training: a policy trained
once over a bank of other subjects' sub-models (``workbench train --model-bank``, or a fold's
policy of ``workbench study``) is warm-started on the new patient's identified model for a small
budget, checked against the design specification in a simulated session, and handed to
``workbench deploy``. :func:`new_patient` runs that path in the patient's workspace:

1. the recordings are imported and identified (:func:`workbench.pipeline.identify_step`);
2. the stored policy is fine-tuned on the identified model (:func:`workbench.pipeline.train_step`
   with ``init_from``: the policy's networks, normalisers and optimiser state carry on, and so do
   its banks and its observation, the MMAE posterior over its bank included);
3. the fine-tuned actors run one simulated session on the identified model
   (:func:`workbench.redesign_loop.simulate_step`), checked against the specification
   (:func:`workbench.redesign_loop.check_simulated`);
4. a failing check goes through Step 3 (:func:`workbench.redesign_loop.redesign`, at most
   ``max_redesigns`` times), each redesign checked the same way.

The run directory of the policy that passed (or of the last attempt) holds ``actors.json``, ready
for ``workbench deploy``; ``new-patient.json`` in the workspace's ``reports/`` records every stage
with its wall time.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from rl.runs import ACTORS, TrainingRun
from submodels.errors import InputError
from submodels.io import write_json_atomic
from submodels.subject import ModelFile
from workbench import pipeline
from workbench.redesign_loop import RetrainOptions, check_simulated, redesign, simulate_step
from workbench.session_spec import SessionSpec, SpecCheck
from workbench.workspace import SubjectWorkspace, import_recordings

SCHEMA = "dammrl.new-patient/1"
COMMAND = "workbench new-patient"


@dataclass(frozen=True)
class NewPatientOptions:
    """How :func:`new_patient` fine-tunes and checks.

    Attributes
    ----------
    steps : int
        Fine-tuning budget [decisions summed over parallel episodes], on top of the stored policy's.
    seed : int
        Seed of the simulated check session (the fine-tuning keeps the stored run's seed).
    eval_episodes : int
        Greedy evaluation episodes of the fine-tuned run.
    max_redesigns : int
        Step 3 rounds at most when the check fails (0: none).
    redesign_steps : int
        Retraining budget of each redesign.
    """

    steps: int = 19_200
    seed: int = 0
    eval_episodes: int = 4
    max_redesigns: int = 1
    redesign_steps: int = 19_200


@dataclass
class NewPatientResult:
    """What :func:`new_patient` made (paths inside the subject workspace).

    Attributes
    ----------
    model : Path
        The identified model.
    run : Path
        The run whose ``actors.json`` is to be deployed (the last one checked).
    check : SpecCheck
        Its simulated session against the specification.
    stages : list of dict
        Each stage with its wall time [s] (``{"stage", "seconds", ...}``).
    summary : Path
        ``reports/new-patient-vNNN.json``.
    """

    model: Path
    run: Path
    check: SpecCheck
    stages: list[dict[str, Any]] = field(default_factory=list)
    summary: Path | None = None

    @property
    def passed(self) -> bool:
        return self.check.passed

    @property
    def actors(self) -> Path:
        return self.run / ACTORS


def _stored_policy(policy: str | Path) -> TrainingRun:
    run = TrainingRun.load(policy)
    if run.status != "complete":
        raise InputError(f"the stored policy's run is {run.status!r}, not complete", path=policy)
    return run


def new_patient(recordings: Sequence[str | Path], *, root: str | Path, subject: str, policy: str | Path,
                spec: SessionSpec | None = None, options: NewPatientOptions | None = None,
                progress: Callable[[str], None] | None = None) -> NewPatientResult:
    """Take a new patient's Step 0 recordings to a checked, deployable policy (see the module docstring).

    Parameters
    ----------
    recordings : sequence of path
        The patient's pre-experiment recordings (the recording format ``identify`` reads).
    root : path
        Workspace root (the patient's workspace is created when missing).
    subject : str
        The patient's id in the workspace.
    policy : path
        A complete training run to start from (typically trained over a model bank that does not
        contain this patient).
    spec : SessionSpec, optional
        Default: the packaged ``default.toml``.
    options : NewPatientOptions, optional
    progress : callable, optional
        ``progress(text)`` for each stage.

    Returns
    -------
    NewPatientResult
    """
    say, spec, opt = progress or (lambda _s: None), spec or SessionSpec.load(), options or NewPatientOptions()
    stored = _stored_policy(policy)
    ws = SubjectWorkspace(root, subject)
    stages: list[dict[str, Any]] = []

    def timed(stage: str, fn: Callable[[], Any], **fields: Any) -> Any:
        t = time.perf_counter()
        out = fn()
        stages.append({"stage": stage, "seconds": time.perf_counter() - t, **fields})
        say(f"{stage}: {stages[-1]['seconds']:.1f} s")
        return out

    recs = timed("import", lambda: import_recordings(ws, recordings, command=COMMAND))
    model = ModelFile.read(timed("identify", lambda: pipeline.identify_step(ws, recs, command=COMMAND)))
    runs = timed("fine-tune", lambda: pipeline.train_step(
        ws, [pipeline.TrainSpec("finetune", extra_inputs=(str(policy),))], model,
        pipeline.TrainBudget(opt.steps, stored.seed, opt.eval_episodes, env=stored.env_config), workers=1,
        init_from={"finetune": Path(policy)}, command=COMMAND), steps=opt.steps)
    run = runs["finetune"]
    sim = timed("check", lambda: simulate_step(ws, run, model, opt.seed, COMMAND))
    check = check_simulated(sim, spec, model.model, None, sim.name)
    stages[-1]["passed"] = check.passed
    for k in range(opt.max_redesigns):
        if check.passed:
            break
        res = timed(f"redesign {k + 1}", lambda: redesign(
            sim, root=root, subject=subject, spec=spec, run=run, model=model,
            options=RetrainOptions(steps=opt.redesign_steps, seed=opt.seed, eval_episodes=opt.eval_episodes),
            progress=lambda s: say("  " + s), command=COMMAND))
        if res.after is None or res.run is None:
            break
        run, sim, check = res.run, res.simulated_session, res.after
        stages[-1]["passed"] = check.passed
    result = NewPatientResult(model.path, run, check, stages)
    result.summary = _write_summary(ws, result, policy, opt)
    return result


def _write_summary(ws: SubjectWorkspace, result: NewPatientResult, policy: str | Path, opt: NewPatientOptions
                   ) -> Path:
    data = {"schema": SCHEMA, "subject": ws.subject, "policy": str(policy), "options": dataclasses.asdict(opt),
            "model": ws.relative(result.model), "run": ws.relative(result.run),
            "actors": ws.relative(result.actors), "passed": result.passed, "check": result.check.to_dict(),
            "stages": result.stages, "seconds": sum(s["seconds"] for s in result.stages)}
    with ws.new_artifact("reports", "new-patient", ".json", inputs=[result.model, result.run], command=COMMAND,
                         parameters={"policy": str(policy), "steps": opt.steps}) as st:
        write_json_atomic(st.path, data)
    return st.final_path


__all__ = ["NewPatientOptions", "NewPatientResult", "new_patient"]
