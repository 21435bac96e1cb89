"""``workbench study``: the paper's protocol over subjects (Step 0 to Step 3) and its report.

Parses and dispatches only; the protocol is :mod:`workbench.study`, the report
:mod:`workbench.study_report`.
"""

from __future__ import annotations

import argparse
import dataclasses

from workbench import exit_codes
from workbench.commands import _options

HELP = ("identify every subject, train settings on subject 1, over leave-one-out model banks, on each subject and "
        "fine-tuned from the banks; test every policy against the design spec, redesign the failures "
        "(writes DIR/study.{md,html,csv,json})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory (models/, modelbanks/, runs/, sessions/, tests/, redesign/, the report); "
                             "running again with the same arguments resumes")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="directory of recordings, grouped by subject (default: the bundled 13-subject study)")
    parser.add_argument("--settings", default="2,4,6,8", metavar="LIST",
                        help="settings to train and test, e.g. 2,4,6,8 (default) or 1-8")
    parser.add_argument("--quick", action="store_true",
                        help="small budget: 48,000 steps per policy, 1 seed, 3 folds, 4 episodes, at most 4 "
                             "redesigns of 19,200 steps (docs/study.md has its measured time)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="training seeds 0..N-1 per policy (default 3; 1 with --quick)")
    parser.add_argument("--folds", type=int, default=None, metavar="K",
                        help="deal the subjects round-robin into K folds; each fold is tested on a bank of the "
                             "others (default: leave-one-out, K = number of subjects; 3 with --quick)")
    parser.add_argument("--clusters", type=int, default=None, metavar="K",
                        help="representatives per fold's model bank (default 3)")
    parser.add_argument("--steps", type=int, default=None, metavar="N",
                        help="training decisions per policy, the same for both kinds (default 998400; 48000 with "
                             "--quick)")
    parser.add_argument("--episodes", type=int, default=None, metavar="N",
                        help="greedy evaluation episodes per test (default 16; 4 with --quick)")
    parser.add_argument("--max-redesigns", type=int, default=None, metavar="N",
                        help="redesign at most N failing sessions, strongest subject first (default all; 4 with "
                             "--quick)")
    parser.add_argument("--redesign-steps", type=int, default=None, metavar="N",
                        help="retraining decisions per redesign (default 48000; 19200 with --quick)")
    parser.add_argument("--reference", default=None, metavar="ID",
                        help="subject whose model trains the single-model policy (default subject01, else the first)")
    parser.add_argument("--spec", default=None, metavar="SPEC.toml",
                        help="design specification (default workbench/specs/default.toml)")
    parser.add_argument("--episode-s", type=float, default=None, metavar="S", help="episode length [s] (default 30)")
    parser.add_argument("--strategies", default="single,bank,own,finetune", metavar="LIST",
                        help="the policies for a new subject to test: single (trained on the reference subject), "
                             "bank (the fold's bank policy, zero-shot), own (trained on the held-out subject's "
                             "model), finetune (the fold's bank policy fine-tuned on it); default all four")
    parser.add_argument("--member-weights", default=None, metavar="RULE",
                        help="each bank member's share of the bank policy's training episodes: cluster (its "
                             "cluster's weight) or uniform (an equal share; default, workbench.study.BANK_TRAINING)")
    parser.add_argument("--perturb", type=int, default=None, metavar="N",
                        help="the bank policy also trains on N perturbations of each member within its cluster's "
                             "spread (default 2, workbench.study.BANK_TRAINING)")
    parser.add_argument("--own-steps", type=int, default=None, metavar="N",
                        help="training decisions of each own-model policy, per subject (default: --steps)")
    parser.add_argument("--finetune-steps", type=int, default=None, metavar="N",
                        help="fine-tuning decisions of each fine-tuned policy, per subject (default: a quarter "
                             "of --steps)")
    parser.add_argument("--curve", default=None, metavar="LIST",
                        help="further per-subject budgets [decisions], e.g. 19200,48000, at which the own and "
                             "finetune policies are also tested (their learning curves; default 4800,19200 with "
                             "--quick, else 19200,48000,96000,124800)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local worker processes (default) or Ray")
    _options.add_workers(parser, what="jobs run in parallel")
    _options.add_progress(parser, "a progress bar over all jobs")


def _budget(args: argparse.Namespace):
    from workbench.study import StudyBudget
    from workbench.sweep import parse_int_list

    budget = StudyBudget.quick() if args.quick else StudyBudget.full()
    given = {"seeds": args.seeds, "folds": args.folds, "clusters": args.clusters, "steps": args.steps,
             "episodes": args.episodes, "max_redesigns": args.max_redesigns, "redesign_steps": args.redesign_steps,
             "own_steps": args.own_steps, "finetune_steps": args.finetune_steps,
             "curve": None if args.curve is None else tuple(parse_int_list(args.curve, name="--curve", low=1))}
    return dataclasses.replace(budget, **{k: v for k, v in given.items() if v is not None})


class _Bar:
    """A tqdm bar over every job of the study (its total grows as the stages are planned)."""

    def __init__(self, enabled: bool, say):
        from tqdm import tqdm

        self.bar = tqdm(total=0, unit="job", disable=not enabled, dynamic_ncols=True)
        self.say = say

    def planned(self, n: int, stage: str) -> None:
        self.bar.total += n
        self.bar.set_description(stage)
        self.bar.refresh()

    def finished(self, label: str) -> None:
        self.bar.update(1)
        self.bar.set_postfix_str(label, refresh=False)
        self.say(label)


@_options.locks_output(lambda args: args.out, what="study output")
def run(args: argparse.Namespace) -> int:
    from workbench import pipeline, study, study_report
    from workbench.session_spec import SessionSpec
    from workbench.sweep import parse_int_list

    settings = parse_int_list(args.settings, name="--settings", low=1)
    recordings = study.discover_subjects(args.data if args.data is not None else pipeline.bundled_data_dir())
    env = {} if args.episode_s is None else {"episode_s": float(args.episode_s)}
    plan = study.plan_study(args.out, recordings, budget=_budget(args), settings=settings, reference=args.reference,
                            spec=SessionSpec.load(args.spec), env=env, workers=_options.workers(args),
                            backend=args.backend,
                            strategies=[k.strip() for k in args.strategies.split(",") if k.strip()])
    chosen = {"member_weights": args.member_weights, "perturb": args.perturb}
    plan = dataclasses.replace(plan, bank_training={k: v for k, v in chosen.items() if v is not None})
    say = _options.say(args, prefix="study: ")
    bar = _Bar(_options.progress_enabled(args), _options.detail(args))
    try:
        record = study.run_study(plan, progress=bar, log=say)
    finally:
        bar.bar.close()
    stats = study_report.study_statistics(record)
    paths = study_report.write_study_report(plan.out, record, stats)
    for o in stats["observations"]:
        print(f"({o['id']}) [{o['verdict']}] {o['claim']}")
    comp = stats["comparison"]["failures"]
    print("spec failures per seed: " + ", ".join(f"{p} {comp[p]}" for p in stats["comparison"]["policies"]))
    for d in record["redesigns"]:
        seed = f" seed {d['seed']}" if "seed" in d else ""
        print(f"redesign {d['subject']} setting {d['setting']}{seed}: {d['outcome']}")
    print(f"{paths['html']} ({record['wall_time_s']:.0f} s)")
    return exit_codes.OK
