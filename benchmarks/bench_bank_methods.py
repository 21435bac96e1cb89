"""Ablation of how the multiple-model (bank) policy is trained: failing cells at the same steps and seeds.

Each variant is one ``workbench study`` of the bank strategy only (the fold's policy over the model bank
of the other folds' subjects, tested zero-shot on the fold's subjects) with one way of drawing the bank's
training episodes (:class:`rl.training.TrainOptions`): ``member_weights`` (``cluster``: each
representative's cluster weight; ``uniform``: an equal share) and ``perturb`` (copies of each member within
its cluster's spread). The peer, in the same run and on the same cells: the single-model policy trained on
the reference subject (the paper's way). Every variant identifies the same recordings, clusters the same
folds and trains with the same seeds and budget; no redesign.

Prints JSON: per variant, the failing cells (of subjects x settings x seeds) in all and per setting, the
pass rate, and the wall time; the peer's the same; the best variant (fewest failing cells; ties: the first
listed). ``--out DIR`` keeps every variant's study directory (report included) under ``DIR``.

Usage: ``python benchmarks/bench_bank_methods.py [--settings 2 6] [--seeds 1] [--folds 3] [--steps 200000]
[--episodes 4] [--workers 2] [--variants cluster:0 uniform:0 cluster:2 uniform:2] [--out DIR] [--json FILE]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

from workbench.benchmarking import emit, machine


def parse_variant(text: str) -> dict[str, object]:
    """``RULE:PERTURB`` (e.g. ``uniform:2``) as the study's ``bank_training``."""
    rule, _, perturb = text.partition(":")
    try:
        return {"member_weights": rule, "perturb": int(perturb or 0)}
    except ValueError:
        raise SystemExit(f"bench_bank_methods: variant {text!r} must look like RULE:PERTURB, e.g. uniform:2") from None


def failing(rows, policy: str, settings) -> dict[str, object]:
    """A policy's failing cells in all and per setting, its cells and pass rate, from the study's rows."""
    mine = [r for r in rows if r["policy"] == policy]
    fails = [r for r in mine if not r["spec_passed"]]
    return {"cells": len(mine), "failing": len(fails),
            "failing_per_setting": {str(n): sum(r["setting"] == n for r in fails) for n in settings},
            "pass_rate": (len(mine) - len(fails)) / len(mine) if mine else None}


def main() -> None:
    from workbench import pipeline, study

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", type=int, nargs="+", default=[2, 6])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--folds", type=int, default=3)
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--episode-s", type=float, default=None, help="episode length [s] (default 30)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=["cluster:0", "uniform:0", "cluster:2", "uniform:2"])
    p.add_argument("--out", default=None, help="keep each variant's study directory under this directory")
    p.add_argument("--json", default=None, help="also write the JSON here")
    args = p.parse_args()
    variants = [parse_variant(v) for v in args.variants]
    recordings = study.discover_subjects(pipeline.bundled_data_dir())
    budget = study.StudyBudget(steps=args.steps, seeds=args.seeds, folds=args.folds, episodes=args.episodes,
                               redesign_steps=1, max_redesigns=0)
    env = {} if args.episode_s is None else {"episode_s": args.episode_s}
    load_before = list(os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="bench-bank-") as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        out: dict[str, object] = {"benchmark": "bench_bank_methods", "settings": args.settings,
                                  "seeds": args.seeds, "folds": args.folds, "steps": args.steps,
                                  "episodes": args.episodes, "env": env, "load_before": load_before}
        results = []
        for i, bt in enumerate(variants):
            name = f"{bt['member_weights']}-p{bt['perturb']}"
            strategies = ("single", "bank") if i == 0 else ("bank",)      # the peer once: it does not vary
            plan = dataclasses.replace(study.plan_study(root / name, recordings, budget=budget, settings=args.settings,
                                                        env=env, workers=args.workers, strategies=strategies),
                                       bank_training=bt)
            t0 = time.perf_counter()
            record = study.run_study(plan)
            wall = time.perf_counter() - t0
            if i == 0:
                out["peer_single"] = failing(record["rows"], study.SINGLE, args.settings)
            results.append({"variant": name, "bank_training": bt, "wall_s": wall,
                            **failing(record["rows"], study.MULTIPLE, args.settings)})
        out["variants"] = results
        out["best"] = min(results, key=lambda r: r["failing"])["variant"]
        out["load_after"] = list(os.getloadavg())
        out["machine"] = machine()
        emit(out, args.json)


if __name__ == "__main__":
    main()
