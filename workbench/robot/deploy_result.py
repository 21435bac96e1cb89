"""What a deployment session records as it runs and reports at its end: latency statistics and the result.

:class:`_SessionState` is the bookkeeping the session loop of :class:`workbench.robot.runtime.DeployRuntime`
carries from sample to sample (the decision in force, the torque sums, the latency and
arrival lists); :class:`DeploymentResult` is what it returns and writes to ``SESSION.summary.json``.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from workbench.robot.safety import Trip


def latency_stats(values_s: Any) -> dict[str, float]:
    """Count, mean, p50, p90, p99 and max of durations given in seconds, reported in microseconds."""
    v = np.asarray(values_s, dtype=float)
    if v.size == 0:
        return {"count": 0}
    us = v * 1e6
    return {"count": int(v.size), "mean_us": float(us.mean()), "p50_us": float(np.percentile(us, 50)),
            "p90_us": float(np.percentile(us, 90)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


@dataclass
class DeploymentResult:
    """Outcome of a session (also written to ``SESSION.summary.json``).

    Attributes
    ----------
    outcome : str
        ``"finished"``, ``"ended_by_operator"`` (an orderly early end, :mod:`workbench.robot.operator`)
        or ``"protective_stop"``.
    exit_code : int
        0 or 3.
    rows : int
        Samples written to the session log.
    trip : Trip or None
    latency : dict
        ``step`` (compute per sample), ``decision`` (samples with an actor decision),
        ``round_trip`` (heartbeat RTT), ``inter_arrival`` (wall time between samples); each
        from :func:`latency_stats`.
    """

    outcome: str
    exit_code: int
    rows: int
    trip: Trip | None
    latency: dict[str, dict[str, float]]
    rejected_frames: int
    sequence_gaps: int
    log_path: Path
    events_path: Path
    summary_path: Path
    wall_duration_s: float
    robot_time_s: float | None
    drive_disabled_confirmed: bool | None = None
    notes: list[str] = field(default_factory=list)
    #: The operator's pauses and early end (:func:`workbench.robot.operator.summary`).
    operator: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.session_summary/1", "outcome": self.outcome, "exit_code": self.exit_code,
                "rows": self.rows, "trip": None if self.trip is None else self.trip.to_dict(),
                "drive_disabled_confirmed": self.drive_disabled_confirmed,
                "latency": self.latency, "rejected_frames": self.rejected_frames,
                "sequence_gaps": self.sequence_gaps, "log": str(self.log_path), "events": str(self.events_path),
                "wall_duration_s": self.wall_duration_s, "robot_time_s": self.robot_time_s, "notes": self.notes,
                "operator": self.operator}

    def report(self) -> str:
        """Lines for the terminal: outcome, rows, latency statistics."""
        lines = []
        if self.trip is None:
            early = f" (ended early by the operator, {self.operator['ended_by']})" if self.outcome == \
                "ended_by_operator" else ""
            lines.append(f"session finished{early}: {self.rows} samples logged to {self.log_path}")
        else:
            lines.append(f"PROTECTIVE STOP ({self.trip.check}): {self.trip.cause}")
            confirm = {True: "robot confirmed the drive disabled", False: "no confirmation from the robot "
                       "(link down)", None: ""}[self.drive_disabled_confirmed]
            lines.append(f"  drive disable sent; {confirm}; {self.rows} samples logged to {self.log_path}")
        for name in ("step", "decision", "inter_arrival", "round_trip"):
            s = self.latency.get(name, {})
            if s.get("count"):
                lines.append(f"  latency {name:13s} n={s['count']:6d}  p50 {s['p50_us']:9.1f} us  "
                             f"p99 {s['p99_us']:9.1f} us  max {s['max_us']:9.1f} us")
        if self.rejected_frames or self.sequence_gaps:
            lines.append(f"  rejected frames: {self.rejected_frames}, sequence gaps: {self.sequence_gaps} "
                         f"(reasons in {self.events_path})")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


@dataclass
class _SessionState:
    last_k: int = -1
    last_seq: int = 0
    last_time_s: float = 0.0
    last_angle_deg: float = 0.0
    ref_deg: float = 0.0
    decision_index: int = -1
    n_decisions: int = 0
    indicator: int = 0
    human_action: int = 2
    human_index: int = -1
    machine_action: int = 0
    sum_machine: float = 0.0
    sum_human: float = 0.0
    n_sum: int = 0
    queued_samples: int = 0
    rejected: int = 0
    gaps: int = 0
    # per-sample times as packed doubles (8 bytes a sample, not a list's 32: a 40-minute session holds 240,000)
    step: array = field(default_factory=lambda: array("d"))
    decision_step: array = field(default_factory=lambda: array("d"))
    arrivals: array = field(default_factory=lambda: array("d"))
    rtt: array = field(default_factory=lambda: array("d"))
    fault_traceback: str | None = None
    lsl_time_s: float = 0.0                    # receive time of the sample in hand (the lsl_time_s column) [s]
    first_lsl_time_s: float | None = None      # ... of the session's first sample, and its robot time [s]
    first_time_s: float | None = None
    probabilities: np.ndarray | None = None    # MMAE posterior over the observed bank (None: not started)


__all__ = ["latency_stats", "DeploymentResult"]
