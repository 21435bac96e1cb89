"""Tests of rl.reproduction and rl.tables: the relations, rankings and tables on hand-made numbers, and
a tiny end-to-end reproduction through the command line."""

from __future__ import annotations

import json

import pytest

from rl.simulator import EnvConfig
from rl.ppo import PPOConfig
from rl.reproduction import ReproduceOptions, Variant, find_subject1_model, parse_vary, reproduce, study
from rl.tables import Estimate, TablesResult, decide, kendall_tau, paper_table3, rankings, relations, reward_groups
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
    assert len(rels) == 12
    for r in rels:
        if r.paper is not None:
            assert r.here == r.paper, r.claim
    assert all(r.paper for r in rels if r.paper is not None)     # every relation drawn holds in the paper
    # means over 1-4 and 5-8 with the made-up MSEs: human (480+502.25+480+468.17)/4 > (400+419.35+400+460.84)/4
    c = by_claim(rels)
    assert c["human action MSE: mean over settings 1-4 above mean over 5-8"].here
    assert c["tracking error MSE: mean over settings 1-4 above mean over 5-8"].here


def test_bank_matched_pairs_come_from_the_settings_data_and_decide_per_seed():
    """1/5, 2/6, 3/8, 4/7 share both banks (Table 2); the claim holds in a seed only if every pair has the sign."""
    from rl.tables import bank_matched_pairs

    assert bank_matched_pairs(SETTINGS) == [(1, 5), (2, 6), (3, 8), (4, 7)]
    assert bank_matched_pairs({n: SETTINGS[n] for n in (2, 4, 6, 8)}) == [(2, 6)]
    key = ("human action MSE: effort-weighted above comfort-weighted in every pair with the same controller banks "
           "(1/5, 2/6, 3/8, 4/7)")
    seed0, seed1 = paper_like(), paper_like()
    seed1[7]["human_action_mse"] = 470.0            # 4/7: 468.17 - 470 < 0 in this seed only
    r = by_claim(relations({n: [seed0[n], seed1[n]] for n in seed0}, SETTINGS))[key]
    assert r.verdict == "mixed" and r.seeds_agree == 1 and r.paper is None
    assert r.effect.values == pytest.approx([480.0 - 460.84, 468.17 - 470.0])   # each seed's smallest pair (3/8, 4/7)
    assert "(paper: only 2, 4, 6, 8 reported)" in r.detail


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
                     quick=True, seeds=[0], episodes=4, wall_time_s=12.0, processes=2, notes=["a note"])
    paths = t.save(tmp_path)
    data = json.loads(paths["json"].read_text())
    assert set(data["settings"]) == {str(n) for n in range(1, 9)}
    assert set(data["settings"]["4"]) >= {"value", "human_action_mse", "tracking_mse_deg2"}
    assert data["settings"]["4"]["tracking_mse_deg2"] == 4.57 and data["paper_table3"]["8"]["value"] == 1626.40
    md = paths["md"].read_text()
    assert "| 4 | r_m + r_c + 5 r_e | 5, 0.1 | 2.5, 0.05 | 12, 1.2, 12 | 6, 0.6, 6 | 2738.69 |" in md
    assert "308.80" in md and "holds here" in md and "a note" in md and "Kendall tau +1.00" in md


def test_estimate_is_the_mean_with_a_student_t_interval_by_hand():
    e = Estimate.of([1.0, 2.0, 3.0])            # sd 1, t(0.975, 2) = 4.302653
    assert e.mean == 2.0 and e.low == pytest.approx(2 - 4.302653 / 3 ** 0.5, abs=1e-6)
    assert e.high == pytest.approx(2 + 4.302653 / 3 ** 0.5, abs=1e-6)
    assert Estimate.of([5.0]).low is None and Estimate.of([5.0]).text() == "5"
    with pytest.raises(ValueError):
        Estimate.of([1.0, float("nan")])


def test_the_relation_rules_on_hand_made_seed_differences():
    assert decide([0.5, 2.0, 0.1]) == "holds" and decide([-1.0, -0.2]) == "reversed"
    assert decide([1.0, -0.1, 3.0]) == "mixed" and decide([0.0, 1.0]) == "mixed"
    assert decide([1.0, 1.1, 0.9], "interval") == "holds"              # 1.0 +- 4.30 * 0.1 / sqrt(3)
    assert decide([0.5, 2.0, 0.1], "interval") == "undecided"          # 0.87 +- 2.41: straddles 0
    assert decide([-3.0, -3.2, -2.9], "interval") == "reversed"
    assert decide([2.0], "interval") == "holds"                        # one seed: its sign
    with pytest.raises(ValueError, match="rule"):
        decide([1.0], "majority")


def test_relations_over_seeds_use_each_seeds_own_difference():
    seeds = [paper_like() for _ in range(3)]
    seeds[1][4]["tracking_mse_deg2"] = 400.0            # seed 1: setting 4 tracks worse than 2 (308.8)
    res = {n: [s[n] for s in seeds] for n in seeds[0]}
    c = by_claim(relations(res, SETTINGS))
    rel = c["setting 4 (higher paper value) tracks better than setting 2"]
    assert rel.verdict == "mixed" and not rel.here and rel.seeds_agree == 2 and rel.n_seeds == 3
    assert rel.effect.values == pytest.approx((308.80 - 4.57, 308.80 - 400.0, 308.80 - 4.57))
    assert c["setting 8 has a higher value than setting 6"].verdict == "holds"
    for n in (2, 4):
        for s in seeds:
            s[n]["human_action_mse"] = 100.0             # effort-weighted now below comfort-weighted in every seed
    c = by_claim(relations({n: [s[n] for s in seeds] for n in seeds[0]}, SETTINGS))
    key = "human action MSE: settings 2 and 4 (effort-weighted) above 6 and 8 (comfort-weighted)"
    assert c[key].verdict == "reversed" and c[key].paper is True
    assert c[key].effect.mean == pytest.approx(100.0 - 460.84)


def test_rankings_over_seeds_mark_unresolved_neighbours():
    seeds = [paper_like() for _ in range(2)]
    seeds[1][3]["value"] = 2000.0                        # seed 1: 3 below 1 (2124.89); the mean keeps 3 first
    rk = rankings({n: [s[n] for s in seeds] for n in seeds[0]}, SETTINGS)["r_m + r_c + 5 r_e"]
    assert rk["here"] == [4, 3, 1, 2] and rk["resolved"] == [True, False, True]
    assert rk["here_text"] == "4 > 3 ~ 1 > 2" and rk["kendall_tau_seeds"] == pytest.approx([1.0, 2 / 3])


def test_vary_builds_every_combination_and_names_bad_keys():
    vs = parse_vary(["human_min_hold_s=0,auto", "gae_lambda=1,0.95"])
    assert [v.label for v in vs] == ["human_min_hold_s=0,gae_lambda=1", "human_min_hold_s=0,gae_lambda=0.95",
                                     "human_min_hold_s=auto,gae_lambda=1", "human_min_hold_s=auto,gae_lambda=0.95"]
    assert vs[2].env == {"human_min_hold_s": None} and vs[3].ppo == {"gae_lambda": 0.95}
    assert parse_vary([]) == [Variant()] and Variant().label == "default"
    oat = parse_vary(["human_min_hold_s=0,auto", "reward_position_unit=deg,rad"], "one-at-a-time")
    assert [v.label for v in oat] == ["default", "human_min_hold_s=0", "reward_position_unit=rad"]
    with pytest.raises(InputError, match="not a field"):
        parse_vary(["warp_speed=1,2"])
    with pytest.raises(InputError, match="reward_position_unit"):
        parse_vary(["reward_position_unit=deg,furlong"])
    with pytest.raises(InputError, match="KEY=V1"):
        parse_vary(["gae_lambda"])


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
    t = reproduce(tmp_path, config=cfg, env_config=EnvConfig(episode_s=3.0), seeds=2, data_root=tmp_path / "no-data",
                  options=ReproduceOptions(episodes=2, baseline_episodes=1, processes=1), log=notes.append)
    assert any("default SubjectModel()" in n for n in notes)
    data = json.loads((tmp_path / "tables.json").read_text())
    assert set(data["settings"]) == {str(n) for n in range(1, 9)} and data["steps_per_setting"] == 120
    assert data["seeds"] == [0, 1] and data["env_config"]["human_min_hold_s"] == pytest.approx(0.388, abs=2e-3)
    for n in range(1, 9):
        for seed in (0, 1):
            assert (tmp_path / "runs" / f"seed{seed}" / f"setting{n}" / "evaluation.json").exists()
        r = data["settings"][str(n)]
        per = [r["per_seed"][s]["value"] for s in ("0", "1")]
        assert r["value"] == pytest.approx(sum(per) / 2) and r["value"] == t.summary[n]["value"].mean
        assert r["per_seed"]["0"]["train_steps"] == 120 and len(r["ci95"]["value"]) == 2
        assert r["human_action_mse"] > 0 and r["tracking_mse_deg2"] > 0
        assert 0.0 <= r["rest_fraction"] <= 1.0 and r["indicator_changes_per_s"] >= 0.0
    assert len(data["relations"]) == 12 and (tmp_path / "tables.md").exists()
    assert {rel["verdict"] for rel in data["relations"]} <= {"holds", "reversed", "mixed"}
    assert sorted(data["figures"].values()) == ["traces-reward1.svg", "traces-reward2.svg"]
    assert (tmp_path / "traces-reward1.svg").read_text().lstrip().startswith("<?xml")
    assert "Why each policy does what it does" in (tmp_path / "tables.md").read_text()


@pytest.mark.slow
def test_study_of_an_open_decision_one_row_per_variant(tmp_path):
    cfg = PPOConfig(total_steps=2 * 30, num_envs=2, num_steps=30, num_minibatches=1, update_epochs=1,
                    hidden_units=8)
    variants = parse_vary(["reward_position_unit=deg,rad"])
    tables = study(tmp_path, variants, config=cfg, env_config=EnvConfig(episode_s=3.0), seeds=1, settings=[2, 4, 6, 8],
                   options=ReproduceOptions(episodes=1, baseline_episodes=1, processes=1, figures=False),
                   data_root=tmp_path / "no-data", log=lambda s: None)
    data = json.loads((tmp_path / "study.json").read_text())
    assert [v["variant"] for v in data["variants"]] == ["reward_position_unit=deg", "reward_position_unit=rad"]
    assert [t.env_config["reward_position_unit"] for t in tables] == ["deg", "rad"]
    for v in data["variants"]:
        assert (tmp_path / v["tables"]).exists() and len(v["relations"]) == 12
        assert all(r["verdict"] in ("holds", "reversed", "mixed") for r in v["relations"])
    # same seed, same episodes: the rad variant's tracking MSE (in deg^2) is measured alike, its value differs
    deg, rad = tables
    assert deg.summary[2]["value"].mean != rad.summary[2]["value"].mean
    assert "| reward_position_unit=rad |" in (tmp_path / "study.md").read_text()
