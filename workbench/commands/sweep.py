"""``workbench sweep``: train and evaluate every setting x subject x seed, locally or on Ray."""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "train and evaluate settings x subjects x seeds on local processes or a Ray cluster"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--settings", default="1-8", help="setting numbers, e.g. 1-8 or 2,4,6,8 (default 1-8)")
    parser.add_argument("--settings-file", metavar="SETTINGS.json", default=None,
                        help="settings file instead of the paper's Table 2")
    parser.add_argument("--subjects", default="default",
                        help="comma-separated subjects: 'default' (the default subject model), a model file "
                             "MODEL.json, or a subject id with --workspace (its newest model) (default: default)")
    parser.add_argument("--workspace", metavar="DIR", default=None,
                        help="workspace root holding subjects/ID/models/ (for subject ids in --subjects)")
    parser.add_argument("--seeds", type=int, default=1, metavar="K", help="seeds 0..K-1 per task (default 1)")
    parser.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--steps", type=int, default=20_000,
                        help="training budget per task [decisions, summed over parallel episodes] (default 20000)")
    parser.add_argument("--episodes", type=int, default=2, help="greedy evaluation episodes per task (default 2)")
    parser.add_argument("--episode-s", type=float, default=None, help="episode length [s] (default: 30)")
    parser.add_argument("--task", choices=("train", "fixed-policy"), default="train",
                        help="'train': train and evaluate (default); 'fixed-policy': no training, the fixed pair "
                             "(human rest, machine PID 1) as a baseline")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local processes (default) or Ray")
    _options.add_workers(parser, what="tasks run in parallel on the local backend (Ray runs each task on one of "
                         "its CPUs instead)")
    _options.add_progress(parser, "the trainers' progress bars from the local workers")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (e.g. ray://head:10001 or auto); default: start a local Ray")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray instance")
    parser.add_argument("--out", default="out/sweep", help="output directory (default out/sweep)")


@_options.locks_output(lambda args: args.out, what="sweep output")
def run(args: argparse.Namespace) -> int:
    from submodels.errors import InputError
    from workbench import sweep

    settings = sweep.parse_int_list(args.settings, name="--settings", low=0)
    if args.seeds < 1:
        raise InputError("--seeds must be >= 1", column="--seeds")
    subjects = sweep.resolve_subjects(args.subjects, workspace=args.workspace)
    env = {} if args.episode_s is None else {"episode_s": float(args.episode_s)}
    tasks = sweep.make_tasks(settings, subjects, range(args.seed_base, args.seed_base + args.seeds),
                             train_steps=args.steps, eval_episodes=args.episodes, env=env,
                             settings_path=args.settings_file)
    fn = sweep.DEFAULT_TASK_FUNCTION if args.task == "train" else "workbench.sweep:fixed_policy_evaluation"
    say = _options.say(args)
    say(f"sweep: {len(tasks)} tasks on the {args.backend} backend")
    result = sweep.run_sweep(tasks, backend=args.backend, task_function=fn, max_workers=_options.workers(args),
                             address=args.address, num_cpus=args.num_cpus, progress=_options.say(args, prefix="  "),
                             progress_bars=_options.progress_enabled(args))
    paths = result.save(Path(args.out))
    say(f"sweep: {len(result.rows)} rows in {result.timings['wall_s']:.1f} s")
    print(paths["json"])
    return exit_codes.OK
