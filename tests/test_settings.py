"""The paper's Table 2 as a data file, and user settings files."""

import json

import pytest

from submodels.controllers import PIDGains
from submodels.settings import load_setting, load_settings
from submodels.errors import InputError


def test_table2_is_loadable_by_number():
    s = load_settings()
    assert sorted(s) == list(range(1, 9))
    # Table 2 rows (paper): setting 3 and setting 6
    s3 = load_setting(3)
    assert s3.human_pd == (PIDGains(5, 0, 0.1), PIDGains(2.5, 0, 0.05))
    assert s3.machine_pid == (PIDGains(24, 2.4, 24), PIDGains(12, 1.2, 12))
    assert (s3.reward.tracking, s3.reward.comfort, s3.reward.effort) == (1, 1, 5)
    assert s3.paper_value == pytest.approx(2617.20)
    s6 = load_setting(6)
    assert (s6.reward.tracking, s6.reward.comfort, s6.reward.effort) == (1, 8, 1)
    assert s6.machine_pid[1] == PIDGains(6, 0.6, 6)
    assert s6.reward.label() == "r_m + 8 r_c + r_e"
    # setting 7 keeps the table's machine gains (equal to setting 4's), with a note
    assert load_setting(7).machine_pid == load_setting(4).machine_pid
    assert "setting 3" in load_setting(7).note


def test_user_settings_file_round_trip(tmp_path):
    s = load_setting(5).to_dict()
    s["number"] = 42
    s["machine_pid"].append([3, 0.3, 3])
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"schema": "dammrl.settings/1", "settings": [s]}))
    mine = load_setting(42, path)
    assert len(mine.machine_pid) == 3 and mine.machine_pid[2] == PIDGains(3, 0.3, 3)


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(schema="other"), "schema"),
    (lambda d: d["settings"][0]["human_pd"].__setitem__(0, [1, 2, 3, 4]), r"settings\[1\].human_pd\[0\]"),
    (lambda d: d["settings"][0]["reward"].__setitem__("effort", -2), r"reward.effort.*>= 0"),
    (lambda d: d["settings"][0].update(bogus=1), r"settings\[1\].bogus"),
    (lambda d: d["settings"].append(dict(d["settings"][0])), "appears twice"),
])
def test_bad_settings_files_name_file_and_field(tmp_path, mutate, match):
    data = {"schema": "dammrl.settings/1", "settings": [load_setting(1).to_dict()]}
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=match) as info:
        load_settings(path)
    assert "bad.json" in str(info.value)


def test_missing_setting_number():
    with pytest.raises(InputError, match=r"no setting number 9 \(available: \[1, 2"):
        load_setting(9)
