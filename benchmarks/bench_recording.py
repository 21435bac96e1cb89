"""The recording reader on long files: time to the error of a bad early line, and a full read against numpy.

A 5,000,000-row recording whose 3rd line is invalid must be refused at once (the reader
streams and stops at the first bad row), not after reading the whole file; a valid file is read
at a speed comparable to ``numpy.loadtxt`` on the same text (the peer, in the same run).

    python benchmarks/bench_recording.py [--rows 5000000] [--valid-rows 500000]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from identification.recording import REQUIRED_COLUMNS, load_recording  # noqa: E402
from submodels.errors import InputError  # noqa: E402
from workbench.benchmarking import machine, pin_one_core  # noqa: E402


def write_recording(path: Path, rows: int, bad_line: int | None = None) -> None:
    """A recording of ``rows`` rows at 100 Hz (``bad_line``: that file line gets a non-number)."""
    t = np.arange(rows) * 0.01
    with path.open("w") as fh:
        fh.write(",".join(REQUIRED_COLUMNS) + "\n")
        block = 100_000
        for start in range(0, rows, block):
            tt = t[start:start + block]
            lines = [f"{x:.2f},{10 * np.sin(x):.3f},0.000,0.000,30.0,30.0,0" for x in tt]
            if bad_line is not None and start <= bad_line - 2 < start + len(lines):
                cells = lines[bad_line - 2 - start].split(",")
                lines[bad_line - 2 - start] = ",".join([cells[0], "abc"] + cells[2:])
            fh.write("\n".join(lines) + "\n")


def time_error(path: Path) -> dict:
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        load_recording(path, sidecar=False)
        message = None
    except InputError as exc:
        message = str(exc)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"seconds_to_error": seconds, "peak_python_memory_mb": peak / 2**20, "message": message}


def time_full(path: Path) -> dict:
    t0 = time.perf_counter()
    rec = load_recording(path, sidecar=False)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    peer = np.loadtxt(path, delimiter=",", skiprows=1)
    numpy_s = time.perf_counter() - t0
    assert np.array_equal(peer[:, 0], rec.time_s)
    return {"rows": rec.n_samples, "ours_s": ours, "numpy_loadtxt_s": numpy_s, "ratio_numpy_over_ours": numpy_s / ours}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=5_000_000, help="rows of the file with a bad 3rd line")
    p.add_argument("--valid-rows", type=int, default=500_000, help="rows of the valid file read in full")
    args = p.parse_args()
    pin_one_core()
    with tempfile.TemporaryDirectory() as tmp:
        bad = Path(tmp) / "bad.csv"
        write_recording(bad, args.rows, bad_line=3)
        early = dict(time_error(bad), rows=args.rows, file_mb=bad.stat().st_size / 2**20)
        bad.unlink()
        good = Path(tmp) / "good.csv"
        write_recording(good, args.valid_rows)
        full = time_full(good)
    print(json.dumps({"benchmark": "recording_reader", "bad_line_3": early, "full_read": full,
                      "machine": machine()}, indent=2))


if __name__ == "__main__":
    main()
