"""``workbench evaluate``: the trained pair's value, human action MSE and tracking error MSE."""

from __future__ import annotations

import argparse
import json

from workbench import exit_codes
from workbench.commands import _options

HELP = "evaluate a training run: value, critics' V(s0), human action MSE [N^2], tracking MSE [deg^2]"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", nargs="?", default=None,
                        help="run directory written by 'workbench train' (with --workspace default: the subject's "
                             "newest run)")
    parser.add_argument("--episodes", type=int, default=16, help="evaluation episodes (default 16)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the evaluation episodes")
    parser.add_argument("--sample", action="store_true",
                        help="sample actions instead of taking the most probable ones (as deployed)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="where to write evaluation.json and evaluation.csv (default RUN/; in a workspace "
                             "evaluations/evaluation-vNNN/)")
    _options.add_workspace(parser, workspace_help="evaluate the subject's newest run (unless RUN) and commit the "
                           "evaluation to its workspace as evaluations/evaluation-vNNN/")


@_options.locks_output(_options.run_dir_written, what="training run")
def run(args: argparse.Namespace) -> int:
    from rl.evaluate import DEFAULT_EVAL_SEED, evaluate_run

    to_workspace = args.workspace is not None and _options.writes_to_workspace(args)
    run_dir = _options.input_path(args, "run_dir", "runs", None, "", flag="RUN", what="training run")
    seed = DEFAULT_EVAL_SEED if args.seed is None else args.seed
    if to_workspace:  # a committed run is never written to: the evaluation is an artefact of its own
        ws = _options.workspace(args, create=True)
        with ws.new_artifact("evaluations", "evaluation", directory=True, inputs=[run_dir], seed=seed,
                             parameters={"episodes": args.episodes, "greedy": not args.sample},
                             command="workbench evaluate") as st:
            ev = evaluate_run(run_dir, episodes=args.episodes, seed=seed, greedy=not args.sample, out=st.path)
        _options.say(args)(f"evaluation: {st.final_path}")
    else:
        ev = evaluate_run(run_dir, episodes=args.episodes, seed=seed, greedy=not args.sample, out=args.out)
    summary = {k: v for k, v in ev.to_dict().items() if k != "episodes_table"}
    print(json.dumps(summary, indent=2))
    return exit_codes.OK
