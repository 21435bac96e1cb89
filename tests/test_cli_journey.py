"""The per-subject journey by hand, every step a ``workbench`` command with ``--workspace ws --subject subject13``.

identify (the subject's pre-experiment recording) -> train (setting 4, a tiny budget) -> export and
evaluate -> robot-sim (the subject's newest model, from the workspace) -> deploy (the newest run,
and a hand-set coach policy for a full 30 s session) -> redesign (under a stricter specification,
so the loop re-identifies, redesigns, retrains and reports). Nothing but the first command
creates the workspace; every artefact lands in it as a version with its inputs in the manifest.

Subject 13 is the synthetic stand-in for the paper's subject 13: biofeedback gain 48 N per
indicator unit, about 2.4 times subject 1's (``identification.synthetic``). The robot runs on
loopback (``tests/robot_helpers.RobotSimProcess``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from identification.synthetic import generate_recording, subject_by_name, write_recording
from robot_helpers import RobotSimProcess, coach_actors_file  # noqa: E402  (tests dir on sys.path)
from submodels.subject import SubjectModel
from workbench.cli import main
from workbench.workspace import SubjectWorkspace
from workbench import exit_codes

SUBJECT = "subject13"
#: A two-update training run: the journey checks the workbench's plumbing, not the policy.
TINY = ["--steps", "2048", "--num-envs", "8", "--num-steps", "128", "--num-minibatches", "1", "--no-progress"]
#: A stricter specification than the default, which the coach's session on subject 13 fails (its
#: RMS effort is about 0.6 of the calibrated 50 N), so the redesign loop runs all its steps.
STRICT_SPEC = '[spec]\nname = "strict"\nmax_human_action_rms_fraction = 0.4\n'


def _out(capsys) -> list[str]:
    return capsys.readouterr().out.strip().splitlines()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_identify_train_deploy_redesign_in_one_subject_workspace(tmp_path, capsys):
    truth = subject_by_name(SUBJECT)
    rec = write_recording(tmp_path / f"{SUBJECT}.csv.gz", generate_recording(truth, np.random.default_rng(13)))
    root = tmp_path / "ws"
    ws_args = ["--workspace", str(root), "--subject", SUBJECT]

    # Step 0: identify creates the subject's workspace
    assert main(["redesign", str(rec), *ws_args]) == exit_codes.BAD_INPUT
    err = capsys.readouterr().err
    assert "no subject workspace here" in err and f"--workspace {root} --subject {SUBJECT}" in err
    assert main(["identify", str(rec), *ws_args, "-q"]) == 0
    model = Path(_out(capsys)[-1])
    ws = SubjectWorkspace(root, SUBJECT, create=False)
    assert model == ws.dir / "models" / "model-v001.json"
    identified = SubjectModel.load(model)
    assert identified.subject == SUBJECT
    assert identified.biofeedback.gain_n == pytest.approx(truth.biofeedback.gain_n, rel=0.05)

    # Step 1: train on the subject's newest model; export and evaluate beside the run, never into it
    assert main(["train", "--setting", "4", *ws_args, *TINY]) == 0
    run = ws.latest("runs", "run-s4", "")
    assert run is not None and run.name == "run-s4-v001" and (run / "actors.json").is_file()
    assert [i["path"] for i in ws.artifact(run).inputs] == ["models/model-v001.json"]
    assert SubjectModel.load(run / "subject.json") == identified
    capsys.readouterr()
    assert main(["export", *ws_args, "--no-onnx"]) == 0
    exported = Path(_out(capsys)[0].split(": ", 1)[1])
    assert exported == ws.dir / "exports" / "actors-v001" / "actors.json"
    assert json.loads(exported.read_text()) == json.loads((run / "actors.json").read_text())
    assert main(["evaluate", *ws_args, "--episodes", "1"]) == 0
    capsys.readouterr()
    evaluation = ws.latest("evaluations", "evaluation", "")
    assert json.loads((evaluation / "evaluation.json").read_text())["episodes"] == 1
    assert ws.verify() == []                                # the committed run was not written to

    # Step 2: the simulated robot plays the identified subject; deploy the newest run, then the coach
    coach = coach_actors_file(tmp_path / "coach.json")
    sessions = []
    for actors in ([], [str(coach)]):
        with RobotSimProcess("--speed", "5", "--sessions", "1", "--seed", "1", *ws_args, via_cli=True,
                             stderr_path=tmp_path / "sim.err") as sim:
            code = main(["deploy", *actors, *ws_args, "--robot", sim.url, "--duration", "30"])
        lines = _out(capsys)
        assert code in (0, 3), lines                              # finished, or a protective stop
        committed = [ln.rsplit(" ", 1)[1] for ln in lines if ln.startswith("deploy: session committed as")]
        sessions.append(Path(committed[0]))
    assert [p.name for p in sessions] == ["session-v001.csv", "session-v002.csv"]
    for p in sessions:
        assert p.with_name(p.stem + ".events.jsonl").is_file() and p.with_name(p.stem + ".summary.json").is_file()
    assert code == 0                                             # the coach completes the 30 s exercise
    assert not any((ws.dir / ".staging").iterdir())

    # Step 3: the session fails the stricter specification -> the whole loop, committed to the workspace
    spec = tmp_path / "strict.toml"
    spec.write_text(STRICT_SPEC)
    code = main(["redesign", str(sessions[1]), *ws_args, "--spec", str(spec), "--steps", "2048",
                 "--episodes", "1"])
    assert code in (0, 1)                                        # 1: the tiny retraining misses the spec
    report = Path(_out(capsys)[-1])
    assert report == ws.dir / "reports" / "redesign-v001" / "report.html" and report.is_file()
    reidentified = SubjectModel.load(ws.latest("models", "model", ".json"))
    assert ws.latest("models", "model", ".json").name == "model-v002.json"
    assert reidentified.biofeedback.gain_n == pytest.approx(truth.biofeedback.gain_n, rel=0.1)
    assert ws.latest("controllers", "controllers", ".json").name == "controllers-v001.json"
    retrained = ws.latest("runs", "run-redesign", "")
    assert retrained.name == "run-redesign-v001"
    assert ws.relative(run) in {i["path"] for i in ws.artifact(retrained).inputs}      # warm start from the run
    checks = json.loads((report.parent / "report.json").read_text())["meta"]["checks"]
    assert checks["before"]["passed"] is False
    assert ws.verify() == []
