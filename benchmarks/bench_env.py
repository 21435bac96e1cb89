"""Throughput of the batched simulator, compiled inner loop against the numpy one, and of the PettingZoo env.

Prints JSON: inner (1 kHz servo) steps/s and agent (0.1 s decision) steps/s of
``BatchedRehabSim`` at 1, 32, 256 and 1024 episodes with the compiled decision period
(:mod:`rl.kernel`, numba) and with the numpy reference loop, measured in the same run on one
core, their ratio at each size, and ``RehabParallelEnv`` (one episode, compiled). The first
call's time (compile or load of the on-disk cache) is reported separately and kept out of the
throughput figures.

The two loops' timed runs alternate (compiled, numpy, compiled, ...; ``REPEATS`` each) and the
fastest of each counts, so that a shared machine's load falls on both alike; ``ratio_cpu`` is the
same ratio of process CPU time, which waiting for the core does not enter. ``--mmae`` adds the
multiple-model observation (a bank of three biofeedback sub-models) to every simulator.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from workbench.benchmarking import best_of, machine, pin_one_core, timer

pin_one_core()

import numpy as np  # noqa: E402

from rl.env import RehabParallelEnv  # noqa: E402
from rl.simulator import BatchedRehabSim  # noqa: E402
from submodels.biofeedback import FOPDT, SOPDT  # noqa: E402
from submodels.subject import SubjectModel  # noqa: E402

SETTING = 4
EPISODES = (1, 32, 256, 1024)
#: decisions per timed run (compiled, numpy) at each episode count: ~0.1-2 s each
DECISIONS = {1: (600, 60), 32: (300, 30), 256: (100, 10), 1024: (30, 4)}
TARGET_RATIO_AT_32 = 20.0
TARGET_INNER_STEPS_PER_S_AT_32 = 2e6
REPEATS = 5
#: the multiple-model observation's bank with ``--mmae``
MODEL_BANK = (SubjectModel().biofeedback, FOPDT(gain_n=10.0, time_constant_s=0.2, delay_s=0.25),
              SOPDT(gain_n=25.0, natural_frequency_rad_s=9.0, damping_ratio=0.8, delay_s=0.15))


def first_call_s() -> float:
    """Construction and first decision of a compiled simulator (numba compile, or its cache load)."""
    t0 = time.perf_counter()
    sim = BatchedRehabSim(SETTING, n_envs=1, seed=0, kernel="compiled")
    sim.step(np.zeros(1, dtype=int), np.zeros(1, dtype=int))
    return time.perf_counter() - t0


def batched_run(n: int, agent_steps: int, kernel: str, bank: tuple | None):
    """A timed run of ``agent_steps`` random decisions of ``n`` episodes: returns ``once() -> (wall_s, cpu_s)``."""
    sim = BatchedRehabSim(SETTING, n_envs=n, seed=0, kernel=kernel, observed_model_bank=bank)
    rng = np.random.default_rng(0)
    acts = [(rng.integers(0, 5, n), rng.integers(0, 2, n)) for _ in range(agent_steps)]

    def once() -> tuple[float, float]:
        sim.reset(seed=0)
        t0, c0 = timer(), time.process_time()
        for a_h, a_m in acts:
            sim.step(a_h, a_m)
        return timer() - t0, time.process_time() - c0

    return once, sim.config.agent_decimation


def bench_size(n: int, bank: tuple | None) -> dict:
    """Both loops at ``n`` episodes, their timed runs alternating; the fastest run of each."""
    runs = {kernel: batched_run(n, steps, kernel, bank) for kernel, steps in zip(("compiled", "numpy"), DECISIONS[n])}
    best = {kernel: [np.inf, np.inf] for kernel in runs}
    for _ in range(REPEATS):
        for kernel, (once, _) in runs.items():
            best[kernel] = np.minimum(best[kernel], once())
    row: dict = {"episodes": n}
    for (kernel, (_, inner)), steps in zip(runs.items(), DECISIONS[n]):
        wall, cpu = best[kernel]
        row[kernel] = {"kernel": kernel, "agent_steps_per_s": n * steps / wall,
                       "inner_steps_per_s": n * steps * inner / wall, "agent_steps_per_cpu_s": n * steps / cpu}
    row["ratio"] = row["compiled"]["inner_steps_per_s"] / row["numpy"]["inner_steps_per_s"]
    row["ratio_cpu"] = row["compiled"]["agent_steps_per_cpu_s"] / row["numpy"]["agent_steps_per_cpu_s"]
    return row


def bench_pettingzoo(agent_steps: int) -> dict:
    env = RehabParallelEnv(setting=SETTING, seed=0)
    inner = env.sim.config.agent_decimation
    rng = np.random.default_rng(0)
    acts = [{"human": int(rng.integers(5)), "machine": int(rng.integers(2))} for _ in range(agent_steps)]

    def once() -> float:
        env.reset(seed=0)
        t0 = timer()
        for a in acts:
            env.step(a)
        return timer() - t0

    elapsed = best_of(once)
    return {"episodes": 1, "agent_steps_per_s": agent_steps / elapsed,
            "inner_steps_per_s": agent_steps * inner / elapsed}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mmae", action="store_true", help="with the multiple-model observation (three sub-models)")
    p.add_argument("--episodes", type=int, nargs="+", default=list(EPISODES), choices=EPISODES)
    args = p.parse_args()
    bank = MODEL_BANK if args.mmae else None
    load_before = list(os.getloadavg())
    first = first_call_s()
    rows = [bench_size(n, bank) for n in args.episodes]
    at32 = next((r for r in rows if r["episodes"] == 32), None)      # the target's size, when measured
    out = {
        "benchmark": "bench_env",
        "setting": SETTING,
        "observed_models": len(bank or ()),
        "load_before": load_before,
        "first_call_s": first,
        "batched_core": rows,
        "pettingzoo_env": bench_pettingzoo(200),
        "ratio_at_32": None if at32 is None else at32["ratio"],
        "ratio_cpu_at_32": None if at32 is None else at32["ratio_cpu"],
        "compiled_inner_steps_per_s_at_32": None if at32 is None else at32["compiled"]["inner_steps_per_s"],
        "targets": {"ratio_at_32": TARGET_RATIO_AT_32, "inner_steps_per_s_at_32": TARGET_INNER_STEPS_PER_S_AT_32},
        "meets_target": None if at32 is None else bool(at32["ratio"] >= TARGET_RATIO_AT_32 and
                                                       at32["compiled"]["inner_steps_per_s"] >= TARGET_INNER_STEPS_PER_S_AT_32),
        "load_after": list(os.getloadavg()),
        "machine": machine(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
