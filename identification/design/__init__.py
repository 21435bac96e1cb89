"""Sub-controller bank design for one subject (Procedure Step 0 and Step 3).

This subpackage designs controllers; it is not identification and imports nothing from the
rest of :mod:`identification` (an import-linter contract checks it): it works on the
sub-models of :mod:`submodels` whatever produced them.

Machine PID bank (CasADi + IPOPT)
---------------------------------
Each member minimises the tracking ISE of the exercise trajectory on the identified pedal,
with the 1 kHz discrete PID of :class:`submodels.controllers.ControllerBank` in the loop::

    min_{Kp, Ki, Kd, w_c}  int (r - theta)^2 dt                      exercise sine, subject passive
    s.t.  |L(e^{j w_c dt})| = 1,  Re L(e^{j w_c dt}) >= -cos(PM_min)  phase margin >= PM_min at w_c
          theta_step[k] <= 1 + OS_max                                unit-step overshoot
          |u[k]| <= tau_budget_i  (<= motor limit)                   peak torque on the trajectory

The closed loop (pedal ZOH from :meth:`PedalParams.discrete`, PID difference equations of
:class:`ControllerBank`) is one CasADi step function rolled out with ``mapaccum``; the phase
margin constraint places the gain crossover ``w_c`` as a decision variable (on the unit circle
the angle to -1 is at least ``PM_min`` exactly when ``Re L >= -cos PM_min``).

"Gentle to stiff" is the assistance the machine may give: member ``i`` may use at most
``tau_budget_i`` of peak torque, from ``gentle_torque_fraction`` of the exercise torque
(``A |P^-1(j w)|``, what driving the pedal along the sine alone takes) up to the motor limit
for the stiffest. A gentle controller leaves part of the work to the subject; the stiff one
tracks as well as the margins allow. Explicit budgets (e.g. the paper's presets' peak
torques, :func:`preset_torque_budgets`) design a drop-in bank at the same torque levels.

The design model is the linear part of the pedal; friction and gravity, where the identified
pedal has them, add at most ``Fc + |G|`` to the torque, and the check allows for that.

Every member is then *checked by simulation*, not by the optimiser's word
(:func:`identification.design.metrics.machine_pid_metrics`: margins of the exact discrete loop,
simulated step overshoot, simulated trajectory with saturation); a member that fails is
re-solved with the conservative sensitivity form of the margin constraint
(``|1 + L| >= 2 sin(PM_min / 2)`` on a frequency grid, which implies the phase margin at every
crossover), and reported as failed if it still does not meet them.

Human PD bank
-------------
PD ``j`` serves indicator level ``|v_j|`` (``|v| = 2`` -> PD 1, ``|v| = 1`` -> PD 2). Its
proportional gain is scaled to the subject's identified biofeedback gain ``K`` so that the
effective human torque, the steady motor drive ``PD_j(K |v_j| / dp_max) = Kp_j K |v_j| / dp_max``
the subject commands through the pressure sensors, hits a target spread over a stated range
(default: 0.5 to 1.5 times the exercise torque, the most intense PD at the top; the paper's
setting-3 PDs give 1 and 4 N m on the default subject, 0.37 and 1.5 times). The subject's direct
torque ``r K |v|`` comes on top and is reported with the metrics. ``Kd_j = Kp_j T_d`` with a
stated derivative time.

Output
------
:class:`BankDesign` serialises to ``CONTROLLERS.json`` (schema ``dammrl.controller-bank/1``) with each
controller's gains and metrics, the constraints and whether each member meets them, and the
paper's presets evaluated with the same metrics. :func:`submodels.settings.load_controller_bank` reads it back as
a :class:`submodels.settings.Setting`, so training and the environment accept a ``CONTROLLERS.json`` in
place of a preset.

Modules
-------
* :mod:`identification.design.metrics`: margins, step and trajectory metrics of one controller (python-control);
* :mod:`identification.design.pid`: :class:`DesignSpec`, the closed loop in CasADi and :class:`PIDDesignProblem`;
* :mod:`identification.design.bank`: the members, :class:`BankDesign` and :func:`design_bank`.
"""

from __future__ import annotations

from identification.design.bank import (
    BankDesign,
    HumanMember,
    MachineMember,
    design_bank,
    design_human_bank,
    design_machine_bank,
    evaluate_presets,
    preset_torque_budgets,
    torque_budgets,
)
from identification.design.metrics import (
    ControllerMetrics,
    ExerciseSpec,
    Margins,
    bandwidth_rad_s,
    controller_tf,
    exercise_torque_nm,
    human_pd_metrics,
    human_torque_path,
    loop_margins,
    machine_loop,
    machine_pid_metrics,
    pedal_tf,
    response_metrics,
    simulate_machine_loops,
    step_metrics,
)
from identification.design.pid import (
    DesignSpec,
    PIDDesignProblem,
    closed_loop_expressions,
    initial_guess,
    optimise_pid,
)
from submodels.settings import CONTROLLERS_SCHEMA as SCHEMA
from submodels.settings import load_controller_bank

__all__ = [
    "ExerciseSpec",
    "Margins",
    "loop_margins",
    "bandwidth_rad_s",
    "step_metrics",
    "response_metrics",
    "pedal_tf",
    "controller_tf",
    "machine_loop",
    "exercise_torque_nm",
    "simulate_machine_loops",
    "ControllerMetrics",
    "machine_pid_metrics",
    "human_torque_path",
    "human_pd_metrics",
    "DesignSpec",
    "closed_loop_expressions",
    "initial_guess",
    "PIDDesignProblem",
    "optimise_pid",
    "MachineMember",
    "HumanMember",
    "BankDesign",
    "torque_budgets",
    "preset_torque_budgets",
    "design_machine_bank",
    "design_human_bank",
    "evaluate_presets",
    "design_bank",
    "SCHEMA",
    "load_controller_bank",
]
