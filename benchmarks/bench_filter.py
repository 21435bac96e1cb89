"""Pedal-state filter throughput: filterpy's ``KalmanFilter`` in a Python loop vs the batched filter.

Prints one JSON object: filter steps per second (one step = one predict/update of one episode)
for filterpy (one ``KalmanFilter`` per episode, looped) and for
:class:`submodels.estimation.KalmanEstimator` (all episodes at once), at each episode count,
with the speed-up ratio measured in the same run, and the largest state difference between the
two on the benchmark data (they must agree).

    .venv/bin/python benchmarks/bench_filter.py [--episodes 1 1024] [--steps 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from submodels.estimation import KalmanEstimator, PedalFilterModel
from submodels.subject import SubjectModel

DT = 0.01


def _data(n: int, steps: int, seed: int):
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1)[:, None] * DT
    angle = 0.26 * np.sin(2 * np.pi * 0.2 * t + rng.uniform(0, 6, n)) + rng.normal(0, 2e-4, (steps + 1, n))
    torque = 2.7 * np.cos(2 * np.pi * 0.2 * t) + rng.normal(0, 0.3, (steps + 1, n))
    dp = rng.normal(0, 10, (steps + 1, n))
    return angle, torque, dp


def bench_batched(subject, angle, torque, dp, repeats: int = 3) -> tuple[float, np.ndarray]:
    steps, n = angle.shape[0] - 1, angle.shape[1]
    best = np.inf
    for _ in range(repeats):
        est = KalmanEstimator(subject, DT)
        est.reset(n)
        est.reset_envs(np.ones(n, bool), angle[0])
        est.update(angle[1], torque[1], dp[1])                    # build the gain table outside the timing
        est.reset_envs(np.ones(n, bool), angle[0])
        t0 = time.perf_counter()
        for k in range(1, steps + 1):
            est.update(angle[k], torque[k], dp[k])
        best = min(best, time.perf_counter() - t0)
    return steps * n / best, est.filter.x.copy()


def bench_filterpy(model, angle, torque, dp, max_episodes: int) -> tuple[float, np.ndarray]:
    steps, n = angle.shape[0] - 1, min(angle.shape[1], max_episodes)
    filters = [model.filterpy(model.initial_state(angle[0, e:e + 1])[0]) for e in range(n)]
    z = np.stack([model.measurement(angle[:, e], dp[:, e]) for e in range(n)], axis=1)   # (T, n, nz)
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        for e, kf in enumerate(filters):
            kf.predict(u=np.array([[torque[k, e]]]))
            kf.update(z[k, e].reshape(-1, 1))
    elapsed = time.perf_counter() - t0
    return steps * n / elapsed, np.array([kf.x[:, 0] for kf in filters])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 1024])
    ap.add_argument("--steps", type=int, default=300, help="filter steps per episode (default 300 = 3 s)")
    ap.add_argument("--filterpy-episodes", type=int, default=64,
                    help="episodes filterpy runs at the large sizes (its cost is linear in episodes)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    subject = SubjectModel()
    model = PedalFilterModel.from_subject(subject, DT)
    rows = []
    for n in args.episodes:
        angle, torque, dp = _data(n, args.steps, args.seed)
        rate_b, x_b = bench_batched(subject, angle, torque, dp)
        rate_f, x_f = bench_filterpy(model, angle, torque, dp, args.filterpy_episodes)
        rows.append({"episodes": n, "filterpy_steps_per_s": rate_f, "batched_steps_per_s": rate_b,
                     "ratio_batched_over_filterpy": rate_b / rate_f,
                     "filterpy_episodes_timed": min(n, args.filterpy_episodes),
                     "max_abs_state_difference": float(np.max(np.abs(x_b[: x_f.shape[0]] - x_f)))})
    print(json.dumps({"benchmark": "bench_filter", "steps_per_episode": args.steps, "dt_s": DT,
                      "python": platform.python_version(), "machine": platform.machine(), "results": rows},
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
