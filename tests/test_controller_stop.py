"""Every way out of a deploy session is one protective stop (issue 16, Build 2).

SIGTERM and SIGINT, an exception of the controller's own, a full disk, a failed ``fsync``, an
invalid frame (a HEARTBEAT reply with ``time_s = NaN``), a wrong echo of the commands: each ends
with the drive disabled and STOP sent, the trip with its cause in the event log, the summary
written (strict JSON) and exit code 3; the session log reads back whole.
"""

import errno
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fuzz_link import ControllerCase, deploy_against_fake
from robot_helpers import RobotSimProcess
from submodels.estimation import observers as estimators
from workbench.robot import runtime as runtime_mod
from workbench.robot import session_log
from workbench.robot.session_log import SessionLogWriter, read_events, read_session_log, sidecar_paths

pytestmark = pytest.mark.timeout(90)
HELPERS = Path(__file__).resolve().parent / "robot_helpers.py"


def wait_for(predicate, timeout_s: float) -> bool:
    """Poll ``predicate`` until it holds (True) or ``timeout_s`` [s wall] have passed (False)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def logged_rows(log) -> int:
    """Whole data rows in a session log being written (complete lines after the header; 0 before the file)."""
    try:
        return max(0, log.read_bytes().count(b"\n") - 1)
    except FileNotFoundError:
        return 0


def strict_summary(log):
    def refuse(name):
        raise AssertionError(f"summary holds {name}")
    return json.loads(sidecar_paths(log).summary.read_text(), parse_constant=refuse)


def trip_events(log):
    return [e for e in read_events(sidecar_paths(log).events) if e["event"] == "trip"]


# -- issue table, row 5: SIGTERM (and SIGINT) --------------------------------------------------------
@pytest.mark.parametrize("sig, cause", [(signal.SIGTERM, "terminated by SIGTERM"),
                                        (signal.SIGINT, "interrupted by the operator (Ctrl-C)")])
def test_signal_is_a_protective_stop(coach_run_dir, tmp_path, sig, cause, robot_end):
    log, err = tmp_path / "s.csv", tmp_path / "sim.err"
    with RobotSimProcess(*robot_end, "--speed", "2", "--sessions", "1", stderr_path=err) as sim:
        proc = subprocess.Popen([sys.executable, str(HELPERS), "deploy", str(coach_run_dir), "--robot", sim.url, "--log",
                                 str(log), "--duration", "30"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        assert wait_for(lambda: logged_rows(log) > 60, timeout_s=60), f"no 60 rows in {log}"
        sent = time.monotonic()
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 3, out
    assert "PROTECTIVE STOP (operator)" in out and cause in out
    summ = strict_summary(log)
    assert summ["exit_code"] == 3 and summ["trip"]["check"] == "operator" and cause in summ["trip"]["cause"]
    assert summ["trip"]["wall_time_s"] >= sent
    assert summ["rows"] < 3000                       # stopped: the 30 s session did not run to its end
    assert len(trip_events(log)) == 1
    assert f"controller protective stop: {cause}" in err.read_text()      # the robot got STOP, not a lost link
    s = read_session_log(log)
    assert s.n_rows > 60 and not s.truncated


# -- row 6: a HEARTBEAT reply with time_s = NaN -------------------------------------------------------
def test_heartbeat_reply_with_nan_time_is_rejected_and_the_session_continues(coach_run_dir, tmp_path):
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase("heartbeat", 1, 20, False), 80)
    assert result.exit_code == 0 and result.rows == 80 and result.rejected_frames == 1
    rejected = [e for e in read_events(sidecar_paths(log).events) if e["event"] == "rejected"]
    assert "HEARTBEAT field 'time_s' is not finite (nan)" in rejected[0]["reason"]
    assert strict_summary(log)["outcome"] == "finished"


def test_repeated_invalid_heartbeat_replies_stop_cleanly(coach_run_dir, tmp_path):
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase("heartbeat", 3, 20, True), 80)
    assert result.exit_code == 3 and result.trip.check == "rejected_frames"
    assert "not a request of this controller" in json.dumps(read_events(sidecar_paths(log).events))
    assert strict_summary(log)["exit_code"] == 3 and robot.stop_cause and robot.disabled_after_enable


# -- the robot's echo of the commands ------------------------------------------------------------------
@pytest.mark.parametrize("fault, match", [("echo_seq", "which this controller did not send"),
                                          ("echo_indicator", "the robot displays indicator")])
def test_wrong_echo_of_the_commands_is_a_protective_stop(coach_run_dir, tmp_path, fault, match):
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase(fault, 2 ** 21, 30, True), 80)
    assert result.exit_code == 3 and result.trip.check == "echo" and match in result.trip.cause
    assert robot.stop_cause and match in robot.stop_cause and robot.disabled_after_enable
    assert read_session_log(log).n_rows >= 30


# -- an exception of the controller's own, a full disk, a failed fsync ------------------------------------
def test_estimator_exception_is_a_protective_stop(coach_run_dir, tmp_path, monkeypatch):
    class Broken:
        def __init__(self, inner):
            self.inner, self.n = inner, 0

        def reset_envs(self, *a):
            self.inner.reset_envs(*a)

        def update(self, *a):
            self.n += 1
            if self.n == 40:
                raise RuntimeError("estimator diverged")
            return self.inner.update(*a)

    real = estimators.make_estimator
    monkeypatch.setattr(runtime_mod, "make_estimator", lambda *a, **k: Broken(real(*a, **k)))
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase("none", None, 10, False), 80)
    assert result.exit_code == 3 and result.trip.check == "controller_fault"
    assert "RuntimeError: estimator diverged" in result.trip.cause and "estimator diverged" in robot.stop_cause
    events = read_events(sidecar_paths(log).events)
    assert [e["event"] for e in events][-3:] == ["trip", "controller_fault", "session_end"]
    assert "Traceback" in events[-2]["traceback"]
    assert strict_summary(log)["trip"]["check"] == "controller_fault"
    assert read_session_log(log).n_rows >= 39


class FullDisk:
    """A file object whose writes fail with ENOSPC after ``ok`` of them (the rest passes through)."""

    def __init__(self, fh, ok):
        self._fh, self._ok = fh, ok

    def write(self, text):
        self._ok -= 1
        if self._ok < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self._fh.write(text)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def test_full_disk_is_a_protective_stop(coach_run_dir, tmp_path, monkeypatch):
    class Writer(SessionLogWriter):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self._fh = FullDisk(self._fh, ok=3)              # (after the header) 3 blocks of 10 rows

    monkeypatch.setattr(runtime_mod, "SessionLogWriter", Writer)
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase("none", None, 10, False), 80)
    assert result.exit_code == 3 and result.trip.check == "log" and "No space left on device" in result.trip.cause
    assert robot.stop_cause and robot.disabled_after_enable
    assert strict_summary(log)["trip"]["check"] == "log" and len(trip_events(log)) == 1
    s = read_session_log(log)
    assert s.n_rows == 30 and not s.truncated


def test_failed_fsync_is_raised_on_the_next_block(tmp_path, monkeypatch):
    calls = []

    def fsync(self):
        calls.append(1)
        if len(calls) > 1:                                   # the header's sync passes, the helper thread's fails
            raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(session_log.SessionLogWriter, "_fsync", fsync)
    w = SessionLogWriter(tmp_path / "s.csv", ("time_s",), block_rows=1, fsync_every_blocks=1)
    w.append((0.0,))                                         # block 1 written; its fsync fails on the thread
    assert wait_for(lambda: w.sync_error is not None, timeout_s=30)
    with pytest.raises(OSError, match=r"s.csv \(fsync failed\): Input/output error \(EIO\)"):
        w.append((0.01,))
    with pytest.raises(OSError):
        w.close()
    assert w.closed


def test_failed_fsync_is_a_protective_stop(coach_run_dir, tmp_path, monkeypatch):
    calls = []

    def fsync(self):
        calls.append(1)
        if len(calls) > 1:
            raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(session_log.SessionLogWriter, "_fsync", fsync)
    log = tmp_path / "s.csv"
    result, robot = deploy_against_fake(coach_run_dir / "actors.json", log, ControllerCase("none", None, 10, False), 200)
    assert result.exit_code == 3 and result.trip.check == "log" and "fsync" in result.trip.cause
    assert robot.stop_cause and robot.disabled_after_enable
    assert strict_summary(log)["exit_code"] == 3
    s = read_session_log(log)
    # the failure is raised at the first block after the helper thread reported it, or at the close
    # (a thread the load delays past the last block): 100 rows at least, never a torn file
    assert 100 <= s.n_rows <= 200 and not s.truncated


def test_non_finite_values_never_reach_the_summary(coach_run_dir, tmp_path):
    log = tmp_path / "s.csv"
    result, _ = deploy_against_fake(coach_run_dir / "actors.json", log,
                                    ControllerCase("nonfinite", ("time_s", math.nan), 20, True), 60)
    assert result.exit_code == 3 and result.trip.check == "non_finite"
    strict_summary(log)
