"""The pre-experiment's plan, its analyses and its result (:mod:`workbench.robot.preexperiment` runs it).

:class:`PreExperimentPlan` (timing, hold gains, probe, margins), the per-phase command arrays,
the calibration's analysis (:func:`analyse_calibration`: ``dp_max``, pressure baseline, reaction
and rise time), the quick estimate of the pedal (:func:`quick_plant_estimate`) and
:class:`PreExperimentResult`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from identification.synthetic import Protocol
from submodels.controllers import PIDGains
from workbench.robot.safety import Trip

#: What the HMI tells the patient in each phase.
PROMPTS = {
    "baseline": "Relax your foot", "push_toes": "Push with your toes as hard as you can",
    "rest_toes": "Relax", "push_heel": "Push with your heel as hard as you can", "rest_heel": "Relax",
    "biofeedback": None, "gap": "Relax your foot: the pedal will move by itself",
    "probe": "Stay relaxed: the pedal moves by itself", "plant": "Stay relaxed: the pedal moves by itself",
    "tail": "Stay relaxed",
}


@dataclass(frozen=True)
class PreExperimentPlan:
    """Timing and excitation of the pre-experiment (SI units; robot seconds).

    Attributes
    ----------
    baseline_s, prompt_s, recover_s : float
        Rest at the start (the pressure baseline), each maximal push, the rest after each [s].
    protocol : identification.synthetic.Protocol
        Biofeedback and plant timing, hold ranges and the excitation's static angle amplitude,
        as the bundled recordings (``rest_s`` before the schedule, ``biofeedback_s``, ``gap_s``,
        ``plant_s``, ``tail_s``, ``hold_range_s``, ``torque_hold_range_s``, ``angle_amplitude_rad``).
    hold_gains : PIDGains
        The machine PID that holds the pedal (and drives the probe) [N m/rad, N m/(rad s), N m s/rad].
    probe_angle_deg, probe_rate_deg_s, probe_hold_s : float
        The quick estimate's ramps: their angle, rate and the hold at each end.
    velocity_margin : float
        The excitation's largest torque step over the damping stays under this fraction of
        the patient's velocity limit (``step / b`` bounds a step's peak speed; on the default
        pedal the peak measured is about a third of it, 24 deg/s at a margin of 0.3).
    seed : int
        Seed of the schedule and the excitation.
    """

    baseline_s: float = 2.0
    prompt_s: float = 3.0
    recover_s: float = 2.0
    protocol: Protocol = field(default_factory=Protocol)
    hold_gains: PIDGains = field(default_factory=lambda: PIDGains(200.0, 400.0, 4.0))
    probe_angle_deg: float = 6.0
    probe_rate_deg_s: float = 20.0
    probe_hold_s: float = 0.7
    velocity_margin: float = 0.6
    seed: int = 0


@dataclass
class _Phase:
    """One phase: per-sample indicator, reference [rad, rad/s] and torque (None: position hold)."""

    name: str
    indicator: np.ndarray
    ref_rad: np.ndarray
    ref_vel: np.ndarray
    torque_nm: np.ndarray | None = None
    start_k: int = 0

    @property
    def n(self) -> int:
        return int(self.indicator.size)


def _rest(name: str, n: int, indicator: int = 0) -> _Phase:
    return _Phase(name, np.full(n, indicator, dtype=int), np.zeros(n), np.zeros(n))


def _ramp_profile(angle_rad: float, rate_rad_s: float, hold_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """0 -> +a -> 0 -> -a -> 0 in ramps of ``rate``, holding ``hold_s`` at each corner: (angle, velocity)."""
    n_ramp = max(1, int(round(angle_rad / rate_rad_s / dt_s)))
    n_hold = int(round(hold_s / dt_s))
    up = np.linspace(0.0, 1.0, n_ramp + 1)[1:]
    pieces, vel = [], []
    for a, b in ((0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0)):
        pieces += [a + (b - a) * up, np.full(n_hold, b)]
        vel += [np.full(n_ramp, (b - a) * rate_rad_s), np.zeros(n_hold)]
    return angle_rad * np.concatenate(pieces), np.concatenate(vel)


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Means of every ``n`` consecutive samples (``len(x) - n + 1`` of them; ``x`` itself when shorter)."""
    if x.size < n or n <= 1:
        return x.astype(float)
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[n:] - c[:-n]) / n


def analyse_calibration(dp_rest: np.ndarray, dp_toes: np.ndarray, dp_heel: np.ndarray, front_rest: np.ndarray,
                        back_rest: np.ndarray, dt_s: float) -> dict[str, float]:
    """``dp_max``, the pressure baseline and the person's reaction and rise time from the calibration.

    Parameters
    ----------
    dp_rest : ndarray
        ``front - back`` at rest [N] (the end of the baseline).
    dp_toes, dp_heel : ndarray
        ``front - back`` from the toe (heel) prompt's onset to its end [N].
    front_rest, back_rest : ndarray
        The two sensors at rest [N].
    dt_s : float
        Sample time [s].

    Returns
    -------
    dict
        ``max_pressure_difference_n`` (the larger of the toe and heel push, each the largest
        1 s mean of ``|dp - dp_rest|``), ``toe_push_n``, ``heel_push_n``, ``dp_rest_n``,
        ``pressure_baseline_front_n``, ``pressure_baseline_back_n``, ``reaction_time_s`` (first
        crossing of 10 % of the held toe push, the mean of the prompt's second half, after the prompt) and
        ``rise_time_s`` (10 % to 90 %).
    """
    rest = float(np.mean(dp_rest))
    n = max(1, int(round(1.0 / dt_s)))
    toes = float(np.max(moving_mean(dp_toes - rest, n)))
    heel = float(np.max(moving_mean(rest - dp_heel, n)))
    m = max(1, int(round(0.05 / dt_s)))
    smooth = moving_mean(dp_toes - rest, m)                    # smooth[i]: the mean of samples i .. i + m - 1
    plateau = float(np.mean(smooth[smooth.size // 2:]))       # the held push, for the rise
    above10 = np.nonzero(smooth >= 0.1 * plateau)[0]
    above90 = np.nonzero(smooth >= 0.9 * plateau)[0]
    t10 = (above10[0] + (m - 1) / 2) * dt_s if above10.size else math.nan     # at the window's centre
    t90 = (above90[0] + (m - 1) / 2) * dt_s if above90.size else math.nan
    return {"max_pressure_difference_n": max(toes, heel), "toe_push_n": toes, "heel_push_n": heel,
            "dp_rest_n": rest, "pressure_baseline_front_n": float(np.mean(front_rest)),
            "pressure_baseline_back_n": float(np.mean(back_rest)), "reaction_time_s": t10,
            "rise_time_s": t90 - t10}


def quick_plant_estimate(angle_rad: np.ndarray, torque_nm: np.ndarray, dt_s: float) -> dict[str, float]:
    """Stiffness and damping from the probe: least squares of ``torque = k theta + b omega``.

    ``torque`` is the motor torque plus the subject's (``r dp``) over each interval, ``omega``
    the central difference of the angle; the inertia is neglected (the ramps hardly accelerate).
    """
    omega = np.gradient(angle_rad, dt_s)
    a = np.column_stack([angle_rad, omega])
    (k, b), *_ = np.linalg.lstsq(a, torque_nm, rcond=None)
    return {"stiffness_nm_per_rad": float(k), "damping_nm_s_per_rad": float(b)}


@dataclass
class PreExperimentResult:
    """Outcome of a pre-experiment.

    Attributes
    ----------
    trip : Trip or None
        The protective stop that ended it early, if any.
    rows : int
        Rows of the recording.
    complete : list of str
        The phases completed (``biofeedback`` and ``plant`` are the segments ``identify`` fits).
    path : Path
        The recording.
    results : dict
        Calibration, schedule and plant excitation (as in the sidecar's ``extra.pre_experiment``).
    """

    trip: Trip | None
    rows: int
    complete: list[str]
    path: Path
    results: dict[str, Any]
    drive_disabled_confirmed: bool | None = None
    wall_duration_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def outcome(self) -> str:
        return "finished" if self.trip is None else "protective_stop"

    @property
    def segments_complete(self) -> list[str]:
        return [s for s in ("biofeedback", "plant") if s in self.complete]

    def report(self) -> str:
        lines = []
        if self.trip is None:
            lines.append(f"pre-experiment finished: {self.rows} samples recorded to {self.path}")
        else:
            lines.append(f"PROTECTIVE STOP ({self.trip.check}): {self.trip.cause}")
            lines.append(f"  kept {self.rows} samples in {self.path}; complete: "
                         + (", ".join(self.complete) or "nothing") + "; segments for identify: "
                         + (", ".join(self.segments_complete) or "none"))
        cal = self.results.get("calibration")
        if cal:
            lines.append(f"  calibration: dp_max {cal['max_pressure_difference_n']:.1f} N (toes "
                         f"{cal['toe_push_n']:.1f} N, heel {cal['heel_push_n']:.1f} N), baseline front "
                         f"{cal['pressure_baseline_front_n']:.1f} N / back {cal['pressure_baseline_back_n']:.1f} N, "
                         f"reaction {cal['reaction_time_s']:.2f} s, rise {cal['rise_time_s']:.2f} s")
        exc = self.results.get("plant_excitation")
        if exc:
            amp = f"{exc['amplitude_nm']:.2f} N m" if exc["mode"] == "torque" else f"{exc['amplitude_rad']:.3f} rad"
            lines.append(f"  plant excitation: {exc['mode']} mode, amplitude {amp}")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


__all__ = ["PROMPTS", "PreExperimentPlan", "PreExperimentResult", "analyse_calibration", "quick_plant_estimate",
           "moving_mean"]
