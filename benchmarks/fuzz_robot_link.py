"""Long run of the robot-link fuzzer: robot-sim and the deploy runtime under hypothesis-generated faults.

``python benchmarks/fuzz_robot_link.py --minutes 10`` alternates batches of robot cases and
controller cases (``tests/fuzz_link.py``: the same strategies, client, fake robot and invariants
as ``tests/test_fuzz_robot_link.py``, which runs a fixed-seed slice of them in CI), each batch
with a fresh seed, until the time is up, and prints JSON: cases tried, faults injected, stops,
rejected configurations, invariants checked and held, every violation (with the seed and the
failing case), and the cases per fault kind.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, seed, settings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fuzz_link import (ServoWatch, Stats, controller_cases, fuzz_server, robot_cases,  # noqa: E402
                       run_controller_case, run_robot_case)
from robot_helpers import coach_actors_file  # noqa: E402

from workbench.benchmarking import machine  # noqa: E402

BATCH = dict(database=None, deadline=None, derandomize=False, phases=[Phase.generate],
             suppress_health_check=list(HealthCheck))


def _batch(run_one, strategy, batch_seed: int, n: int, violations: list, target: str) -> None:
    """``n`` generated cases through ``run_one``; a violation is recorded (not shrunk) and the batch ends."""

    @seed(batch_seed)
    @settings(max_examples=n, **BATCH)
    @given(case=strategy)
    def run(case):
        run_one(case)

    try:
        run()
    except Exception as exc:           # InvariantViolated, or an unexpected error: both are findings
        # a case that failed once and passed when hypothesis re-ran it (timing on a loaded machine) is
        # reported with the failure it first raised
        first = getattr(exc, "exceptions", None)
        cause = f"; first failure: {type(first[0]).__name__}: {first[0]}" if first else ""
        violations.append({"target": target, "seed": batch_seed, "error": f"{type(exc).__name__}: {exc}{cause}"[:2000]})


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="how long to fuzz (default 10)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the batch seeds (default: random)")
    parser.add_argument("--batch", type=int, default=25, help="cases per batch (default 25)")
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    stats = {"robot": Stats(), "controller": Stats()}
    violations: list = []
    watch = ServoWatch().install()
    server = fuzz_server()
    t0 = time.monotonic()
    batches = 0
    with tempfile.TemporaryDirectory() as d:
        actors = coach_actors_file(Path(d) / "actors.json", setting=3)
        try:
            while time.monotonic() - t0 < args.minutes * 60:
                _batch(lambda c: run_robot_case(server, watch, c, stats["robot"]), robot_cases(),
                       rng.randrange(2 ** 32), args.batch, violations, "robot")
                watch.violations.clear()
                _batch(lambda c: run_controller_case(actors, Path(d), c, stats["controller"]), controller_cases(),
                       rng.randrange(2 ** 32), args.batch, violations, "controller")
                batches += 1
        finally:
            server.stop()
            watch.uninstall()
    cases = sum(s.cases for s in stats.values())
    out = {"benchmark": "fuzz_robot_link", "minutes": round((time.monotonic() - t0) / 60, 2), "batches": batches,
           "cases_tried": cases, "faults_injected": sum(s.faults_injected for s in stats.values()),
           "protective_stops": sum(s.stops for s in stats.values()),
           "invariants_checked": sum(s.invariants_checked for s in stats.values()),
           "invariants_held": not violations, "violations": violations,
           "servo_samples_checked": watch.samples,
           "robot": vars(stats["robot"]), "controller": vars(stats["controller"]), "machine": machine()}
    print(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
