"""The CasADi (IPOPT) fits agree with the same structures fitted by scipy least_squares."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from identification import baseline, codegen
from identification.biofeedback_fit import BiofeedbackEstimator, BiofeedbackExperiment
from identification.plant_fit import PlantEstimator, PlantExperiment
from identification.recording import find_segments, load_recording

DATA = Path(__file__).resolve().parents[1] / "data"


def segments(name, kind):
    return [s for s in find_segments(load_recording(DATA / f"{name}.csv.gz")) if s.kind == kind]


@pytest.mark.parametrize("name, structure", [("subject01", "fopdt"), ("subject02", "sopdt")])
def test_biofeedback_agrees_with_scipy(name, structure):
    segs = segments(name, "biofeedback")
    ours = BiofeedbackEstimator(structure).fit(segs)
    ab = (ours.fit_.noise["noise_model_a"], ours.fit_.noise["noise_model_b"])
    exps = [BiofeedbackExperiment.from_segment(s, 0.3) for s in segs]
    peer = baseline.fit_biofeedback(structure, exps, noise_ab=ab)
    for k, v in ours.params_.items():
        # same optimum: within 2 % of one standard deviation and 1e-3 relative
        assert peer.params[k] == pytest.approx(v, rel=1e-3, abs=0.02 * ours.param_std_[k]), k
    assert peer.fit_percent == pytest.approx(ours.fit_percent_, abs=0.01)
    assert peer.extra["offsets_n"][0] == pytest.approx(ours.nuisance_[0]["offset_n"], abs=0.02)


def test_plant_agrees_with_scipy():
    segs = segments("subject01", "plant")
    ours = PlantEstimator().fit(segs)
    peer = baseline.fit_plant([PlantExperiment.from_segment(s, 0.3) for s in segs])
    for k, v in ours.params_.items():
        assert peer.params[k] == pytest.approx(v, rel=1e-3, abs=0.02 * ours.param_std_[k]), k
    assert peer.fit_percent == pytest.approx(ours.fit_percent_, abs=0.01)


def test_the_benchmark_runs_and_reports_both_modes(tmp_path):
    """benchmarks/bench_identify.py on one subject: valid JSON with the figures the README quotes."""
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_identify.py"), "--subjects", "1",
                           "--repeat", "1", "--cache-dir", str(tmp_path)], capture_output=True, text=True,
                          timeout=300, check=True)
    out = json.loads(proc.stdout)
    modes = ["compiled", "interpreted"] if codegen.compiler() else ["interpreted"]
    assert set(out["cold_start"]) == set(modes)
    (row,) = out["subjects"]
    assert row["structure_chosen"] == row["structure_true"]
    for m in modes:
        assert out["summary"][m]["ratio_median"] == pytest.approx(row["scipy_s"] / row[f"ours_{m}_s"])
    assert row["evaluation"] == ("compiled C" if codegen.compiler() else "CasADi virtual machine")
    assert row["ours_fit_biofeedback_percent"] == pytest.approx(row["scipy_fit_biofeedback_percent"], abs=0.1)
