"""``workbench demo``: the whole procedure on the bundled data of one subject, ending with a report.

identify -> design -> train (a short budget) -> evaluate -> report, in a subject workspace under
``--out`` (default ``./demo-out``). Prints progress on stderr and the report's path on stdout.
"""

from __future__ import annotations

import argparse
import sys
import time

HELP = "run the whole procedure (identify, design, train, evaluate, report) on bundled data; prints the report path"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo-out", help="workspace root (default ./demo-out)")
    parser.add_argument("--subject", default="subject01",
                        help="bundled subject whose recording is used (default subject01, the paper's subject 1)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="directory with the recordings (default: the bundled study, data/ of the project)")
    parser.add_argument("--settings", default="1-8",
                        help="paper settings to train on the identified model, e.g. 2,4,6,8 (default 1-8)")
    parser.add_argument("--no-bank", action="store_true", help="do not train the designed bank")
    parser.add_argument("--bank-reward", type=int, default=2, metavar="N",
                        help="paper setting whose reward weights the designed bank is trained with (default 2)")
    parser.add_argument("--steps", type=int, default=48_000,
                        help="training budget per run [decisions summed over parallel episodes] (default 48000)")
    parser.add_argument("--episodes", type=int, default=4, help="greedy evaluation episodes per run (default 4)")
    parser.add_argument("--episode-s", type=float, default=None, help="episode length [s] (default 30)")
    parser.add_argument("--num-envs", type=int, default=None, help="parallel episodes per PPO update (default 16)")
    parser.add_argument("--num-steps", type=int, default=None, help="rollout length per update [decisions]")
    parser.add_argument("--seed", type=int, default=0, help="seed of training and evaluation (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="parallel training processes, 1-2 (default 2)")


def run(args: argparse.Namespace) -> int:
    from submodels.errors import InputError
    from workbench.pipeline import PipelineConfig, bundled_recordings, run_pipeline
    from workbench.sweep import parse_int_list

    if args.steps < 1 or args.episodes < 1:
        raise InputError("--steps and --episodes must be >= 1", column="--steps")
    settings = () if args.settings.strip() in ("", "none") else tuple(parse_int_list(args.settings,
                                                                                      name="--settings", low=1))
    env = {} if args.episode_s is None else {"episode_s": float(args.episode_s)}
    ppo = {k: v for k, v in (("num_envs", args.num_envs), ("num_steps", args.num_steps)) if v is not None}
    if "num_envs" in ppo or "num_steps" in ppo:
        ppo["num_minibatches"] = 1
    cfg = PipelineConfig(subject=args.subject, recordings=tuple(str(p) for p in bundled_recordings(args.subject,
                                                                                                  args.data)),
                         settings=settings, train_bank=not args.no_bank, bank_reward_setting=args.bank_reward,
                         steps=args.steps, seed=args.seed, eval_episodes=args.episodes, workers=args.workers,
                         env=env, ppo=ppo)
    t0 = time.perf_counter()
    result = run_pipeline(args.out, cfg, progress=lambda s: print(s, file=sys.stderr, flush=True),
                          command="workbench demo")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s; report:", file=sys.stderr)
    print(result.report_html)
    return 0
