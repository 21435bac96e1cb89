"""``workbench evaluate``: the trained pair's value, human action MSE and tracking error MSE."""

from __future__ import annotations

import argparse
import json

HELP = "evaluate a training run: value, critics' V(s0), human action MSE [N^2], tracking MSE [deg^2]"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", help="run directory written by 'workbench train'")
    parser.add_argument("--episodes", type=int, default=16, help="evaluation episodes (default 16)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the evaluation episodes")
    parser.add_argument("--sample", action="store_true",
                        help="sample actions instead of taking the most probable ones (as deployed)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="where to write evaluation.json and evaluation.csv (default RUN/)")


def run(args: argparse.Namespace) -> int:
    from rl.evaluate import DEFAULT_EVAL_SEED, evaluate_run

    ev = evaluate_run(args.run_dir, episodes=args.episodes,
                      seed=DEFAULT_EVAL_SEED if args.seed is None else args.seed, greedy=not args.sample,
                      out=args.out)
    summary = {k: v for k, v in ev.to_dict().items() if k != "episodes_table"}
    print(json.dumps(summary, indent=2))
    return 0
