"""The operator's controls of a deploy session: pause, resume and an orderly early end.

From the terminal (SIGUSR1 toggles pause/resume, SIGUSR2 ends in order; a ``deploy`` child
process) and from the HMI's operator page (``POST /operator/<action>`` with the session's token;
refused with 403 without it). After an orderly end the session log, events and summary are whole,
the exit code is 0 and the robot has latched nothing: the same robot-sim accepts the next session.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rl.simulator import EnvConfig, reference_angle_deg
from robot_helpers import RobotSimProcess  # tests dir on sys.path
from workbench.robot.operator import OperatorControls, PauseClock
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
from submodels.plant import PedalParams
from workbench.robot.safety import SafetyLimits
from workbench.robot.server import RobotLimits, RobotSimOptions, RobotSimServer
from workbench.robot.session_log import read_events, read_session_log, sidecar_paths

pytestmark = pytest.mark.timeout(120)
HELPERS = Path(__file__).resolve().parent / "robot_helpers.py"


def wait_for(condition, what: str, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def events_of(log: Path) -> list[str]:
    path = sidecar_paths(log).events
    return [e["event"] for e in read_events(path)] if path.exists() else []


def rows_of(log: Path) -> int:
    return log.read_text().count("\n") - 1 if log.exists() else 0


def check_pause(log: Path, summary: dict) -> None:
    """While paused: indicator 0, the reference held, the drive on; across pause and resume nothing steps,
    and after the resume the trajectory continues on the session clock (robot time less the pause)."""
    s = read_session_log(log)
    assert not s.truncated
    (pause,) = summary["operator"]["pauses"]
    t, ref = s["time_s"], s["ref_angle_deg"]
    held = (t > pause["start_s"] + 0.1) & (t < pause["end_s"])
    assert held.sum() > 30
    assert np.all(s["vr_indicator"][held] == 0) and np.ptp(ref[held]) == 0.0 and np.all(s["drive_enabled"][held] == 1)
    assert np.abs(np.diff(ref)).max() < 0.25                     # the trajectory's own step is 0.19 deg
    after = t > pause["end_s"] + 0.05
    np.testing.assert_allclose(ref[after], reference_angle_deg(t[after] - summary["operator"]["paused_s"],
                                                               EnvConfig()), atol=1e-6)


def test_terminal_pause_resume_and_orderly_end(coach_run_dir, tmp_path):
    log, err = tmp_path / "s.csv", tmp_path / "sim.err"
    with RobotSimProcess("--speed", "4", "--sessions", "2", stderr_path=err) as sim:
        proc = subprocess.Popen([sys.executable, str(HELPERS), "deploy", str(coach_run_dir), "--robot", sim.url, "--log",
                                 str(log), "--duration", "30"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        try:
            wait_for(lambda: rows_of(log) > 100, "a second of the session")
            proc.send_signal(signal.SIGUSR1)
            wait_for(lambda: "pause" in events_of(log), "the pause event")
            paused_at = rows_of(log)
            wait_for(lambda: rows_of(log) > paused_at + 100, "a second of pause")
            proc.send_signal(signal.SIGUSR1)
            wait_for(lambda: "resume" in events_of(log), "the resume event")
            resumed_at = rows_of(log)
            wait_for(lambda: rows_of(log) > resumed_at + 50, "half a second after the resume")
            proc.send_signal(signal.SIGUSR2)
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, out
        assert "session finished (ended early by the operator, SIGUSR2)" in out
        assert "kill -USR1" in out and "kill -USR2" in out                     # the operator's instructions
        summary = json.loads(sidecar_paths(log).summary.read_text())
        assert summary["outcome"] == "ended_by_operator" and summary["exit_code"] == 0 and summary["trip"] is None
        assert summary["operator"]["ended_by"] == "SIGUSR2"
        assert events_of(log) == ["session_start", "pause", "resume", "operator_end", "session_end"]
        check_pause(log, summary)
        # the robot saw an orderly BYE: nothing latched, the next session is accepted and runs to its end
        log2 = tmp_path / "s2.csv"
        again = subprocess.run([sys.executable, str(HELPERS), "deploy", str(coach_run_dir), "--robot", sim.url, "--log",
                                str(log2), "--duration", "1"], capture_output=True, text=True, timeout=60)
        assert again.returncode == 0, again.stdout + again.stderr
        assert "session finished: 100 samples" in again.stdout
    assert sim.returncode == 0
    assert "protective stop" not in err.read_text()


def _post(url: str, token: str | None) -> int:
    req = urllib.request.Request(url, method="POST", headers={} if token is None else {"X-Operator-Token": token})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def _state(base: str) -> dict:
    with urllib.request.urlopen(base + "state", timeout=5) as r:
        return json.loads(r.read()) or {}


def test_operator_page_needs_the_token(coach_run_dir, tmp_path):
    actors, path = load_actors(coach_run_dir)
    log = tmp_path / "s.csv"
    # both ends' watchdogs and the backlog limit at 1 s, as in the fault tests of test_deploy: this test is about
    # the operator's page, and with the HMI and the operator's requests beside a 4x session on a loaded
    # machine a 0.25 s watchdog measures the scheduler
    robot = RobotLimits.for_plant(PedalParams(), link_timeout_s=1.0)
    patient = SafetyLimits(link_timeout_s=1.0, max_backlog_s=1.0)
    with RobotSimServer(limits=robot, options=RobotSimOptions(speed=4.0, sessions=2, seed=1)) as server:
        runtime = DeployRuntime(actors, DeployConfig(server.url, 30.0, log, limits=patient, hmi_port=0),
                                actors_path=str(path))
        urls: list[str] = []
        runtime.announce = lambda message: urls.extend(w for w in message.split() if "/operator#token=" in w)
        answers: dict[str, object] = {}

        def operator():
            page = wait_for(lambda: urls and urls[0], "the operator's address")
            base, token = page.split("operator#token=")
            wait_for(lambda: _state(base).get("time_s", 0) > 1.0, "a second of the session")
            answers["no token"] = _post(base + "operator/pause", None)
            answers["wrong token"] = _post(base + "operator/pause", token[:-1] + ("A" if token[-1] != "A" else "B"))
            answers["still running"] = _state(base)["status"]
            with urllib.request.urlopen(page.split("#")[0], timeout=5) as r:
                answers["page"] = r.status, b"End session" in r.read()
            answers["pause"] = _post(base + "operator/pause", token)
            wait_for(lambda: _state(base)["status"] == "paused", "the paused state")
            answers["paused indicator"] = _state(base)["indicator"]
            since = _state(base)["time_s"]
            wait_for(lambda: _state(base)["time_s"] > since + 0.8, "0.8 s of pause")
            answers["resume"] = _post(base + "operator/resume", token)
            wait_for(lambda: _state(base)["status"] == "running", "the running state")
            answers["bad action"] = _post(base + "operator/reboot", token)
            answers["end"] = _post(base + "operator/end", token)

        helper = threading.Thread(target=operator, daemon=True)
        helper.start()
        result = runtime.run()
        helper.join(10)
        assert answers == {"no token": 403, "wrong token": 403, "still running": "running", "page": (200, True),
                           "pause": 200, "paused indicator": 0, "resume": 200, "bad action": 404, "end": 200}, \
            (result.outcome, result.trip)
        assert result.exit_code == 0 and result.outcome == "ended_by_operator" and result.trip is None
        assert result.operator["ended_by"].startswith("hmi ")
        summary = json.loads(sidecar_paths(log).summary.read_text())
        assert events_of(log) == ["session_start", "pause", "resume", "operator_end", "session_end"]
        check_pause(log, summary)
        wait_for(lambda: len(server.sessions) == 1 and server.sessions[0].wall_end_s > 0, "the robot's end")
        assert server.sessions[0].outcome == "finished" and server.latched_stop is None
        again = DeployRuntime(actors, DeployConfig(server.url, 1.0, tmp_path / "s2.csv"), actors_path=str(path)).run()
        assert again.exit_code == 0 and again.outcome == "finished" and again.rows == 100


def test_pause_clock_and_token():
    clock = PauseClock()
    assert clock.session_time_s(2.0) == 2.0
    clock.pause(2.0, 0.1, "test")
    assert clock.session_time_s(3.5) == 2.0                         # stands still while paused
    assert clock.resume(3.5, "test") == 1.5
    assert clock.session_time_s(4.0) == 2.5 and clock.log == [{"start_s": 2.0, "end_s": 3.5, "source": "test",
                                                                "resumed_by": "test"}]
    controls = OperatorControls()
    assert len(controls.token) >= 20 and controls.authorised(controls.token)
    assert not controls.authorised(None) and not controls.authorised("") and not controls.authorised(controls.token + "x")
    with pytest.raises(ValueError, match="unknown operator action"):
        controls.request("reboot", "test")
    controls.request("pause", "a")
    controls.request("end", "b")
    assert controls.take() == [("pause", "a"), ("end", "b")] and controls.take() == []
