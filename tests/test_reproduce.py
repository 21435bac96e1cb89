"""Tests of rl.reproduce and rl.tables: the relations, rankings and tables on hand-made numbers, and
a tiny end-to-end reproduction through the command line."""

from __future__ import annotations

import json

import pytest

from rl.simulator import EnvConfig
from rl.ppo import PPOConfig
from rl.reproduce import find_subject1_model, reproduce
from rl.tables import TablesResult, kendall_tau, paper_table3, rankings, relations, reward_groups
from submodels.settings import load_settings
from submodels.errors import InputError

SETTINGS = load_settings()
PAPER_TABLE3 = paper_table3(SETTINGS)


def paper_like() -> dict[int, dict[str, float]]:
    """Table 3's numbers for 2, 4, 6, 8; Table 2's values; made-up MSEs for 1, 3, 5, 7."""
    out = {n: {"value": SETTINGS[n].paper_value, "human_action_mse": 480.0, "tracking_mse_deg2": 50.0}
           for n in (1, 3, 5, 7)}
    out[5].update(human_action_mse=400.0, tracking_mse_deg2=2.0)
    out[7].update(human_action_mse=400.0, tracking_mse_deg2=3.0)
    for n, (h, t, v) in PAPER_TABLE3.items():
        out[n] = {"value": v, "human_action_mse": h, "tracking_mse_deg2": t}
    return out


def by_claim(rels):
    return {r.claim: r for r in rels}


def test_reward_groups_follow_the_settings_file():
    assert reward_groups(SETTINGS) == {"r_m + r_c + 5 r_e": [1, 2, 3, 4], "r_m + 8 r_c + r_e": [5, 6, 7, 8]}


def test_relations_on_the_papers_own_numbers_hold_as_the_paper_says():
    rels = relations(paper_like(), SETTINGS)
    assert len(rels) == 10
    for r in rels:
        if r.paper is not None:
            assert r.here == r.paper, r.claim
    assert all(r.paper for r in rels if r.paper is not None)     # every relation drawn holds in the paper
    # means over 1-4 and 5-8 with the made-up MSEs: human (480+502.25+480+468.17)/4 > (400+419.35+400+460.84)/4
    c = by_claim(rels)
    assert c["human action MSE: mean over settings 1-4 above mean over 5-8"].here
    assert c["tracking error MSE: mean over settings 1-4 above mean over 5-8"].here


def test_relations_report_a_reversal():
    res = paper_like()
    res[4]["tracking_mse_deg2"], res[2]["tracking_mse_deg2"] = 400.0, 1.0       # 4 now tracks worse than 2
    res[6]["human_action_mse"] = 900.0                                          # 6 now has the most human action
    c = by_claim(relations(res, SETTINGS))
    assert not c["setting 4 (higher paper value) tracks better than setting 2"].here
    assert c["setting 4 (higher paper value) tracks better than setting 2"].paper
    key = "human action MSE: settings 2 and 4 (effort-weighted) above 6 and 8 (comfort-weighted)"
    assert not c[key].here and c[key].paper
    assert "6: 900" in c[key].detail


def test_rankings_and_kendall_tau_by_hand():
    assert kendall_tau([1, 2, 3], [1, 2, 3]) == 1.0
    assert kendall_tau([1, 2, 3], [3, 2, 1]) == -1.0
    assert kendall_tau([1, 2, 3], [1, 3, 2]) == pytest.approx(1 / 3)      # 2 concordant, 1 discordant pair
    res = paper_like()
    rk = rankings(res, SETTINGS)
    assert rk["r_m + r_c + 5 r_e"]["here"] == [4, 3, 1, 2] == rk["r_m + r_c + 5 r_e"]["paper"]
    assert rk["r_m + 8 r_c + r_e"]["paper"] == [8, 5, 6, 7]                  # the paper's lowest is 7, not 6
    assert rk["r_m + 8 r_c + r_e"]["kendall_tau"] == 1.0
    for n in (1, 2, 3, 4):
        res[n]["value"] = -res[n]["value"]                                   # reverse the first group
    rk = rankings(res, SETTINGS)
    assert rk["r_m + r_c + 5 r_e"]["here"] == [2, 1, 3, 4] and rk["r_m + r_c + 5 r_e"]["kendall_tau"] == -1.0
    assert rk["r_m + r_c + 5 r_e"]["lowest_here"] == 4 and rk["r_m + r_c + 5 r_e"]["highest_paper"] == 4


def test_tables_files(tmp_path):
    res = paper_like()
    t = TablesResult(results=res, settings=SETTINGS, subject_source="default SubjectModel()", config=PPOConfig(),
                     quick=True, seed=0, episodes=4, wall_time_s=12.0, processes=2, notes=["a note"])
    paths = t.save(tmp_path)
    data = json.loads(paths["json"].read_text())
    assert set(data["settings"]) == {str(n) for n in range(1, 9)}
    assert set(data["settings"]["4"]) >= {"value", "human_action_mse", "tracking_mse_deg2"}
    assert data["settings"]["4"]["tracking_mse_deg2"] == 4.57 and data["paper_table3"]["8"]["value"] == 1626.40
    md = paths["md"].read_text()
    assert "| 4 | r_m + r_c + 5 r_e | 5, 0.1 | 2.5, 0.05 | 12, 1.2, 12 | 6, 0.6, 6 | 2738.69 |" in md
    assert "308.80" in md and "holds here" in md and "a note" in md and "Kendall tau +1.00" in md


def test_find_subject1_model(tmp_path):
    assert find_subject1_model(tmp_path / "absent") is None
    (tmp_path / "subject01.json").write_text('{"subject": "subject01"}')          # a recording's metadata
    assert find_subject1_model(tmp_path) is None
    from submodels.subject import SubjectModel
    SubjectModel(subject="subject01").save(tmp_path / "models" / "subject01_model.json")
    assert find_subject1_model(tmp_path).name == "subject01_model.json"


def test_reproduce_needs_the_table3_settings(tmp_path):
    with pytest.raises(InputError, match="settings"):
        reproduce(tmp_path, settings=[1, 2, 3], log=lambda s: None)
    with pytest.raises(InputError, match="unknown setting"):
        reproduce(tmp_path, settings=[2, 4, 6, 8, 9], log=lambda s: None)


@pytest.mark.slow
def test_reproduce_end_to_end_tiny(tmp_path):
    cfg = PPOConfig(total_steps=4 * 30, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1,
                    hidden_units=8)
    notes = []
    t = reproduce(tmp_path, config=cfg, env_config=EnvConfig(episode_s=3.0), episodes=2, baseline_episodes=1,
                  processes=1, data_root=tmp_path / "no-data", log=notes.append)
    assert any("default SubjectModel()" in n for n in notes)
    data = json.loads((tmp_path / "tables.json").read_text())
    assert set(data["settings"]) == {str(n) for n in range(1, 9)} and data["steps_per_setting"] == 120
    for n in range(1, 9):
        assert (tmp_path / "runs" / f"setting{n}" / "evaluation.json").exists()
        r = data["settings"][str(n)]
        assert r["train_steps"] == 120 and r["value"] == t.results[n]["value"]
        assert r["human_action_mse"] > 0 and r["tracking_mse_deg2"] > 0
    assert len(data["relations"]) == 10 and (tmp_path / "tables.md").exists()
