"""The C++ robot end (robot-end/) against the Python reference: a noise-free session of its servo equals the Python one.

``workbench deploy`` runs a whole session against ``workbench robot-sim --end cpp --trace``; the
trace holds the configuration, every command the C++ tick applied with the servo sample it
applied it at, and every sample it sent (full precision). The Python robot
(:class:`workbench.robot.sim.RobotPhysics`, the reference) then replays those commands at those
samples, and every sample field must agree to 1e-9, for every setting of the paper; the
session log ``deploy`` wrote must be the traced samples (to the CSV's printed precision).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from robot_helpers import RobotSimProcess, coach_actors_file, deploy_main, robot_end_args
from submodels.controllers import PIDGains
from submodels.settings import load_settings
from submodels.subject import SensorNoise, SubjectModel
from workbench.commands import robot_sim
from workbench.robot import protocol as proto
from workbench.robot.session_log import read_session_log
from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig

pytestmark = pytest.mark.timeout(120)

QUIET = SensorNoise(encoder_noise_rad=0.0, pressure_noise_n=0.0, pressure_drift_n_per_s=0.0, human_noise_n=0.0)
SAMPLE_FIELDS = ("angle_rad", "front_pressure_n", "back_pressure_n", "motor_torque_nm", "machine_torque_nm",
                 "human_pd_torque_nm")


def read_trace(path):
    header, commands, samples = None, [], []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if "session" in rec:
            header = rec
        elif "servo_index" in rec:
            commands.append(rec)
        else:
            samples.append(rec)
    return header, commands, samples


def replay(subject: SubjectModel, header: dict, commands: list[dict], n_samples: int) -> list[dict]:
    """The Python robot's samples under the traced commands, applied at the traced servo samples."""
    cfg = ServoConfig(tuple(PIDGains(*g) for g in header["machine_pid"]), tuple(PIDGains(*g) for g in header["human_pd"]),
                      header["derivative_time_constant_s"], header["bumpless_time_constant_s"],
                      header["human_torque_limit_nm"], header["torque_min_nm"], header["torque_max_nm"],
                      header["pressure_baseline_n"], header["angle_min_rad"], header["angle_max_rad"],
                      header["reference_rate_limit_rad_s"], dp_max_n=header["dp_max_n"],
                      tracking_time_constant_s=header["tracking_time_constant_s"])
    physics = RobotPhysics(subject, cfg, seed=header["seed"])
    by_index: dict[int, list[dict]] = {}
    for c in commands:
        by_index.setdefault(c["servo_index"], []).append(c)
    cmd, cmd_seq, sums, out = ServoCommand(), 0xFFFFFFFF, [0.0, 0.0, 0.0], []
    for n in range(n_samples * 10):
        if n % 10 == 0:
            k = n // 10
            status = proto.Status.DEADMAN_PRESSED | (proto.Status.DRIVE_ENABLED if cmd.enable else 0)
            status |= (proto.Status.AT_STOP if physics.stop_flag else 0) | (proto.Status.TORQUE_SATURATED if physics.sat_flag else 0)
            out.append({"sample_time_s": k * 0.01, "angle_rad": physics.theta_meas, "front_pressure_n": physics.front_n,
                        "back_pressure_n": physics.back_n, "motor_torque_nm": sums[0] / 10 if k else 0.0,
                        "machine_torque_nm": sums[1] / 10 if k else 0.0, "human_pd_torque_nm": sums[2] / 10 if k else 0.0,
                        "status": int(status), "indicator": cmd.indicator if cmd.enable else 0, "command_seq": cmd_seq})
            sums = [0.0, 0.0, 0.0]
            physics.sat_flag = physics.stop_flag = False
        for c in by_index.get(n, ()):
            cmd = ServoCommand(bool(c["enable"]), c["mode"], c["indicator"], c["machine_index"], c["human_index"],
                               c["ref_time_s"], c["ref_angle_rad"], c["ref_velocity_rad_s"], c["ref_acceleration_rad_s2"],
                               c["torque_nm"])
            cmd_seq = c["seq"]
            if not cmd.enable:
                physics.disable()
        motor, tau_m, tau_h = physics.step(cmd)
        sums[0] += motor
        sums[1] += tau_m
        sums[2] += tau_h
    return out


@pytest.fixture(scope="module")
def quiet_model(tmp_path_factory):
    return SubjectModel(subject="quiet", noise=QUIET).save(tmp_path_factory.mktemp("model") / "quiet.json")


@pytest.mark.parametrize("setting", sorted(load_settings()))
def test_a_noise_free_cpp_session_equals_the_python_robot(setting, quiet_model, tmp_path):
    robot_end_args("cpp")
    run = tmp_path / "run"
    run.mkdir()
    coach_actors_file(run / "actors.json", setting=setting)
    trace, log = tmp_path / "trace.jsonl", tmp_path / "session.csv"
    limits = tmp_path / "safety.json"           # noise-free load cells read constant: no frozen-sensor trip
    limits.write_text(json.dumps({"schema": "dammrl.safety/1", "frozen_samples": 100000}))
    with RobotSimProcess("--end", "cpp", "--speed", "20", "--sessions", "1", "--model", str(quiet_model),
                         "--trace", str(trace)) as sim:
        code = deploy_main([str(run), "--robot", sim.url, "--duration", "3", "--log", str(log),
                            "--model", str(quiet_model), "--limits", str(limits)])
    assert code == 0 and sim.returncode == 0
    header, commands, samples = read_trace(trace)
    assert len(samples) >= 300 and len(commands) >= 290
    assert len({c["machine_index"] for c in commands}) == 2 and len({c["indicator"] for c in commands}) >= 2, \
        "the session must switch PIDs and cues"
    expected = replay(SubjectModel.load(quiet_model), header, commands, len(samples))
    for got, want in zip(samples, expected):
        for name in ("sample_time_s", *SAMPLE_FIELDS):
            assert got[name] == pytest.approx(want[name], abs=1e-9), (name, got["sample_time_s"])
        for name in ("status", "indicator", "command_seq"):
            assert got[name] == want[name], (name, got["sample_time_s"])
    assert max(abs(s["human_pd_torque_nm"]) for s in samples) > 0.1, "the human PD must drive"
    # the session log is these samples (to the CSV's printed precision)
    rows = read_session_log(log).data
    n = min(len(rows), len(samples))
    got = np.array([[s["angle_rad"] for s in samples[:n]], [s["motor_torque_nm"] for s in samples[:n]],
                    [s["front_pressure_n"] for s in samples[:n]]])
    logged = np.array([np.radians(rows["pedal_angle_deg"][:n]), rows["motor_torque_nm"][:n],
                       rows["front_pressure_n"][:n]])
    np.testing.assert_allclose(logged, got, rtol=1e-8, atol=1e-8)


def test_cpp_end_names_the_missing_build_step(tmp_path, monkeypatch, capsys):
    from robot_helpers import robot_sim_main

    monkeypatch.setattr(robot_sim, "CPP_BINARY", tmp_path / "absent" / "dammrl-robot-sim")
    assert robot_sim_main(["--end", "cpp", "--port", "0"]) == 2
    assert "cmake --build robot-end/build" in capsys.readouterr().err


def test_cpp_ctest_passes():
    """The C++ unit tests (codec against the golden vectors, servo, limits) pass in the build the tests use."""
    robot_end_args("cpp")
    build = robot_sim.CPP_BINARY.parent
    result = subprocess.run(["ctest", "--output-on-failure"], cwd=build, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


def test_cpp_end_off_loopback_needs_a_key(tmp_path):
    """As the Python robot: without a session key it listens on loopback only."""
    robot_end_args("cpp")
    result = subprocess.run([str(robot_sim.CPP_BINARY), "--port", "0", "--host", "0.0.0.0"], capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 2 and "needs the shared session key" in result.stderr
    key = tmp_path / "key"
    key.write_bytes(b"x" * 20)
    key.chmod(0o644)
    result = subprocess.run([str(robot_sim.CPP_BINARY), "--port", "0", "--key-file", str(key)], capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 2 and "accessible by other users" in result.stderr
