"""``workbench redesign``: check a session against the design specification; redesign when it fails."""

from __future__ import annotations

import argparse
import sys

HELP = "check a session log against the design specification; re-identify, redesign and retrain when it fails"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION.csv", help="session log (recording format + the agents' actions)")
    parser.add_argument("--subject", required=True, help="subject id in the workspace")
    parser.add_argument("--workspace", default="demo-out", metavar="ROOT", help="workspace root (default ./demo-out)")
    parser.add_argument("--spec", metavar="SPEC.toml", default=None,
                        help="design specification (default: the packaged workbench/specs/default.toml)")
    parser.add_argument("--run", metavar="RUN", default=None,
                        help="the training run whose policies ran the session (default: the subject's newest)")
    parser.add_argument("--steps", type=int, default=48_000, help="retraining budget [decisions] (default 48000)")
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes of the retrained run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the retraining and the simulated session")
    parser.add_argument("--check-only", action="store_true", help="only check the session; no redesign")


def run(args: argparse.Namespace) -> int:
    from workbench.redesign import redesign
    from workbench.session_spec import SessionSpec, check_spec, evaluate_session

    spec = SessionSpec.load(args.spec)
    if args.check_only:
        chk = check_spec(evaluate_session(args.session, spec), spec)
        for item in chk.items:
            print(f"{'ok  ' if item.passed else 'FAIL'} {item.name} = {item.value:.4g} (needs {item.limit})")
        return 0 if chk.passed else 1
    res = redesign(args.session, root=args.workspace, subject=args.subject, spec=spec, run=args.run,
                   steps=args.steps, seed=args.seed, eval_episodes=args.episodes,
                   progress=lambda s: print(s, file=sys.stderr, flush=True))
    if res.after is None:
        print("session meets the specification; no redesign", file=sys.stderr)
    else:
        print("redesign " + ("meets" if res.after.passed else "does NOT meet") + " the specification in simulation",
              file=sys.stderr)
    print(res.report / "report.html")
    return 0 if (res.after is None or res.after.passed) else 1
