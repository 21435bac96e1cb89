"""rl.tables: the paper's settings are told by their reward weights and banks, never by their number."""

from __future__ import annotations

import dataclasses

from rl.tables import (PAPER_TABLE3_MSE, Table3Row, as_setting, effort_and_comfort, paper_table3, relation_sentences,
                       relations, table3_row, paper_tested_pairs)
from submodels.controllers import PIDGains
from submodels.settings import load_settings

SETTINGS = load_settings()
NEW = {n: 9 - n for n in SETTINGS}        # renumbered: the comfort-weighted settings become 1-4


def renumbered():
    return {NEW[n]: dataclasses.replace(s, number=NEW[n]) for n, s in SETTINGS.items()}


def results():
    """Made-up results by the bundled numbers: distinct values, so every relation is decided."""
    return {n: {"value": -100.0 * n, "human_action_mse": 50.0 + 7 * n * (-1) ** n, "tracking_mse_deg2": 10.0 / n}
            for n in SETTINGS}


def test_the_bundled_grouping():
    assert effort_and_comfort(SETTINGS) == ([1, 2, 3, 4], [5, 6, 7, 8])
    assert paper_tested_pairs(SETTINGS) == [(2, 4), (6, 8)]
    t3 = paper_table3(SETTINGS)
    assert list(t3) == [2, 4, 6, 8] and t3[4] == Table3Row(468.17, 4.57, 2738.69)
    assert all(t3[n].value == SETTINGS[n].paper_value for n in t3)          # the value column is Table 2's


def test_renumbered_settings_give_the_same_relations_under_their_new_numbers():
    moved = renumbered()
    assert effort_and_comfort(moved) == ([5, 6, 7, 8], [1, 2, 3, 4])
    assert paper_tested_pairs(moved) == [(NEW[2], NEW[4]), (NEW[6], NEW[8])] == [(7, 5), (3, 1)]
    assert paper_table3(moved) == {NEW[n]: paper_table3(SETTINGS)[n] for n in sorted(PAPER_TABLE3_MSE, reverse=True)}
    res = results()
    before = relations(res, SETTINGS)
    after = relations({NEW[n]: r for n, r in res.items()}, moved)
    assert [(r.paper, r.here) for r in after] == [(r.paper, r.here) for r in before]
    assert after[0].claim == "human action MSE: settings 7 and 5 (effort-weighted) above 3 and 1 (comfort-weighted)"
    assert after[1].claim == "human action MSE: mean over settings 5-8 above mean over 1-4"
    assert "(paper: only 1, 3, 5, 7 reported)" in after[1].detail


def test_labels_and_designed_banks():
    """Keys may be labels; a setting with other gains is not the paper's, whatever its number."""
    labelled = {f"paper-{n}": s for n, s in SETTINGS.items()}
    bank = dataclasses.replace(SETTINGS[2], machine_pid=(PIDGains(20, 2, 20), PIDGains(10, 1, 10)), paper_value=None)
    labelled["bank"] = bank
    assert table3_row(bank) is None and table3_row(labelled["paper-2"]) == paper_table3(SETTINGS)[2]
    assert effort_and_comfort(labelled) == (["paper-1", "paper-2", "paper-3", "paper-4"],
                                           ["paper-5", "paper-6", "paper-7", "paper-8"])
    stats = {k: {"value": -1.0, "human_action_mse_n2": 10.0, "tracking_mse_deg2": 1.0} for k in labelled}
    stats["bank"]["human_action_mse_n2"] = 1e6                              # would flip the relation if it counted
    text = " ".join(relation_sentences(stats, labelled))
    assert "(settings paper-1, paper-2, paper-3, paper-4)" in text and "10 vs 10 N^2 — does not hold" in text
    assert "setting paper-4 over paper-2" in text and "setting paper-8 over paper-6" in text


def test_relation_sentences_need_a_setting_per_key():
    stats = {2: {"value": -1.0, "human_action_mse_n2": 5.0, "tracking_mse_deg2": 1.0},
             6: {"value": -2.0, "human_action_mse_n2": 4.0, "tracking_mse_deg2": 2.0}}
    assert "5 vs 4 N^2 — holds" in relation_sentences(stats, SETTINGS)[0]
    assert relation_sentences(stats, {2: SETTINGS[2], 6: None})[0].startswith("The paper's relations need")


def test_as_setting_reads_setting_dicts_and_refuses_others():
    assert as_setting(SETTINGS[3].to_dict()) == SETTINGS[3]
    d = SETTINGS[3].to_dict()
    del d["number"]
    assert table3_row(as_setting(d)) is None and table3_row(as_setting(SETTINGS[4].to_dict())).tracking_mse_deg2 == 4.57
    assert as_setting({}) is None and as_setting({"reward": "x"}) is None and as_setting(None) is None
