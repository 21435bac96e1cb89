"""``workbench reproduce``: train all eight settings and write the paper's Tables 2 and 3."""

from __future__ import annotations

import argparse

HELP = "train the 8 settings of Table 2 on subject 1 and write DIR/tables.json and DIR/tables.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (runs go to DIR/runs/)")
    parser.add_argument("--quick", action="store_true",
                        help="small training budget (about 10 minutes on 2 cores for all settings)")
    parser.add_argument("--steps", type=int, default=None, help="environment steps per setting (overrides the budget)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument("--model", default=None, metavar="MODEL.json",
                        help="subject model (default: data/*subject01*.json if present, else SubjectModel())")
    parser.add_argument("--episodes", type=int, default=16, help="evaluation episodes per setting (default 16)")
    parser.add_argument("--processes", type=int, default=2, help="settings trained in parallel (default 2)")
    parser.add_argument("--progress", action="store_true", help="progress bars from the workers")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rl.reproduce import full_config, quick_config, reproduce

    config = quick_config() if args.quick else full_config()
    if args.steps is not None:
        config = dataclasses.replace(config, total_steps=args.steps)
    tables = reproduce(args.out, quick=args.quick, config=config, seed=args.seed, model=args.model,
                       episodes=args.episodes, processes=args.processes, progress=args.progress, log=print)
    for rel in tables.relations:
        print(f"[{'holds' if rel.here else 'does not hold'}] {rel.claim}")
    print(f"{args.out}/tables.json, {args.out}/tables.md written in {tables.wall_time_s:.0f} s")
    return 0
