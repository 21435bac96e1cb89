"""Procedure Step 3's yardstick: the design specification, session metrics and the check.

A :class:`SessionSpec` (TOML, default ``workbench/specs/default.toml``) states what one
exercise must achieve. :func:`evaluate_session` reads a robot session log (the recording
format plus the agents' actions, :mod:`workbench.robot.session_log`) and its event log, and
measures what the specification constrains (:class:`SessionEvaluation`): tracking MSE
[deg^2], human action MSE [N^2] (mean squared pressure difference ``front - back``),
completion (fraction of the planned duration logged before the session ended) and safety
trips; :func:`evaluate_signals` does the same for signals in memory (a simulated session).
:func:`check_spec` compares those numbers with the specification (:class:`SpecCheck`).

The metrics themselves (:func:`tracking_mse_deg2`, :func:`human_action_mse_n2`,
:func:`time_span_s`, :func:`logged_duration_s`) are defined here once; the report's session
traces (:class:`workbench.report_traces.SessionTrace`) use them too.
:func:`workbench.redesign_loop.redesign` is the loop that acts on a failed check.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from identification.recording import load_recording
from submodels.errors import ConfigError, InputError
from submodels.io import read_json
from workbench.robot.session_log import read_events, sidecar_paths

SPEC_SCHEMA_TABLE = "spec"
EVALUATION_SCHEMA = "dammrl.session-evaluation/1"
CHECK_SCHEMA = "dammrl.spec-check/1"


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


def time_span_s(time_s: np.ndarray) -> float:
    """Last minus first sample time [s]; 0 with fewer than two samples."""
    t = np.asarray(time_s, dtype=float)
    return float(t[-1] - t[0]) if t.size > 1 else 0.0


def logged_duration_s(time_s: np.ndarray) -> float:
    """What a session covered: :func:`time_span_s` plus one sample interval (the median step) [s]."""
    t = np.asarray(time_s, dtype=float)
    return time_span_s(t) + (float(np.median(np.diff(t))) if t.size > 1 else 0.0)


def tracking_mse_deg2(reference_deg: np.ndarray, angle_deg: np.ndarray) -> float:
    """Mean squared tracking error ``mean((ref - angle)^2)`` [deg^2]; NaN without samples."""
    e = np.asarray(reference_deg, dtype=float) - np.asarray(angle_deg, dtype=float)
    return float(np.mean(e * e)) if e.size else math.nan


def human_action_mse_n2(human_action_n: np.ndarray) -> float:
    """Mean squared human action (pressure difference) ``mean(dp^2)`` [N^2]; NaN without samples."""
    dp = np.asarray(human_action_n, dtype=float)
    return float(np.mean(dp * dp)) if dp.size else math.nan


def evaluate_signals(time_s: np.ndarray, reference_deg: np.ndarray, angle_deg: np.ndarray,
                     human_action_n: np.ndarray, *, planned_duration_s: float, max_pressure_difference_n: float,
                     safety_trips: int = 0,
                     trip_causes: tuple[str, ...] = (), source: str = "session",
                     meta: Mapping[str, Any] | None = None) -> SessionEvaluation:
    """Spec quantities of one exercise's signals (arrays at one rate, equal length)."""
    if np.asarray(time_s).size == 0:
        raise InputError("no samples", column="time_s")
    duration = logged_duration_s(time_s)
    return SessionEvaluation(source=source, tracking_mse_deg2=tracking_mse_deg2(reference_deg, angle_deg),
                             human_action_mse_n2=human_action_mse_n2(human_action_n), duration_s=duration,
                             planned_duration_s=float(planned_duration_s),
                             completion=float(min(1.0, duration / planned_duration_s + 1e-9)),
                             max_pressure_difference_n=float(max_pressure_difference_n),
                             safety_trips=int(safety_trips), trip_causes=tuple(trip_causes), meta=dict(meta or {}))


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
                            planned_duration_s=planned, max_pressure_difference_n=dp_max, safety_trips=len(trips),
                            trip_causes=tuple(trips), source="session",
                            meta={"file": str(path), "rows": rec.n_samples,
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


__all__ = ["SPEC_SCHEMA_TABLE", "EVALUATION_SCHEMA", "CHECK_SCHEMA", "SessionSpec", "SessionEvaluation",
           "time_span_s", "logged_duration_s", "tracking_mse_deg2", "human_action_mse_n2", "evaluate_signals",
           "evaluate_session", "CheckItem", "SpecCheck", "check_spec"]
