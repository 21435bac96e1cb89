"""Lab Streaming Layer: ``deploy --lsl``, ``robot-sim --lsl`` and ``redesign --lsl`` on loopback.

Every stream is resolved by its name and its source id (which holds the session file's or the
robot's unique name), so sessions of other test processes on this machine never mix in. LSL is
kept on 127.0.0.1 by ``tests/lsl_api.cfg`` (``LSLAPICFG``, set by ``tests/conftest.py``).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import uuid
from datetime import datetime, timezone

import numpy as np
import pytest

from identification.recording import load_recording
from rl import rewards
from rl.simulator import EnvConfig
from submodels.settings import load_setting
from workbench.cli import main
from workbench.robot import lsl as wlsl
from workbench.robot import protocol as proto
from workbench.robot.session_log import read_events, read_session_log, sidecar_paths
from workbench.session_spec import SessionSpec, check_spec, evaluate_session

from lsl_fixtures import LSL_API_CFG  # tests dir on sys.path
from robot_helpers import RobotSimProcess, coach_actors_file

pytestmark = pytest.mark.timeout(120)
SETTING = 3


@pytest.fixture(scope="module")
def pylsl():
    assert os.environ["LSLAPICFG"] == str(LSL_API_CFG)      # loopback only, before pylsl is imported
    return pytest.importorskip("pylsl")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    coach_actors_file(d / "actors.json", setting=SETTING)
    return d


def unique_log(tmp_path):
    """A session CSV whose name no other process on this machine uses (its streams' source ids hold it)."""
    return tmp_path / f"s-{os.getpid()}-{uuid.uuid4().hex[:8]}.csv"


class Consumer:
    """Inlets on streams resolved by name and source id, pulled on a thread until the end marker or a timeout."""

    def __init__(self, pylsl, streams: dict[str, str], *, until_marker: str | None = "session_end",
                 timeout_s: float = 30.0):
        self.pylsl, self.streams, self.until, self.timeout_s = pylsl, streams, until_marker, timeout_s
        self.values = {n: [] for n in streams}
        self.stamps = {n: [] for n in streams}
        self.infos: dict = {}
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _open(self):
        inlets = {}
        for name, source_id in self.streams.items():
            found = self.pylsl.resolve_bypred(f"name='{name}' and source_id='{source_id}'", 1, 45.0)
            assert found, f"LSL stream {name} ({source_id}) not found"
            inlet = self.pylsl.StreamInlet(found[0], max_buflen=60)   # keeps what it received when the outlet goes
            inlet.open_stream(10.0)
            self.infos[name] = inlet.info(5.0)
            inlets[name] = inlet
        return inlets

    def _pull(self, inlets) -> int:
        got = 0
        for name, inlet in inlets.items():
            chunk, stamps = inlet.pull_chunk(timeout=0.02)
            self.values[name].extend(chunk)
            self.stamps[name].extend(stamps)
            got += len(stamps)
        return got

    def _run(self) -> None:
        try:
            inlets = self._open()
            self.ready.set()
            deadline = time.monotonic() + self.timeout_s
            while time.monotonic() < deadline and not self.stop.is_set() and not self._ended():
                self._pull(inlets)
            quiet_since = time.monotonic()                    # then what is still on its way, until 0.5 s of quiet
            while time.monotonic() - quiet_since < 0.5 and time.monotonic() < deadline:
                if self._pull(inlets):
                    quiet_since = time.monotonic()
        except BaseException as exc:                          # reported by join()
            self.error = exc
            self.ready.set()

    def _ended(self) -> bool:
        if self.until is None:
            return False
        return any(json.loads(v[0])["event"] == self.until for v in self.values.get(wlsl.MARKERS_STREAM, []))

    def join(self, stop: bool = False):
        if stop:
            self.stop.set()
        self.thread.join(self.timeout_s + 3 * 45.0 + 10)          # pulling, after resolving every stream
        assert not self.thread.is_alive(), "the LSL consumer did not finish"
        if self.error is not None:
            raise self.error
        return self

    def markers(self) -> list[dict]:
        return [json.loads(v[0]) for v in self.values[wlsl.MARKERS_STREAM]]


def session_streams(log) -> dict[str, str]:
    src = f"dammrl-deploy:{log.name}"
    return {wlsl.PEDAL_STREAM: f"{src}:pedal", wlsl.DECISIONS_STREAM: f"{src}:decisions",
            wlsl.MARKERS_STREAM: f"{src}:markers"}


def deployed_with_lsl(pylsl, capsys, run_dir, log, sim_args, duration_s):
    """``deploy --lsl --lsl-wait`` against a robot-sim child, with a consumer on the three streams."""
    with RobotSimProcess(*sim_args, stderr_path=log.with_suffix(".sim.err")) as sim:
        consumer = Consumer(pylsl, session_streams(log))
        code = main(["deploy", str(run_dir), "--robot", sim.url, "--log", str(log), "--duration", str(duration_s),
                     "--lsl", "--lsl-wait", "45"])
    out = capsys.readouterr()
    consumer.join()
    return code, out.out + out.err, consumer


def channels_of(info) -> list[tuple[str, str, str]]:
    ch = info.desc().child("channels").child("channel")
    out = []
    while not ch.empty():
        out.append((ch.child_value("label"), ch.child_value("unit"), ch.child_value("type")))
        ch = ch.next_sibling()
    return out


def check_pedal_stream(consumer, s) -> None:
    """Every logged row on ``dammrl-pedal``: same count, values equal at the CSV's precision, same time."""
    vals = np.array(consumer.values[wlsl.PEDAL_STREAM])
    stamps = np.array(consumer.stamps[wlsl.PEDAL_STREAM])
    assert vals.shape == (s.n_rows, len(wlsl.PEDAL_CHANNELS))
    assert np.array_equal(stamps, s["lsl_time_s"])                # the CSV prints them to the microsecond
    for j, ch in enumerate(wlsl.PEDAL_CHANNELS):
        if ch.label in s.columns:
            printed = np.array([float("%.10g" % v) for v in vals[:, j]])
            assert np.array_equal(printed, s[ch.label]), ch.label
    dp = s["front_pressure_n"] - s["back_pressure_n"]
    np.testing.assert_allclose(vals[:, 7], dp, rtol=0, atol=1e-7)


def expected_rewards(s, rows, setting):
    """The reward terms (eqs. 2-5) of the windows after each decision, rebuilt from the CSV."""
    k = EnvConfig().reward_window
    pos = np.full(k, s["pedal_angle_deg"][0])
    ref = np.full(k, s["ref_angle_deg"][0])
    ind = np.zeros(k)
    w = setting.reward
    out = []
    for n, r in enumerate(rows):
        if n > 0:
            pos, ref = np.append(pos[1:], s["pedal_angle_deg"][r]), np.append(ref[1:], s["ref_angle_deg"][r])
            ind = np.append(ind[1:], s["human_action"][rows[n - 1]] - 2)
        r_m, r_c, r_e = rewards.tracking_penalty(pos, ref), rewards.comfort_penalty(pos), rewards.effort_reward(ind)
        total = rewards.combined_reward(r_m, r_c, r_e, w.tracking, w.comfort, w.effort, s["est_velocity_deg_s"][r],
                                        w.speed)
        out.append((r_m, r_c, r_e, total))
    return np.array(out)


def test_deploy_streams_every_logged_sample(pylsl, capsys, run_dir, tmp_path):
    log = unique_log(tmp_path)
    t_before = datetime.now(timezone.utc)
    code, out, consumer = deployed_with_lsl(pylsl, capsys, run_dir, log, ("--speed", "5", "--sessions", "1"), 3)
    assert code == 0, out
    s = read_session_log(log)
    assert s.n_rows == 300
    check_pedal_stream(consumer, s)
    # decisions: one per decision period, at the row it was taken, with that row's actions
    rows = np.flatnonzero(np.round(s["time_s"] / 0.01).astype(int) % 10 == 0)
    dec = np.array(consumer.values[wlsl.DECISIONS_STREAM])
    assert dec.shape == (30, len(wlsl.DECISION_CHANNELS)) and len(rows) == 30
    assert np.array_equal(consumer.stamps[wlsl.DECISIONS_STREAM], s["lsl_time_s"][rows])
    assert np.array_equal(dec[:, 0], s["human_action"][rows] - 2)
    assert np.array_equal(dec[:, 1], s["machine_action"][rows])
    np.testing.assert_allclose(dec[:, 2:], expected_rewards(s, rows, load_setting(SETTING)), rtol=1e-7, atol=1e-6)
    assert len(set(dec[:, 0])) >= 2                                       # the indicator changed
    # markers: start, every indicator change at its decision, end
    marks, stamps = consumer.markers(), consumer.stamps[wlsl.MARKERS_STREAM]
    assert marks[0]["event"] == "session_start" and marks[0]["session_file"] == log.name
    assert marks[-1] == {"event": "session_end", "outcome": "finished", "rows": 300, "exit_code": 0}
    assert stamps[0] < s["lsl_time_s"][0] and stamps[-1] > s["lsl_time_s"][-1]
    changes = [(t, int(v)) for t, v, before in zip(s["lsl_time_s"][rows], dec[:, 0], np.r_[0, dec[:-1, 0]])
               if v != before]
    assert [(t, m["indicator"]) for t, m in zip(stamps, marks) if m["event"] == "indicator"] == changes
    assert {m["event"] for m in marks} == {"session_start", "indicator", "session_end"}
    # stream descriptions (XDF meta-data) and the absolute start time of the log
    info = consumer.infos[wlsl.PEDAL_STREAM]
    assert (info.type(), info.channel_count(), info.nominal_srate()) == ("MoCap", 9, 100.0)
    assert channels_of(info) == [(c.label, c.unit, c.type) for c in wlsl.PEDAL_CHANNELS]
    assert channels_of(consumer.infos[wlsl.DECISIONS_STREAM]) == [(c.label, c.unit, c.type)
                                                                  for c in wlsl.decision_channels("deg")]
    sess = info.desc().child("session")
    assert (sess.child_value("subject"), sess.child_value("setting"), sess.child_value("session_file")) == \
        ("default", str(SETTING), log.name)
    assert sess.child_value("run").endswith("actors.json")
    side = json.loads(sidecar_paths(log).metadata.read_text())
    meta = side["session"]
    start = datetime.fromisoformat(meta["start_utc"])
    assert start.utcoffset().total_seconds() == 0 and 0 <= (start - t_before).total_seconds() < 30
    assert meta["start_lsl_time_s"] < s["lsl_time_s"][0] < meta["start_lsl_time_s"] + 30
    assert read_events(sidecar_paths(log).events)[0]["start_utc"] == meta["start_utc"]
    # the recording format's start_time_utc: the time_s = 0 sample, through the clock pair
    first = datetime.fromisoformat(side["start_time_utc"])
    assert side["start_time_utc"].endswith("Z")
    assert abs((first - start).total_seconds() - (s["lsl_time_s"][0] - meta["start_lsl_time_s"])) < 2e-6
    assert load_recording(log).n_samples == 300                       # the loader takes the sidecar


def test_trip_is_a_marker_with_its_cause(pylsl, capsys, run_dir, tmp_path):
    log = unique_log(tmp_path)
    code, out, consumer = deployed_with_lsl(pylsl, capsys, run_dir, log,
                                            ("--speed", "5", "--sessions", "1", "--fault", "deadman@1.0"), 10)
    assert code == 3 and "PROTECTIVE STOP (deadman)" in out, out
    s = read_session_log(log)
    check_pedal_stream(consumer, s)                                # the trip's own row included
    marks, stamps = consumer.markers(), consumer.stamps[wlsl.MARKERS_STREAM]
    trips = [(t, m) for t, m in zip(stamps, marks) if m["event"] == "trip"]
    assert len(trips) == 1
    t_trip, trip = trips[0]
    summary = json.loads(sidecar_paths(log).summary.read_text())["trip"]
    assert trip["check"] == "deadman" and trip["cause"] == summary["cause"] and "dead-man" in trip["cause"]
    assert trip["drive_disabled_confirmed"] is True and trip["robot_time_s"] == summary["robot_time_s"]
    assert t_trip >= s["lsl_time_s"][-1]
    assert marks[-1]["event"] == "session_end" and marks[-1]["outcome"] == "protective_stop"


def test_robot_sim_publishes_its_true_state(pylsl, capsys, run_dir, tmp_path):
    log = unique_log(tmp_path)
    with RobotSimProcess("--lsl", "--speed", "5", "--sessions", "1", stderr_path=tmp_path / "sim.err") as sim:
        port = proto.parse_robot_url(sim.url)[1]
        consumer = Consumer(pylsl, {wlsl.SIM_TRUTH_STREAM: f"dammrl-robot-sim:{port}:truth"}, until_marker=None)
        assert consumer.ready.wait(20) and consumer.error is None
        code = main(["deploy", str(run_dir), "--robot", sim.url, "--log", str(log), "--duration", "2"])
    assert code == 0, capsys.readouterr()
    consumer.join(stop=True)
    info = consumer.infos[wlsl.SIM_TRUTH_STREAM]
    assert channels_of(info) == [(c.label, c.unit, c.type) for c in wlsl.SIM_TRUTH_CHANNELS]
    truth = np.array(consumer.values[wlsl.SIM_TRUTH_STREAM])
    sent = np.array(consumer.stamps[wlsl.SIM_TRUTH_STREAM])
    s = read_session_log(log)
    index = {round(t, 6): i for i, t in enumerate(truth[:, 0])}
    at = np.array([index[round(t, 6)] for t in s["time_s"]])        # every logged sample was sent, and streamed
    # the true angle under the encoder's noise and 16384-count quantisation; the applied torque exactly
    assert np.max(np.abs(truth[at, 1] - s["pedal_angle_deg"])) < 0.1
    assert np.array_equal([float("%.10g" % v) for v in truth[at, 3]], s["motor_torque_nm"])
    assert np.array_equal(truth[at, 7], (s["robot_status"].astype(int) & int(proto.Status.DRIVE_ENABLED)) > 0)
    # one clock on both sides: without --lsl lsl_time_s is CLOCK_MONOTONIC, LSL's local_clock on Linux,
    # so each sample is received (lsl_time_s) after the robot sent it (its truth timestamp)
    lag = s["lsl_time_s"] - sent[at]
    assert lag.min() >= -1e-6 and np.median(lag) < 0.05


def test_redesign_check_publishes_the_verdict(pylsl, capsys, run_dir, tmp_path):
    log = unique_log(tmp_path)
    with RobotSimProcess("--speed", "5", "--sessions", "1") as sim:
        assert main(["deploy", str(run_dir), "--robot", sim.url, "--log", str(log), "--duration", "3"]) == 0
    consumer = Consumer(pylsl, {wlsl.MARKERS_STREAM: f"dammrl-redesign:{log.name}:markers"},
                        until_marker="spec_verdict")
    code = main(["redesign", str(log), "--subject", "default", "--check-only", "--lsl", "--lsl-wait", "45"])
    consumer.join()
    spec = SessionSpec.load()
    chk = check_spec(evaluate_session(log, spec), spec)
    assert code == (0 if chk.passed else 1)
    (mark,) = consumer.markers()
    assert mark == {"event": "spec_verdict", "stage": "session", "session": log.name, "passed": chk.passed,
                    "items": [i.to_dict() for i in chk.items]}


@pytest.mark.parametrize("argv", [["deploy", "RUN", "--robot", "tcp://127.0.0.1:9", "--log", "LOG", "--lsl"],
                                  ["robot-sim", "--port", "0", "--lsl"],
                                  ["redesign", "LOG", "--subject", "x", "--check-only", "--lsl"]])
def test_lsl_without_the_extra_names_it(argv, run_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pylsl", None)                # as if pylsl were not installed
    log = tmp_path / "s.csv"
    code = main([str(run_dir) if a == "RUN" else str(log) if a == "LOG" else a for a in argv])
    err = capsys.readouterr().err
    # before anything else: no robot contacted (that error would name it), no server started (it would
    # serve on), nothing made
    assert code == 2 and "pip install 'dammrl-workbench[lsl]'" in err and "pylsl" in err, err
    assert "127.0.0.1:9" not in err and not list(tmp_path.iterdir())


def test_outlets_wait_for_consumers_and_time_out(pylsl):
    streams = wlsl.SessionStreams(subject="s", setting=1, run="r", session_file=f"w-{uuid.uuid4().hex}.csv",
                                  sensor_rate_hz=100.0, decision_rate_hz=10.0)
    t0 = time.monotonic()
    assert streams.wait_for_consumers(0.2) is False        # returned: it timed out (a load may make it later)
    assert time.monotonic() - t0 >= 0.15                   # after waiting
    streams.close()


def test_marker_text_is_one_json_object():
    assert wlsl.marker_text("trip", check="deadman", value=float("nan")) == \
        '{"event":"trip","check":"deadman","value":"nan"}'
