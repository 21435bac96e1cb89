"""Wall time of the full reproduction of the paper's tables (8 settings, 998,400 decisions each) per seed.

The compiled kernels are put into their on-disk cache first (untimed; a machine compiles them once).
Prints JSON: for each seed, the wall time of ``rl.reproduction.reproduce`` with that one seed (all
eight settings trained and evaluated, as ``workbench reproduce --seeds 1`` runs them) on
``--processes`` worker processes, the decisions trained per second over the whole run, and the
machine's load average before and after (the machine is shared: a busy one stretches the wall
time). A peer in the same run would take another 19 minutes, so the ratio is against the recorded
figure for the same reproduction before the compiled simulator and learner (1,132 s, numpy
simulator, docs/rl.md; ``BASELINE_WALL_S``); the target of issue 14 is 6 minutes per seed.

Usage: ``python benchmarks/bench_reproduce.py [--seeds 0] [--processes 2] [--quick] [--out FILE.json]``
(``--quick``: the 8-update budget, for a check of the script; a few minutes).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from rl.reproduction import FULL_STEPS, QUICK_STEPS, ReproduceOptions, reproduce
from workbench.benchmarking import emit, machine

SETTINGS = 8
#: Full reproduction, one seed, 2 processes, numpy simulator and the learner before issue 14 (docs/rl.md)
BASELINE_WALL_S = 1132.0
TARGET_WALL_S = 360.0


def load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def warm_caches() -> None:
    """Compile the simulator's and the learner's numba kernels into their on-disk cache (once per machine, as
    any first run does), so that the timed workers load them instead of each compiling them."""
    from rl.ppo import DualAgentPPO, PPOConfig
    from rl.training import load_subject, make_env, resolve_setting

    env = make_env(resolve_setting(4), load_subject(None), 4, 0)
    config = PPOConfig(total_steps=16, num_envs=4, num_steps=4, num_minibatches=2, update_epochs=1)
    DualAgentPPO(env.obs_dims, env.n_actions, config).train_iteration(env)


def bench_seed(seed: int, processes: int, quick: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_reproduce_") as tmp:
        load_before = load()
        t0 = time.perf_counter()
        reproduce(Path(tmp) / "out", quick=quick, seeds=[seed],
                  options=ReproduceOptions(processes=processes, figures=False), log=lambda s: None)
        wall = time.perf_counter() - t0
    steps = SETTINGS * (QUICK_STEPS if quick else FULL_STEPS)
    return {"seed": seed, "wall_s": wall, "decisions_per_s": steps / wall, "load_before": load_before,
            "load_after": load()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="one timed reproduction per seed (default 0)")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="the --quick budget (8 updates per setting)")
    p.add_argument("--out", type=Path, help="also write the JSON to this file")
    args = p.parse_args()
    warm_caches()
    runs = [bench_seed(s, args.processes, args.quick) for s in args.seeds]
    mean_wall = sum(r["wall_s"] for r in runs) / len(runs)
    out = {"benchmark": "bench_reproduce", "quick": args.quick, "settings": SETTINGS,
           "decisions_per_setting": QUICK_STEPS if args.quick else FULL_STEPS, "processes": args.processes,
           "runs": runs, "mean_wall_s_per_seed": mean_wall, "machine": machine()}
    if not args.quick:
        out.update(baseline_wall_s=BASELINE_WALL_S, speedup_vs_baseline=BASELINE_WALL_S / mean_wall,
                   target_wall_s=TARGET_WALL_S, meets_target=bool(mean_wall <= TARGET_WALL_S))
    emit(out, args.out)


if __name__ == "__main__":
    main()
