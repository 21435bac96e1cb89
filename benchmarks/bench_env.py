"""Throughput of the batched simulator, compiled inner loop against the numpy one, and of the PettingZoo env.

Prints JSON: inner (1 kHz servo) steps/s and agent (0.1 s decision) steps/s of
``BatchedRehabSim`` at 1, 32, 256 and 1024 episodes with the compiled decision period
(:mod:`rl.kernel`, numba) and with the numpy reference loop, measured in the same run on one
core, their ratio at each size, and ``RehabParallelEnv`` (one episode, compiled). The first
call's time (compile or load of the on-disk cache) is reported separately and kept out of the
throughput figures.
"""

from __future__ import annotations

import json
import time

from workbench.benchmarking import best_of, machine, pin_one_core, timer

pin_one_core()

import numpy as np  # noqa: E402

from rl.env import RehabParallelEnv  # noqa: E402
from rl.simulator import BatchedRehabSim  # noqa: E402

SETTING = 4
EPISODES = (1, 32, 256, 1024)
#: decisions per timed run (compiled, numpy) at each episode count: ~0.1-2 s each
DECISIONS = {1: (600, 60), 32: (300, 30), 256: (100, 10), 1024: (30, 4)}
TARGET_RATIO_AT_32 = 20.0
TARGET_INNER_STEPS_PER_S_AT_32 = 2e6


def first_call_s() -> float:
    """Construction and first decision of a compiled simulator (numba compile, or its cache load)."""
    t0 = time.perf_counter()
    sim = BatchedRehabSim(SETTING, n_envs=1, seed=0, kernel="compiled")
    sim.step(np.zeros(1, dtype=int), np.zeros(1, dtype=int))
    return time.perf_counter() - t0


def bench_batched(n: int, agent_steps: int, kernel: str) -> dict:
    sim = BatchedRehabSim(SETTING, n_envs=n, seed=0, kernel=kernel)
    inner = sim.config.agent_decimation
    rng = np.random.default_rng(0)
    acts = [(rng.integers(0, 5, n), rng.integers(0, 2, n)) for _ in range(agent_steps)]

    def once() -> float:
        sim.reset(seed=0)
        t0 = timer()
        for a_h, a_m in acts:
            sim.step(a_h, a_m)
        return timer() - t0

    elapsed = best_of(once)
    return {"episodes": n, "kernel": kernel, "agent_steps_per_s": n * agent_steps / elapsed,
            "inner_steps_per_s": n * agent_steps * inner / elapsed}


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
    first = first_call_s()
    rows = []
    for n in EPISODES:
        steps_compiled, steps_numpy = DECISIONS[n]
        compiled = bench_batched(n, steps_compiled, "compiled")
        numpy_ = bench_batched(n, steps_numpy, "numpy")
        rows.append({"episodes": n, "compiled": compiled, "numpy": numpy_,
                     "ratio": compiled["inner_steps_per_s"] / numpy_["inner_steps_per_s"]})
    at32 = next(r for r in rows if r["episodes"] == 32)
    out = {
        "benchmark": "bench_env",
        "setting": SETTING,
        "first_call_s": first,
        "batched_core": rows,
        "pettingzoo_env": bench_pettingzoo(200),
        "ratio_at_32": at32["ratio"],
        "compiled_inner_steps_per_s_at_32": at32["compiled"]["inner_steps_per_s"],
        "targets": {"ratio_at_32": TARGET_RATIO_AT_32, "inner_steps_per_s_at_32": TARGET_INNER_STEPS_PER_S_AT_32},
        "meets_target": bool(at32["ratio"] >= TARGET_RATIO_AT_32
                             and at32["compiled"]["inner_steps_per_s"] >= TARGET_INNER_STEPS_PER_S_AT_32),
        "machine": machine(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
