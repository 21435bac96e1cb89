"""The CasADi (IPOPT) fits agree with the same structures fitted by scipy least_squares."""

from __future__ import annotations

from pathlib import Path

import pytest

from identification import baseline
from identification.biofeedback import BiofeedbackEstimator, BiofeedbackExperiment
from identification.plant import PlantEstimator, PlantExperiment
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
