"""Procedure Step 3: check a session against the design specification and redesign when it fails.

:func:`evaluate_session` reads a robot session log (the recording format plus the agents'
actions, :mod:`workbench.robot.session_log`) and its event log, and measures what the
specification constrains: tracking MSE [deg^2], human action MSE [N^2] (mean squared pressure
difference ``front - back``), completion (fraction of the planned duration logged before the
session ended) and safety trips. :func:`check_spec` compares those numbers with a
:class:`SessionSpec` (TOML, default ``workbench/specs/default.toml``).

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
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from identification.biofeedback_fit import (
    BiofeedbackEstimator,
    BiofeedbackExperiment,
    select_structure,
)
from identification.design import load_controller_bank
from identification.recording import (
    SegmentationOptions,
    check_segment,
    find_segments,
    load_recording,
)
from rl.numpy_policy import ActorsFile
from rl.runs import TrainingRun, read_metrics
from rl.simulator import BatchedRehabSim, EnvConfig, reference_angle_deg
from submodels.errors import ConfigError, InputError
from submodels.io import read_json
from submodels.settings import Setting
from submodels.subject import SubjectModel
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
    read_events,
    sidecar_paths,
)
from workbench.workspace import SubjectWorkspace, package_versions

SPEC_SCHEMA_TABLE = "spec"
EVALUATION_SCHEMA = "dammrl.session-evaluation/1"
CHECK_SCHEMA = "dammrl.spec-check/1"
REDESIGN_SCHEMA = "dammrl.redesign/1"


# ---------------------------------------------------------------------------------------------
# The design specification
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SessionSpec:
    """What one exercise must achieve (Procedure Step 3).

    Attributes
    ----------
    name : str
    max_tracking_mse_deg2 : float
        Mean squared tracking error ``mean((ref - angle)^2)`` at most [deg^2].
    min_human_action_rms_fraction, max_human_action_rms_fraction : float
        Band for the subject's effort: the RMS pressure difference ``sqrt(mean(dp^2))`` as a
        fraction of the subject's calibrated maximum pressure difference ``dp_max`` [1]. Below
        the band the subject is passive; above it the subject works at (or past) their maximum.
    min_human_action_mse_n2, max_human_action_mse_n2 : float or None
        Optional absolute band on ``mean(dp^2)`` [N^2] (the paper's "human action MSE"); None
        leaves it unchecked.
    min_completion : float
        Fraction of the planned duration the session must cover, in (0, 1].
    planned_duration_s : float
        Planned exercise duration [s] (a session's event log overrides it).
    max_safety_trips : int
        Protective stops allowed.
    """

    name: str = "default"
    max_tracking_mse_deg2: float = 25.0
    min_human_action_rms_fraction: float = 0.1
    max_human_action_rms_fraction: float = 0.8
    min_human_action_mse_n2: float | None = None
    max_human_action_mse_n2: float | None = None
    min_completion: float = 1.0
    planned_duration_s: float = 30.0
    max_safety_trips: int = 0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "name":
                if not isinstance(self.name, str) or not self.name:
                    raise ConfigError("must be a non-empty string", column="spec.name")
                continue
            v = getattr(self, f.name)
            if v is None and f.name in ("min_human_action_mse_n2", "max_human_action_mse_n2"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", column=f"spec.{f.name}")
        if isinstance(self.max_safety_trips, float) and not self.max_safety_trips.is_integer():
            raise ConfigError("must be a whole number", column="spec.max_safety_trips")
        for lo, hi in (("min_human_action_rms_fraction", "max_human_action_rms_fraction"),
                       ("min_human_action_mse_n2", "max_human_action_mse_n2")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and a > b:
                raise ConfigError(f"{lo} is above {hi}", column=f"spec.{lo}")
        if not 0 < self.min_completion <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.min_completion!r}", column="spec.min_completion")
        if self.planned_duration_s <= 0:
            raise ConfigError("must be > 0", column="spec.planned_duration_s")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, where: str | None = None) -> "SessionSpec":
        table = data.get(SPEC_SCHEMA_TABLE) if isinstance(data, Mapping) else None
        if not isinstance(table, Mapping):
            raise ConfigError("missing [spec] table", path=where, column="spec")
        known = {f.name for f in dataclasses.fields(cls)}
        for key in table:
            if key not in known:
                raise ConfigError(f"unknown field (expected one of {sorted(known)})", path=where,
                                  column=f"spec.{key}")
        try:
            return cls(**dict(table))
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None

    @classmethod
    def load(cls, path: str | Path | None = None) -> "SessionSpec":
        """Read a TOML specification (None: the packaged ``default.toml``); errors name file and line."""
        if path is None:
            text = (resources.files("workbench") / "specs" / "default.toml").read_text(encoding="utf-8")
            where = "workbench/specs/default.toml"
        else:
            where = str(path)
            try:
                text = Path(path).read_text(encoding="utf-8")
            except FileNotFoundError:
                raise InputError("specification file not found", path=path) from None
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"cannot read specification: {exc}", path=path) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:

            m = re.search(r"line (\d+)", str(exc))
            raise InputError(f"invalid TOML: {exc}", path=where, line=int(m.group(1)) if m else None) from None
        return cls.from_mapping(data, where=where)


# ---------------------------------------------------------------------------------------------
# Measuring a session
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SessionEvaluation:
    """What a session (logged or simulated) achieved, in the specification's terms.

    Attributes
    ----------
    source : str
        ``"session"`` (a log) or ``"simulation"``.
    tracking_mse_deg2 : float
    human_action_mse_n2 : float
    duration_s : float
        Logged duration (last minus first sample time plus one sample interval) [s].
    planned_duration_s : float
    completion : float
        ``min(1, duration_s / planned_duration_s)``, and < 1 when the session ended early.
    safety_trips : int
    trip_causes : tuple of str
    max_pressure_difference_n : float
        The subject's calibrated ``dp_max`` the session ran with [N].
    meta : dict
        File names, row counts.
    """

    source: str
    tracking_mse_deg2: float
    human_action_mse_n2: float
    duration_s: float
    planned_duration_s: float
    completion: float
    max_pressure_difference_n: float = 50.0
    safety_trips: int = 0
    trip_causes: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    @property
    def human_action_rms_fraction(self) -> float:
        """``sqrt(mean(dp^2)) / dp_max`` [1]."""
        return math.sqrt(self.human_action_mse_n2) / self.max_pressure_difference_n

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["human_action_rms_fraction"] = self.human_action_rms_fraction
        d["schema"] = EVALUATION_SCHEMA
        d["trip_causes"] = list(self.trip_causes)
        d["meta"] = dict(self.meta)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SessionEvaluation":
        d = {k: v for k, v in data.items() if k not in ("schema", "human_action_rms_fraction")}
        d["trip_causes"] = tuple(d.get("trip_causes", ()))
        return cls(**d)


def evaluate_signals(time_s: np.ndarray, reference_deg: np.ndarray, angle_deg: np.ndarray,
                     human_action_n: np.ndarray, *, planned_duration_s: float, max_pressure_difference_n: float,
                     safety_trips: int = 0,
                     trip_causes: tuple[str, ...] = (), source: str = "session",
                     meta: Mapping[str, Any] | None = None) -> SessionEvaluation:
    """Spec quantities of one exercise's signals (arrays at one rate, equal length)."""
    t = np.asarray(time_s, dtype=float)
    if t.size == 0:
        raise InputError("no samples", column="time_s")
    e = np.asarray(reference_deg, float) - np.asarray(angle_deg, float)
    dp = np.asarray(human_action_n, float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    duration = float(t[-1] - t[0] + dt)
    return SessionEvaluation(source=source, tracking_mse_deg2=float(np.mean(e * e)),
                             human_action_mse_n2=float(np.mean(dp * dp)), duration_s=duration,
                             planned_duration_s=float(planned_duration_s),
                             completion=float(min(1.0, duration / planned_duration_s + 1e-9)),
                             max_pressure_difference_n=float(max_pressure_difference_n), safety_trips=int(safety_trips), trip_causes=tuple(trip_causes), meta=dict(meta or {}))


def evaluate_session(path: str | Path, spec: SessionSpec | None = None, *,
                     max_pressure_difference_n: float | None = None) -> SessionEvaluation:
    """Measure a session log: tracking and human action MSE, completion and safety trips.

    Parameters
    ----------
    path : path
        ``SESSION.csv`` (recording format; any extra columns allowed). A torn tail (a crash
        mid-write) is refused: a redesign on a damaged log needs a repaired or recovered file.
    spec : SessionSpec, optional
        Supplies the planned duration when the session has no event log.
    max_pressure_difference_n : float, optional
        The subject's calibrated ``dp_max`` [N]; default: the session's metadata sidecar
        (``SESSION.json`` calibration), else 50 N (the SPEC's default).

    Raises
    ------
    InputError
        Bad rows (naming the file, line and column), missing columns, a missing file.
    """

    spec = spec or SessionSpec.load()
    path = Path(path)
    # the recording loader names file, line and column of any bad cell, and checks the
    # indicator values and the sample times; a session log is a recording plus extra columns
    rec = load_recording(path)
    side = sidecar_paths(path)
    events_path, summary_path = side[0], side[1]
    planned = spec.planned_duration_s
    trips: list[str] = []
    if events_path.exists():
        for ev in read_events(events_path):
            if ev.get("event") == "session_start" and isinstance(ev.get("duration_s"), (int, float)):
                planned = float(ev["duration_s"])
            if ev.get("event") in ("trip", "later_trip"):
                trips.append(f"{ev.get('check', '?')}: {ev.get('cause', '')}".strip())
    elif summary_path.exists():

        summary = read_json(summary_path)
        trip = summary.get("trip") if isinstance(summary, Mapping) else None
        if isinstance(trip, Mapping):
            trips.append(f"{trip.get('check', '?')}: {trip.get('cause', '')}".strip())
    c = rec.columns
    dp_max = max_pressure_difference_n or rec.calibration.get("max_pressure_difference_n", 50.0)
    return evaluate_signals(rec.time_s, c["ref_angle_deg"], c["pedal_angle_deg"], rec.pressure_difference_n,
                            planned_duration_s=planned, max_pressure_difference_n=dp_max, safety_trips=len(trips), trip_causes=tuple(trips),
                            source="session", meta={"file": str(path), "rows": rec.n_samples,
                                                    "events": str(events_path) if events_path.exists() else None})


# ---------------------------------------------------------------------------------------------
# Checking
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CheckItem:
    """One line of a specification check."""

    name: str
    value: float
    limit: str
    passed: bool

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SpecCheck:
    """Result of :func:`check_spec`: every item and the verdict."""

    spec: SessionSpec
    evaluation: SessionEvaluation
    items: tuple[CheckItem, ...]

    @property
    def passed(self) -> bool:
        return all(i.passed for i in self.items)

    @property
    def failures(self) -> list[str]:
        return [f"{i.name} = {i.value:.4g} (needs {i.limit})" for i in self.items if not i.passed]

    def to_dict(self) -> dict[str, Any]:
        return {"schema": CHECK_SCHEMA, "passed": self.passed, "spec": self.spec.to_dict(),
                "evaluation": self.evaluation.to_dict(), "items": [i.to_dict() for i in self.items]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SpecCheck":
        return cls(spec=SessionSpec(**data["spec"]), evaluation=SessionEvaluation.from_dict(data["evaluation"]),
                   items=tuple(CheckItem(**i) for i in data["items"]))


def check_spec(ev: SessionEvaluation, spec: SessionSpec) -> SpecCheck:
    """Compare a session's (or simulation's) numbers with the specification."""
    items = [
        CheckItem("tracking_mse_deg2", ev.tracking_mse_deg2, f"<= {spec.max_tracking_mse_deg2:g}",
                  ev.tracking_mse_deg2 <= spec.max_tracking_mse_deg2),
        CheckItem("human_action_rms_fraction", ev.human_action_rms_fraction,
                  f"in [{spec.min_human_action_rms_fraction:g}, {spec.max_human_action_rms_fraction:g}] "
                  f"(dp_max {ev.max_pressure_difference_n:g} N)",
                  spec.min_human_action_rms_fraction <= ev.human_action_rms_fraction
                  <= spec.max_human_action_rms_fraction),
    ]
    lo, hi = spec.min_human_action_mse_n2, spec.max_human_action_mse_n2
    if lo is not None or hi is not None:
        lo_v, hi_v = (lo if lo is not None else 0.0), (hi if hi is not None else math.inf)
        items.append(CheckItem("human_action_mse_n2", ev.human_action_mse_n2, f"in [{lo_v:g}, {hi_v:g}]",
                               lo_v <= ev.human_action_mse_n2 <= hi_v))
    items += [
        CheckItem("completion", ev.completion, f">= {spec.min_completion:g}",
                  ev.completion >= spec.min_completion - 1e-9),
        CheckItem("safety_trips", float(ev.safety_trips), f"<= {spec.max_safety_trips:g}",
                  ev.safety_trips <= spec.max_safety_trips),
    ]
    items = tuple(items)
    return SpecCheck(spec=spec, evaluation=ev, items=items)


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

    actors = ActorsFile.load(actors_path)
    if setting is None:
        setting = Setting.from_dict(actors.setting, where=f"{actors_path}: setting")
    cfg_dict = dict(actors.env_config)
    cfg_dict.update(config_overrides or {})
    cfg = EnvConfig.from_dict(cfg_dict)
    if isinstance(model, Mapping):
        model = SubjectModel.from_dict(model, where="model")
    human, machine = actors.actors["human"], actors.actors["machine"]
    if machine.n_actions != len(setting.machine_pid):
        raise ConfigError(f"the machine actor has {machine.n_actions} actions, the setting's bank "
                          f"{len(setting.machine_pid)} PIDs", column="machine_pid")
    sim = BatchedRehabSim(setting, n_envs=1, seed=seed, config=cfg, subjects=model)
    obs_h, obs_m = sim.reset(seed=seed)
    out_csv = Path(out_csv)
    events_path = sidecar_paths(out_csv)[0]
    base = cfg.pressure_baseline_n
    with SessionLogWriter(out_csv, SIMULATED_SESSION_COLUMNS) as log:
        events = EventLog(events_path, clock=lambda: 0.0)
        try:
            events.write("session_start", sync=True, source="simulation", duration_s=cfg.episode_s,
                         subject=model.subject, setting=setting.number, actors=str(actors_path), seed=seed)
            # row k: time t_k, the signals measured at t_k, the decision taken at t_k (shown over
            # [t_k, t_k+1)) and the mean torques over that period, as the recording format defines
            rows = 0
            t_k, ref_k = 0.0, float(reference_angle_deg(0.0, cfg))
            ang_k, dp_k = float(np.rad2deg(sim.theta_meas[0])), float(sim.dp_meas[0])
            for _ in range(cfg.max_agent_steps):
                a_h = np.atleast_1d(human.act(obs_h))
                a_m = np.atleast_1d(machine.act(obs_m))
                obs_h, obs_m, _r, term, trunc, info = sim.step(a_h, a_m)
                rows += 1
                log.append((t_k, ref_k, ang_k, float(info["motor_torque_nm"][0]), base + max(dp_k, 0.0),
                            base + max(-dp_k, 0.0), int(info["indicator"][0]), int(a_h[0]), int(a_m[0]),
                            float(info["machine_torque_nm"][0]), float(info["human_pd_torque_nm"][0])))
                t_k, ref_k = float(info["time_s"][0]), float(info["reference_deg"][0])
                ang_k, dp_k = float(info["angle_deg"][0]), float(info["human_action_n"][0])
                if term[0]:
                    events.write("trip", sync=True, check="range_of_motion",
                                 cause=f"simulated pedal reached a mechanical stop at "
                                       f"{float(info['angle_deg'][0]):.1f} deg")
                    break
                if trunc[0]:
                    break
            events.write("session_end", sync=True, outcome="protective_stop" if term[0] else "finished",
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


#: Segmentation of a session for re-identification. A session's indicator may change at every
#: decision (0.1 s), several times more often than the pre-experiment protocol's holds of
#: 0.8-2.5 s, so a shorter span holds as many transitions as a pre-experiment segment: 3 s
#: with 6 indicator changes in the estimation part (the pre-experiment minimum count) is
#: required, not the 10 s of a pre-experiment segment; a session that stopped earlier is
#: refused with the segment check's message. Plant segments are never taken from a session
#: (closed-loop torque is not an identification experiment for the plant).
SESSION_SEGMENTATION = {"min_biofeedback_s": 3.0, "min_indicator_changes": 3, "min_plant_s": 1e9}


def reidentify_biofeedback(session_csv: str | Path, previous_model: Any, *, subject: str | None = None,
                           max_indicator_level: int = 2, validation_fraction: float = 0.3,
                           structures: Sequence[str] = ("fopdt", "sopdt")):
    """Re-fit the biofeedback sub-model on a session's closed-loop data; keep the plant and noise.

    The indicator the agent showed is the input and the measured pressure difference the
    output, as in the pre-experiment. The session's indicator-following segments
    (:func:`identification.recording.find_segments` with :data:`SESSION_SEGMENTATION`, checked
    by :func:`identification.recording.check_segment`) are fitted jointly by
    :class:`identification.biofeedback_fit.BiofeedbackEstimator` for every structure, and
    :func:`identification.biofeedback_fit.select_structure` picks one, as ``identify`` does for a
    pre-experiment. The pedal plant, lever arm and sensor noise stay those of ``previous_model``.

    The calibrated maximum pressure difference ``dp_max`` is raised to the re-identified
    steady response to the most intense cue, ``|K| * max_indicator_level``, when that is larger:
    the hardest cue asks for the subject's hardest press, so a calibration below it is stale
    (it is never lowered).

    Returns
    -------
    (SubjectModel, list of BiofeedbackFit)
        The updated model and every candidate fit (the chosen one first).
    """

    prev = SubjectModel.load(previous_model) if isinstance(previous_model, (str, Path)) else previous_model
    rec = load_recording(session_csv)
    seg_opts = SegmentationOptions(**SESSION_SEGMENTATION)
    segs = [sg for sg in find_segments(rec, seg_opts) if sg.kind == "biofeedback"]
    if not segs:
        raise InputError("no indicator-following segment in the session (the indicator never changes); the "
                         "biofeedback sub-model cannot be re-identified from it", path=session_csv,
                         column="vr_indicator")
    for sg in segs:
        check_segment(sg, seg_opts, validation_fraction)
    exps = [BiofeedbackExperiment.from_segment(sg, validation_fraction) for sg in segs]
    fits = [BiofeedbackEstimator(name, validation_fraction=validation_fraction).fit(exps).fit_
            for name in structures]
    chosen = select_structure(fits)
    bio_info = chosen.to_dict()
    bio_info.pop("structure", None)
    bio_info.pop("params", None)
    info: dict[str, Any] = {"biofeedback": bio_info,
                            "candidates": [{k: f.to_dict().get(k) for k in ("structure", "params", "std",
                                                                             "fit_percent", "aic")} for f in fits]}
    if "plant" in prev.fit_info:
        info["plant"] = dict(prev.fit_info["plant"])
    gain = abs(float(chosen.model().to_dict()["params"]["gain_n"]))
    dp_max = max(prev.max_pressure_difference_n, gain * max_indicator_level)
    info["reidentified_from"] = {"session": str(session_csv), "segments": [sg.describe() for sg in segs],
                                 "segmentation": dict(SESSION_SEGMENTATION),
                                 "previous_biofeedback": prev.biofeedback.to_dict(),
                                 "previous_max_pressure_difference_n": prev.max_pressure_difference_n,
                                 "max_pressure_difference_rule": f"max(previous, |gain| * {max_indicator_level})"}
    model = dataclasses.replace(prev, subject=subject or prev.subject, biofeedback=chosen.model(),
                                max_pressure_difference_n=dp_max, fit_info=info)
    return model, [chosen] + [f for f in fits if f is not chosen]


def redesign(session_csv: str | Path, *, root: str | Path, subject: str, spec: SessionSpec | None = None,
             run: str | Path | None = None, steps: int = 48_000, seed: int = 0, eval_episodes: int = 4,
             design_options: Mapping[str, Any] | None = None, ppo: Mapping[str, Any] | None = None,
             keep_machine_bank: bool = True, progress: Callable[[str], None] | None = None,
             command: str = "workbench redesign") -> RedesignResult:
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
    run : path, optional
        The training run whose policies ran the session (default: the subject's newest run).
    steps : int
        Retraining budget [decisions summed over parallel episodes].
    seed : int
        Seed of the retraining and of the simulated session.
    eval_episodes : int
    design_options : mapping, optional
        :class:`identification.design.DesignSpec` overrides (the bank size always follows the
        previous policy's machine bank, so the policy can be retrained rather than restarted).
    ppo : mapping, optional
        PPO overrides of the retraining (shape fields must match the previous run's).
    keep_machine_bank : bool
        Retrain with the redesigned human PD bank and the previous machine PID bank (default:
        the session changes what is known about the subject's biofeedback, not about the pedal,
        and the machine design depends on the pedal only); False uses both redesigned banks.

    Returns
    -------
    RedesignResult
    """

    say = progress or (lambda _s: None)
    spec = spec or SessionSpec.load()
    session_csv = Path(session_csv)
    ws = SubjectWorkspace(root, subject, create=False)
    prev_run = Path(run) if run is not None else ws.latest("runs", suffix="")
    if prev_run is None:
        raise InputError("the subject has no training run to redesign from (run workbench demo or train first)",
                         path=ws.kind_dir("runs"))
    prev = TrainingRun.load(prev_run)
    prev_setting = prev.setting_obj()
    # the model and bank the policy was trained with: the run's own record, and their files
    # from the run's manifest inputs when the run is a workspace artifact
    prev_model = prev.subject_obj()
    prev_model_path = prev_bank = None
    try:
        for inp in ws.artifact(prev_run).inputs:
            p = ws.dir / inp["path"]
            if inp["path"].startswith("models/") and prev_model_path is None:
                prev_model_path = p
            elif inp["path"].startswith("banks/") and prev_bank is None:
                prev_bank = p
    except InputError:
        pass
    previous = {"run": ws.relative(prev_run), "model": None if prev_model_path is None else ws.relative(prev_model_path),
                "bank": None if prev_bank is None else ws.relative(prev_bank)}
    # an unreadable session fails here, before anything is copied into the workspace
    evaluate_session(session_csv, spec, max_pressure_difference_n=prev_model.max_pressure_difference_n)
    side = sidecar_paths(session_csv)
    sides = {sfx: p for sfx, p in ((".events.jsonl", side[0]), (".summary.json", side[1]), (".json", side[2]))
             if p.is_file()}
    sess = ws.add_file(session_csv, "sessions", "session", command=command, sidecars=sides)
    before = check_spec(evaluate_session(sess, spec, max_pressure_difference_n=prev_model.max_pressure_difference_n),
                        spec)
    say(f"session {sess.name}: " + ("meets the specification" if before.passed else
                                    "FAILS the specification: " + "; ".join(before.failures)))
    before_trace = SessionTrace.from_session_log(sess, subject=subject, setting=str(prev_setting.number),
                                                 expected_duration_s=before.evaluation.planned_duration_s)
    if before.passed:
        report = _redesign_report(ws, checks={"session": before.to_dict()}, traces=[before_trace],
                                  inputs=[sess, prev_run], command=command, spec=spec)
        return RedesignResult(before=before, after=None, session=sess, report=report, previous=previous)

    # 1. re-identify the biofeedback model from the session's closed-loop data
    say("re-identifying the biofeedback sub-model from the session")
    new_model, _ = reidentify_biofeedback(sess, prev_model, subject=subject)
    inputs = [sess] + ([prev_model_path] if prev_model_path else [])
    with ws.new_artifact("models", "model", ".json", inputs=inputs, command=command,
                         parameters={"reidentified_from_session": ws.relative(sess)}) as st:
        new_model.save(st.path)
    model_path = st.final_path
    say(f"    {prev_model.biofeedback.to_dict()['params']} -> {new_model.biofeedback.to_dict()['params']}; "
        f"dp_max {prev_model.max_pressure_difference_n:g} -> {new_model.max_pressure_difference_n:g} N")
    # 2. redesign the banks on it (same sizes as the previous policy's banks; same reward)
    say("redesigning the sub-controller banks")
    opts = dict(design_options or {})
    opts["bank_size"] = len(prev_setting.machine_pid)
    opts["human_levels"] = list(opts.get("human_levels", [2, 1]))[: len(prev_setting.human_pd)]
    bank_path = pipeline.design_step(ws, model_path, reward=prev_setting.reward, options=opts, command=command)

    designed = load_controller_bank(bank_path)
    if keep_machine_bank:
        # the plant is unchanged, so is its machine PID design: only the human PD bank depends on
        # the biofeedback model; the machine bank stays the one the policy was trained with
        retrain_setting = dataclasses.replace(prev_setting, human_pd=designed.human_pd, paper_value=None,
                                              note=f"human PD bank redesigned ({ws.relative(bank_path)}), machine "
                                                   f"PID bank kept from {ws.relative(prev_run)}")
    else:
        retrain_setting = dataclasses.replace(designed, number=prev_setting.number, reward=prev_setting.reward)
    # 3. retrain from the previous policies
    say(f"retraining from {ws.relative(prev_run)} ({steps} steps)")
    runs = pipeline.train_step(ws, [pipeline.TrainSpec("redesign", setting=retrain_setting, bank=None,
                                                         extra_inputs=(str(bank_path),))], model_path,
                               steps=steps, seed=seed, eval_episodes=eval_episodes, workers=1,
                               env=prev.env_config, ppo=ppo, init_from={"redesign": prev_run}, command=command,
                               progress=progress)
    new_run = runs["redesign"]
    # 4. simulate the new design on the re-identified model, as a session, and check it
    say("simulating the new design on the re-identified model")
    with ws.new_artifact("sessions", "simulated", ".csv", inputs=[new_run / "actors.json", model_path], seed=seed,
                         command=command, parameters={"source": "simulation"}) as st:
        st.path.unlink(missing_ok=True)
        simulate_session(new_run / "actors.json", new_model, st.path, seed=seed)
        ev_side = sidecar_paths(st.path)[0]
        st.companions[".events.jsonl"] = ev_side
    Path(ev_side).unlink(missing_ok=True)
    sim_sess = st.final_path
    after = check_spec(dataclasses.replace(evaluate_session(sim_sess, spec, max_pressure_difference_n=new_model
                                                            .max_pressure_difference_n), source="simulation"), spec)
    say("new design in simulation: " + ("meets the specification" if after.passed else
                                        "still FAILS: " + "; ".join(after.failures)))
    after_trace = SessionTrace.from_session_log(sim_sess, subject=subject, setting="redesigned",
                                                expected_duration_s=after.evaluation.planned_duration_s,
                                                source="simulation on the re-identified model")
    if prev_bank is not None:
        extra = [bank_section(json_load(prev_bank), section_id="bank-before", title="Controller bank before")]
    else:

        extra = [setting_section(prev.setting, section_id="bank-before", title="Controller bank before",
                                 note=f"The banks the previous policy ({ws.relative(prev_run)}) was trained with.")]
    after_sec = bank_section(json_load(bank_path), section_id="bank-after", title="Controller bank after")
    if keep_machine_bank:
        after_sec = dataclasses.replace(after_sec, paragraphs=after_sec.paragraphs + (
            "Retrained with this design's human PD bank and the previous machine PID bank "
            f"({', '.join(f'[{g.kp:g}, {g.ki:g}, {g.kd:g}]' for g in prev_setting.machine_pid)}): the pedal plant "
            "is unchanged, and the machine design depends on it alone.",))
    extra.append(after_sec)
    report = _redesign_report(ws, checks={"before": before.to_dict(), "after": after.to_dict()},
                              traces=[before_trace, after_trace], inputs=[sess, model_path, bank_path, new_run,
                                                                          sim_sess],
                              command=command, spec=spec, models=(prev_model, new_model), extra=extra,
                              run=new_run)
    return RedesignResult(before=before, after=after, session=sess, report=report, model=model_path,
                          bank=bank_path, run=new_run, simulated_session=sim_sess, previous=previous)


def json_load(path: str | Path) -> Any:

    return read_json(path)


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
