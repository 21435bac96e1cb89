"""Shared helpers for the scripts under benchmarks/: one-core pinning, best-of timing, machine description, output."""

from __future__ import annotations

import json
import os
import platform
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


def emit(out: dict, path: str | Path | None = None) -> None:
    """Print a benchmark's JSON result, and write it (atomically) to ``path`` when given."""
    text = json.dumps(out, indent=2)
    print(text)
    if path is not None:
        write_text_atomic(path, text + "\n")
