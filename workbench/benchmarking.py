"""Shared helpers for the scripts under benchmarks/: one-core pinning, best-of timing, machine description, output."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from submodels.io import write_text_atomic


def pin_one_core() -> None:
    """Limit BLAS/OpenMP pools to one thread (the benchmarks measure single-core throughput)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass


def best_of(fn: Callable[[], float], repeats: int = 3) -> float:
    """Run ``fn`` (returning elapsed seconds) ``repeats`` times and keep the fastest (least disturbed) run."""
    return min(fn() for _ in range(repeats))


def machine() -> dict[str, str | int]:
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count() or 0}


def timer() -> float:
    return time.perf_counter()


#: A consumer of LSL streams in a child process (``python -c LSL_CONSUMER SOURCE_ID...``): resolves each
#: stream by source id, prints ``ready`` once every inlet is open, pulls until the outlets close, then
#: prints how many samples it received. It moves itself off the calling process's cores (if any are left).
LSL_CONSUMER = """
import os, sys, pylsl
others = sorted(os.sched_getaffinity(0) ^ set(range(os.cpu_count())))
if others:
    os.sched_setaffinity(0, others)           # not the benchmark's core (it would compete for it)
inlets = []
for sid in sys.argv[1:]:
    found = pylsl.resolve_bypred(f"source_id='{sid}'", 1, 20.0)
    inlets.append(pylsl.StreamInlet(found[0], max_buflen=360, recover=False))
    inlets[-1].open_stream(20.0)
print("ready", flush=True)
n = 0
while inlets:
    for inlet in list(inlets):
        try:
            n += len(inlet.pull_chunk(timeout=0.005)[1])
        except pylsl.util.LostError:
            inlets.remove(inlet)
print(n, flush=True)
"""


def session_source_ids(session_file: str) -> list[str]:
    """The LSL source ids of ``workbench deploy --lsl``'s three streams for the session CSV named ``session_file``."""
    return [f"dammrl-deploy:{session_file}:{kind}" for kind in ("pedal", "decisions", "markers")]


def start_lsl_consumer(source_ids: list[str]) -> subprocess.Popen:
    """:data:`LSL_CONSUMER` in a child process (text stdout: read its ``ready`` line, then :func:`consumer_count`)."""
    return subprocess.Popen([sys.executable, "-c", LSL_CONSUMER, *source_ids], stdout=subprocess.PIPE, text=True)


def consumer_count(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """The samples an :data:`LSL_CONSUMER` child received, once its streams closed."""
    return int(proc.communicate(timeout=timeout_s)[0].split()[-1])


def emit(out: dict, path: str | Path | None = None) -> None:
    """Print a benchmark's JSON result, and write it (atomically) to ``path`` when given."""
    text = json.dumps(out, indent=2)
    print(text)
    if path is not None:
        write_text_atomic(path, text + "\n")
