"""The seeded synthetic study bundled in data/: coverage of the published ranges, determinism, ground truth."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from identification.recording import find_segments, load_recording
from identification.synthetic import (SUBJECTS, Protocol, generate_dataset, generate_recording, recordings_of,
                                      subject_by_name)
from submodels.biofeedback import FOPDT
from submodels.plant import PedalParams

DATA = Path(__file__).resolve().parents[1] / "data"


def test_study_spans_the_published_ranges():
    assert [s.subject for s in SUBJECTS] == [f"subject{i:02d}" for i in range(1, 14)]
    structures = {s.biofeedback.structure for s in SUBJECTS}
    assert structures == {"fopdt", "sopdt"}
    delays = [s.biofeedback.delay_s for s in SUBJECTS]
    assert min(delays) >= 0.12 and max(delays) <= 0.30  # SPEC 1: 0.12-0.3 s
    assert min(delays) <= 0.14 and max(delays) >= 0.29  # both ends covered
    taus = [s.biofeedback.time_constant_s for s in SUBJECTS if s.biofeedback.structure == "fopdt"]
    assert any(abs(t - 0.09) < 0.011 for t in taus) and max(taus) >= 0.3  # typical and a slow responder
    text = " ".join(s.description for s in SUBJECTS)
    for hard in ("slow responder", "long delay", "drift", "high noise"):
        assert hard in text
    gains = np.array([s.biofeedback.gain_n for s in SUBJECTS])
    assert subject_by_name("subject13").biofeedback.gain_n >= 2 * np.median(gains)  # paper's subject 13
    # subject 1 is the paper's reference subject: the shared sub-model defaults
    assert subject_by_name("subject01").biofeedback == FOPDT()
    assert subject_by_name("subject01").plant == PedalParams()


def test_bundled_files_are_the_generator_output(tmp_path):
    """Regenerating subject01 with the documented seed reproduces the bundled bytes and truth."""
    generate_dataset(tmp_path, subjects=SUBJECTS[:1])
    assert gzip.decompress((tmp_path / "subject01.csv.gz").read_bytes()) == \
        gzip.decompress((DATA / "subject01.csv.gz").read_bytes())
    assert json.loads((tmp_path / "subject01.truth.json").read_text()) == \
        json.loads((DATA / "subject01.truth.json").read_text())
    assert json.loads((tmp_path / "subject01.json").read_text()) == json.loads((DATA / "subject01.json").read_text())


def test_every_bundled_recording_loads_and_segments():
    for s in SUBJECTS:
        paths = recordings_of(DATA, s.subject)
        assert paths, s.subject
        for p in paths:
            rec = load_recording(p)
            truth = json.loads(p.with_name(p.name.replace(".csv.gz", ".truth.json")).read_text())
            assert truth["biofeedback"] == s.biofeedback.to_dict()
            assert rec.subject == s.subject
            assert sorted(seg.kind for seg in find_segments(rec)) == ["biofeedback", "plant"]
    assert len(recordings_of(DATA, "subject08")) == 2  # the high-noise subject has two sessions
    total = sum(p.stat().st_size for p in DATA.iterdir())
    assert total < 1_000_000  # small enough to bundle


def test_generator_is_seeded_and_follows_the_sensor_model():
    subj = subject_by_name("subject03")
    proto = Protocol(biofeedback_s=12.0, plant_s=6.0)
    a = generate_recording(subj, np.random.default_rng(5), proto)
    b = generate_recording(subj, np.random.default_rng(5), proto)
    c = generate_recording(subj, np.random.default_rng(6), proto)
    for k in a.columns:
        np.testing.assert_array_equal(a.columns[k], b.columns[k])
    assert not np.array_equal(a.columns["front_pressure_n"], c.columns["front_pressure_n"])
    # encoder: quantised to 2 pi / counts
    q_deg = np.degrees(subj.noise.encoder_quantum_rad)
    steps = a.columns["pedal_angle_deg"] / q_deg
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    # pedal locked and motor off during the biofeedback experiment, indicator 0 during the plant one
    i0, i1 = (int(round(x / proto.log_dt_s)) for x in a.truth["segments_s"]["biofeedback"])
    j0, j1 = (int(round(x / proto.log_dt_s)) for x in a.truth["segments_s"]["plant"])
    assert np.all(a.columns["motor_torque_nm"][i0:i1] == 0)
    assert np.max(np.abs(a.columns["pedal_angle_deg"][:j0])) <= 2 * q_deg + 1e-9  # locked: encoder noise only
    assert np.all(a.columns["vr_indicator"][j0:j1] == 0) and np.std(a.columns["motor_torque_nm"][j0:j1]) > 0.5
    # the pressure offset stated in the truth: rest-load difference plus the sensor offsets
    ps = a.truth["pressure_sensors"]
    assert ps["dp_offset_n"] == pytest.approx(ps["rest_front_n"] - ps["rest_back_n"] + ps["offset_front_n"]
                                              - ps["offset_back_n"])
