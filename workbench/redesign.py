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
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from workbench.errors import ConfigError, InputError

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
    min_human_action_mse_n2, max_human_action_mse_n2 : float
        Band for the mean squared pressure difference ``mean(dp^2)`` [N^2].
    min_completion : float
        Fraction of the planned duration the session must cover, in (0, 1].
    planned_duration_s : float
        Planned exercise duration [s] (a session's event log overrides it).
    max_safety_trips : int
        Protective stops allowed.
    """

    name: str = "default"
    max_tracking_mse_deg2: float = 25.0
    min_human_action_mse_n2: float = 25.0
    max_human_action_mse_n2: float = 900.0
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
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", column=f"spec.{f.name}")
        if isinstance(self.max_safety_trips, float) and not self.max_safety_trips.is_integer():
            raise ConfigError("must be a whole number", column="spec.max_safety_trips")
        if self.min_human_action_mse_n2 > self.max_human_action_mse_n2:
            raise ConfigError("min_human_action_mse_n2 is above max_human_action_mse_n2",
                              column="spec.min_human_action_mse_n2")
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
            line = getattr(exc, "lineno", None)
            if line is None:
                import re

                m = re.search(r"line (\d+)", str(exc))
                line = int(m.group(1)) if m else None
            raise InputError(f"invalid TOML: {exc}", path=where, line=line) from None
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
    meta : dict
        File names, row counts.
    """

    source: str
    tracking_mse_deg2: float
    human_action_mse_n2: float
    duration_s: float
    planned_duration_s: float
    completion: float
    safety_trips: int = 0
    trip_causes: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["schema"] = EVALUATION_SCHEMA
        d["trip_causes"] = list(self.trip_causes)
        d["meta"] = dict(self.meta)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SessionEvaluation":
        d = {k: v for k, v in data.items() if k != "schema"}
        d["trip_causes"] = tuple(d.get("trip_causes", ()))
        return cls(**d)


def evaluate_signals(time_s: np.ndarray, reference_deg: np.ndarray, angle_deg: np.ndarray,
                     human_action_n: np.ndarray, *, planned_duration_s: float, safety_trips: int = 0,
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
                             safety_trips=int(safety_trips), trip_causes=tuple(trip_causes), meta=dict(meta or {}))


def evaluate_session(path: str | Path, spec: SessionSpec | None = None) -> SessionEvaluation:
    """Measure a session log: tracking and human action MSE, completion and safety trips.

    Parameters
    ----------
    path : path
        ``SESSION.csv`` (recording format; any extra columns allowed). A torn tail (a crash
        mid-write) is refused: a redesign on a damaged log needs a repaired or recovered file.
    spec : SessionSpec, optional
        Supplies the planned duration when the session has no event log.

    Raises
    ------
    InputError
        Bad rows (naming the file, line and column), missing columns, a missing file.
    """
    from identification.recording import load_recording
    from workbench.robot.session_log import read_events, sidecar_paths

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
        from workbench.io import read_json

        summary = read_json(summary_path)
        trip = summary.get("trip") if isinstance(summary, Mapping) else None
        if isinstance(trip, Mapping):
            trips.append(f"{trip.get('check', '?')}: {trip.get('cause', '')}".strip())
    c = rec.columns
    return evaluate_signals(rec.time_s, c["ref_angle_deg"], c["pedal_angle_deg"], rec.pressure_difference_n,
                            planned_duration_s=planned, safety_trips=len(trips), trip_causes=tuple(trips),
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
    items = (
        CheckItem("tracking_mse_deg2", ev.tracking_mse_deg2, f"<= {spec.max_tracking_mse_deg2:g}",
                  ev.tracking_mse_deg2 <= spec.max_tracking_mse_deg2),
        CheckItem("human_action_mse_n2", ev.human_action_mse_n2,
                  f"in [{spec.min_human_action_mse_n2:g}, {spec.max_human_action_mse_n2:g}]",
                  spec.min_human_action_mse_n2 <= ev.human_action_mse_n2 <= spec.max_human_action_mse_n2),
        CheckItem("completion", ev.completion, f">= {spec.min_completion:g}",
                  ev.completion >= spec.min_completion - 1e-9),
        CheckItem("safety_trips", float(ev.safety_trips), f"<= {spec.max_safety_trips:g}",
                  ev.safety_trips <= spec.max_safety_trips),
    )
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

    The greedy actors drive :class:`rl.core.BatchedRehabSim` (one episode) and every decision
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
        :class:`rl.core.EnvConfig` field overrides.

    Returns
    -------
    Path
        ``out_csv``.
    """
    from rl.core import BatchedRehabSim, EnvConfig, reference_angle_deg
    from rl.numpy_policy import ActorsFile
    from submodels.settings import Setting
    from submodels.subject import SubjectModel
    from workbench.robot.session_log import EventLog, SessionLogWriter, sidecar_paths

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
