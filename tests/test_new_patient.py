"""A new patient after Step 0 (``workbench new-patient``): a bundled subject left out of the bank,
identified, the stored bank policy fine-tuned on its model, checked in simulation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rl.numpy_policy import ActorsFile
from rl.ppo_config import PPOConfig
from rl.runs import ACTORS, TrainingRun
from submodels.biofeedback import FOPDT
from submodels.subject import SubjectModel
from workbench import exit_codes
from workbench.cli import main
from workbench.new_patient import NewPatientOptions, new_patient
from workbench.pipeline import bundled_recordings
from workbench.session_spec import SessionSpec, check_spec, evaluate_session

#: The bank of other subjects the stored policy was trained over (subject01 is not in it).
BANK = ([SubjectModel(subject="weak", biofeedback=FOPDT(gain_n=10.0, time_constant_s=0.09, delay_s=0.19)),
         SubjectModel(subject="strong", biofeedback=FOPDT(gain_n=40.0, time_constant_s=0.12, delay_s=0.25))], [3, 1])
TINY = PPOConfig(total_steps=2 * 4 * 30, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1, hidden_units=8)
FINETUNE_STEPS = 3 * 4 * 30


@pytest.fixture(scope="module")
def bank_policy(tmp_path_factory):
    from rl import TrainOptions, train

    out = tmp_path_factory.mktemp("bank") / "run"
    train(4, out, model_bank=BANK, config=TINY, options=TrainOptions(progress=False, log=lambda _s: None))
    return out


def _agents(run_dir):
    return json.loads((run_dir / ACTORS).read_text())["agents"]


def test_a_left_out_subject_gets_a_fine_tuned_checked_policy(tmp_path, bank_policy):
    recs = bundled_recordings("subject01")
    res = new_patient(recs, root=tmp_path / "ws", subject="subject01", policy=bank_policy,
                      options=NewPatientOptions(steps=FINETUNE_STEPS, max_redesigns=0))
    stored, tuned = TrainingRun.load(bank_policy), TrainingRun.load(res.run)
    # the fine-tuning carried on from the stored policy: its counters, its observation of the bank's posterior
    assert tuned.global_step - stored.global_step == FINETUNE_STEPS
    assert tuned.env_config["observed_models"] == stored.env_config["observed_models"]
    assert len(tuned.env_config["observed_models"]) == 2
    assert tuned.subject["subject"] == "subject01" and tuned.status == "complete"
    before, after = _agents(bank_policy), _agents(res.run)
    assert before.keys() == after.keys() == {"human", "machine"}
    assert before["human"] != after["human"] and before["machine"] != after["machine"]
    actors = ActorsFile.load(res.actors)
    assert set(actors.actors) == {"human", "machine"}
    # the verdict is the specification's on the recorded check session, recomputed here
    summary = json.loads(res.summary.read_text())
    ws_dir = res.summary.parents[1]
    sessions = sorted((ws_dir / "sessions").glob("simulated-v*.csv"))
    assert len(sessions) == 1
    spec = SessionSpec.load()
    model = SubjectModel.load(res.model)
    again = check_spec(evaluate_session(sessions[0], spec, max_pressure_difference_n=model.max_pressure_difference_n),
                       spec)
    assert again.passed == res.passed == summary["passed"]
    assert [s["stage"] for s in summary["stages"]] == ["import", "identify", "fine-tune", "check"]
    assert np.isclose(summary["seconds"], sum(s["seconds"] for s in summary["stages"]))
    assert summary["actors"] == str((res.run / "actors.json").relative_to(ws_dir))


def test_the_command_exits_by_the_verdict_and_prints_the_actors(tmp_path, bank_policy, capsys):
    recs = [str(p) for p in bundled_recordings("subject01")]
    code = main(["new-patient", *recs, "--policy", str(bank_policy), "--workspace", str(tmp_path / "ws"),
                 "--subject", "subject01", "--steps", str(FINETUNE_STEPS), "--redesigns", "0", "-q"])
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    summary = json.loads(next((tmp_path / "ws").rglob("new-patient-v*.json")).read_text())
    assert code == (exit_codes.OK if summary["passed"] else exit_codes.CHECK_FAILED)
    assert printed.endswith("actors.json") and (tmp_path / "ws").resolve() in Path(printed).resolve().parents


def test_an_incomplete_stored_policy_is_refused_naming_it(tmp_path, bank_policy):
    from submodels.errors import InputError

    run = TrainingRun.load(bank_policy)
    broken = tmp_path / "partial"
    broken.mkdir()
    data = json.loads((bank_policy / "run.json").read_text())
    data["status"] = "running"
    (broken / "run.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="not complete") as err:
        new_patient(bundled_recordings("subject01"), root=tmp_path / "ws", subject="subject01", policy=broken)
    assert str(broken) in str(err.value)
    assert run.status == "complete"
