"""The C++ robot end (robot-end/): its tick's worst case over a million servo samples, beside the Python robot.

Prints JSON:

``tick``
    ``bench_tick`` (robot-end/bench/bench_tick.cpp): a configured session on the simulated
    pedal, a command every 10 servo samples; only ``RobotEnd::tick`` is timed. Its ``max_ns``
    against the 1 ms budget of a 1 kHz loop; on a shared, non-real-time machine the maximum is
    the scheduler's (``ticks_over_100us`` counts those), on an RT kernel with the loop thread
    at RT priority it is the tick's.
``python_servo_step``
    the Python robot's servo sample (:meth:`workbench.robot.sim.RobotPhysics.step`: servo and
    pedal), the same banks, 20000 samples; ``ratio_mean``, ``ratio_p50``: its mean (median) over the C++ tick's.
``deploy``
    one ``workbench deploy`` session (5 s at 20x, the coach actors) against each robot end in
    turn, in this run: the controller's step latency p50/p99 from the session summary.

Run: ``python benchmarks/bench_robot_end.py`` after ``./run`` (or ``cmake --build robot-end/build``) built the C++ end.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def python_servo_step(n: int = 20000) -> dict:
    from submodels.settings import load_setting
    from submodels.subject import SubjectModel
    from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig

    s = load_setting(3)
    physics = RobotPhysics(SubjectModel(), ServoConfig(s.machine_pid, s.human_pd, reference_rate_limit_rad_s=2.0),
                           seed=1)
    times = []
    for i in range(n):
        cmd = ServoCommand(True, 0, (i // 1000) % 3 - 1, (i // 700) % 2, (i // 1300) % 3 - 1, i * 1e-3)
        t0 = time.perf_counter_ns()
        physics.step(cmd)
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    return {"samples": n, "mean_ns": sum(times) / n, "p50_ns": times[n // 2], "p99_ns": times[int(0.99 * (n - 1))],
            "max_ns": times[-1]}


def deploy_session(end: str, tmp: Path) -> dict:
    from robot_helpers import RobotSimProcess, coach_actors_file, deploy_main

    run = tmp / f"run-{end}"
    run.mkdir()
    coach_actors_file(run / "actors.json", setting=3)
    log = tmp / f"{end}.csv"
    with RobotSimProcess("--end", end, "--speed", "20", "--sessions", "1") as sim, \
            contextlib.redirect_stdout(sys.stderr):                 # stdout is the JSON only
        code = deploy_main([str(run), "--robot", sim.url, "--duration", "5", "--log", str(log)])
    summary = json.loads(log.with_suffix(".summary.json").read_text())
    step = summary["latency"]["step"]
    return {"exit_code": code, "rows": summary["rows"], "step_p50_us": step["p50_us"], "step_p99_us": step["p99_us"]}


def main() -> int:
    from workbench.commands import robot_sim

    bench = robot_sim.CPP_BINARY.parent / "bench_tick"
    if not bench.exists():
        print(json.dumps({"benchmark": "robot_end", "error": f"{bench} is not built (./run builds it)"}))
        return 1
    tick = json.loads(subprocess.run([str(bench), "1000000"], capture_output=True, text=True, check=True).stdout)
    py = python_servo_step()
    with tempfile.TemporaryDirectory() as d:
        deploy = {end: deploy_session(end, Path(d)) for end in ("python", "cpp")}
    print(json.dumps({"benchmark": "robot_end", "tick": tick, "python_servo_step": py,
                      "ratio_mean": py["mean_ns"] / tick["mean_ns"], "ratio_p50": py["p50_ns"] / tick["p50_ns"],
                      "deploy": deploy}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
