"""Banks of representative biofeedback sub-models: clustering, weights, file format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from identification.bank import BANK_SCHEMA, build_bank, features, load_model_bank, rise_time_63_s
from identification.synthetic import SUBJECTS
from submodels.biofeedback import FOPDT, SOPDT
from submodels.subject import SubjectModel
from submodels.errors import InputError


def model(name, bio):
    return SubjectModel(subject=name, biofeedback=bio)


def test_rise_time_hand_computed():
    assert rise_time_63_s(FOPDT(20.0, 0.09, 0.19)) == pytest.approx(0.09, abs=0.0015)  # 63 % at t = tau
    # SOPDT, zeta = 1: 1 - (1 + wn t) e^{-wn t} = 1 - e^{-1}  ->  wn t = 2.1462
    assert rise_time_63_s(SOPDT(10.0, 20.0, 1.0, 0.1)) == pytest.approx(2.1462 / 20.0, abs=0.0015)


def test_bank_recovers_separated_groups():
    weak = [model(f"w{i}", FOPDT(10.0 + 0.3 * i, 0.15, 0.28)) for i in range(4)]
    typical = [model(f"t{i}", FOPDT(20.0 + 0.3 * i, 0.09, 0.19)) for i in range(5)]
    strong = [model("strong", FOPDT(48.0, 0.08, 0.14))]
    bank = build_bank(weak + typical + strong, 3, seed=1)
    assert [sorted(m) for m in bank.members] == [["strong"], sorted(t.subject for t in typical),
                                                 sorted(w.subject for w in weak)]
    np.testing.assert_allclose(bank.weights, [0.1, 0.5, 0.4])
    for rep, mem in zip(bank.representatives, bank.members):
        assert rep in mem
    assert bank.models[0].biofeedback.gain_n == 48.0  # strongest first


def test_bank_round_trip_and_validation(tmp_path):
    models = [SubjectModel(subject=s.subject, biofeedback=s.biofeedback, plant=s.plant) for s in SUBJECTS]
    bank = build_bank(models, 4, seed=0)
    path = bank.save(tmp_path / "bank.json")
    loaded, weights = load_model_bank(path)
    assert loaded == bank.models
    np.testing.assert_allclose(weights, bank.weights)
    assert weights.sum() == pytest.approx(1.0)
    assert build_bank(models, 4, seed=0).to_dict() == bank.to_dict()  # seeded
    data = json.loads(path.read_text())
    assert data["schema"] == BANK_SCHEMA and data["clusters"] == 4
    data["entries"][0]["weight"] = 0.9
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"bank\.json, column 'entries': weights must sum to 1"):
        load_model_bank(path)
    data["entries"][0]["weight"] = -1
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"column 'entries\[0\]\.weight': weight must be a number > 0"):
        load_model_bank(path)
    with pytest.raises(InputError, match=r"13 model\(s\) cannot form 14 clusters"):
        build_bank(models, 14)
    one_each = build_bank(models, 13)
    assert sorted(one_each.representatives) == sorted(m.subject for m in models)


def test_features_put_structures_on_one_axis():
    f = features(model("a", FOPDT(20.0, 0.1, 0.2)))
    g = features(model("b", SOPDT(20.0, 20.0, 1.0, 0.2)))
    assert f[0] == pytest.approx(np.log(20.0)) and f[1] == 0.2
    assert abs(f[2] - g[2]) < 0.1  # similar rise times, similar feature
