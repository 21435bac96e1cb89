"""Throughput of the batched simulator against the PettingZoo environment stepped one at a time.

Prints JSON: inner (1 kHz servo) steps/s and agent (0.1 s decision) steps/s of
``BatchedRehabSim`` at 1, 64 and 1024 episodes, and of ``RehabParallelEnv``; the ratio is
the speed-up of the batched core over the PettingZoo loop, measured in the same run on one core.
"""

from __future__ import annotations

import json

from workbench.benchmarking import best_of, machine, pin_one_core, timer

pin_one_core()

import numpy as np  # noqa: E402

from rl.simulator import BatchedRehabSim  # noqa: E402
from rl.env import RehabParallelEnv  # noqa: E402

SETTING = 4


def bench_batched(n: int, agent_steps: int) -> dict:
    sim = BatchedRehabSim(SETTING, n_envs=n, seed=0)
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
    return {"episodes": n, "agent_steps_per_s": n * agent_steps / elapsed,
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
    pz = bench_pettingzoo(200)
    batched = [bench_batched(1, 200), bench_batched(64, 100), bench_batched(1024, 30)]
    out = {
        "benchmark": "bench_env",
        "setting": SETTING,
        "pettingzoo_env": pz,
        "batched_core": batched,
        "speedup_vs_pettingzoo_at_1024": batched[-1]["inner_steps_per_s"] / pz["inner_steps_per_s"],
        "target_inner_steps_per_s_at_1024": 1_000_000,
        "meets_target": batched[-1]["inner_steps_per_s"] >= 1_000_000,
        "machine": machine(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
