"""Subject model files (dammrl.submodels/1)."""

import json

import pytest

from submodels.biofeedback import SOPDT
from submodels.plant import PedalParams
from submodels.subject import SensorNoise, SubjectModel
from submodels.errors import InputError


def test_round_trip_keeps_fit_information(tmp_path):
    m = SubjectModel(subject="S07", biofeedback=SOPDT(gain_n=18.0, natural_frequency_rad_s=8.0,
                                                     damping_ratio=0.6, delay_s=0.21),
                     plant=PedalParams(inertia_kg_m2=0.06), max_pressure_difference_n=40.0,
                     noise=SensorNoise(pressure_noise_n=1.0),
                     fit_info={"biofeedback": {"fit_percent": 91.2, "std": {"gain_n": 0.3}},
                               "candidates": [{"structure": "fopdt"}]})
    path = m.save(tmp_path / "S07.json")
    back = SubjectModel.load(path)
    assert back == m
    data = json.loads(path.read_text())
    assert data["schema"] == "dammrl.submodels/1"
    assert data["biofeedback"]["structure"] == "sopdt" and data["biofeedback"]["fit_percent"] == 91.2
    assert data["plant"]["params"]["inertia_kg_m2"] == 0.06


@pytest.mark.parametrize("text, match", [
    ('{"schema": "x"}', "schema"),
    ('{"schema": "dammrl.submodels/1", "subject": ""}', "subject"),
    ('{"schema": "dammrl.submodels/1", "subject": "a"}', "missing 'biofeedback'"),
    ('{"schema": "dammrl.submodels/1", "subject": "a", "biofeedback": {"structure": "fopdt", "params": '
     '{"gain_n": 1, "time_constant_s": 0.1, "delay_s": 0.1}}, "plant": {"params": {"inertia_kg_m2": -1}}}',
     r"plant.params.inertia_kg_m2"),
    ('{"schema": "dammrl.submodels/1", "subject": "a", "biofeedback": {"structure": "fopdt", "params": '
     '{"gain_n": 1, "time_constant_s": 0.1, "delay_s": 0.1}}, "noise": {"pressure_noise_n": -2}}',
     r"noise.pressure_noise_n"),
    ('{"schema": "dammrl.submodels/1", "subject": "a", "biofeedback": NaN}', "non-finite"),
    ('{"schema": ', "invalid JSON"),
])
def test_bad_model_files_name_file_and_field(tmp_path, text, match):
    path = tmp_path / "bad_model.json"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as info:
        SubjectModel.load(path)
    assert "bad_model.json" in str(info.value)
