"""``workbench reproduce``: train all eight settings and write the paper's Tables 2 and 3."""

from __future__ import annotations

import argparse

from workbench import exit_codes
from workbench.commands import _options

HELP = ("train the 8 settings of Table 2 on subject 1 with several seeds and write DIR/tables.json and "
        "DIR/tables.md (with --vary: a study of the open decisions, DIR/study.md)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (runs go to DIR/runs/)")
    parser.add_argument("--quick", action="store_true",
                        help="small training budget (about 10 minutes on 2 cores for all settings)")
    parser.add_argument("--steps", type=int, default=None, help="environment steps per setting (overrides the budget)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="training seeds per setting (default 3); each relation is decided over them")
    parser.add_argument("--seed", type=int, default=0, help="first training seed (default 0): seeds SEED..SEED+N-1")
    parser.add_argument("--settings", default=None, metavar="LIST",
                        help="comma-separated settings (default all eight; 2, 4, 6 and 8 are needed)")
    parser.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="study an open decision: one variant per value (EnvConfig or PPOConfig field, e.g. "
                             "human_min_hold_s=0,auto or reward_position_unit=deg,rad,amplitude); repeat for "
                             "every combination; writes DIR/study.json and DIR/study.md")
    parser.add_argument("--design", choices=("grid", "one-at-a-time"), default="grid",
                        help="--vary variants: every combination (default), or each value alone beside the "
                             "defaults (the defaults are the first row)")
    parser.add_argument("--rule", choices=("seeds", "interval"), default="seeds",
                        help="how seeds decide a relation: the same sign in every seed (default), or a 95%% "
                             "interval of the difference that excludes 0")
    parser.add_argument("--model", default=None, metavar="MODEL.json",
                        help="subject model (default: data/*subject01*.json if present, else SubjectModel())")
    parser.add_argument("--episodes", type=int, default=16, help="evaluation episodes per setting (default 16)")
    _options.add_workers(parser, what="settings trained in parallel", aliases=("--processes",))
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local worker processes (default) or Ray (the [ray] extra); the same runs and tables")
    _options.add_progress(parser, "progress bars from the workers")


@_options.locks_output(lambda args: args.out, what="reproduction output")
def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rl.reproduction import DEFAULT_SEEDS, ReproduceOptions, full_config, parse_vary, quick_config, study
    from submodels.errors import InputError

    config = quick_config() if args.quick else full_config()
    if args.steps is not None:
        config = dataclasses.replace(config, total_steps=args.steps)
    try:
        settings = None if args.settings is None else [int(x) for x in args.settings.split(",")]
    except ValueError:
        raise InputError(f"--settings needs comma-separated numbers, got {args.settings!r}",
                         column="settings") from None
    n_seeds = DEFAULT_SEEDS if args.seeds is None else args.seeds
    variants = parse_vary(args.vary, args.design)
    tables = study(args.out, variants, quick=args.quick, config=config,
                   seeds=list(range(args.seed, args.seed + n_seeds)), model=args.model, settings=settings,
                   options=ReproduceOptions(episodes=args.episodes, processes=_options.workers(args),
                                            backend=args.backend, progress=_options.progress_enabled(args),
                                            rule=args.rule),
                   log=_options.say(args))
    for variant, t in zip(variants, tables):
        if len(tables) > 1:
            print(f"{variant.label}:")
        for rel in t.relations:
            print(f"[{rel.verdict}] {rel.claim}")
    written = "study.json, study.md" if len(tables) > 1 else "tables.json, tables.md"
    print(f"{args.out}: {written} written in {tables[0].wall_time_s:.0f} s")
    return exit_codes.OK
