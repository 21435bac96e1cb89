"""Start-up time of the ``workbench`` command line: ``--help``, each ``COMMAND --help``, and deploy's first sample.

Prints JSON. Every figure is the best of ``--repeats`` runs (default 5) of a fresh interpreter
(``python -m workbench ...``), timed from just before the child is spawned:

``peers``
    ``python -c pass`` (the interpreter's own start) and ``python -c "import numpy"``, in the same run,
    so a figure can be read against what the machine gives any Python program.
``help_s``
    ``workbench --help`` until the child exits.
``command_help_s``
    ``workbench COMMAND --help`` for every command, until the child exits.
``deploy_first_sample_s``
    ``workbench deploy RUN --robot tcp://... --block-rows 1`` against a running ``workbench robot-sim``
    (started once, before the timed runs, with ``--sessions`` for all of them): the time until the
    session log holds its first data row (polled every millisecond; ``--block-rows 1`` makes the
    log flush that row at once, so the figure is the first sample's, not a block's). The numba
    caches are filled by a throw-away deploy before the timed ones (a warm machine).

``target_s`` are the issue's targets (``--help`` 0.3 s, first sample 1 s) and ``meets_targets`` says
whether every figure is below its target.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from robot_helpers import RobotSimProcess, coach_actors_file  # noqa: E402

from workbench.benchmarking import emit, machine  # noqa: E402

HELP_TARGET_S = 0.3
FIRST_SAMPLE_TARGET_S = 1.0


def timed_run(argv: list[str]) -> float:
    """Seconds from spawning ``python *argv`` until it exits (exit code 0 required)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return elapsed


def best(argv: list[str], repeats: int) -> float:
    return min(timed_run(argv) for _ in range(repeats))


def command_names() -> list[str]:
    from workbench.cli import _command_modules

    return [name for name, _ in _command_modules()]


def first_row_time(log: Path, proc: subprocess.Popen, t0: float, timeout_s: float = 60.0) -> float:
    """Seconds from ``t0`` until ``log`` holds a header and one data row (polled every millisecond)."""
    deadline = t0 + timeout_s
    while time.perf_counter() < deadline:
        try:
            if log.read_bytes().count(b"\n") >= 2:
                return time.perf_counter() - t0
        except FileNotFoundError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"deploy exited {proc.returncode} before its first sample")
        time.sleep(0.001)
    raise RuntimeError(f"no first sample in {log} after {timeout_s} s")


def deploy_first_sample(tmp: Path, repeats: int) -> dict:
    """Best and every time to deploy's first logged sample, against one robot-sim serving every session."""
    actors = coach_actors_file(tmp / "actors.json", setting=3)
    times = []
    with RobotSimProcess("--sessions", str(repeats + 1), via_cli=True, timeout_s=60.0) as sim:
        for i in range(repeats + 1):                   # the first fills the numba caches: not counted
            log = tmp / f"session-{i}.csv"
            t0 = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "workbench", "deploy", str(actors), "--robot", sim.url,
                                     "--duration", "0.5", "--block-rows", "1", "--log", str(log)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            try:
                elapsed = first_row_time(log, proc, t0)
            finally:
                _, err = proc.communicate(timeout=60)
            if proc.returncode != 0:
                raise RuntimeError(f"deploy exited {proc.returncode}: {err[-2000:]}")
            if i:
                times.append(elapsed)
    return {"best_s": min(times), "all_s": times}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="runs of each figure; the best is reported (default 5)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args(argv)
    n = args.repeats
    peers = {"python_c_pass_s": best(["-c", "pass"], n), "python_import_numpy_s": best(["-c", "import numpy"], n)}
    help_s = best(["-m", "workbench", "--help"], n)
    commands = {name: best(["-m", "workbench", name, "--help"], n) for name in command_names()}
    with tempfile.TemporaryDirectory() as d:
        deploy = deploy_first_sample(Path(d), n)
    slowest = max(commands.values())
    out = {"benchmark": "bench_startup", "repeats": n, "peers": peers, "help_s": help_s,
           "command_help_s": commands, "slowest_command_help_s": slowest,
           "help_over_python_c_pass": help_s / peers["python_c_pass_s"],
           "deploy_first_sample_s": deploy,
           "target_s": {"help": HELP_TARGET_S, "deploy_first_sample": FIRST_SAMPLE_TARGET_S},
           "meets_targets": max(help_s, slowest) < HELP_TARGET_S and deploy["best_s"] < FIRST_SAMPLE_TARGET_S,
           "machine": machine()}
    emit(out, args.out)


if __name__ == "__main__":
    main()
