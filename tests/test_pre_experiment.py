"""``workbench pre-experiment`` on ``workbench robot-sim``: Procedure Step 0 recorded on the robot, then identified.

The simulated robot plays a known subject (bundled subjects 1 and 13, and one whose every
parameter lies outside the bundled range); the recording the command writes into the workspace
is fitted by ``identify`` and must recover the subject's biofeedback gain, delay and time
constant and the pedal's inertia, damping and stiffness within the identification tests'
tolerances (``tests/test_identification.py``). The robot runs 20 times faster than real time in a
child process (``tests/robot_helpers.RobotSimProcess``).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from identification.subject_fit import identify
from identification.recording import load_recording
from identification.synthetic import SUBJECTS, subject_by_name
from robot_helpers import RobotSimProcess, command_main  # tests dir on sys.path
from submodels.biofeedback import FOPDT
from submodels.plant import PedalParams
from submodels.subject import SubjectModel
from test_identification import check_recovery
from workbench import exit_codes
from workbench.commands import pre_experiment
from workbench.robot.preexperiment_plan import analyse_calibration, moving_mean, quick_plant_estimate
from workbench.workspace import SubjectWorkspace

#: A subject outside the bundled range in every parameter: stronger, slower and later than any
#: bundled subject, on a heavier, more damped and stiffer ankle.
OUTSIDE = SubjectModel(subject="outside", biofeedback=FOPDT(75.0, 0.40, 0.42),
                       plant=PedalParams(inertia_kg_m2=0.09, damping_nm_s_per_rad=4.0, stiffness_nm_per_rad=40.0))


def _simulated(name: str) -> SubjectModel:
    if name == "outside":
        return OUTSIDE
    s = subject_by_name(name)
    return SubjectModel(subject=name, biofeedback=s.biofeedback, plant=s.plant, noise=s.noise)


def test_the_outside_subject_is_outside_the_bundled_range():
    fopdt = [s for s in SUBJECTS if s.biofeedback.structure == "fopdt"]
    for attr in ("gain_n", "time_constant_s", "delay_s"):
        assert getattr(OUTSIDE.biofeedback, attr) > max(getattr(s.biofeedback, attr) for s in fopdt), attr
    for attr in ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"):
        assert getattr(OUTSIDE.plant, attr) > max(getattr(s.plant, attr) for s in SUBJECTS), attr


def _pre_experiment(tmp_path: Path, name: str, *extra_sim: str, seed: int = 2) -> tuple[int, list[str], Path]:
    model = _simulated(name).save(tmp_path / f"{name}.truth.json")
    root = tmp_path / "ws"
    with RobotSimProcess("--model", str(model), "--speed", "20", "--sessions", "1", "--seed", "5", *extra_sim,
                         stderr_path=tmp_path / "sim.err") as sim:
        code = command_main(pre_experiment, "pre-experiment", ["--robot", sim.url, "--workspace", str(root),
                                                                "--subject", name, "--seed", str(seed)])
    return code, root


@pytest.mark.parametrize("name", ["subject01", "subject13", "outside"])
def test_pre_experiment_then_identify_recovers_the_simulated_subject(tmp_path, capsys, name):
    code, root = _pre_experiment(tmp_path, name)
    out = capsys.readouterr().out
    assert code == 0, out
    ws = SubjectWorkspace(root, name, create=False)
    rec = ws.latest("recordings", "rec", ".csv")
    assert rec is not None and rec.name == "rec-v001.csv"
    assert f"next: workbench identify {rec} --workspace {root} --subject {name}" in out
    assert not any((ws.dir / ".staging").iterdir())
    recording = load_recording(rec)
    side = recording.metadata
    assert side["subject"] == name and side["start_time_utc"].endswith("Z")
    assert set(side["segments"]) == {"biofeedback", "plant"}
    extra = side["extra"]["pre_experiment"]
    assert extra["complete"][-2:] == ["plant", "tail"] and extra["interrupted"] is None
    assert extra["plant_excitation"]["mode"] == "torque"                 # robot-sim offers the torque mode
    # the schedule holds every level at least the person's reaction plus rise time
    cal = extra["calibration"]
    lo = extra["schedule"]["hold_range_s"][0]
    assert lo >= max(0.8, cal["reaction_time_s"] + cal["rise_time_s"]) - 1e-9
    (b0, b1), = side["segments"]["biofeedback"]
    v = recording.indicator[(recording.time_s >= b0) & (recording.time_s <= b1)]
    runs = np.diff(np.nonzero(np.diff(v))[0])
    assert runs.min() * recording.dt_s >= lo - 0.02                     # one sample of the robot's latency
    # robot-sim's subject answers the +-2 prompt with its biofeedback response: dp_max about 2 x gain
    truth = _simulated(name)
    assert side["calibration"]["max_pressure_difference_n"] == pytest.approx(2 * truth.biofeedback.gain_n, rel=0.15)
    # the patient's limits held: angle inside the range, the excitation under the velocity limit
    assert np.all(np.abs(recording.columns["pedal_angle_deg"]) < 25.0)
    (p0, p1), = side["segments"]["plant"]
    plant = (recording.time_s >= p0) & (recording.time_s <= p1)
    assert np.abs(np.diff(recording.columns["pedal_angle_deg"][plant])).max() / recording.dt_s < 0.6 * 120.0
    held = np.abs(recording.columns["pedal_angle_deg"][(recording.time_s >= b0) & (recording.time_s <= b1)])
    assert held.mean() < 1.5 and held.max() < 6.0          # the machine PID holds the pedal near 0 deg
    result = identify([rec])
    check_recovery(result, truth)


def test_interrupted_pre_experiment_keeps_what_it_recorded(tmp_path, capsys):
    """The link lost during the plant experiment: a protective stop; the biofeedback segment is kept."""
    code, root = _pre_experiment(tmp_path, "subject01", "--fault", "disconnect@70")
    out = capsys.readouterr().out
    assert code == 3, out
    assert "PROTECTIVE STOP (link_lost)" in out and "segments for identify: biofeedback" in out
    ws = SubjectWorkspace(root, "subject01", create=False)
    rec = ws.latest("recordings", "rec", ".csv")
    assert f"next: workbench identify {rec}" in out
    recording = load_recording(rec)
    extra = recording.metadata["extra"]["pre_experiment"]
    assert "biofeedback" in extra["complete"] and "plant" not in extra["complete"]
    assert extra["interrupted"] and list(recording.metadata["segments"]) == ["biofeedback"]
    assert 69.0 < recording.time_s[-1] < 70.5
    events = [json.loads(line)["event"] for line in rec.with_name("rec-v001.events.jsonl").read_text().splitlines()]
    assert events[0] == "session_start" and "trip" in events and events[-1] == "session_end"


def test_calibration_analysis_on_a_known_push():
    """A first-order push with a known delay and time constant: dp_max, baseline, reaction and rise time."""
    dt = 0.01
    t = np.arange(300) * dt
    delay, tau, push = 0.2, 0.1, 40.0
    toes = 3.0 + np.where(t > delay, push * (1 - np.exp(-(t - delay) / tau)), 0.0)
    heel = 3.0 - np.where(t > delay, 0.5 * push * (1 - np.exp(-(t - delay) / tau)), 0.0)
    cal = analyse_calibration(np.full(100, 3.0), toes, heel, np.full(100, 23.0), np.full(100, 20.0), dt)
    assert cal["dp_rest_n"] == pytest.approx(3.0)
    assert cal["toe_push_n"] == pytest.approx(push, rel=1e-3)          # the held push (1 s mean)
    assert cal["heel_push_n"] == pytest.approx(0.5 * push, rel=1e-3)
    assert cal["max_pressure_difference_n"] == cal["toe_push_n"]
    assert cal["pressure_baseline_front_n"] == 23.0 and cal["pressure_baseline_back_n"] == 20.0
    # 10 % is reached at delay + tau ln(1/0.9), 90 % at delay + tau ln 10 (to a sample)
    assert cal["reaction_time_s"] == pytest.approx(delay + tau * np.log(1 / 0.9), abs=0.011)
    assert cal["rise_time_s"] == pytest.approx(tau * np.log(9.0), abs=0.011)
    assert moving_mean(np.arange(5.0), 2).tolist() == [0.5, 1.5, 2.5, 3.5]


def test_quick_plant_estimate_on_a_noise_free_ramp():
    dt, k, b = 0.01, 12.0, 2.5
    theta = np.concatenate([np.linspace(0, 0.1, 30), np.full(50, 0.1), np.linspace(0.1, -0.1, 60)])
    torque = k * theta + b * np.gradient(theta, dt)
    est = quick_plant_estimate(theta, torque, dt)
    assert est["stiffness_nm_per_rad"] == pytest.approx(k) and est["damping_nm_s_per_rad"] == pytest.approx(b)


#: A two-update training run: the chain checks the plumbing from the robot to the robot, not the policy.
TINY = ["--steps", "2048", "--num-envs", "8", "--num-steps", "128", "--num-minibatches", "1", "--no-progress"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_whole_chain_from_the_robot_back_to_the_robot_in_one_workspace(tmp_path, capsys):
    """pre-experiment -> identify -> design -> train (tiny) -> deploy -> redesign, every step a command."""
    from workbench.cli import main

    name = "subject01"
    truth = _simulated(name).save(tmp_path / "truth.json")
    root = tmp_path / "ws"
    ws_args = ["--workspace", str(root), "--subject", name]
    with RobotSimProcess("--model", str(truth), "--speed", "20", "--sessions", "1", stderr_path=tmp_path / "sim.err",
                         via_cli=True) as sim:
        assert main(["pre-experiment", "--robot", sim.url, *ws_args]) == 0
    out = capsys.readouterr().out.splitlines()
    nxt = next(ln for ln in out if ln.startswith("next: "))[len("next: workbench "):].split()
    assert main([*nxt, "-q", "--no-plot"]) == 0                                    # the printed command, as given
    ws = SubjectWorkspace(root, name, create=False)
    model = ws.latest("models", "model", ".json")
    assert model.name == "model-v001.json"
    assert [i["path"] for i in ws.artifact(model).inputs] == ["recordings/rec-v001.csv"]
    assert main(["design", *ws_args, "-q"]) == 0
    bank = ws.latest("controllers", "controllers", ".json")
    assert bank is not None
    assert main(["train", "--controllers", str(bank), *ws_args, *TINY]) == 0
    run = ws.latest("runs", None, "")
    assert run is not None and (run / "actors.json").is_file()
    capsys.readouterr()
    # the designed bank's stiffest PID has an integral gain above robot-sim's default gain limit (1000):
    # this robot's configuration file allows it
    limits = tmp_path / "robot.toml"
    limits.write_text('schema = "dammrl.robot_limits/1"\nmax_gain = 10000.0\n')
    with RobotSimProcess("--model", str(truth), "--speed", "10", "--sessions", "1", "--limits", str(limits),
                         stderr_path=tmp_path / "sim2.err", via_cli=True) as sim:
        code = main(["deploy", *ws_args, "--robot", sim.url, "--duration", "10"])
    lines = capsys.readouterr().out.splitlines()
    assert code in (0, 3), lines                                   # a tiny policy may trip a limit: still a session
    session = Path(next(ln for ln in lines if ln.startswith("deploy: session committed as")).rsplit(" ", 1)[1])
    summary = json.loads(session.with_name(session.stem + ".summary.json").read_text())
    assert summary["exit_code"] == code
    code = main(["redesign", str(session), *ws_args, "--steps", "2048", "--episodes", "1"])
    captured = capsys.readouterr()
    if code in (exit_codes.OK, exit_codes.CHECK_FAILED):           # 1: the tiny retraining misses the spec
        report = Path(captured.out.strip().splitlines()[-1])
        assert report.is_file() and report.parent.parent == ws.dir / "reports"
    else:
        # the untrained policy tripped the robot within seconds (the designed bank's stiffest PID, taken
        # after the gentler ones had integrated an error): the check runs, the re-identification refuses
        assert code == exit_codes.BAD_INPUT, captured.err
        assert "FAILS the specification" in captured.err and "too short to fit" in captured.err
        assert summary["outcome"] == "protective_stop"
    assert ws.verify() == []


def test_hmi_state_takes_an_optional_prompt():
    from submodels.errors import InputError
    from workbench.hmi import validate_state

    base = {"time_s": 1.0, "indicator": 2, "target_angle_deg": 0.0, "actual_angle_deg": 0.1, "status": "running",
            "cause": None}
    assert "prompt" not in validate_state(base)
    assert validate_state({**base, "prompt": "Push with your toes"})["prompt"] == "Push with your toes"
    assert "prompt" not in validate_state({**base, "prompt": None})
    for bad in ("x" * 201, 3):
        with pytest.raises(InputError) as err:
            validate_state({**base, "prompt": bad})
        assert err.value.column == "prompt"


def test_robot_end_without_torque_mode_gets_a_position_mode_excitation(tmp_path):
    """A robot end whose WELCOME offers no torque mode: the plant is excited through the hold PID (slew-limited
    reference levels) and still identified from the measured motor torque."""
    from workbench.robot.preexperiment import PreExperiment, PreExperimentPlan
    from workbench.robot.runtime import DeployConfig

    class SelectionOnly(PreExperiment):
        def _handshake(self, link):
            return dataclasses.replace(super()._handshake(link), modes=("selection",))

    truth = _simulated("subject01")
    model = truth.save(tmp_path / "truth.json")
    out = tmp_path / "rec.csv"
    seen: set[tuple] = set()
    urls: list[str] = []
    done = threading.Event()

    def watch_the_patients_page():                 # what the patient is told: the page's event stream
        while not urls and not done.is_set():
            time.sleep(0.01)
        if not urls:
            return
        with urllib.request.urlopen(urls[0] + "events", timeout=30) as stream:
            for line in stream:
                if line.startswith(b"data: {") and b'"indicator"' in line:
                    state = json.loads(line[len(b"data: "):])
                    seen.add((state["indicator"], state.get("prompt"), state["status"]))
                    if state["status"] != "running":
                        return

    watcher = threading.Thread(target=watch_the_patients_page, daemon=True)
    watcher.start()
    with RobotSimProcess("--model", str(model), "--speed", "10", "--sessions", "1", stderr_path=tmp_path / "sim.err") as sim:
        session = SelectionOnly(DeployConfig(sim.url, 1.0, out, hmi_port=0), PreExperimentPlan(seed=4), subject="s")
        session.announce = lambda message: urls.append(message.rsplit(" ", 1)[1])
        result = session.run()
    done.set()
    watcher.join(5)
    assert result.trip is None, result.report()
    assert (2, "Push with your toes as hard as you can", "running") in seen
    assert (-2, "Push with your heel as hard as you can", "running") in seen
    assert {v for v, prompt, _ in seen if prompt is None} >= {-1, 1}         # the biofeedback schedule
    exc = result.results["plant_excitation"]
    assert exc["mode"] == "position" and 0.0 < exc["amplitude_rad"] <= 0.2
    rec = load_recording(out)
    (p0, p1), = rec.metadata["segments"]["plant"]
    ref = rec.columns["ref_angle_deg"][(rec.time_s >= p0) & (rec.time_s <= p1)]
    step = 0.5 * PreExperimentPlan().velocity_margin * 120.0 * 0.01        # half the margin of the 120 deg/s limit
    assert np.abs(np.diff(ref)).max() <= step + 1e-9                       # slew-limited to it
    check_recovery(identify([out]), truth)


def test_ctrl_c_during_the_pre_experiment_is_a_protective_stop(tmp_path):
    """SIGINT: the deploy runtime's stop path (disable + STOP, the trip), the rows kept, the complete phases named."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "rec.csv"
    with RobotSimProcess("--speed", "5", "--sessions", "1", stderr_path=tmp_path / "sim.err") as sim:
        proc = subprocess.Popen([sys.executable, "-m", "workbench", "pre-experiment", "--robot", sim.url, "--out",
                                 str(out), "--subject", "s"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out.exists() and out.read_text().count("\n") > 1300):
            time.sleep(0.01)                                   # into the biofeedback experiment (12 s)
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=30)
    assert proc.returncode == exit_codes.PROTECTIVE_STOP, text
    assert "PROTECTIVE STOP (operator): interrupted by the operator (Ctrl-C)" in text
    assert "segments for identify: none" in text and "next:" not in text
    assert "controller protective stop" in (tmp_path / "sim.err").read_text()     # the robot got STOP
    rec = load_recording(out)
    extra = rec.metadata["extra"]["pre_experiment"]
    assert extra["complete"] == ["baseline", "push_toes", "rest_toes", "push_heel", "rest_heel"]
    assert "segments" not in rec.metadata and rec.metadata["calibration"]["max_pressure_difference_n"] > 0
    assert rec.n_samples >= 1300
