"""Bank design: the machine PID and human PD members, the result object behind ``CONTROLLERS.json``.

See :mod:`identification.design` for the formulation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from identification.design.metrics import (
    ControllerMetrics,
    ExerciseSpec,
    exercise_torque_nm,
    human_pd_metrics,
    machine_pid_metrics,
)
from identification.design.pid import DesignSpec, PIDDesignProblem
from submodels.controllers import PIDGains
from submodels.errors import ConfigError
from submodels.io import write_json_atomic
from submodels.plant import PedalParams
from submodels.settings import CONTROLLERS_SCHEMA as SCHEMA
from submodels.settings import RewardWeights, Setting, load_settings
from submodels.subject import SubjectModel


# ---------------------------------------------------------------------------------------
# Result objects
# ---------------------------------------------------------------------------------------
@dataclass
class MachineMember:
    """One designed machine PID with its budget, metrics and constraint check."""

    gains: PIDGains
    torque_budget_nm: float
    metrics: ControllerMetrics
    constraints: dict[str, bool]
    solver_status: str
    sensitivity_form: bool

    @property
    def meets_constraints(self) -> bool:
        return all(self.constraints.values())

    def to_dict(self) -> dict[str, Any]:
        return {"gains": self.gains.to_dict(), "torque_budget_nm": self.torque_budget_nm,
                "constraints_met": self.constraints, "solver_status": self.solver_status,
                "margin_constraint": "sensitivity" if self.sensitivity_form else "crossover",
                "metrics": self.metrics.to_dict()}


@dataclass
class HumanMember:
    """One human PD with its indicator level, target torque and metrics."""

    gains: PIDGains
    indicator_level: int
    target_torque_nm: float
    metrics: ControllerMetrics

    def to_dict(self) -> dict[str, Any]:
        return {"gains": self.gains.to_dict(), "indicator_level": self.indicator_level,
                "target_torque_nm": self.target_torque_nm, "metrics": self.metrics.to_dict()}


@dataclass
class BankDesign:
    """A designed controller bank: the result object behind ``CONTROLLERS.json``.

    Attributes
    ----------
    subject : str
    machine : list of MachineMember
        Gentle to stiff.
    human : list of HumanMember
        Most intense first (PD 1 serves ``|v| = 2``).
    presets : dict
        The paper's distinct presets evaluated with the same metrics
        (``{"machine_pid": [...], "human_pd": [...]}``, each with the settings that use it).
    exercise : ExerciseSpec
    design : DesignSpec
    exercise_torque_nm : float
    reward : RewardWeights or None
        Reward weights to train with (None: the defaults).
    """

    subject: str
    machine: list[MachineMember]
    human: list[HumanMember]
    presets: dict[str, list[dict[str, Any]]]
    exercise: ExerciseSpec
    design: DesignSpec
    exercise_torque_nm: float
    torque_limit_nm: float
    reward: RewardWeights | None = None
    source: str = ""

    @property
    def all_constraints_met(self) -> bool:
        return all(m.meets_constraints for m in self.machine)

    def setting(self, number: int = 0) -> Setting:
        """The bank as a :class:`Setting` (reward weights from :attr:`reward` or the defaults)."""
        return Setting(number=number, reward=self.reward or RewardWeights(),
                       human_pd=tuple(h.gains for h in self.human), machine_pid=tuple(m.gains for m in self.machine),
                       note=f"designed bank for subject {self.subject}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "schema": SCHEMA, "subject": self.subject, "source_model": self.source,
            "exercise": self.exercise.to_dict(), "design": self.design.to_dict(),
            "exercise_torque_nm": self.exercise_torque_nm, "torque_limit_nm": self.torque_limit_nm,
            "all_constraints_met": self.all_constraints_met,
            "machine_pid": [m.to_dict() for m in self.machine],
            "human_pd": [h.to_dict() for h in self.human],
            "presets": self.presets,
        }
        if self.reward is not None:
            out["reward"] = {"tracking": self.reward.tracking, "comfort": self.reward.comfort,
                             "effort": self.reward.effort, "speed": self.reward.speed}
        return out

    def save(self, path: str | Path) -> Path:
        """Write ``CONTROLLERS.json`` atomically."""

        return write_json_atomic(path, self.to_dict())

    def plot(self, ax=None):
        """Tracking ISE against peak torque: designed members and the paper's presets."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        ax.plot([m.metrics.peak_torque_nm for m in self.machine],
                [m.metrics.tracking_ise_rad2_s for m in self.machine], "o-", label="designed")
        pre = self.presets.get("machine_pid", [])
        ax.plot([p["metrics"]["peak_torque_nm"] for p in pre], [p["metrics"]["tracking_ise_rad2_s"] for p in pre],
                "s", label="paper presets")
        ax.set_xlabel("peak motor torque [N m]")
        ax.set_ylabel("tracking ISE [rad^2 s]")
        ax.set_yscale("log")
        ax.legend()
        return ax


# ---------------------------------------------------------------------------------------
# Design
# ---------------------------------------------------------------------------------------
def torque_budgets(plant: PedalParams, spec: ExerciseSpec, design: DesignSpec) -> list[float]:
    """Peak-torque budgets of the bank, gentle to stiff [N m] (see module doc)."""
    if design.torque_budgets_nm is not None:
        return [min(float(b), plant.torque_limit_nm) for b in design.torque_budgets_nm]
    tau_ex = exercise_torque_nm(plant, spec)
    n = design.bank_size
    lo = min(design.gentle_torque_fraction * tau_ex, plant.torque_limit_nm)
    if design.stiff_torque_fraction is not None:
        hi = min(design.stiff_torque_fraction * tau_ex, plant.torque_limit_nm)
        return [hi] if n == 1 else [float(b) for b in np.geomspace(lo, max(lo, hi), n)]
    # the stiffest member is bounded by the motor limit only; the others spread from the gentle
    # fraction up to the exercise torque (above it a budget no longer binds)
    if n == 1:
        return [plant.torque_limit_nm]
    hi = min(max(tau_ex, lo), plant.torque_limit_nm)
    return [float(b) for b in np.geomspace(lo, hi, n)][:-1] + [plant.torque_limit_nm]


def preset_torque_budgets(plant: PedalParams, spec: ExerciseSpec | None = None,
                          settings: Sequence[Setting] | None = None) -> list[float]:
    """Peak trajectory torques of the paper's distinct machine presets, ascending [N m]."""
    spec = spec or ExerciseSpec()
    gains = _distinct([g for s in (settings or load_settings().values()) for g in s.machine_pid])
    return sorted(m.peak_torque_nm for m in machine_pid_metrics(gains, plant, spec))


def _distinct(gains: Sequence[PIDGains]) -> list[PIDGains]:
    out: list[PIDGains] = []
    for g in gains:
        if g not in out:
            out.append(g)
    return out


def design_machine_bank(plant: PedalParams, spec: ExerciseSpec | None = None,
                        design: DesignSpec | None = None) -> list[MachineMember]:
    """Design the machine PID bank, gentle to stiff, each member checked by simulation."""
    spec = spec or ExerciseSpec()
    design = design or DesignSpec()
    budgets = torque_budgets(plant, spec, design)
    limits = dict(phase_margin_min_deg=design.phase_margin_min_deg,
                  overshoot_max_percent=design.overshoot_max_percent)
    members: list[MachineMember | None] = [None] * len(budgets)
    problems: dict[bool, PIDDesignProblem] = {}
    # friction and gravity (absent on a compensated pedal) come on top of the linear design's torque
    allowance = plant.coulomb_friction_nm + abs(plant.gravity_torque_nm)
    previous: PIDGains | None = None
    for i in sorted(range(len(budgets)), key=lambda j: -budgets[j]):
        best = None
        # crossover form from the screened start, then from the stiffer neighbour, then the
        # conservative sensitivity form; the first that meets every constraint by simulation wins
        attempts = [(False, None)] + ([(False, previous)] if previous is not None else []) + [(True, None)]
        for form, start in attempts:
            if form not in problems:
                problems[form] = PIDDesignProblem(plant, spec, design, sensitivity_form=form)
            sol = problems[form].solve(budgets[i], start)
            met = machine_pid_metrics([sol.gains], plant, spec)[0]
            ok = met.meets(torque_limit_nm=(budgets[i] + allowance) * (1 + 1e-6), **limits)
            ok["torque_limit"] = bool(met.peak_torque_nm <= plant.torque_limit_nm)
            cand = MachineMember(sol.gains, budgets[i], met, ok, sol.status, form)
            if best is None or (cand.meets_constraints and not best.meets_constraints) or (
                    cand.meets_constraints == best.meets_constraints
                    and met.tracking_ise_rad2_s < best.metrics.tracking_ise_rad2_s):
                best = cand
            if cand.meets_constraints and sol.success:
                break
        members[i] = best
        previous = best.gains
    return [m for m in members if m is not None]


def design_human_bank(subject: SubjectModel, spec: ExerciseSpec | None = None,
                      design: DesignSpec | None = None) -> list[HumanMember]:
    """Scale the human PD bank to the subject's biofeedback gain (see module doc)."""
    spec = spec or ExerciseSpec()
    design = design or DesignSpec()
    gain_n = float(subject.biofeedback.gain_n)                          # K [N per indicator unit]
    if abs(gain_n) < 1e-9:
        raise ConfigError("the biofeedback gain is zero: no human PD can be scaled to it",
                          column="biofeedback.params.gain_n")
    if design.human_torque_range_nm is not None:
        lo, hi = design.human_torque_range_nm
    else:
        tau_ex = exercise_torque_nm(subject.plant, spec)
        lo, hi = (f * tau_ex for f in design.human_torque_fractions)
    levels = design.human_levels
    targets = [hi] if len(levels) == 1 else list(np.linspace(hi, lo, len(levels)))
    out = []
    dp_max = subject.max_pressure_difference_n
    for level, target in zip(levels, targets):
        kp = target * dp_max / (abs(gain_n) * level)                     # Kp K |v| / dp_max = target
        g = PIDGains(kp=float(kp), ki=0.0, kd=float(kp * design.human_derivative_time_s))
        out.append(HumanMember(g, level, float(target), human_pd_metrics(g, subject, level, spec)))
    return out


def evaluate_presets(subject: SubjectModel, spec: ExerciseSpec | None = None,
                     settings: Mapping[int, Setting] | None = None,
                     levels: Sequence[int] = (2, 1)) -> dict[str, list[dict[str, Any]]]:
    """The paper's distinct machine PIDs and human PDs, evaluated with the same metrics."""
    spec = spec or ExerciseSpec()
    settings = settings or load_settings()
    machine: list[tuple[PIDGains, list[int]]] = []
    human: list[tuple[PIDGains, int, list[int]]] = []
    for num, s in sorted(settings.items()):
        for g in s.machine_pid:
            for item in machine:
                if item[0] == g:
                    item[1].append(num)
                    break
            else:
                machine.append((g, [num]))
        for j, g in enumerate(s.human_pd):
            level = levels[j] if j < len(levels) else levels[-1]
            for item in human:
                if item[0] == g and item[1] == level:
                    item[2].append(num)
                    break
            else:
                human.append((g, level, [num]))
    mm = machine_pid_metrics([g for g, _ in machine], subject.plant, spec)
    return {
        "machine_pid": [{"gains": g.to_dict(), "settings": nums, "metrics": m.to_dict()}
                        for (g, nums), m in zip(machine, mm)],
        "human_pd": [{"gains": g.to_dict(), "indicator_level": level, "settings": nums,
                      "metrics": human_pd_metrics(g, subject, level, spec).to_dict()}
                     for g, level, nums in human],
    }


def design_bank(subject: SubjectModel, spec: ExerciseSpec | None = None, design: DesignSpec | None = None, *,
                reward: RewardWeights | None = None, include_presets: bool = True, source: str = "") -> BankDesign:
    """Design both banks for ``subject`` and evaluate the paper's presets with the same metrics."""
    spec = spec or ExerciseSpec()
    design = design or DesignSpec()
    machine = design_machine_bank(subject.plant, spec, design)
    human = design_human_bank(subject, spec, design)
    presets = evaluate_presets(subject, spec, levels=design.human_levels) if include_presets else {}
    return BankDesign(subject=subject.subject, machine=machine, human=human, presets=presets, exercise=spec,
                      design=design, exercise_torque_nm=exercise_torque_nm(subject.plant, spec),
                      torque_limit_nm=subject.plant.torque_limit_nm, reward=reward, source=source)
