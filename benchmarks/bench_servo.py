"""Per-sample time of the simulated robot's servo (:meth:`workbench.robot.sim.RobotPhysics.step`), in pure Python.

Prints JSON: the best and the median of ``REPEATS`` timed runs of ``SAMPLES`` servo samples
(setting 3, the default subject, drive enabled, the indicator and the human PD changing every
3 s as in ``bench_deploy``'s recorded session), and the final state (equal between two trees
whose servo computes the same numbers). Compare two trees by running it in each, alternately.
"""

from __future__ import annotations

import json
import math
import time

from workbench.benchmarking import machine, pin_one_core

pin_one_core()

from submodels import SubjectModel, load_setting  # noqa: E402
from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig  # noqa: E402

SETTING = 3
SAMPLES = 20000
REPEATS = 7


def main() -> None:
    s = load_setting(SETTING)
    phys = RobotPhysics(SubjectModel(), ServoConfig(s.machine_pid, s.human_pd), seed=0)
    commands = [ServoCommand(True, 0, (k // 300) % 3 - 1, 0, 1 if (k // 300) % 3 != 1 else -1, k * 0.01,
                             0.2 * math.sin(k * 0.01), 0.2 * math.cos(k * 0.01), 0.0) for k in range(SAMPLES // 10)]
    runs_us = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for cmd in commands:
            for _ in range(10):
                phys.step(cmd)
        runs_us.append((time.perf_counter() - t0) / SAMPLES * 1e6)
    runs_us.sort()
    print(json.dumps({"benchmark": "bench_servo", "setting": SETTING, "samples": SAMPLES, "repeats": REPEATS,
                      "us_per_sample_best": runs_us[0], "us_per_sample_median": runs_us[REPEATS // 2],
                      "real_time_factor_best": 1e3 / runs_us[0],
                      "final_state": {"angle_rad": phys.theta, "velocity_rad_s": phys.omega,
                                      "encoder_rad": phys.theta_meas, "front_n": phys.front_n, "back_n": phys.back_n,
                                      "machine_integrator": phys.machine.integ},
                      "machine": machine()}, indent=2))


if __name__ == "__main__":
    main()
