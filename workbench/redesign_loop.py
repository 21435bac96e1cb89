"""Procedure Step 3: check a session against the design specification and redesign when it fails.

:func:`workbench.session_spec.evaluate_session` measures a robot session log in the terms of
the specification (tracking MSE, human action MSE, completion, safety trips) and
:func:`workbench.session_spec.check_spec` compares them with a
:class:`~workbench.session_spec.SessionSpec` (TOML, default ``workbench/specs/default.toml``).

:func:`redesign` is the loop (SPEC section 8, Step 3): when the session fails the
specification it

1. re-identifies the subject's biofeedback model from the session's closed-loop data
   (indicator -> pressure difference; the plant and calibration are kept from the previous model),
2. redesigns the sub-controller banks on the re-identified model,
3. retrains both agents starting from the previous policies,
4. simulates the new design on the re-identified model and checks it against the same
   specification, and
5. writes a before/after report.

Every artifact goes into the subject workspace as a new version (:mod:`workbench.workspace`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from identification.reidentify import reidentify_biofeedback
from rl.runs import TrainingRun, read_metrics
from rl.rollout import actors_rollout
from rl.simulator import reference_angle_deg
from submodels.errors import InputError
from submodels.io import read_json
from submodels.settings import Setting, load_controller_bank
from submodels.subject import ModelFile, SubjectModel
from workbench import pipeline
from workbench.report import Report, Section, Table
from workbench.report_sections import (
    bank_section,
    comparison_section,
    provenance_section,
    setting_section,
    spec_section,
    training_section,
)
from workbench.report_traces import SessionTrace
from workbench.robot.session_log import (
    EventLog,
    SessionLogWriter,
    sidecar_paths,
)
from workbench.session_spec import SessionSpec, SpecCheck, check_spec, evaluate_session
from workbench.workspace import SubjectWorkspace, package_versions

REDESIGN_SCHEMA = "dammrl.redesign/1"


# ---------------------------------------------------------------------------------------------
# Simulated sessions (the new design on the re-identified model; test sessions)
# ---------------------------------------------------------------------------------------------
#: Columns of a simulated session log: the recording format plus the agents' actions and the
#: machine PID torque (a subset of :data:`workbench.robot.session_log.SESSION_COLUMNS`).
SIMULATED_SESSION_COLUMNS = ("time_s", "ref_angle_deg", "pedal_angle_deg", "motor_torque_nm", "front_pressure_n",
                             "back_pressure_n", "vr_indicator", "human_action", "machine_action",
                             "machine_torque_nm", "human_pd_torque_nm")


def simulate_session(actors_path: str | Path, model: Any, out_csv: str | Path, *, seed: int = 0,
                     setting: Any = None, config_overrides: Mapping[str, Any] | None = None) -> Path:
    """Run trained actors on a subject model and log it like a robot session.

    The greedy actors drive :class:`rl.simulator.BatchedRehabSim` (one episode) and every decision
    period is logged as one row of the recording format plus the agents' actions
    (:data:`SIMULATED_SESSION_COLUMNS`), with the event log a deployment writes beside it
    (``session_start`` with the planned duration, a ``trip`` when the pedal reached a
    mechanical stop, which ends the session as the robot's range-of-motion check would, and
    ``session_end``). Rows are at the agents' decision rate (the simulator's reporting rate),
    ``front/back`` pressures are ``baseline + max(+-dp, 0)``.

    Parameters
    ----------
    actors_path : path
        ``actors.json`` of a training run (``dammrl.actors/1``).
    model : SubjectModel or mapping
        The simulated subject.
    out_csv : path
        The session CSV to create (never overwritten: an existing file is an error).
    seed : int
    setting : Setting, optional
        Banks and reward to run with instead of the ones stored with the actors (same
        action-space sizes required).
    config_overrides : mapping, optional
        :class:`rl.simulator.EnvConfig` field overrides.

    Returns
    -------
    Path
        ``out_csv``.
    """
    ro = actors_rollout(actors_path, model, seed=seed, setting=setting, config_overrides=config_overrides)
    sim, cfg = ro.sim, ro.sim.config
    out_csv = Path(out_csv)
    base = cfg.pressure_baseline_n
    with SessionLogWriter(out_csv, SIMULATED_SESSION_COLUMNS) as log:
        events = EventLog(sidecar_paths(out_csv)[0], clock=lambda: 0.0)
        try:
            events.write("session_start", sync=True, source="simulation", duration_s=cfg.episode_s,
                         subject=sim.subjects[0].subject, setting=sim.setting.number, actors=str(actors_path),
                         seed=seed)
            # row k: time t_k, the signals measured at t_k, the decision taken at t_k (shown over
            # [t_k, t_k+1)) and the mean torques over that period, as the recording format defines
            rows = 0
            t_k, ref_k = 0.0, float(reference_angle_deg(0.0, cfg))
            ang_k, dp_k = float(np.rad2deg(sim.theta_meas[0])), float(sim.dp_meas[0])
            for step in ro:
                info, act = step.info, step.actions
                rows += 1
                log.append((t_k, ref_k, ang_k, float(info["motor_torque_nm"][0]), base + max(dp_k, 0.0),
                            base + max(-dp_k, 0.0), int(info["indicator"][0]), int(act["human"][0]),
                            int(act["machine"][0]), float(info["machine_torque_nm"][0]),
                            float(info["human_pd_torque_nm"][0])))
                t_k, ref_k = float(info["time_s"][0]), float(info["reference_deg"][0])
                ang_k, dp_k = float(info["angle_deg"][0]), float(info["human_action_n"][0])
                if step.terminated[0]:
                    events.write("trip", sync=True, check="range_of_motion",
                                 cause=f"simulated pedal reached a mechanical stop at "
                                       f"{float(info['angle_deg'][0]):.1f} deg")
            events.write("session_end", sync=True, outcome="protective_stop" if ro.terminated[0] else "finished",
                         rows=rows)
        finally:
            events.close()
    return out_csv


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
@dataclass
class RedesignResult:
    """What :func:`redesign` found and made (paths inside the subject workspace).

    Attributes
    ----------
    before : SpecCheck
        The session against the specification.
    after : SpecCheck or None
        The new design simulated on the re-identified model (None when the session passed).
    session : Path
        The session log as imported into ``sessions/``.
    model, bank, run, simulated_session : Path or None
        Re-identified model, redesigned bank, retrained run, simulated session of the new design.
    report : Path
        The before/after report directory.
    """

    before: SpecCheck
    after: SpecCheck | None
    session: Path
    report: Path
    model: Path | None = None
    bank: Path | None = None
    run: Path | None = None
    simulated_session: Path | None = None
    previous: Mapping[str, str | None] = field(default_factory=dict)

    @property
    def redesigned(self) -> bool:
        return self.after is not None

    def to_dict(self) -> dict[str, Any]:
        return {"schema": REDESIGN_SCHEMA, "before": self.before.to_dict(),
                "after": None if self.after is None else self.after.to_dict(), "session": str(self.session),
                "model": _s(self.model), "bank": _s(self.bank), "run": _s(self.run),
                "simulated_session": _s(self.simulated_session), "report": str(self.report),
                "previous": dict(self.previous)}


def _s(p: Path | None) -> str | None:
    return None if p is None else str(p)


@dataclass(frozen=True)
class RetrainOptions:
    """How :func:`redesign` redesigns and retrains.

    Attributes
    ----------
    steps : int
        Retraining budget [decisions summed over parallel episodes].
    seed : int
        Seed of the retraining and of the simulated session.
    eval_episodes : int
        Greedy evaluation episodes of the retrained run.
    design_options : mapping, optional
        :class:`identification.design.DesignSpec` overrides (the bank size always follows the
        previous policy's machine bank, so the policy can be retrained rather than restarted).
    ppo : mapping, optional
        PPO overrides of the retraining (shape fields must match the previous run's).
    keep_machine_bank : bool
        Retrain with the redesigned human PD bank and the previous machine PID bank (default:
        the session changes what is known about the subject's biofeedback, not about the pedal,
        and the machine design depends on the pedal only); False uses both redesigned banks.
    """

    steps: int = 48_000
    seed: int = 0
    eval_episodes: int = 4
    design_options: Mapping[str, Any] | None = None
    ppo: Mapping[str, Any] | None = None
    keep_machine_bank: bool = True


def redesign(session_csv: str | Path, *, root: str | Path, subject: str, spec: SessionSpec | None = None,
             run: str | Path | None = None, model: str | Path | ModelFile | None = None,
             options: RetrainOptions | None = None, progress: Callable[[str], None] | None = None,
             command: str = "workbench redesign", markers: Callable[..., None] | None = None) -> RedesignResult:
    """Procedure Step 3 on one session (see the module docstring).

    Parameters
    ----------
    session_csv : path
        The session log (its ``.events.jsonl`` beside it is read for the planned duration and
        the safety trips).
    root : path
        Workspace root; the subject must already have a model and a training run.
    subject : str
    spec : SessionSpec, optional
        Default: the packaged ``default.toml``.
    run, model : path, optional
        The training run whose policies ran the session (default: the subject's newest run), and the subject's
        model whose plant and calibration are kept (default: the model that run was trained on; a
        :class:`submodels.subject.ModelFile` the caller already read is not read again).
    options : RetrainOptions, optional
        The retraining budget, seed and design overrides (default: ``RetrainOptions()``).
    progress : callable, optional
        ``progress(text)`` for each stage.
    command : str
        The command recorded in the workspace manifest.
    markers : callable, optional
        ``markers(event, **fields)`` (e.g. an LSL marker stream): each verdict, :func:`spec_verdict_marker`.

    Returns
    -------
    RedesignResult
    """
    say, spec = progress or (lambda _s: None), spec or SessionSpec.load()
    opt = options or RetrainOptions()
    ws = SubjectWorkspace(root, subject, create=False)
    prev = _previous_policy(ws, run, model)
    sess, before = _import_session(ws, Path(session_csv), spec, prev, command, markers)
    say(f"session {sess.name}: " + ("meets the specification" if before.passed else
                                    "FAILS the specification: " + "; ".join(before.failures)))
    before_trace = SessionTrace.from_session_log(sess, subject=subject, setting=str(prev.setting.number),
                                                 expected_duration_s=before.evaluation.planned_duration_s)
    if before.passed:
        report = _redesign_report(ws, checks={"session": before.to_dict()}, traces=[before_trace],
                                  inputs=[sess, prev.run_dir], command=command, spec=spec)
        return RedesignResult(before=before, after=None, session=sess, report=report, previous=prev.record(ws))
    say("re-identifying the biofeedback sub-model from the session")
    new = _reidentify_step(ws, sess, prev, command, say)
    say("redesigning the sub-controller banks")
    bank_path, retrain_setting = _redesign_banks(ws, new, prev, opt.design_options,
                                                 opt.keep_machine_bank, command)
    say(f"retraining from {ws.relative(prev.run_dir)} ({opt.steps} steps)")
    runs = pipeline.train_step(ws, [pipeline.TrainSpec("redesign", setting=retrain_setting, bank=None,
                                                         extra_inputs=(str(bank_path),))], new,
                               pipeline.TrainBudget(opt.steps, opt.seed, opt.eval_episodes, prev.run.env_config,
                                                    opt.ppo),
                               workers=1, init_from={"redesign": prev.run_dir}, command=command, progress=progress)
    new_run = runs["redesign"]
    say("simulating the new design on the re-identified model")
    sim_sess = simulate_step(ws, new_run, new, opt.seed, command)
    after = check_simulated(sim_sess, spec, new.model, markers, Path(session_csv).name)
    say("new design in simulation: " + ("meets the specification" if after.passed else
                                        "still FAILS: " + "; ".join(after.failures)))
    after_trace = SessionTrace.from_session_log(sim_sess, subject=subject, setting="redesigned",
                                                expected_duration_s=after.evaluation.planned_duration_s,
                                                source="simulation on the re-identified model")
    report = _redesign_report(ws, checks={"before": before.to_dict(), "after": after.to_dict()},
                              traces=[before_trace, after_trace], inputs=[sess, new.path, bank_path, new_run,
                                                                          sim_sess],
                              command=command, spec=spec, models=(prev.model, new.model),
                              extra=_bank_sections(ws, prev, bank_path, opt.keep_machine_bank), run=new_run)
    return RedesignResult(before=before, after=after, session=sess, report=report, model=new.path,
                          bank=bank_path, run=new_run, simulated_session=sim_sess, previous=prev.record(ws))


def check_simulated(sim_sess: Path, spec: SessionSpec, model: SubjectModel, markers: Callable[..., None] | None,
                     session: str) -> SpecCheck:
    """Step 4's verdict: the simulated session of the new design against ``spec`` (and its marker)."""
    after = check_spec(dataclasses.replace(evaluate_session(sim_sess, spec, max_pressure_difference_n=model
                                                            .max_pressure_difference_n), source="simulation"), spec)
    spec_verdict_marker(markers, after, stage="redesign_simulation", session=session)
    return after


def spec_verdict_marker(markers: Callable[..., None] | None, check: SpecCheck, *, stage: str, session: str) -> None:
    """``markers("spec_verdict", ...)`` with the verdict and every item of ``check`` (nothing when ``markers`` is None).

    ``stage`` is ``"session"`` (the session replayed against the specification) or
    ``"redesign_simulation"`` (the new design simulated on the re-identified model).
    """
    if markers is not None:
        markers("spec_verdict", stage=stage, session=session, passed=check.passed,
                items=[i.to_dict() for i in check.items])


@dataclass(frozen=True)
class _PreviousPolicy:
    """The training run whose policies ran the session, with the model and bank it was trained on."""

    run_dir: Path
    run: TrainingRun
    setting: Setting
    model: SubjectModel
    model_path: Path | None
    bank_path: Path | None

    def record(self, ws: SubjectWorkspace) -> dict[str, str | None]:
        return {"run": ws.relative(self.run_dir),
                "model": None if self.model_path is None else ws.relative(self.model_path),
                "bank": None if self.bank_path is None else ws.relative(self.bank_path)}


def _previous_policy(ws: SubjectWorkspace, run: str | Path | None,
                     model: str | Path | ModelFile | None = None) -> _PreviousPolicy:
    """The run (default: the subject's newest), and its model and bank files from its manifest inputs.

    ``model``: the subject's own model instead of the run's (a policy trained on another subject's model).
    """
    run_dir = Path(run) if run is not None else ws.latest("runs", suffix="")
    if run_dir is None:
        raise InputError("the subject has no training run to redesign from (run workbench demo or train first)",
                         path=ws.kind_dir("runs"))
    prev = TrainingRun.load(run_dir)
    model_path = bank_path = None
    try:
        for inp in ws.artifact(run_dir).inputs:
            path = ws.dir / inp["path"]
            if inp["path"].startswith("models/") and model_path is None:
                model_path = path
            elif inp["path"].startswith("controllers/") and bank_path is None:
                bank_path = path
    except InputError:  # a run that is not a workspace artifact: its own record is all there is
        pass
    if model is not None:
        own = model if isinstance(model, ModelFile) else ModelFile.read(model)
        return _PreviousPolicy(run_dir, prev, prev.setting_obj(), own.model, own.path, bank_path)
    return _PreviousPolicy(run_dir, prev, prev.setting_obj(), prev.subject_obj(), model_path, bank_path)


def _import_session(ws: SubjectWorkspace, session_csv: Path, spec: SessionSpec, prev: _PreviousPolicy,
                    command: str, markers: Callable[..., None] | None = None) -> tuple[Path, SpecCheck]:
    """Copy the session (and its sidecars) into ``sessions/`` and check it against ``spec`` (the verdict's marker)."""
    dp_max = prev.model.max_pressure_difference_n
    # an unreadable session fails here, before anything is copied into the workspace
    evaluate_session(session_csv, spec, max_pressure_difference_n=dp_max)
    side = sidecar_paths(session_csv)
    sides = {sfx: p for sfx, p in ((".events.jsonl", side[0]), (".summary.json", side[1]), (".json", side[2]))
             if p.is_file()}
    sess = ws.add_file(session_csv, "sessions", "session", command=command, sidecars=sides)
    before = check_spec(evaluate_session(sess, spec, max_pressure_difference_n=dp_max), spec)
    spec_verdict_marker(markers, before, stage="session", session=session_csv.name)
    return sess, before


def _reidentify_step(ws: SubjectWorkspace, sess: Path, prev: _PreviousPolicy, command: str,
                     say: Callable[[str], None]) -> ModelFile:
    """Step 1: the biofeedback sub-model re-fitted on the session, committed to ``models/``."""
    new_model, _ = reidentify_biofeedback(sess, prev.model, subject=ws.subject)
    inputs = [sess] + ([prev.model_path] if prev.model_path else [])
    with ws.new_artifact("models", "model", ".json", inputs=inputs, command=command,
                         parameters={"reidentified_from_session": ws.relative(sess)}) as st:
        new_model.save(st.path)
    say(f"    {prev.model.biofeedback.to_dict()['params']} -> {new_model.biofeedback.to_dict()['params']}; "
        f"dp_max {prev.model.max_pressure_difference_n:g} -> {new_model.max_pressure_difference_n:g} N")
    return ModelFile(st.final_path, new_model.to_dict(), new_model)      # the document it saved


def _redesign_banks(ws: SubjectWorkspace, model: ModelFile, prev: _PreviousPolicy,
                    design_options: Mapping[str, Any] | None, keep_machine_bank: bool,
                    command: str) -> tuple[Path, Setting]:
    """Step 2: both banks designed on the re-identified model (the previous banks' sizes and reward).

    Returns the designed controller file and the setting to retrain with: with
    ``keep_machine_bank`` the new human PD bank and the previous machine PID bank (the plant is
    unchanged, so is its machine design), else both designed banks.
    """
    prev_setting = prev.setting
    opts = dict(design_options or {})
    opts["bank_size"] = len(prev_setting.machine_pid)
    opts["human_levels"] = list(opts.get("human_levels", [2, 1]))[: len(prev_setting.human_pd)]
    bank_path = pipeline.design_step(ws, model, reward=prev_setting.reward, options=opts, command=command)
    designed = load_controller_bank(bank_path)
    if keep_machine_bank:
        return bank_path, dataclasses.replace(
            prev_setting, human_pd=designed.human_pd, paper_value=None,
            note=f"human PD bank redesigned ({ws.relative(bank_path)}), machine "
                 f"PID bank kept from {ws.relative(prev.run_dir)}")
    return bank_path, dataclasses.replace(designed, number=prev_setting.number, reward=prev_setting.reward)


def simulate_step(ws: SubjectWorkspace, new_run: Path, model: ModelFile, seed: int, command: str) -> Path:
    """Step 4: the retrained policy simulated on the re-identified model as a session log."""
    with ws.new_artifact("sessions", "simulated", ".csv", inputs=[new_run / "actors.json", model.path], seed=seed,
                         command=command, parameters={"source": "simulation"}) as st:
        st.path.unlink(missing_ok=True)
        simulate_session(new_run / "actors.json", model.model, st.path, seed=seed)
        ev_side = sidecar_paths(st.path)[0]
        st.companions[".events.jsonl"] = ev_side
    Path(ev_side).unlink(missing_ok=True)
    return st.final_path


def _bank_sections(ws: SubjectWorkspace, prev: _PreviousPolicy, bank_path: Path, keep_machine_bank: bool) -> list:
    """The report's controller-bank sections, before and after."""
    if prev.bank_path is not None:
        sections = [bank_section(read_json(prev.bank_path), section_id="bank-before",
                                 title="Controller bank before")]
    else:
        sections = [setting_section(prev.run.setting, section_id="bank-before", title="Controller bank before",
                                    note=f"The banks the previous policy ({ws.relative(prev.run_dir)}) was trained "
                                         "with.")]
    after_sec = bank_section(read_json(bank_path), section_id="bank-after", title="Controller bank after")
    if keep_machine_bank:
        after_sec = dataclasses.replace(after_sec, paragraphs=after_sec.paragraphs + (
            "Retrained with this design's human PD bank and the previous machine PID bank "
            f"({', '.join(f'[{g.kp:g}, {g.ki:g}, {g.kd:g}]' for g in prev.setting.machine_pid)}): the pedal plant "
            "is unchanged, and the machine design depends on it alone.",))
    sections.append(after_sec)
    return sections


def _redesign_report(ws: Any, *, checks: Mapping[str, Any], traces: Sequence[Any], inputs: Sequence[Path],
                     command: str, spec: SessionSpec, models: tuple[Any, Any] | None = None,
                     extra: Sequence[Any] = (), run: Path | None = None) -> Path:

    sections = [spec_section(checks)]
    if models is not None:
        old, new = (m.biofeedback.to_dict() for m in models)
        names = list(dict.fromkeys(list(old["params"]) + list(new["params"])))
        rows = tuple((n, old["params"].get(n), new["params"].get(n)) for n in names)
        rows = ((("structure", old["structure"], new["structure"]),) + rows
                + (("max_pressure_difference_n", models[0].max_pressure_difference_n,
                    models[1].max_pressure_difference_n),))
        sections.append(Section("reidentification", "Biofeedback model: before and after re-identification",
                                paragraphs=("Re-fitted on the session's closed-loop data (indicator shown -> "
                                            "pressure difference measured); plant and calibration kept.",),
                                tables=(Table("reidentification", "Biofeedback sub-model", ("parameter", "before",
                                                                                          "after"), rows),)))
    sections.extend(extra)
    if run is not None:
        sections.append(training_section({f"retraining ({ws.relative(run)})": read_metrics(run / "metrics.jsonl")}))
    sections.append(comparison_section(traces, title="Before and after: comparison plots"))
    arts = []
    for p in inputs:
        try:
            arts.append(ws.artifact(p).to_dict())
        except InputError:
            continue
    sections.append(provenance_section(arts, versions=package_versions()))
    report = Report(f"Redesign report: subject {ws.subject}", tuple(sections),
                    meta={"subject": ws.subject, "spec": spec.to_dict(), "checks": dict(checks)})
    with ws.new_artifact("reports", "redesign", directory=True, inputs=list(inputs), command=command,
                         parameters={"spec": spec.to_dict()}) as st:
        report.write(st.path)
    return st.final_path
