"""Identification time per subject and fit %, CasADi (IPOPT) against the scipy ``least_squares`` baseline.

Prints JSON. Both pipelines do the same work on the same bundled recordings (``data/``): load and
segment the recordings, fit FOPDT and SOPDT (each: grid start, output-error pass, prewhitened
pass) and the pedal plant. Ours is :func:`identification.subject_fit.identify` (which also selects
the structure, estimates noise levels and prepares the plots); the peer is
:mod:`identification.baseline` (finite-difference ``least_squares``, scipy ``expm`` discretisation).

Ours runs in two modes, each timed on every subject in the same run as scipy:

* ``compiled`` (the default where a C compiler exists): the fits' sensitivity scans are CasADi
  functions compiled to C (:mod:`identification.codegen`);
* ``interpreted``: the same functions in CasADi's virtual machine (``DAMMRL_CASADI_CODEGEN=off``,
  what a machine without a compiler gets).

Both give the same iterations and parameters (``tests/test_codegen.py``). ``ours_s`` / ``scipy_s``
are best-of-``--repeat`` wall times per subject with warm solvers; ``ratio`` = scipy / ours (> 1:
ours faster). The cold start is the first subject in this process: ``empty_cache_s`` with an
empty library cache (builds the solvers and compiles the scans), ``cached_libraries_s`` after the
solvers are dropped but the compiled libraries are on disk (what every later process pays).
The library cache is a fresh temporary directory unless ``--cache-dir`` is given. BLAS pools are
pinned to one thread for both (tiny matrices; a multi-threaded BLAS only adds contention).

Usage: ``python benchmarks/bench_identify.py [--subjects N] [--repeat R] [--cache-dir DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from workbench.benchmarking import machine, pin_one_core

pin_one_core()

from identification import baseline, codegen, lsq  # noqa: E402
from identification.biofeedback_fit import BiofeedbackExperiment  # noqa: E402
from identification.subject_fit import identify  # noqa: E402
from identification.plant_fit import PlantExperiment  # noqa: E402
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


def _ours(paths, mode: str):
    codegen.set_mode("on" if mode == "compiled" else "off")
    return timed(lambda: identify(paths))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=len(SUBJECTS), help="how many bundled subjects (default all)")
    parser.add_argument("--repeat", type=int, default=2, help="best-of repeats per subject (default 2)")
    parser.add_argument("--cache-dir", help="compiled-library cache (default: a fresh temporary directory)")
    args = parser.parse_args(argv)
    tmp = None
    if args.cache_dir:
        os.environ["DAMMRL_CACHE_DIR"] = args.cache_dir
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bench-identify-cache-")
        os.environ["DAMMRL_CACHE_DIR"] = tmp.name
    modes = ["compiled", "interpreted"] if codegen.compiler() is not None else ["interpreted"]
    rows = []
    cold = {}
    for subj in SUBJECTS[: args.subjects]:
        paths = recordings_of(DATA, subj.subject)
        times, results = {}, {}
        for mode in modes:
            t_first, res = _ours(paths, mode)
            if not rows:  # cold start, first subject
                lsq.clear_cache()
                t_cached, _ = _ours(paths, mode)
                cold[mode] = {"subject": subj.subject, "empty_cache_s": t_first, "cached_libraries_s": t_cached,
                              "solver_build_s": {c.structure: c.solver["build_s"] for c in res.candidates}
                              | ({"plant": res.plant.solver["build_s"]} if res.plant else {})}
                t_first = t_cached
            times[mode] = min([t_first] + [_ours(paths, mode)[0] for _ in range(args.repeat - 1)])
            results[mode] = res
        codegen.set_mode(None)
        peer_runs = [timed(lambda: scipy_pipeline(paths)) for _ in range(args.repeat)]
        peer_t = min(t for t, _ in peer_runs)
        peer = peer_runs[0][1]
        res = results[modes[0]]
        chosen = res.biofeedback.structure
        row = {"subject": subj.subject, "recordings": len(paths), "structure_true": subj.biofeedback.structure,
               "structure_chosen": chosen, "evaluation": res.biofeedback.solver["evaluation"]}
        row |= {f"ours_{m}_s": times[m] for m in modes}
        row |= {"scipy_s": peer_t}
        row |= {f"ratio_{m}": peer_t / times[m] for m in modes}
        row |= {
            "ours_fit_biofeedback_percent": res.biofeedback.fit_percent,
            "scipy_fit_biofeedback_percent": peer[chosen].fit_percent,
            "ours_fit_plant_percent": res.plant.fit_percent if res.plant else None,
            "scipy_fit_plant_percent": peer["plant"].fit_percent,
            "ours_ipopt_iterations": sum(c.solver["iterations"] for c in res.candidates)
            + (res.plant.solver["iterations"] if res.plant else 0),
            "scipy_function_evaluations": sum(f.nfev for f in peer.values()),
        }
        rows.append(row)
        print(f"bench_identify: {subj.subject}: " + ", ".join(f"ours {m} {times[m]:.3f} s" for m in modes)
              + f", scipy {peer_t:.3f} s", file=sys.stderr)
    peer = [r["scipy_s"] for r in rows]
    summary = {"subjects": len(rows), "scipy_median_s": statistics.median(peer), "scipy_max_s": max(peer),
               "scipy_total_s": sum(peer)}
    for m in modes:
        ours = [r[f"ours_{m}_s"] for r in rows]
        ratios = [r[f"ratio_{m}"] for r in rows]
        summary[m] = {"ours_median_s": statistics.median(ours), "ours_max_s": max(ours), "ours_total_s": sum(ours),
                      "ratio_median": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios),
                      "subjects_faster_than_scipy": sum(x > 1 for x in ratios),
                      "target_under_1_s_per_subject": max(ours) < 1.0}
    summary |= {
        "structures_right": sum(r["structure_true"] == r["structure_chosen"] for r in rows),
        "ours_fit_biofeedback_median_percent": statistics.median(r["ours_fit_biofeedback_percent"] for r in rows),
        "scipy_fit_biofeedback_median_percent": statistics.median(r["scipy_fit_biofeedback_percent"] for r in rows),
    }
    out = {
        "benchmark": "identify",
        "what": "per subject: load + segment + FOPDT + SOPDT (two passes each) + plant, bundled data",
        "machine": machine(),
        "blas_threads": 1,
        "compiler": " ".join(codegen.compiler() or []) or None,
        "stopping": {
            "ours": "IPOPT tol 1e-8 (scaled KKT), or 'acceptable': relative objective change < 1e-8 "
                    "(scaled by max(1, |f|)) on 3 consecutive iterations with dual infeasibility < 1e-4",
            "scipy": "least_squares trf, ftol = xtol = gtol = 1e-10 (relative cost change, step, scaled gradient)",
            "note": "different solvers, so not identical criteria; both reach the same optimum to within "
                    "2 % of a standard deviation (tests/test_identification_baseline.py) and the same fit %",
        },
        "residual_and_model": "same data, same whitened residual, same structures, same starts, same delay-bin walk",
        "cold_start": cold,
        "summary": summary,
        "subjects": rows,
    }
    print(json.dumps(out, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
