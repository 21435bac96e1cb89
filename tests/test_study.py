"""``workbench study`` (issue 15): folds that never test a subject on a bank containing it, the statistics over
subjects on hand-made tables, and a two-subject study end to end with tiny budgets."""

from __future__ import annotations

import csv
import dataclasses
import math
import os

import pytest

from identification.design import design_bank
from identification.synthetic import SUBJECTS
from rl.runs import TrainingRun
from submodels.errors import InputError
from submodels.io import read_json
from submodels.settings import load_controller_bank, load_setting
from submodels.subject import SubjectModel
from workbench import pipeline, study, study_report
from workbench.session_spec import SessionSpec, check_spec, evaluate_session
from workbench.study import MULTIPLE, SINGLE
from workbench import exit_codes

NAMES = [s.subject for s in SUBJECTS]


def truth_models() -> dict[str, SubjectModel]:
    """The 13 bundled subjects' generating models (test use only: the study itself identifies them)."""
    return {s.subject: SubjectModel(subject=s.subject, biofeedback=s.biofeedback, plant=s.plant, noise=s.noise,
                                 max_pressure_difference_n=s.max_pressure_difference_n, lever_arm_m=s.lever_arm_m)
            for s in SUBJECTS}


# ---------------------------------------------------------------------------------------------
# Folds and banks
# ---------------------------------------------------------------------------------------------
def test_folds_are_leave_one_out_by_default_and_round_robin_otherwise():
    assert len(NAMES) == 13
    assert study.make_folds(NAMES) == [(n,) for n in sorted(NAMES)]
    three = study.make_folds(list(reversed(NAMES)), 3)
    names = sorted(NAMES)
    assert three == [tuple(names[0::3]), tuple(names[1::3]), tuple(names[2::3])]
    assert three[0] == ("subject01", "subject04", "subject07", "subject10", "subject13")
    assert sorted(n for f in three for n in f) == names            # every subject in exactly one fold
    for bad in (1, 14):
        with pytest.raises(InputError, match="--folds"):
            study.make_folds(NAMES, bad)
    with pytest.raises(InputError, match="repeated subject"):
        study.make_folds(["a", "a", "b"])


@pytest.mark.parametrize("folds", [None, 3, 5, 2])
def test_no_fold_is_tested_on_a_bank_that_contains_it(folds):
    models = truth_models()
    for tested in study.make_folds(NAMES, folds):
        bank = study.fold_bank(models, tested, clusters=3)
        members = {m for cluster in bank.members for m in cluster}
        assert members.isdisjoint(tested)
        assert members | set(tested) == set(NAMES)                  # the bank is every other subject
        assert set(bank.representatives) <= members
        tested_models = [models[t].to_dict() for t in tested]
        for rep, model in zip(bank.representatives, bank.models):
            assert model is models[rep] and model.to_dict() not in tested_models
        assert len(bank.models) == min(3, len(NAMES) - len(tested))
        assert sum(bank.weights) == pytest.approx(1.0)


def test_plan_checks_its_arguments():
    recs = {n: (f"{n}.csv",) for n in NAMES}
    plan = study.plan_study("out", recs, budget=study.StudyBudget.quick())
    assert plan.reference == "subject01" and len(plan.folds) == 3 and plan.settings == (2, 4, 6, 8)
    assert plan.fold_of("subject13") == 0 and plan.fold_of("subject02") == 1
    assert len(study.plan_study("out", recs, budget=study.StudyBudget.full()).folds) == 13
    with pytest.raises(InputError, match="reference subject 'nobody'"):
        study.plan_study("out", recs, budget=study.StudyBudget.quick(), reference="nobody")
    with pytest.raises(InputError, match=r"unknown setting\(s\) \[9\]"):
        study.plan_study("out", recs, budget=study.StudyBudget.quick(), settings=(2, 9))
    assert plan.bank_training == {"member_weights": "uniform", "perturb": 2} == dict(study.BANK_TRAINING)
    with pytest.raises(InputError, match="unknown member weighting 'rank'") as err:
        dataclasses.replace(plan, bank_training={"member_weights": "rank"})
    assert err.value.column == "--member-weights"
    with pytest.raises(InputError, match=r"unknown bank training option\(s\) \['temperature'\]"):
        dataclasses.replace(plan, bank_training={"temperature": 2})
    with pytest.raises(InputError, match="whole number >= 0") as err:
        dataclasses.replace(plan, bank_training={"perturb": -1})
    assert err.value.column == "--perturb"


def test_bundled_subjects_are_grouped_by_their_sidecars():
    found = study.discover_subjects(pipeline.bundled_data_dir())
    assert sorted(found) == sorted(NAMES)
    assert [os.path.basename(p) for p in found["subject08"]] == ["subject08.csv.gz", "subject08_session2.csv.gz"]


# ---------------------------------------------------------------------------------------------
# Statistics over subjects (hand-made tables)
# ---------------------------------------------------------------------------------------------
def _row(subject, setting, seed, ha, tr=10.0, policy=SINGLE, passed=True, gain=20.0, episodes=None):
    return {"subject": subject, "setting": setting, "seed": seed, "policy": policy, "human_action_mse_n2": ha,
            "tracking_mse_deg2": tr, "spec_passed": passed, "failing_checks": [] if passed else ["completion = 0.5"],
            "gain_n": gain, "session_tracking_mse_deg2": tr, "session_human_action_rms_fraction": 0.3,
            "episode_values": episodes or {"human_action_mse_n2": [ha, ha], "tracking_mse_deg2": [tr, tr]}}


def test_coefficient_of_variation_by_hand():
    # mean 5; squared deviations 9+1+1+1+0+0+4+16 = 32; sample variance 32/7; CV = sqrt(32/7)/5
    assert study.coefficient_of_variation([2, 4, 4, 4, 5, 5, 7, 9]) == pytest.approx(math.sqrt(32 / 7) / 5, rel=1e-12)
    assert study.coefficient_of_variation([3.0]) is None
    assert study.coefficient_of_variation([1.0, -1.0]) is None       # zero mean: no CV


def test_across_subjects_and_the_spread_observation_on_a_hand_made_table():
    effort = {0: [10, 20, 30], 1: [20, 40, 60]}                       # CV 10/20 = 0.5 in both seeds
    comfort = {0: [19, 20, 21], 1: [38, 40, 42]}                      # CV 1/20 = 0.05
    rows = [_row(s, 2, seed, v) for seed, vals in effort.items() for s, v in zip("ABC", vals)]
    rows += [_row(s, 6, seed, v) for seed, vals in comfort.items() for s, v in zip("ABC", vals)]
    stats = study.across_subjects(rows, "human_action_mse_n2")
    assert stats[(SINGLE, 2)]["mean"].values == (20.0, 40.0)
    assert stats[(SINGLE, 2)]["cv"].values == pytest.approx((0.5, 0.5), rel=1e-12)
    assert stats[(SINGLE, 6)]["cv"].values == pytest.approx((0.05, 0.05), rel=1e-12)
    assert stats[(SINGLE, 6)]["subjects"] == [3, 3]
    obs = study.spread_observation(rows, "human_action_mse_n2", ([2], [6]))
    assert obs.verdict == "holds" and obs.values["difference"] == pytest.approx([0.45, 0.45], rel=1e-12)
    assert study.spread_observation(rows, "human_action_mse_n2", ([6], [2])).verdict == "reversed"
    mixed = [r if not (r["setting"] == 6 and r["seed"] == 1) else {**r, "human_action_mse_n2": [1, 40, 90][
        "ABC".index(r["subject"])]} for r in rows]                    # seed 1 of setting 6 now spreads more
    assert study.spread_observation(mixed, "human_action_mse_n2", ([2], [6])).verdict == "mixed"
    one = [r for r in rows if r["subject"] == "A"]
    assert study.spread_observation(one, "human_action_mse_n2", ([2], [6])).verdict == "not tested"


def test_subject_effect_is_the_one_way_anova_by_hand():
    # groups [1, 2, 3] and [4, 5, 6]: SSB = 3 (2 - 3.5)^2 + 3 (5 - 3.5)^2 = 13.5 on 1 df, SSW = 2 + 2 = 4 on 4 df
    differ = [_row("A", 2, 0, 2.0, episodes={"human_action_mse_n2": [1, 2, 3]}),
              _row("B", 2, 0, 5.0, episodes={"human_action_mse_n2": [4, 5, 6]})]
    same = [_row("A", 6, 0, 2.0, episodes={"human_action_mse_n2": [1, 2, 3]}),
            _row("B", 6, 0, 2.0, episodes={"human_action_mse_n2": [3, 2, 1]})]
    tests = study.subject_effect(differ + same, "human_action_mse_n2", [2, 6])
    f, p = tests[2][0]
    assert f == pytest.approx(13.5, rel=1e-12) and p < 0.05
    assert tests[6][0][0] == pytest.approx(0.0, abs=1e-12) and tests[6][0][1] == pytest.approx(1.0)
    assert study.variation_observation(differ + same, "human_action_mse_n2", ([2], [6])).verdict == "holds"
    assert study.variation_observation(differ + same, "human_action_mse_n2", ([6], [2])).verdict == "reversed"


def test_strongest_subject_redesign_candidates_and_policy_comparison():
    rows = [_row("A", 2, 0, 5, tr=30.0, gain=20.0), _row("C", 2, 0, 5, tr=12.0, gain=48.0, passed=False),
            _row("B", 2, 0, 5, tr=8.0, gain=25.0, passed=False),
            _row("A", 2, 0, 5, tr=11.0, policy=MULTIPLE, gain=20.0), _row("C", 2, 0, 5, tr=12.0, policy=MULTIPLE,
                                                                          gain=48.0, passed=False)]
    obs = study.strongest_subject_observation(rows, 2, reference="A")
    assert obs.verdict == "holds" and obs.values["subject"] == "C" and "FAILS completion = 0.5" in obs.evidence
    passing = [{**r, "spec_passed": True, "failing_checks": []} for r in rows]
    assert study.strongest_subject_observation(passing, 2, reference="A").verdict == "reversed"
    chosen, skipped = study.redesign_candidates(rows, 1)
    assert [r["subject"] for r in chosen] == ["C"] and [r["subject"] for r in skipped] == ["B"]
    assert [r["subject"] for r in study.redesign_candidates(rows, None)[0]] == ["C", "B"]
    later = _row("B", 2, 1, 5, gain=25.0, passed=False)          # every seed's failures, strongest subject first
    assert [(r["subject"], r["seed"]) for r in study.redesign_candidates(rows + [later], None)[0]] == [
        ("C", 0), ("B", 0), ("B", 1)]
    comp = study.compare_policies(rows)
    assert comp["failures"][SINGLE] == [2] and comp["failures"][MULTIPLE] == [1]
    assert comp["failures"]["verdict"] == "holds"
    worst = comp["worst_tracking"][2]
    assert worst[SINGLE] == [30.0] and worst[MULTIPLE] == [12.0] and worst["verdict"] == "holds"
    worse = study.compare_policies(rows + [_row("B", 2, 0, 5, tr=50.0, policy=MULTIPLE, passed=False),
                                           _row("D", 2, 0, 5, policy=MULTIPLE, passed=False)])
    assert worse["failures"]["verdict"] == "reversed" and worse["worst_tracking"][2]["verdict"] == "reversed"


# ---------------------------------------------------------------------------------------------
# Two subjects end to end
# ---------------------------------------------------------------------------------------------
TINY_PPO = {"num_envs": 4, "num_steps": 50, "num_minibatches": 2, "update_epochs": 1, "hidden_units": 8}


def test_two_subject_study_end_to_end_and_resumed(tmp_path):
    recs = {s: tuple(str(p) for p in pipeline.bundled_recordings(s)) for s in ("subject01", "subject13")}
    budget = study.StudyBudget(steps=400, seeds=1, folds=None, episodes=2, redesign_steps=200, max_redesigns=1)
    plan = study.plan_study(tmp_path / "out", recs, budget=budget, settings=(2, 6), env={"episode_s": 5.0},
                            ppo=TINY_PPO, workers=1, strategies=("single", "bank"))
    plan = dataclasses.replace(plan, bank_training={"member_weights": "uniform", "perturb": 0})
    seen = []

    class Count(study.StudyProgress):
        def planned(self, n, stage):
            seen.append((stage, n))

        def finished(self, label):
            seen.append(label)
    record = study.run_study(plan, progress=Count())
    paths = study_report.write_study_report(plan.out, record)
    out = plan.out
    rows = record["rows"]
    assert len(rows) == 2 * 2 * 2                                    # subjects x settings x policies
    assert [s for s in seen if isinstance(s, tuple)][:3] == [("identify", 2), ("train", 6), ("test", 8)]
    assert sum(isinstance(s, str) for s in seen) == sum(n for s in seen if isinstance(s, tuple) for n in [s[1]])
    spec = SessionSpec.load()
    for r in rows:
        model = SubjectModel.load(out / "models" / f"{r['subject']}.json")
        again = check_spec(evaluate_session(r["session"], spec, max_pressure_difference_n=model
                                            .max_pressure_difference_n), spec)
        assert again.passed == r["spec_passed"] and again.failures == r["failing_checks"]
        assert again.evaluation.tracking_mse_deg2 == pytest.approx(r["session_tracking_mse_deg2"], rel=1e-12)
        assert again.evaluation.planned_duration_s == pytest.approx(5.0)
        run = TrainingRun.load(r["run_dir"])
        assert run.env_config["episode_s"] == 5.0
        if r["policy"] == SINGLE:
            assert run.subject["subject"] == "subject01" and not run.env_config["observed_models"]
        else:
            bank = read_json(out / "modelbanks" / f"fold{r['fold']}.json")
            assert all(r["subject"] not in e["members"] for e in bank["entries"])
            assert {m["subject"] for m in run.population["models"]} == {"subject01", "subject13"} - {r["subject"]}
            assert len(run.env_config["observed_models"]) == len(bank["entries"])
            assert run.population["member_weights"] == "uniform"
    best = study.best_strategy(rows)
    failing = [r for r in rows if r["policy"] == best and not r["spec_passed"]]
    failing.sort(key=lambda r: (-r["gain_n"], r["setting"], r["subject"], r["seed"]))
    red = record["redesigns"]
    assert [(d["subject"], d["setting"], d["seed"]) for d in red] == [(r["subject"], r["setting"], r["seed"])
                                                                      for r in failing]
    if red:
        first = red[0]
        assert first["outcome"] in ("passes after redesign", "still fails", "not redesigned")
        assert first["outcome"] != "not redesigned" or "session" in first["reason"]
        assert all(d["reason"] == "over the limit of 1 redesigns" for d in red[1:])
    for key in ("md", "html", "csv", "json"):
        assert paths[key].is_file()
    assert b"<svg" in (out / "images" / "study-outcomes.svg").read_bytes()[:2000]
    assert "data:image/svg+xml;base64," in paths["html"].read_text()
    with open(paths["csv"], newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 8 and {t["policy"] for t in table} == {SINGLE, MULTIPLE}
    assert "The bank policy's episodes: an equal share per member." in paths["md"].read_text()
    saved = read_json(paths["json"])
    assert [o["id"] for o in saved["observations"]] == ["a", "a", "b", "b", "c"]
    assert saved["observations"][-1]["values"]["subject"] == "subject13"   # the largest identified gain
    # resumed: nothing is trained, tested or redesigned again
    stamps = {r["run_dir"]: os.path.getmtime(os.path.join(r["run_dir"], "checkpoint.pt")) for r in rows}
    again = study.run_study(plan)
    assert again["rows"] == rows and again["redesigns"] == red
    assert {d: os.path.getmtime(os.path.join(d, "checkpoint.pt")) for d in stamps} == stamps


def test_the_command_refuses_bad_options_before_any_work(tmp_path, capsys):
    from workbench.cli import main

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["study", "--out", str(tmp_path / "o"), "--data", str(empty)]) == exit_codes.BAD_INPUT
    assert "a study needs recordings of at least two subjects" in capsys.readouterr().err
    assert main(["study", "--out", str(tmp_path / "o"), "--folds", "1"]) == exit_codes.BAD_INPUT
    assert "column '--folds': needs 2 to 13 folds for 13 subjects, got 1" in capsys.readouterr().err
    assert main(["study", "--out", str(tmp_path / "o"), "--settings", "2,9"]) == exit_codes.BAD_INPUT
    assert "unknown setting(s) [9]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_own_and_fine_tuned_strategies_train_for_each_held_out_subject(tmp_path):
    recs = {s: tuple(str(p) for p in pipeline.bundled_recordings(s)) for s in ("subject01", "subject13")}
    budget = study.StudyBudget(steps=400, seeds=1, folds=None, episodes=2, redesign_steps=200, max_redesigns=0,
                               own_steps=600, finetune_steps=400, curve=(200,))
    plan = study.plan_study(tmp_path / "out", recs, budget=budget, settings=(4,), env={"episode_s": 5.0},
                            ppo=TINY_PPO, workers=1, strategies=("own", "finetune"))
    record = study.run_study(plan)
    rows = record["rows"]
    assert [(r["subject"], r["policy"]) for r in rows] == [
        ("subject01", study.OWN), ("subject01", study.FINETUNE), ("subject13", study.OWN), ("subject13", study.FINETUNE)]
    assert record["per_subject_steps"] == {study.OWN: 600, study.FINETUNE: 400}
    assert sorted((r["subject"], r["policy"], r["per_subject_steps"]) for r in record["curve_rows"]) == [
        ("subject01", study.FINETUNE, 200), ("subject01", study.OWN, 200),
        ("subject13", study.FINETUNE, 200), ("subject13", study.OWN, 200)]
    for r in rows + record["curve_rows"]:
        run = TrainingRun.load(r["run_dir"])
        assert run.subject["subject"] == r["subject"]                     # trained on the held-out subject's model
        if r["policy"] == study.OWN:
            assert run.global_step == r["per_subject_steps"] and not run.env_config["observed_models"]
            # Step 0 for this subject: the human PD bank designed on its model; the setting's machine bank and reward
            designed = load_controller_bank(record["controllers"][r["subject"]])
            expected = design_bank(SubjectModel.load(plan.out / "models" / f"{r['subject']}.json"),
                                   include_presets=False).setting()
            trained, paper = run.setting_obj(), load_setting(4)
            assert trained.human_pd == designed.human_pd == expected.human_pd != paper.human_pd
            assert (trained.machine_pid, trained.reward) == (paper.machine_pid, paper.reward)
        else:
            assert run.setting_obj().human_pd == load_setting(4).human_pd   # the paper's banks of the setting
            bank_run = TrainingRun.load(plan.out / "runs" / f"fold{r['fold']}" / "seed0" / "s4")
            bank = read_json(out_bank := plan.out / "modelbanks" / f"fold{r['fold']}.json")
            assert all(r["subject"] not in e["members"] for e in bank["entries"]), out_bank
            # warm-started from the bank policy (through the curve's earlier point): its decisions on top
            assert run.global_step == bank_run.global_step + r["per_subject_steps"]
            assert run.env_config["observed_models"] == bank_run.env_config["observed_models"]
            assert len(run.env_config["observed_models"]) == len(bank["entries"])
    comp = study.compare_policies(rows)
    assert comp["policies"] == [study.OWN, study.FINETUNE] and comp["failures"]["verdict"] == "not tested"
    for p in comp["policies"]:
        mine = [r for r in rows if r["policy"] == p]
        assert comp["pass_rate"][p]["per_seed"] == [sum(r["spec_passed"] for r in mine) / len(mine)]
    curves = study.learning_curves(rows + record["curve_rows"])
    assert {p: [pt["decisions_per_subject"] for pt in pts] for p, pts in curves.items()} == {
        study.OWN: [200, 600], study.FINETUNE: [200, 400]}
    for p, pts in curves.items():
        for pt in pts:
            cells = [r for r in rows + record["curve_rows"] if r["policy"] == p
                     and r["per_subject_steps"] == pt["decisions_per_subject"]]
            assert pt["pass_rate"] == [sum(r["spec_passed"] for r in cells) / len(cells)]
            assert pt["worst_tracking_mse_deg2"] == [max(r["tracking_mse_deg2"] for r in cells)]
    paths = study_report.write_study_report(plan.out, record)
    assert b"<svg" in (plan.out / "images" / "study-learning-curves.svg").read_bytes()[:2000]
    text = paths["md"].read_text()
    assert "A policy for a new subject: the strategies" in text and study.FINETUNE in text
    assert "own-model: trained on the held-out subject's identified model with the human PD bank designed" in text
    assert "identified model on the setting's banks" in study_report.strategies_table(
        {k: v for k, v in record.items() if k != "controllers"}, study.compare_policies(rows)).note
    assert [o["verdict"] for o in read_json(paths["json"])["observations"]] == ["not tested"] * 3


def test_the_best_strategy_has_the_fewest_failures():
    rows = [_row("A", 2, 0, 5, policy=SINGLE, passed=False), _row("B", 2, 0, 5, policy=SINGLE, passed=False),
            _row("A", 2, 0, 5, policy=MULTIPLE, passed=False), _row("B", 2, 0, 5, policy=MULTIPLE),
            _row("A", 2, 0, 5, policy=study.OWN), _row("B", 2, 0, 5, policy=study.OWN)]
    assert study.best_strategy(rows) == study.OWN
    assert study.best_strategy(rows[:4]) == MULTIPLE
    assert study.best_strategy(rows[:2] + [{**r, "spec_passed": False} for r in rows[2:4]]) == SINGLE   # a tie
    with pytest.raises(InputError, match="unknown strategy"):
        study.plan_study("o", {"a": ("x",), "b": ("y",)}, budget=study.StudyBudget.quick(), strategies=("best",))


def test_a_curve_stops_improving_within_one_cell_of_its_best():
    def pt(d, rate, cells=4):
        return {"decisions_per_subject": d, "pass_rate_estimate": {"mean": rate}, "cells_per_seed": cells}
    assert study.chosen_budget([pt(100, 0.25), pt(200, 0.75), pt(400, 1.0), pt(800, 1.0)]) == 200   # 0.75 >= 1 - 1/4
    assert study.chosen_budget([pt(100, 0.25), pt(200, 0.5), pt(400, 1.0)]) == 400
    assert study.chosen_budget([pt(100, 1.0), pt(200, 0.5)]) == 100
    assert study.chosen_budget([]) is None
    assert study.curve_points(study.StudyBudget(steps=400, seeds=1, folds=None, episodes=1, redesign_steps=1,
                                                max_redesigns=0, own_steps=600, curve=(900, 200, 0, 600)),
                              study.OWN) == [200, 600]


STUDY_ROW_NUMBERS = ("subject", "setting", "policy", "seed", "fold", "human_action_mse_n2", "tracking_mse_deg2",
                     "completion", "rest_fraction", "session_tracking_mse_deg2", "session_human_action_mse_n2",
                     "spec_passed", "failing_checks", "episode_values", "per_subject_steps")


@pytest.mark.slow
def test_a_study_on_a_two_node_ray_cluster_equals_the_local_one(tmp_path):
    """The same plan on the local backend and on Ray's own two-node test cluster: equal rows."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    recs = {s: tuple(str(p) for p in pipeline.bundled_recordings(s)) for s in ("subject01", "subject13")}
    budget = study.StudyBudget(steps=200, seeds=1, folds=None, episodes=1, redesign_steps=200, max_redesigns=0)

    def plan(out, backend):
        return study.plan_study(out, recs, budget=budget, settings=(4,), env={"episode_s": 3.0}, ppo=TINY_PPO,
                                workers=2, backend=backend, strategies=("bank",))
    local = study.run_study(plan(tmp_path / "local", "local"))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        remote = study.run_study(plan(tmp_path / "ray", "ray"))
    finally:
        ray.shutdown()
        cluster.shutdown()
    keep = [[{k: r[k] for k in STUDY_ROW_NUMBERS} for r in rec["rows"]] for rec in (local, remote)]
    assert keep[0] == keep[1] and len(keep[0]) == 2                  # each fold's bank policy on its subject
    assert [len(r["subjects"]) for r in (local, remote)] == [2, 2]
