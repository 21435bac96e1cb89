"""``workbench new-patient``: a new patient's Step 0 recordings to a checked, deployable policy."""

from __future__ import annotations

import argparse

from workbench import exit_codes
from workbench.commands import _options

HELP = ("a new patient after Step 0: identify the recordings, fine-tune a stored (bank) policy on the model, "
        "check it against the design specification, redesign if it fails; prints the actors.json to deploy")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="RECORDING.csv",
                        help="the patient's pre-experiment recordings (with their .json sidecars)")
    parser.add_argument("--policy", required=True, metavar="RUN",
                        help="a complete training run to start from, e.g. trained with --model-bank over other "
                        "subjects (workbench train) or a fold's policy of workbench study")
    _options.add_workspace(parser, subject_required=True, workspace_default="patients",
                           workspace_help="workspace root; the patient's recordings, model, fine-tuned run, "
                           "check sessions and summary are committed there",
                           subject_help="the patient's id in the workspace")
    parser.add_argument("--spec", metavar="SPEC.toml", default=None,
                        help="design specification (default: the packaged workbench/specs/default.toml)")
    parser.add_argument("--steps", type=int, default=19_200,
                        help="fine-tuning budget [decisions] on top of the stored policy's (default 19200)")
    parser.add_argument("--redesigns", type=int, default=1,
                        help="Step 3 rounds at most when the check fails (default 1; 0: none)")
    parser.add_argument("--redesign-steps", type=int, default=19_200,
                        help="retraining budget of each redesign [decisions] (default 19200)")
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes of the fine-tuned run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated check session")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from submodels.errors import ConfigError
    from workbench.new_patient import NewPatientOptions, new_patient
    from workbench.session_spec import SessionSpec

    for name in ("steps", "redesign_steps", "episodes"):
        if getattr(args, name) < 1:
            raise ConfigError("must be >= 1", column="--" + name.replace("_", "-"))
    if args.redesigns < 0:
        raise ConfigError("must be >= 0", column="--redesigns")
    res = new_patient(args.recordings, root=args.workspace, subject=args.subject, policy=args.policy,
                      spec=SessionSpec.load(args.spec),
                      options=NewPatientOptions(steps=args.steps, seed=args.seed, eval_episodes=args.episodes,
                                                max_redesigns=args.redesigns, redesign_steps=args.redesign_steps),
                      progress=_options.say(args))
    total = sum(s["seconds"] for s in res.stages)
    verdict = "meets" if res.passed else "does NOT meet"
    _options.say(args)(f"the policy {verdict} the specification in simulation ({total:.1f} s in all); "
                       f"summary {res.summary}")
    if not res.passed:
        _options.say(args)("failing items: " + "; ".join(res.check.failures))
    print(res.actors)
    if res.passed:
        _options.say(args)(f"next: workbench deploy {res.run} --robot tcp://HOST:PORT --duration S --log SESSION.csv")
    return exit_codes.OK if res.passed else exit_codes.CHECK_FAILED
