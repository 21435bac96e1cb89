"""Session traces: the time series behind the paper's comparison plots, and their plots.

The paper's result figures (Figs. "Comparison Plot for Subject S Setting N") show, over one
exercise, the reference and the actual pedal angle, the human action (pressure difference),
the indicator and the machine sub-controller in force. A :class:`SessionTrace` holds exactly
those signals at the sensor rate, from either source:

* a robot session log (:meth:`SessionTrace.from_session_log`, the recording format plus the
  agents' actions, see :mod:`workbench.robot.session_log`), or
* a greedy rollout of trained actors on a subject model (:func:`simulate_trace`), using the
  same simulator (:class:`rl.simulator.BatchedRehabSim`) the agents were trained in.

Both serialise to JSON (:meth:`SessionTrace.to_dict`), and reports plot them only from there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from rl.rollout import TRACE_SIGNALS, greedy_trace
from submodels.errors import InputError
from submodels.io import require_schema
from workbench.report import new_figure
from workbench.robot.session_log import read_session_log
from workbench.session_spec import (
    human_action_mse_n2,
    logged_duration_s,
    time_span_s,
    tracking_mse_deg2,
)

TRACE_SCHEMA = "dammrl.trace/1"
_SIGNALS = TRACE_SIGNALS


@dataclass(frozen=True)
class SessionTrace:
    """One exercise's signals (decision-rate or sensor-rate samples).

    Attributes
    ----------
    subject : str
    setting : str
        Setting label (``"2"``, ``"designed"``).
    source : str
        ``"simulation"`` or ``"session"`` (and the file it came from, in ``meta``).
    time_s : ndarray
    reference_deg, angle_deg : ndarray
        Reference and measured pedal angle [deg].
    human_action_n : ndarray
        Pressure difference ``front - back`` [N].
    indicator : ndarray
        The indicator shown, -2..2.
    machine_pid_index : ndarray
        Machine PID in force (0-based; the paper numbers them from 1).
    completed : bool
        The exercise ran its full length without a stop.
    meta : dict
    """

    subject: str
    setting: str
    source: str
    time_s: np.ndarray
    reference_deg: np.ndarray
    angle_deg: np.ndarray
    human_action_n: np.ndarray
    indicator: np.ndarray
    machine_pid_index: np.ndarray
    completed: bool = True
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.time_s)
        for name in _SIGNALS:
            if len(getattr(self, name)) != n:
                raise InputError(f"trace signal {name} has {len(getattr(self, name))} samples, time_s has {n}",
                                 column=name)

    # -- statistics (same definitions as the paper's Table 3) ----------------------------------
    @property
    def tracking_mse_deg2(self) -> float:
        """``mean((ref - angle)^2)`` [deg^2]: :func:`workbench.session_spec.tracking_mse_deg2`."""
        return tracking_mse_deg2(self.reference_deg, self.angle_deg)

    @property
    def human_action_mse_n2(self) -> float:
        """``mean(dp^2)`` [N^2]: :func:`workbench.session_spec.human_action_mse_n2`."""
        return human_action_mse_n2(self.human_action_n)

    @property
    def duration_s(self) -> float:
        """Last minus first sample time [s]: :func:`workbench.session_spec.time_span_s`."""
        return time_span_s(self.time_s)

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"schema": TRACE_SCHEMA, "subject": self.subject, "setting": self.setting,
                             "source": self.source, "completed": bool(self.completed), "meta": dict(self.meta)}
        for name in _SIGNALS:
            d[name] = [float(v) for v in np.asarray(getattr(self, name), dtype=float)]
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "SessionTrace":
        require_schema(data, TRACE_SCHEMA, "a trace", where)
        arrays = {}
        for name in _SIGNALS:
            try:
                a = np.asarray(data[name], dtype=float)
            except (KeyError, TypeError, ValueError):
                raise InputError("must be a list of numbers", path=where, column=name) from None
            if a.ndim != 1 or not np.all(np.isfinite(a)):
                raise InputError("must be a finite 1-D list", path=where, column=name)
            arrays[name] = a
        return cls(subject=str(data.get("subject", "")), setting=str(data.get("setting", "")),
                   source=str(data.get("source", "")), completed=bool(data.get("completed", True)),
                   meta=dict(data.get("meta", {})), **arrays)

    @classmethod
    def from_session_log(cls, path: str | Path, *, subject: str = "", setting: str = "",
                         expected_duration_s: float | None = None, source: str = "session") -> "SessionTrace":
        """Read a robot session log (recording format; ``machine_action`` column optional).

        ``completed`` is true when the log covers ``expected_duration_s`` (within one sample;
        a protective stop ends the log early).
        """

        log = read_session_log(path)
        if log.n_rows == 0:
            raise InputError("session log has no samples", path=path)
        t = log["time_s"]
        dp = log["front_pressure_n"] - log["back_pressure_n"]
        machine = log["machine_action"] if "machine_action" in log.columns else np.full(t.size, np.nan)
        completed = True
        if expected_duration_s is not None:
            completed = logged_duration_s(t) >= expected_duration_s - 1e-9
        return cls(subject=subject, setting=setting, source=source, time_s=t,
                   reference_deg=log["ref_angle_deg"], angle_deg=log["pedal_angle_deg"], human_action_n=dp,
                   indicator=log["vr_indicator"], machine_pid_index=machine, completed=bool(completed),
                   meta={"file": str(path), "rows": log.n_rows})

    # -- plotting -----------------------------------------------------------------------------
    def plot(self, title: str | None = None):
        """The paper's comparison plot: angle, human action, indicator, machine PID over time.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig = new_figure((9, 7.5))
        ax = fig.subplots(4, 1, sharex=True, gridspec_kw={"height_ratios": [2.2, 1.6, 1, 1]})
        t = self.time_s
        ax[0].plot(t, self.reference_deg, "k--", lw=1.2, label="reference")
        ax[0].plot(t, self.angle_deg, color="tab:blue", lw=1.2, label="actual")
        ax[0].set_ylabel("angle [deg]")
        ax[0].legend(loc="upper right", fontsize=8)
        ax[1].plot(t, self.human_action_n, color="goldenrod", lw=1.0)
        ax[1].set_ylabel("human action\ndp [N]")
        ax[2].step(t, self.indicator, where="post", color="tab:red", lw=1.0)
        ax[2].set_ylabel("indicator v")
        ax[2].set_yticks([-2, -1, 0, 1, 2])
        ax[2].set_ylim(-2.5, 2.5)
        ax[3].step(t, self.machine_pid_index + 1, where="post", color="tab:green", lw=1.0)
        ax[3].set_ylabel("machine PID")
        n_pid = int(self.meta.get("n_machine_pid") or 0)
        if np.isfinite(self.machine_pid_index).any():
            n_pid = max(n_pid, int(np.nanmax(self.machine_pid_index)) + 1)
        ax[3].set_yticks(range(1, max(n_pid, 2) + 1))
        ax[3].set_ylim(0.5, max(n_pid, 2) + 0.5)
        ax[3].set_xlabel("time [s]")
        for a in ax:
            a.grid(alpha=0.3)
        state = "" if self.completed else " — NOT COMPLETED"
        fig.suptitle(title or f"Subject {self.subject}, setting {self.setting} ({self.source}){state}", fontsize=11)
        fig.tight_layout()
        return fig


def simulate_trace(actors_path: str | Path, *, model: Any = None, subject: str = "", setting_label: str = "",
                   seed: int = 0, config_overrides: Mapping[str, Any] | None = None) -> SessionTrace:
    """Greedy rollout of a trained pair on a subject model, recorded at the decision rate.

    Parameters
    ----------
    actors_path : path
        ``actors.json`` (``dammrl.actors/1``) of a training run; it carries the setting and
        the environment configuration the actors were trained with.
    model : SubjectModel, mapping or None
        The simulated subject (None: the default subject).
    subject, setting_label : str
        Labels for the plot.
    seed : int
        Simulator seed (sensor and force noise).
    config_overrides : mapping, optional
        :class:`rl.simulator.EnvConfig` fields to change (e.g. a shorter episode).

    Returns
    -------
    SessionTrace
        ``completed`` is False when the episode ended at a mechanical stop.
    """
    return trace_from_record(greedy_trace(actors_path, model=model, seed=seed, config_overrides=config_overrides),
                             subject=subject, setting_label=setting_label)


def trace_from_record(record: Mapping[str, Any], *, subject: str = "", setting_label: str = "") -> SessionTrace:
    """The :class:`SessionTrace` of a :func:`rl.rollout.greedy_trace` record (labels default to its own)."""
    return SessionTrace(subject=subject or record["subject"], setting=setting_label or str(record["setting"]),
                        source="simulation", completed=record["completed"],
                        meta={"actors": record["actors"], "seed": record["seed"],
                              "n_machine_pid": record["n_machine_pid"]},
                        **{k: np.asarray(record["signals"][k]) for k in _SIGNALS})


__all__ = ["TRACE_SCHEMA", "SessionTrace", "simulate_trace", "trace_from_record"]
