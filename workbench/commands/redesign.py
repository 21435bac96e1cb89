"""``workbench redesign``: check a session against the design specification; redesign when it fails."""

from __future__ import annotations

import argparse

from workbench import exit_codes
from workbench.commands import _options

HELP = "check a session log against the design specification; re-identify, redesign and retrain when it fails"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION.csv", help="session log (recording format + the agents' actions)")
    _options.add_workspace(parser, subject_required=True, workspace_default="demo-out",
                           workspace_help="workspace root holding the subject's model and training run; the session, "
                           "the new model, banks, run and report are committed there",
                           subject_help="the subject's id in the workspace")
    parser.add_argument("--spec", metavar="SPEC.toml", default=None,
                        help="design specification (default: the packaged workbench/specs/default.toml)")
    parser.add_argument("--run", metavar="RUN", default=None,
                        help="the training run whose policies ran the session (default: the subject's newest)")
    parser.add_argument("--steps", type=int, default=48_000, help="retraining budget [decisions] (default 48000)")
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes of the retrained run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the retraining and the simulated session")
    parser.add_argument("--check-only", action="store_true", help="only check the session; no redesign")
    parser.add_argument("--lsl", action="store_true", help="publish each verdict of the specification as a "
                        "spec_verdict marker on the LSL stream dammrl-markers (docs/lab.md); needs the extra [lsl]")
    parser.add_argument("--lsl-wait", type=float, default=0.0, metavar="S",
                        help="with --lsl: wait up to S seconds for a consumer of the markers first (default 0)")


@_options.locks_output(when=lambda args: not args.check_only)
def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from workbench.redesign_loop import RetrainOptions, redesign, spec_verdict_marker
    from workbench.robot.lsl import MarkerStream
    from workbench.session_spec import SessionSpec, check_spec, evaluate_session

    stream = MarkerStream(program="workbench redesign", session_file=Path(args.session).name,
                          subject=args.subject) if args.lsl else None      # stops here without the extra [lsl]
    if stream is not None and args.lsl_wait > 0:
        stream.wait_for_consumers(args.lsl_wait)
    markers = None if stream is None else stream.marker
    spec = SessionSpec.load(args.spec)
    if args.check_only:
        chk = check_spec(evaluate_session(args.session, spec), spec)
        spec_verdict_marker(markers, chk, stage="session", session=Path(args.session).name)
        if stream is not None:
            stream.close()
        for item in chk.items:
            print(f"{'ok  ' if item.passed else 'FAIL'} {item.name} = {item.value:.4g} (needs {item.limit})")
        return exit_codes.OK if chk.passed else exit_codes.CHECK_FAILED
    res = redesign(args.session, root=args.workspace, subject=args.subject, spec=spec, run=args.run,
                   options=RetrainOptions(steps=args.steps, seed=args.seed, eval_episodes=args.episodes),
                   progress=_options.say(args), markers=markers)
    if stream is not None:
        stream.close()
    if res.after is None:
        _options.say(args)("session meets the specification; no redesign")
    else:
        _options.say(args)("redesign " + ("meets" if res.after.passed else "does NOT meet") +
                           " the specification in simulation")
    print(res.report / "report.html")
    return exit_codes.OK if (res.after is None or res.after.passed) else exit_codes.CHECK_FAILED
