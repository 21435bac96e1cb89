"""Identification time per subject and fit %, CasADi (IPOPT) against the scipy ``least_squares`` baseline.

Prints JSON. Both pipelines do the same work on the same bundled recordings (``data/``): load and
segment the recordings, fit FOPDT and SOPDT (each: grid start, output-error pass, prewhitened
pass) and the pedal plant. Ours is :func:`identification.identify.identify` (which also selects
the structure, estimates noise levels and prepares the plots); the peer is
:mod:`identification.baseline` (finite-difference ``least_squares``, scipy ``expm`` discretisation).

``ours_cold_s`` is the first subject in a fresh process: it includes building the CasADi solvers
(once per structure and data length; later subjects of the same length reuse them).
``ours_s`` / ``scipy_s`` are best-of-``--repeat`` wall times per subject with warm solvers.
``ratio`` = scipy / ours (> 1: ours faster). BLAS pools are pinned to one thread for both
(tiny matrices; a multi-threaded BLAS only adds contention).

Usage: ``python benchmarks/bench_identify.py [--subjects N] [--repeat R]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from workbench.benchmarking import machine, pin_one_core

pin_one_core()

from identification import baseline  # noqa: E402
from identification.biofeedback import BiofeedbackExperiment  # noqa: E402
from identification.identify import identify  # noqa: E402
from identification.plant import PlantExperiment  # noqa: E402
from identification.recording import check_segment, find_segments, load_recordings  # noqa: E402
from identification.synthetic import SUBJECTS, recordings_of  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data"


def scipy_pipeline(paths):
    """Load, segment, fit FOPDT, SOPDT and the plant with scipy; returns the fits."""
    recs = load_recordings(paths)
    bio, plant = [], []
    for r in recs:
        for s in find_segments(r):
            check_segment(s)
            (bio if s.kind == "biofeedback" else plant).append(s)
    bexp = [BiofeedbackExperiment.from_segment(s, 0.3) for s in bio]
    fits = {st: baseline.fit_biofeedback(st, bexp) for st in ("fopdt", "sopdt")}
    fits["plant"] = baseline.fit_plant([PlantExperiment.from_segment(s, 0.3) for s in plant])
    return fits


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=len(SUBJECTS), help="how many bundled subjects (default all)")
    parser.add_argument("--repeat", type=int, default=2, help="best-of repeats per subject (default 2)")
    args = parser.parse_args(argv)
    rows = []
    cold = None
    for subj in SUBJECTS[: args.subjects]:
        paths = recordings_of(DATA, subj.subject)
        t_first, res = timed(lambda: identify(paths))
        if cold is None:
            cold = {"subject": subj.subject, "ours_cold_s": t_first,
                    "solver_build_s": {c.structure: c.solver["build_s"] for c in res.candidates}
                    | ({"plant": res.plant.solver["build_s"]} if res.plant else {})}
        ours_t = min([t_first] + [timed(lambda: identify(paths))[0] for _ in range(args.repeat - 1)])
        peer_runs = [timed(lambda: scipy_pipeline(paths)) for _ in range(args.repeat)]
        peer_t = min(t for t, _ in peer_runs)
        peer = peer_runs[0][1]
        chosen = res.biofeedback.structure
        rows.append({
            "subject": subj.subject, "recordings": len(paths), "structure_true": subj.biofeedback.structure,
            "structure_chosen": chosen, "ours_s": ours_t, "scipy_s": peer_t, "ratio": peer_t / ours_t,
            "ours_fit_biofeedback_percent": res.biofeedback.fit_percent,
            "scipy_fit_biofeedback_percent": peer[chosen].fit_percent,
            "ours_fit_plant_percent": res.plant.fit_percent if res.plant else None,
            "scipy_fit_plant_percent": peer["plant"].fit_percent,
            "ours_ipopt_iterations": sum(c.solver["iterations"] for c in res.candidates)
            + (res.plant.solver["iterations"] if res.plant else 0),
            "scipy_function_evaluations": sum(f.nfev for f in peer.values()),
        })
        print(f"bench_identify: {subj.subject}: ours {ours_t:.3f} s, scipy {peer_t:.3f} s", file=sys.stderr)
    ours = [r["ours_s"] for r in rows]
    peer = [r["scipy_s"] for r in rows]
    out = {
        "benchmark": "identify",
        "what": "per subject: load + segment + FOPDT + SOPDT (two passes each) + plant, bundled data",
        "machine": machine(),
        "blas_threads": 1,
        "stopping": {
            "ours": "IPOPT tol 1e-8 (scaled KKT), or 'acceptable': relative objective change < 1e-8 "
                    "(scaled by max(1, |f|)) on 3 consecutive iterations with dual infeasibility < 1e-4",
            "scipy": "least_squares trf, ftol = xtol = gtol = 1e-10 (relative cost change, step, scaled gradient)",
            "note": "different solvers, so not identical criteria; both reach the same optimum to within "
                    "2 % of a standard deviation (tests/test_identification_baseline.py) and the same fit %",
        },
        "residual_and_model": "same data, same whitened residual, same structures, same starts, same delay-bin walk",
        "cold_start": cold,
        "summary": {
            "subjects": len(rows),
            "ours_median_s": statistics.median(ours), "ours_max_s": max(ours),
            "scipy_median_s": statistics.median(peer), "scipy_max_s": max(peer),
            "ratio_median": statistics.median(r["ratio"] for r in rows),
            "ours_total_s": sum(ours), "scipy_total_s": sum(peer),
            "target_under_1_s_per_subject": max(ours) < 1.0,
            "structures_right": sum(r["structure_true"] == r["structure_chosen"] for r in rows),
            "ours_fit_biofeedback_median_percent": statistics.median(r["ours_fit_biofeedback_percent"] for r in rows),
            "scipy_fit_biofeedback_median_percent": statistics.median(r["scipy_fit_biofeedback_percent"] for r in rows),
        },
        "subjects": rows,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
