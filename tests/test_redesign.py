"""Procedure Step 3: a session of a much stronger subject fails the specification; the redesign meets it.

The previous policy is the demo's (``tests/test_demo.py``): both agents trained on subject 1's
identified model with paper setting 4 (the effort-weighted reward of settings 1-4; the paper
tested subject 13 on settings 2 and 4). The session is that policy run on the synthetic
subject 13 (biofeedback gain 48 N per indicator unit against subject 1's 20 N; the paper's
subject 13, who could not finish setting 2), simulated with :class:`rl.simulator.BatchedRehabSim`
and written with the robot's session-log writer.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from identification.synthetic import subject_by_name
from submodels.subject import SubjectModel
from test_demo import DEMO_ARGS, run_demo_once  # noqa: E402  (tests dir on sys.path)
from workbench.cli import main
from submodels.errors import ConfigError, InputError
from workbench.redesign_loop import RetrainOptions, redesign, simulate_session
from workbench.session_spec import SessionSpec, check_spec, evaluate_session, evaluate_signals
from workbench.workspace import SubjectWorkspace
from workbench import exit_codes

DEMO_STEPS = DEMO_ARGS[DEMO_ARGS.index("--steps") + 1]


def truth_model(name: str) -> SubjectModel:
    s = subject_by_name(name)
    return SubjectModel(subject=name, biofeedback=s.biofeedback, plant=s.plant, noise=s.noise,
                        max_pressure_difference_n=s.max_pressure_difference_n, lever_arm_m=s.lever_arm_m)


def test_default_spec_loads_and_bad_specs_are_named(tmp_path):
    spec = SessionSpec.load()
    assert spec.max_tracking_mse_deg2 == 25.0 and spec.max_safety_trips == 0
    bad = tmp_path / "spec.toml"
    bad.write_text("[spec]\nmax_tracking_mse_deg2 = 10\nmin_completion = 1.5\n")
    with pytest.raises(ConfigError, match=r"spec.toml, column 'spec.min_completion': must be in \(0, 1\]"):
        SessionSpec.load(bad)
    bad.write_text("[spec]\nmax_tracking = 10\n")
    with pytest.raises(ConfigError, match="column 'spec.max_tracking': unknown field"):
        SessionSpec.load(bad)
    bad.write_text("[spec]\nname = \n")
    with pytest.raises(InputError, match=r"spec.toml, line 2: invalid TOML"):
        SessionSpec.load(bad)


def test_check_items_on_hand_computed_signals():
    t = np.arange(0, 30, 0.1)
    ref = 15 * np.sin(2 * np.pi * 0.2 * t)
    ev = evaluate_signals(t, ref, ref - 3.0, np.full(t.size, 20.0), planned_duration_s=30.0,
                          max_pressure_difference_n=50.0)
    assert ev.tracking_mse_deg2 == pytest.approx(9.0) and ev.human_action_rms_fraction == pytest.approx(0.4)
    assert ev.completion == pytest.approx(1.0)
    assert check_spec(ev, SessionSpec()).passed
    short = evaluate_signals(t[:150], ref[:150], ref[:150], np.full(150, 1.0), planned_duration_s=30.0,
                             max_pressure_difference_n=50.0, safety_trips=1)
    chk = check_spec(short, SessionSpec())
    assert [i.name for i in chk.items if not i.passed] == ["human_action_rms_fraction", "completion",
                                                            "safety_trips"]


def test_session_file_with_bad_rows_is_a_clear_error(tmp_path):
    good = ("time_s,ref_angle_deg,pedal_angle_deg,motor_torque_nm,front_pressure_n,back_pressure_n,vr_indicator\n"
            + "".join(f"{i * 0.01:.2f},0,0,0,20,20,0\n" for i in range(5)))
    cases = {
        "text.csv": (good.replace("0.02,0,0,0,20,20,0", "0.02,0,abc,0,20,20,0"),
                     r"text.csv, line 4, column 'pedal_angle_deg': not a number: 'abc'"),
        "short.csv": (good.replace("0.03,0,0,0,20,20,0", "0.03,0,0,0,20"), r"short.csv, line 5: row has 5 cells"),
        "ind.csv": (good.replace("0.01,0,0,0,20,20,0", "0.01,0,0,0,20,20,3"),
                    r"ind.csv, line 3, column 'vr_indicator': indicator must be an integer in -2..2"),
        "nan.csv": (good.replace("0.04,0,0,0,20,20,0", "0.04,nan,0,0,20,20,0"),
                    r"nan.csv, line 6, column 'ref_angle_deg': non-finite value"),
        "time.csv": (good.replace("0.03,", "0.01,"), r"time.csv, line 5, column 'time_s': time not strictly"),
        "cols.csv": (good.replace("vr_indicator", "indicator"), r"cols.csv, line 1, column 'vr_indicator': missing"),
    }
    for name, (text, match) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(InputError, match=match):
            evaluate_session(p)
    p = tmp_path / "text.csv"
    code = main(["redesign", str(p), "--subject", "s1", "--workspace", str(tmp_path / "ws"), "--check-only"])
    assert code == exit_codes.BAD_INPUT
    assert not (tmp_path / "ws").exists()       # nothing written for a bad session


@pytest.mark.slow
def test_strong_subject_session_fails_and_the_redesign_meets_the_spec(tmp_path):
    demo = run_demo_once()
    assert demo["code"] == 0, demo["stderr"]
    root = tmp_path / "demo"                   # a copy: the demo's own workspace stays as test_demo checks it
    shutil.copytree(demo["root"], root)
    ws = SubjectWorkspace(root, "subject01", create=False)
    run = ws.latest("runs", "run-s4")
    strong = truth_model("subject13")
    # Precondition: the previous policy does the exercise on the subject it was trained for, so a
    # failure on subject 13 is the model's fault, not the policy's.
    own = evaluate_session(simulate_session(run / "actors.json", truth_model("subject01"), tmp_path / "s1.csv",
                                            seed=1), max_pressure_difference_n=50.0)
    assert own.completion == pytest.approx(1.0) and own.safety_trips == 0, (
        f"precondition: the demo's setting-4 policy does not complete the exercise on subject 1 "
        f"(ran {own.duration_s:.1f} of 30 s, tracking MSE {own.tracking_mse_deg2:.3g} deg^2): the training "
        f"budget {DEMO_STEPS} gives no usable previous policy, so the redesign cannot be judged")
    # The session ends at the first range-of-motion stop; re-identification needs a few seconds of
    # indicator-following (see identification.reidentify.SESSION_SEGMENTATION), so the test takes the first
    # seeded session that lasts 5 s; every session tried is checked to fail.
    sessions = []
    for seed in range(1, 13):
        p = simulate_session(run / "actors.json", strong, tmp_path / f"s13-{seed}.csv", seed=seed)
        ev = evaluate_session(p, max_pressure_difference_n=50.0)
        sessions.append((seed, p, ev))
        if ev.duration_s >= 5.0:
            break
    spec = SessionSpec.load()
    assert all(not check_spec(ev, spec).passed for _, _, ev in sessions)          # every one fails
    seed, session, ev = sessions[-1]
    assert ev.duration_s >= 5.0, [e.duration_s for _, _, e in sessions]

    res = redesign(session, root=root, subject="subject01", run=run,
                   options=RetrainOptions(steps=48_000, seed=0, eval_episodes=2))
    print("redesign before:", {i.name: round(i.value, 4) for i in res.before.items},
          "after:", None if res.after is None else {i.name: round(i.value, 4) for i in res.after.items})
    assert not res.before.passed
    failed = {i.name for i in res.before.items if not i.passed}
    assert "human_action_rms_fraction" in failed or "completion" in failed, failed
    assert res.after is not None and res.after.passed, res.after.failures
    assert res.after.evaluation.completion == pytest.approx(1.0) and res.after.evaluation.source == "simulation"
    new = SubjectModel.load(res.model)
    assert new.biofeedback.to_dict()["params"]["gain_n"] == pytest.approx(48.0, rel=0.1)   # re-identified
    assert new.max_pressure_difference_n > 50.0 and new.plant == SubjectModel.load(
        ws.dir / ws.artifact(run).inputs[0]["path"]).plant
    # every artifact is a new version beside the old ones, with its inputs recorded
    assert res.model.name == "model-v002.json" and res.bank.name == "controllers-v002.json"
    assert res.run.name == "run-redesign-v001" and res.session.name == "session-v001.csv"
    assert (res.session.parent / "session-v001.events.jsonl").is_file()
    assert {i["path"] for i in ws.artifact(res.run).inputs} >= {ws.relative(run), ws.relative(res.bank),
                                                                 ws.relative(res.model)}
    assert ws.verify() == []
    html = (res.report / "report.html").read_text(encoding="utf-8")
    for sid in ("specification", "reidentification", "bank-before", "bank-after", "training", "comparison"):
        assert f'<section id="{sid}">' in html, sid
    checks = json.loads((res.report / "report.json").read_text())["meta"]["checks"]
    assert checks["before"]["passed"] is False and checks["after"]["passed"] is True
