"""``workbench demo``: the whole procedure on the bundled data of one subject, ending with a report.

identify -> design -> train (a short budget) -> evaluate -> report, in a subject workspace under
``--workspace`` (default ``./demo-out``; ``--out`` is the old name). Prints progress on stderr and the
report's path on stdout.
"""

from __future__ import annotations

import argparse
import time

from workbench import exit_codes
from workbench.commands import _options

HELP = "run the whole procedure (identify, design, train, evaluate, report) on bundled data; prints the report path"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _options.add_workspace(parser, workspace_default="demo-out", subject_default="subject01",
                           workspace_help="workspace root the subject's artefacts and report are committed to",
                           subject_help="the subject's id: its recordings are DATA/ID*.csv[.gz] (default subject01, "
                           "the paper's subject 1)")
    _options.add_deprecated_alias(parser, "--out", "--workspace", "workspace", metavar="DIR")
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
    _options.add_workers(parser, what="runs trained in parallel")
    _options.add_progress(parser, "progress bars of the training workers")


@_options.locks_output()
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
                         steps=args.steps, seed=args.seed, eval_episodes=args.episodes,
                         workers=_options.workers(args), env=env, ppo=ppo)
    t0 = time.perf_counter()
    say = _options.say(args)
    result = run_pipeline(args.workspace, cfg, progress=say, command="workbench demo",
                          progress_bars=_options.progress_enabled(args))
    say(f"demo finished in {time.perf_counter() - t0:.0f} s; report:")
    print(result.report_html)
    return exit_codes.OK
