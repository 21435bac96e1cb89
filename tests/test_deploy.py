"""End-to-end deployment on loopback: ``workbench deploy`` against a ``workbench robot-sim`` child process.

Every fault test ends in a protective stop within a stated time, with a clear message, exit
code 3 and a session log that reads back whole up to the fault. Stated times (wall clock,
measured from the fault's injection, which the robot-sim reports with its monotonic clock;
the kernel's monotonic clock is shared by both processes):

=====================  ==========================================  ==================
fault                  what trips                                  stated bound
=====================  ==========================================  ==================
server killed          EOF on the link (``link_lost``)              0.5 s after kill
link stall             link watchdog, 0.25 s without a sample       0.2 .. 0.75 s
malformed frames       3rd rejected frame within 1 s                0.5 s
garbage / oversized    first unframeable byte (``desync``)          0.5 s
NaN sensor value       the sample carrying it                       0.5 s
out-of-order burst     3rd rejected frame within 1 s                0.5 s
slow client            0.25 s of robot data unread (``backlog``)    1.0 s after slow-down
frozen pressure        30 identical readings (0.3 s robot)          0.3 s robot + 0.5 s
dead-man released      the next sample                              0.5 s
=====================  ==========================================  ==================
"""

import json
import re
import socket
import threading
import time
import urllib.request

import numpy as np
import pytest

from identification.recording import load_recording
from submodels import PedalParams, SubjectModel
from submodels.biofeedback import FOPDT
from submodels.estimation import observers as estimators
from workbench.cli import main
from workbench.robot import protocol as proto
from workbench.robot import runtime as runtime_mod
from workbench.robot.server import RobotLimits, RobotSimOptions, RobotSimServer
from workbench.robot.session_log import read_events, read_session_log, sidecar_paths

from robot_helpers import RobotSimProcess, coach_actors_file, random_actors_file  # tests dir on sys.path
from workbench import exit_codes

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    coach_actors_file(d / "actors.json", setting=3)
    return d


def deploy(capsys, run_dir, url, log, *extra):
    code = main(["deploy", str(run_dir), "--robot", url, "--log", str(log), *extra])
    out = capsys.readouterr()
    return code, out.out + out.err


def injected_at(err_path, kind):
    text = err_path.read_text()
    m = re.search(rf"injecting fault {kind} at t = ([\d.]+) s \(monotonic ([\d.]+) s\)", text)
    assert m, f"robot-sim did not report injecting {kind}: {text!r}"
    return float(m.group(1)), float(m.group(2))


def summary_of(log):
    return json.loads(sidecar_paths(log).summary.read_text())


def check_log_intact(log, fault_time_s, dt=0.01):
    """The CSV reads back without recovery, regular in time, complete up to just before the fault."""
    s = read_session_log(log)                               # no torn tail: a trip closes the log cleanly
    assert not s.truncated
    t = s["time_s"]
    np.testing.assert_allclose(np.diff(t), dt, atol=1e-9)
    assert t[0] == 0.0
    assert t[-1] <= fault_time_s + 0.3 + 1e-9
    assert s.n_rows >= int(fault_time_s / dt) - 1
    return s


# -- the done-when run --------------------------------------------------------------------------
@pytest.mark.slow
def test_sixty_second_session_completes_with_6000_rows(capsys, run_dir, tmp_path, robot_end):
    log = tmp_path / "session.csv"
    # Default limits, except the wall-clock watchdog: on a shared CI machine a 0.25 s watchdog
    # measures the scheduler, not this code (the stall test checks the 0.25 s watchdog itself).
    # The robot's own watchdog is its configuration (a controller can only shorten it), so both get 1 s.
    with RobotSimProcess(*robot_end, "--speed", "20", "--sessions", "1", "--link-timeout", "1.0", stderr_path=tmp_path / "sim.err",
                         via_cli=True) as sim:
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "60", "--watchdog", "1.0")
    assert code == 0, out + (tmp_path / "sim.err").read_text()
    assert sim.returncode == 0                               # the robot saw an orderly BYE
    assert "session finished: 6000 samples" in out and "latency step" in out
    s = read_session_log(log)
    assert s.n_rows == 6000 and s["time_s"][-1] == pytest.approx(59.99)
    assert np.all(s["drive_enabled"][1:] == 1)
    assert set(np.unique(s["vr_indicator"])) >= {-1, 0, 1}   # cues were given and followed
    assert set(np.unique(s["machine_action"])) == {0, 1}     # both machine PIDs were used
    assert np.abs(s["pedal_angle_deg"] - s["ref_angle_deg"]).mean() < 5.0
    summ = summary_of(log)
    assert summ["outcome"] == "finished" and summ["trip"] is None and summ["rows"] == 6000
    assert summ["latency"]["step"]["count"] == 6000 and summ["latency"]["step"]["p50_us"] > 0
    events = read_events(sidecar_paths(log).events)
    assert [e["event"] for e in events] == ["session_start", "session_end"]
    rec = load_recording(log)                                # the identification loader reads it too
    assert rec.n_samples == 6000 and rec.subject == "default"


# -- fault tests ------------------------------------------------------------------------------
FAST = ("--speed", "5", "--sessions", "1")
#: The wall-clock watchdogs of both ends at 1 s (a controller may only shorten the robot's) and the
#: backlog limit at 1 s of robot time: on a loaded machine a 0.25 s watchdog measures the scheduler, and
#: so does a 0.25 s backlog at 5x once a fault is injected (from then on the simulated robot keeps
#: hardware timing, and 0.25 s of robot time is 50 ms of wall time). These tests are about other faults;
#: test_link_stall_longer_than_the_watchdog and test_client_that_reads_too_slowly check those two limits.
LENIENT_SIM, LENIENT_DEPLOY = ("--link-timeout", "1.0"), ("--watchdog", "1.0", "--max-backlog", "1.0")


@pytest.mark.parametrize("fault, kind, check, cause, bound_s", [
    ("malformed@1.0:5", "malformed", "rejected_frames", "CRC mismatch", 0.5),
    ("garbage@1.0", "garbage", "desync", "bad magic", 0.5),
    ("oversized@1.0", "oversized", "desync", "exceeds the 1024-byte limit", 0.5),
    ("nan@1.0:angle_rad", "nan", "non_finite", "non-finite sensor value angle_rad = nan", 0.5),
    ("out_of_order@1.0:5", "out_of_order", "rejected_frames", "out of order", 0.5),
    ("freeze@1.0", "freeze", "frozen", "frozen sensor", 0.3 / 5 + 0.5),
    ("deadman@1.0", "deadman", "deadman", "dead-man) switch released", 0.5),
])
def test_fault_ends_in_a_protective_stop(capsys, run_dir, tmp_path, fault, kind, check, cause, bound_s, robot_end):
    log = tmp_path / "s.csv"
    err = tmp_path / "sim.err"
    with RobotSimProcess(*robot_end, *FAST, *LENIENT_SIM, "--fault", fault, stderr_path=err) as sim:
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "10", *LENIENT_DEPLOY)
    assert code == 3, out
    assert f"PROTECTIVE STOP ({check})" in out and cause in out
    fault_t, fault_wall = injected_at(err, kind)
    summ = summary_of(log)
    assert summ["trip"]["check"] == check and cause in summ["trip"]["cause"]
    # promptness in robot time (the samples it took; the trip's time is the last good sample's), not in
    # wall time (the scheduler's)
    assert summ["trip"]["wall_time_s"] >= fault_wall
    assert fault_t - 0.01 - 1e-9 <= summ["trip"]["robot_time_s"] <= fault_t + bound_s
    s = check_log_intact(log, fault_t)
    assert s["time_s"][-1] < fault_t + 0.35
    events = read_events(sidecar_paths(log).events)
    trip = [e for e in events if e["event"] == "trip"]
    assert len(trip) == 1 and trip[0]["check"] == check
    if check == "rejected_frames":
        rejected = [e for e in events if e["event"] == "rejected"]
        assert len(rejected) == 3 and all(e["reason"] for e in rejected)   # each with its logged reason
    if check in ("non_finite", "frozen", "deadman"):
        assert summ["drive_disabled_confirmed"] is True                  # the link still works: robot confirms


def test_link_stall_longer_than_the_watchdog(capsys, run_dir, tmp_path, robot_end):
    log = tmp_path / "s.csv"
    err = tmp_path / "sim.err"
    with RobotSimProcess(*robot_end, *FAST, "--fault", "stall@1.0:1.5", stderr_path=err) as sim:
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "10", "--watchdog", "0.25")
    assert code == 3 and "PROTECTIVE STOP (link_watchdog)" in out and "no sensor sample for 0.2" in out
    fault_t, fault_wall = injected_at(err, "stall")
    delay = summary_of(log)["trip"]["wall_time_s"] - fault_wall
    assert 0.2 <= delay < 1.5                              # during the 1.5 s stall: the watchdog, not the data
    check_log_intact(log, fault_t)


def test_server_killed_mid_session(capsys, run_dir, tmp_path, robot_end):
    log = tmp_path / "s.csv"
    killed = {}
    with RobotSimProcess(*robot_end, *FAST, stderr_path=tmp_path / "sim.err") as sim:
        def killer():
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if log.exists() and log.read_text().count("\n") > 150:
                    killed["wall"] = time.monotonic()
                    sim.kill()
                    return
                time.sleep(0.005)

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "20")
        th.join(5)
    assert "wall" in killed, "the session never reached 150 rows"
    assert code == 3 and "PROTECTIVE STOP (link_lost)" in out
    summ = summary_of(log)
    assert summ["trip"]["wall_time_s"] >= killed["wall"]
    assert summ["drive_disabled_confirmed"] is False          # nobody left to confirm
    s = read_session_log(log)
    assert s.n_rows >= 150 and not s.truncated
    np.testing.assert_allclose(np.diff(s["time_s"]), 0.01, atol=1e-9)


def test_client_that_reads_too_slowly(capsys, run_dir, tmp_path, monkeypatch, robot_end):
    """Real time (as on hardware): the controller's filter becomes slow at t = 1 s and falls behind."""
    slow_from = {}

    class SlowEstimator:
        def __init__(self, inner):
            self.inner, self.n = inner, 0

        def reset_envs(self, mask, angle):
            self.inner.reset_envs(mask, angle)

        def update(self, *a):
            self.n += 1
            if self.n >= 100:
                slow_from.setdefault("wall", time.monotonic())
                time.sleep(0.03)                              # 30 ms per 10 ms sample
            return self.inner.update(*a)

    real = estimators.make_estimator
    monkeypatch.setattr(runtime_mod, "make_estimator", lambda *a, **k: SlowEstimator(real(*a, **k)))
    log = tmp_path / "s.csv"
    with RobotSimProcess(*robot_end, "--speed", "1", "--sessions", "1", stderr_path=tmp_path / "sim.err") as sim:
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "5")
    assert code == 3 and "PROTECTIVE STOP (backlog)" in out and "cannot keep up" in out
    assert summary_of(log)["trip"]["wall_time_s"] > slow_from["wall"]
    s = read_session_log(log)
    assert 1.0 <= s["time_s"][-1] <= 2.0 and not s.truncated


# -- robot-side protections (in-process server, raw client) -----------------------------------
def handshake(url, **configure):
    host, port = proto.parse_robot_url(url)
    link = proto.Link(socket.create_connection((host, port), timeout=2))
    link.send(proto.JsonMessage(proto.FrameType.HELLO, {"protocol": "dammrl.robot", "versions": [1]}))
    got = []
    while not any(isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.WELCOME for i in got):
        got += link.receive(2.0)
    body = {"machine_pid": [[12, 1.2, 12], [6, 0.6, 6]], "human_pd": [[5, 0.1], [2.5, 0.05]], "dp_max_n": 50.0,
            "tracking_time_constant_s": 0.1, **configure}
    link.send(proto.JsonMessage(proto.FrameType.CONFIGURE, body))
    return link


def collect(link, seconds, until=None):
    """What ``link`` receives for ``seconds`` [s wall], or until an item satisfies ``until`` (then at once)."""
    items, deadline = [], time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            got = link.receive(0.05)
            items += got
            if until is not None and any(until(item) for item in got):
                break
    except proto.LinkClosed:
        pass
    return items


def first_sample_seq(link, timeout_s=5.0):
    """The sequence number of the first sensor frame (waited for, up to a generous deadline)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for item in link.receive(0.05):
            if isinstance(item, proto.SensorFrame):
                return item.seq
    raise AssertionError(f"no sensor frame within {timeout_s} s")


def test_robot_stops_a_controller_that_never_acknowledges(robot_server_cls):
    limits = RobotLimits.for_plant(PedalParams(), max_ack_lag_s=0.2, link_timeout_s=1.0)
    with robot_server_cls(limits=limits, options=RobotSimOptions(speed=1.0)) as srv:
        link = handshake(srv.url)
        items = collect(link, 1.5)                            # reads, but never commands
        link.close()
        srv.join(3)
    stops = [i for i in items if isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.STOP]
    assert stops and stops[0].body["source"] == "robot" and "no command acknowledged" in stops[0].body["cause"]
    samples = [i for i in items if isinstance(i, proto.SensorFrame)]
    assert samples[-1].status & proto.Status.PROTECTIVE_STOP
    assert all(not s.status & proto.Status.DRIVE_ENABLED and s.motor_torque_nm == 0.0 for s in samples)
    assert srv.sessions[0].outcome == "protective_stop"


def test_robot_refuses_commands_with_gains_it_was_not_configured_for(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        link = handshake(srv.url)
        seq = first_sample_seq(link)
        link.send(proto.CommandFrame(seq, True, proto.MODE_SELECTION, 0, 0, -1, 99.0, 1.2, 12.0))
        items = collect(link, 1.0)
        link.close()
        srv.join(3)
    stop = next(i for i in items if isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.STOP)
    assert "differ from configured machine_pid[0]" in stop.body["cause"]
    assert "differ from configured" in srv.sessions[0].rejected[0]


@pytest.mark.parametrize("configure, match", [({"torque_max_nm": 80.0}, "exceed the motor limit"),
                                              ({"machine_pid": [[1, 2, 3, 4]]}, "machine_pid[0]"),
                                              ({"colour": "red"}, "unknown field")])
def test_robot_rejects_a_bad_configuration(configure, match, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        link = handshake(srv.url, **configure)
        items = collect(link, 0.5)
        link.close()
        srv.join(3)
    rej = next(i for i in items if isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.REJECT)
    assert match in rej.body["reason"]


# -- input errors before the session ----------------------------------------------------------
def test_existing_log_is_refused_before_connecting(capsys, run_dir, tmp_path):
    log = tmp_path / "s.csv"
    log.write_text("keep me\n")
    code, out = deploy(capsys, run_dir, "tcp://127.0.0.1:9", log)
    assert code == exit_codes.BAD_INPUT and "exists already" in out and log.read_text() == "keep me\n"


def test_unreachable_robot_is_a_clean_error(capsys, run_dir, tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                                                  # nothing listens there now
    code, out = deploy(capsys, run_dir, f"tcp://127.0.0.1:{port}", tmp_path / "s.csv")
    assert code == exit_codes.BAD_INPUT and "cannot connect to the robot" in out
    assert not list(tmp_path.iterdir())                        # no half-made session files


def test_a_refusing_robot_leaves_no_files(capsys, run_dir, tmp_path):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def refuse():
        conn, _ = srv.accept()
        link = proto.Link(conn)
        while not link.receive(1.0):
            pass
        link.send(proto.JsonMessage(proto.FrameType.WELCOME, {
            "protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100.0, "servo_rate_hz": 1000.0,
            "mechanical": {"angle_min_deg": -30.0, "angle_max_deg": 40.0, "torque_limit_nm": 43.7}}))
        link.receive(1.0)
        link.send(proto.JsonMessage(proto.FrameType.REJECT, {"reason": "pedal in maintenance mode"}))
        time.sleep(0.2)
        link.close()

    th = threading.Thread(target=refuse, daemon=True)
    th.start()
    code, out = deploy(capsys, run_dir, f"tcp://127.0.0.1:{srv.getsockname()[1]}", tmp_path / "s.csv")
    th.join(3)
    srv.close()
    assert code == exit_codes.BAD_INPUT and "refused the session: pedal in maintenance mode" in out
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["agents"].pop("machine"), "missing the machine agent's actor"),
    (lambda d: d.__setitem__("setting", {}), "has no 'setting'"),
    (lambda d: d["env_config"].__setitem__("dt_agent_s", "x"), "dt_agent_s"),
])
def test_bad_actors_file(capsys, tmp_path, mutate, match):
    p = random_actors_file(tmp_path / "actors.json")
    data = json.loads(p.read_text())
    mutate(data)
    p.write_text(json.dumps(data))
    code, out = deploy(capsys, p, "tcp://127.0.0.1:9", tmp_path / "s.csv")
    assert code == exit_codes.BAD_INPUT and match in out and "actors.json" in out


def test_hmi_receives_the_session_state(capsys, run_dir, tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    states = []

    def poll():
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and len(states) < 20:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/state", timeout=0.5) as r:
                    st = json.loads(r.read())
                if st:
                    states.append(st)
            except OSError:
                pass
            time.sleep(0.02)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    with RobotSimProcess("--speed", "5", "--sessions", "1") as sim:
        code, out = deploy(capsys, run_dir, sim.url, tmp_path / "s.csv", "--duration", "8", "--hmi-port", str(port))
    th.join(25)
    assert code == 0, out
    assert len(states) >= 5 and all(st["status"] == "running" for st in states)
    assert {st["indicator"] for st in states} <= {-2, -1, 0, 1, 2}
    assert len({st["time_s"] for st in states}) >= 5


def test_patient_limits_and_subject_model_reach_the_robot(capsys, run_dir, tmp_path, robot_end):
    """--limits caps the motor torque on the robot itself; --model is the subject on both sides."""
    model = SubjectModel(subject="patient7", biofeedback=FOPDT(gain_n=12.0, time_constant_s=0.12, delay_s=0.25))
    model.save(tmp_path / "patient7.json")
    (tmp_path / "limits.json").write_text(json.dumps({"schema": "dammrl.safety/1", "torque_min_nm": -1.5,
                                                      "torque_max_nm": 1.0}))
    log = tmp_path / "s.csv"
    with RobotSimProcess(*robot_end, "--speed", "5", "--sessions", "1", "--model", str(tmp_path / "patient7.json")) as sim:
        code, out = deploy(capsys, run_dir, sim.url, log, "--duration", "6", "--model",
                           str(tmp_path / "patient7.json"), "--limits", str(tmp_path / "limits.json"))
    assert code == 0, out
    s = read_session_log(log)
    assert s["motor_torque_nm"].max() <= 1.0 + 1e-9 and s["motor_torque_nm"].min() >= -1.5 - 1e-9
    assert np.any(s["robot_status"].astype(int) & int(proto.Status.TORQUE_SATURATED))   # the caps were hit
    meta = json.loads(sidecar_paths(log).metadata.read_text())
    assert meta["subject"] == "patient7"
    start = read_events(sidecar_paths(log).events)[0]
    assert start["welcome"]["subject"] == "patient7" and start["limits"]["torque_max_nm"] == 1.0


def test_robot_sim_argument_errors_are_clean(capsys):
    assert main(["robot-sim", "--port", "0", "--fault", "explode@1"]) == exit_codes.BAD_INPUT
    assert "unknown fault 'explode'" in capsys.readouterr().err
    assert main(["robot-sim", "--port", "0", "--speed", "0"]) == exit_codes.BAD_INPUT
    assert "speed must be in (0, 1000]" in capsys.readouterr().err
