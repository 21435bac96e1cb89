"""``workbench design``: design the machine PID and human PD banks for a subject (CasADi, python-control).

Writes ``CONTROLLERS.json`` (schema ``dammrl.controller-bank/1``): each controller's gains and metrics,
the constraints and whether each member meets them (checked by simulation), and the paper's
presets evaluated with the same metrics. ``workbench train --controllers CONTROLLERS.json`` and the
environment accept it in place of a preset (:func:`identification.design.load_controller_bank`).
"""

from __future__ import annotations

import argparse
import sys

from workbench import exit_codes
from workbench.commands import _options

HELP = "design the PID/PD sub-controller banks for a subject model; writes CONTROLLERS.json with metrics"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, metavar="MODEL.json",
                        help="subject model file (dammrl.submodels/1); with --workspace default the subject's newest")
    parser.add_argument("--out", default=None, metavar="CONTROLLERS.json",
                        help="output bank file (written atomically), or --workspace DIR --subject ID")
    parser.add_argument("--bank-size", type=int, default=3, metavar="N",
                        help="machine PID sub-controllers, gentle to stiff (default 3)")
    parser.add_argument("--match-presets", action="store_true",
                        help="one member at the peak torque of each of the paper's distinct machine PIDs "
                             "(a drop-in bank at the same torque levels; overrides --bank-size)")
    parser.add_argument("--reward-setting", type=int, default=None, metavar="S",
                        help="store the reward weights of paper setting S in the bank (default: none, the defaults)")
    parser.add_argument("--phase-margin", type=float, default=45.0, metavar="DEG", help="minimum phase margin (45)")
    parser.add_argument("--overshoot", type=float, default=10.0, metavar="PCT", help="maximum step overshoot (10)")
    parser.add_argument("--gentle-fraction", type=float, default=0.5, metavar="F",
                        help="peak-torque budget of the gentlest member / exercise torque (0.5)")
    parser.add_argument("--human-torque-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="effective human torque of the least / most intense PD [N m] "
                             "(default 0.5 and 1.5 times the exercise torque)")
    parser.add_argument("--keep-failed", action="store_true",
                        help="write the bank even when a member misses its constraints (exit code 1 either way)")
    _options.add_workspace(parser, workspace_help="read the subject's newest model and write the bank into its "
                           "workspace as controllers/controllers-vNNN.json")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from identification.design import DesignSpec, design_bank, preset_torque_budgets
    from submodels.errors import ConfigError, InputError
    from submodels.settings import load_setting
    from submodels.subject import SubjectModel

    to_workspace = _options.writes_to_workspace(args)
    model_path = _options.input_path(args, "model", "models", "model", ".json", flag="--model", what="subject model")
    subject = SubjectModel.load(model_path)
    opts = dict(bank_size=args.bank_size, phase_margin_min_deg=args.phase_margin,
                overshoot_max_percent=args.overshoot, gentle_torque_fraction=args.gentle_fraction)
    if args.human_torque_range is not None:
        opts["human_torque_range_nm"] = tuple(args.human_torque_range)
    if args.match_presets:
        opts["torque_budgets_nm"] = tuple(preset_torque_budgets(subject.plant))
    try:
        spec = DesignSpec(**opts)
    except ConfigError as exc:
        flag = {"design.bank_size": "--bank-size", "design.phase_margin_min_deg": "--phase-margin",
                "design.overshoot_max_percent": "--overshoot", "design.gentle_torque_fraction": "--gentle-fraction",
                }.get(exc.column or "", "--human-torque-range")
        raise InputError(exc.reason, column=flag) from None
    reward = None if args.reward_setting is None else load_setting(args.reward_setting).reward
    bank = design_bank(subject, design=spec, reward=reward, source=str(model_path))
    say = _options.say(args)
    for i, m in enumerate(bank.machine):
        mt = m.metrics
        say(f"machine {i + 1}: Kp={m.gains.kp:.4g} Ki={m.gains.ki:.4g} Kd={m.gains.kd:.4g}  "
            f"budget {m.torque_budget_nm:.3g} N m  peak {mt.peak_torque_nm:.3g} N m  ISE {mt.tracking_ise_rad2_s:.3g} "
            f"rad^2 s  PM {mt.min_phase_margin_deg:.1f} deg  OS {mt.overshoot_percent:.1f} %  "
            f"{'ok' if m.meets_constraints else 'FAILS ' + str([k for k, v in m.constraints.items() if not v])}")
    for j, h in enumerate(bank.human):
        say(f"human {j + 1} (|v| = {h.indicator_level}): Kp={h.gains.kp:.4g} Kd={h.gains.kd:.4g}  "
            f"drive {h.metrics.drive_torque_nm:.3g} N m")
    if not bank.all_constraints_met and not args.keep_failed:
        print("workbench design: error: a member misses its constraints; nothing written (--keep-failed writes it)",
              file=sys.stderr)
        return exit_codes.CHECK_FAILED
    if to_workspace:
        ws = _options.workspace(args, create=True)
        with ws.new_artifact("controllers", "controllers", ".json", inputs=[model_path], command="workbench design",
                             parameters={"design": spec.to_dict(), "reward_setting": args.reward_setting}) as st:
            bank.save(st.path)
        out = st.final_path
    else:
        out = bank.save(args.out)
    print(out)
    return exit_codes.OK if bank.all_constraints_met else exit_codes.CHECK_FAILED
