"""``workbench robot-check``: it passes against robot-sim (with and without a session key) and fails,
naming the check, against robot ends with one rule broken each (subclasses of the Python robot-sim)."""

import dataclasses
import math
import os
import signal
import zlib

import pytest

from robot_helpers import command_main
from workbench import exit_codes
from workbench.commands import robot_check
from workbench.robot import protocol as proto
from workbench.robot import server as server_module
from workbench.robot.check import check_names, echo_problems, run_checks, welcome_problems
from workbench.robot.check_link import CheckOptions
from workbench.robot.server import RobotSimServer

pytestmark = pytest.mark.timeout(180)

KEY = b"robot-check test key, 32 bytes!!"
#: A generous margin on every time bound: the tests run on a loaded machine.
MARGIN_S = 1.0


def make_server(cls=RobotSimServer, *, key=None, max_ack_lag_s=2.0, **kw) -> RobotSimServer:
    """The robot end under test (the one place where the tests construct a server).

    The acknowledgement-lag limit is 2 s, so that with the 1 s margin a robot whose heartbeats
    fed its watchdog could still be told apart (``watchdog.heartbeats``). ``kw``: :class:`RobotSimOptions` fields.
    """
    from submodels.plant import PedalParams
    from workbench.robot.server import RobotLimits, RobotSimOptions

    options = RobotSimOptions(**{"speed": 1.0, "sessions": None, **kw})
    return cls(limits=RobotLimits.for_plant(PedalParams(), max_ack_lag_s=max_ack_lag_s), options=options, key=key)


def check(srv, *only, key=None, mode="bench", reset=True, **kw):
    lines = []
    options = CheckOptions(srv.url, key=key, mode=mode, margin_s=MARGIN_S, only=only,
                           reset=(lambda cause: srv.operator_reset()) if reset else None, **kw)
    checker = run_checks(options, lines.append)
    return {r.name: r for r in checker.results}, lines


def cli(argv, capsys):
    rc = command_main(robot_check, "robot-check", argv)
    return rc, capsys.readouterr()


# -- against robot-sim: every check passes ---------------------------------------------------------
def test_passes_against_robot_sim_through_the_command_line(capsys):
    """Bench mode, no key; the latched stops are reset by --reset-command (SIGUSR1 to this process)."""
    with make_server() as srv:
        old = signal.signal(signal.SIGUSR1, lambda *_: srv.operator_reset())
        try:
            rc, out = cli([srv.url, "--mode", "bench", "--margin", str(MARGIN_S),
                           "--reset-command", f"kill -USR1 {os.getpid()}"], capsys)
        finally:
            signal.signal(signal.SIGUSR1, old)
    lines = out.out.splitlines()
    assert lines[0].startswith(f"robot-check {srv.url}: bench mode") and "(simulated)" in lines[2]
    verdicts = {ln.split()[1]: ln.split()[0] for ln in lines if ln[:4] in ("PASS", "FAIL", "SKIP")}
    expected = set(check_names()) - {"auth.untagged", "auth.wrong_key", "auth.replay_other_session"}
    assert set(verdicts) == expected
    assert set(verdicts.values()) == {"PASS"}, [ln for ln in lines if not ln.startswith("PASS")]
    assert rc == exit_codes.OK and lines[-1].startswith(f"robot-check: {len(expected)} passed, 0 failed")
    assert srv.latched_stop is None                       # reset once more at the end


def test_passes_against_robot_sim_with_a_session_key_in_drive_off_mode():
    with make_server(key=KEY) as srv:
        results, lines = check(srv, key=KEY, mode="drive-off")
    assert {n for n, r in results.items() if r.outcome == "FAIL"} == set(), lines
    skipped = {n for n, r in results.items() if r.outcome == "SKIP"}
    assert skipped == {"command.machine_gains", "command.human_gains", "command.reference_time",
                       "command.reference_velocity", "command.reference_acceleration", "command.torque_caps"}
    assert all("needs --mode bench" in results[n].got for n in skipped)
    for name in ("auth.untagged", "auth.wrong_key", "auth.replay_other_session", "echo", "watchdog.heartbeats"):
        assert results[name].outcome == "PASS"
    assert "auth.tagged" not in results                  # a check of unkeyed robots


def test_without_an_operator_reset_the_latching_checks_are_skipped_with_the_reason():
    with make_server() as srv:
        results, lines = check(srv, "stop", "latched", "command.bad_crc", reset=False)
        assert srv.latched_stop is not None               # the robot was left latched
    assert [results[n].outcome for n in ("stop.controller", "latched", "latched.reset", "command.bad_crc")] == \
        ["PASS", "PASS", "SKIP", "SKIP"]
    assert "no operator reset available" in results["latched.reset"].got
    assert "no operator reset available" in results["command.bad_crc"].got


def test_a_robot_that_is_not_simulated_is_checked_only_with_yes(capsys, monkeypatch):
    monkeypatch.setattr(server_module, "ROBOT_NAME", "M1 ankle robot, lab 3")
    with make_server() as srv:
        rc, out = cli([srv.url, "--check", "version"], capsys)
        assert rc == exit_codes.USAGE and "run again with --yes" in out.err
        assert [ln.split()[1] for ln in out.out.splitlines() if ln.startswith("PASS")] == ["handshake"]
        rc, out = cli([srv.url, "--check", "version", "--yes"], capsys)
    assert rc == exit_codes.OK and "not simulated, --yes given" in out.out
    assert "PASS  version.none_common" in out.out


def test_command_line_errors_name_the_option(capsys):
    rc, out = cli(["tcp://127.0.0.1:9", "--check", "nosuch"], capsys)
    assert rc in (exit_codes.USAGE, exit_codes.BAD_INPUT) and "no such check: nosuch" in out.err
    rc, out = cli(["--list"], capsys)
    assert rc == exit_codes.OK and out.out.split() == check_names()
    assert len(set(check_names())) == len(check_names())
    rc, out = cli(["tcp://10.0.0.1:9"], capsys)                   # no key: loopback only, refused before connecting
    assert rc in (exit_codes.USAGE, exit_codes.BAD_INPUT) and "not on loopback" in out.err
    rc, out = cli(["tcp://127.0.0.1:1"], capsys)                  # nothing listens: the handshake fails
    assert rc == exit_codes.CHECK_FAILED and "FAIL  handshake" in out.out and "cannot connect" in out.out


def test_a_robot_that_goes_away_fails_the_remaining_checks_without_a_crash():
    srv = make_server().start()
    lines = []
    checker = run_checks(CheckOptions(srv.url, only=("version", "frame.bad_crc")), lines.append,
                         confirm=lambda welcome: srv.stop() or True)      # the robot goes after the handshake
    outcomes = {r.name: r.outcome for r in checker.results}
    assert outcomes == {"handshake": "PASS", "version.none_common": "FAIL", "frame.bad_crc": "FAIL"}
    assert all("cannot connect" in r.got for r in checker.results[1:]), lines


# -- robot ends with one rule broken: the check that tests it fails, naming it -----------------------
class _LooseTorque(RobotSimServer):
    """Accepts a CONFIGURE loosening its torque limits (quietly clamps them)."""

    def _parse_configure(self, msg):
        lim = self.limits
        tmax, tmin = (lim.torque_max_nm if msg.torque_max_nm is None else msg.torque_max_nm,
                      lim.torque_min_nm if msg.torque_min_nm is None else msg.torque_min_nm)
        msg = dataclasses.replace(msg, torque_max_nm=min(tmax, lim.torque_max_nm),
                                  torque_min_nm=max(tmin, lim.torque_min_nm))
        return super()._parse_configure(msg)


class _NoWatchdog(RobotSimServer):
    """Ignores its command watchdog."""

    def _parse_configure(self, msg):
        cfg, extra = super()._parse_configure(msg)
        return cfg, {**extra, "link_timeout_s": 1e9}


class _NoCrcDecoder(proto.FrameDecoder):
    def _frame(self, ftype, seq, body, crc, tag):
        return super()._frame(ftype, seq, body, zlib.crc32(body), tag)


class _AcceptsBadCrc(RobotSimServer):
    """Never checks a frame's CRC."""

    def _serve_session(self, link, sess, seed):
        link.decoder = _NoCrcDecoder(link.decoder.max_payload_bytes, auth=link.auth)
        return super()._serve_session(link, sess, seed)


class _UnconfiguredGains(RobotSimServer):
    """Applies commands whatever gains they carry."""

    def _check_command(self, cmd, cfg):
        return None


class _NeverLatches(RobotSimServer):
    """Forgets its protective stop when the session ends."""

    def _end_served(self, link, sess, index):
        super()._end_served(link, sess, index)
        self.latched_stop = None


class _AcceptsUntaggedDecoder(proto.FrameDecoder):
    def _auth_fault(self, ftype, seq, body, tag):
        return None if tag is None else super()._auth_fault(ftype, seq, body, tag)


class _AcceptsUntagged(RobotSimServer):
    """Takes untagged frames on a keyed link."""

    def _serve_session(self, link, sess, seed):
        link.decoder = _AcceptsUntaggedDecoder(link.decoder.max_payload_bytes, auth=link.auth)
        return super()._serve_session(link, sess, seed)


@pytest.mark.parametrize("cls, kw, only, failing", [
    (_LooseTorque, {}, ("limits",), {"limits.torque_max_nm", "limits.torque_min_nm"}),
    (_NoWatchdog, {"max_ack_lag_s": 5.0}, ("watchdog",), {"watchdog.silence", "watchdog.heartbeats"}),
    (_AcceptsBadCrc, {}, ("frame.bad_crc", "command.bad_crc"), {"frame.bad_crc", "command.bad_crc"}),
    (_UnconfiguredGains, {}, ("command.machine_gains", "command.human_gains"),
     {"command.machine_gains", "command.human_gains"}),
    (_NeverLatches, {}, ("stop", "latched"), {"latched"}),
    (_AcceptsUntagged, {"key": KEY}, ("auth",), {"auth.untagged"}),
], ids=["loosened-torque-limit", "no-watchdog", "bad-crc-accepted", "unconfigured-gains", "never-latches",
        "untagged-accepted"])
def test_a_broken_rule_fails_the_check_that_tests_it(cls, kw, only, failing):
    with make_server(cls, **kw) as srv:
        results, lines = check(srv, *only, key=kw.get("key"))
    assert {n for n, r in results.items() if r.outcome == "FAIL"} == failing, lines
    assert all(r.outcome == "PASS" for n, r in results.items() if n not in failing), lines
    for name in failing:
        assert any(ln.startswith(f"FAIL  {name} ") for ln in lines)


class _FedByHeartbeats(server_module._ServoLoop):
    """Its command watchdog is fed by heartbeats too."""

    def _take(self, items, arrival_robot):
        if any(isinstance(i, proto.Heartbeat) for i in items):
            self.st.last_rx_s = proto.now_s()
        return super()._take(items, arrival_robot)


class _WrongEcho(server_module._ServoLoop):
    """Reports a command sequence number it never received."""

    def _apply_commands_due(self, t_j):
        super()._apply_commands_due(t_j)
        if self.st.cmd_seq != 0xFFFFFFFF:
            self.st.cmd_seq = (self.st.cmd_seq + 100_000) & 0xFFFFFFFF


@pytest.mark.parametrize("loop, only, failing", [
    (_FedByHeartbeats, ("watchdog",), {"watchdog.heartbeats"}),
    (_WrongEcho, ("echo",), {"echo"}),
], ids=["heartbeats-feed-the-watchdog", "wrong-echo"])
def test_a_broken_servo_loop_fails_the_check_that_tests_it(monkeypatch, loop, only, failing):
    monkeypatch.setattr(server_module, "_ServoLoop", loop)
    with make_server() as srv:
        results, lines = check(srv, *only)
    assert {n for n, r in results.items() if r.outcome == "FAIL"} == failing, lines
    assert all(r.outcome == "PASS" for n, r in results.items() if n not in failing), lines
    assert all(n == "handshake" or n.split(".")[0] in only for n in results)        # only what was selected


def test_the_command_line_exit_code_of_a_failed_check(capsys):
    with make_server(_LooseTorque) as srv:
        rc, out = cli([srv.url, "--check", "limits.torque_max_nm", "--margin", str(MARGIN_S)], capsys)
    assert rc == exit_codes.CHECK_FAILED
    assert "FAIL  limits.torque_max_nm" in out.out and "READY: the robot accepted it" in out.out
    assert out.out.splitlines()[-1] == "robot-check: 1 passed, 1 failed, 0 skipped; failed: limits.torque_max_nm"


# -- the verdicts on hand-made frames ---------------------------------------------------------------
def _sample(seq, command_seq, indicator=0):
    return proto.SensorFrame(seq, 0.01 * seq, 0, 0, 0, 0, 0, 0, 0, indicator, command_seq)


def test_echo_problems_on_hand_made_samples():
    sent = {3: 0, 4: 2, 5: 1}
    good = [_sample(0, 0xFFFFFFFF), _sample(1, 3), _sample(2, 4, 2), _sample(3, 4, 2), _sample(4, 5, 1)]
    assert echo_problems(good, sent) == []
    assert echo_problems(good[:1], sent) == ["no sample echoes a command"]
    assert "not sent" in echo_problems([_sample(0, 9)], sent)[0]
    assert "went back" in echo_problems([_sample(0, 5, 1), _sample(1, 4, 2)], sent)[0]
    assert "asked for 2" in echo_problems([_sample(0, 4, 0)], sent)[0]
    assert "no command after" in echo_problems([_sample(0, 3), _sample(1, 0xFFFFFFFF)], sent)[0]
    assert "before any command" in echo_problems([_sample(0, 0xFFFFFFFF, 1)], sent)[0]


def test_welcome_problems_name_what_is_missing():
    limits = {"angle_min_deg": -30.0, "angle_max_deg": 40.0, "torque_min_nm": -43.7, "torque_max_nm": 43.7,
              "speed_limit_deg_s": 150.0, "link_timeout_s": 0.25, "max_ack_lag_s": 0.5}
    good = {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100.0, "servo_rate_hz": 1000.0,
            "modes": ["selection"], "mechanical": {"angle_min_deg": -30, "angle_max_deg": 40, "torque_limit_nm": 43.7},
            "limits": limits, "authenticated": False}
    assert welcome_problems(good, keyed=False) == []
    assert welcome_problems(good, keyed=True) == ["authenticated False on a link with a key"]
    assert welcome_problems({**good, "sensor_rate_hz": math.nan}, keyed=False) == ["sensor_rate_hz nan"]
    broken = {**good, "limits": {k: v for k, v in limits.items() if k != "max_ack_lag_s"}}
    assert "limits lacks one of" in welcome_problems(broken, keyed=False)[0]
    assert "modes" in welcome_problems({**good, "modes": ["torque"]}, keyed=False)[0]
    assert "limits lacks one of" in welcome_problems({**good, "limits": {**limits, "link_timeout_s": 10 ** 400}},
                                                     keyed=False)[0]


def test_the_checks_configure_is_a_valid_safe_configure():
    from workbench.robot import check_link
    from workbench.robot.protocol.messages import Configure

    limits = {"angle_min_deg": -30.0, "angle_max_deg": 40.0, "torque_min_nm": -43.7, "torque_max_nm": 43.7,
              "speed_limit_deg_s": 150.0, "link_timeout_s": 0.25, "max_ack_lag_s": 0.5}
    body = check_link.configure_body(limits, torque_cap_nm=2.0)
    assert (body["torque_min_nm"], body["torque_max_nm"], body["human_torque_limit_nm"]) == (-2.0, 2.0, 2.0)
    assert body["machine_pid"] == [[0.0, 0.0, 0.0]] * 2 and body["human_pd"] == [[0.0, 0.0]] * 2
    assert body["dp_max_n"] == check_link.DP_MAX_N > 0 and body["tracking_time_constant_s"] == 0.1
    assert Configure.from_dict(body).to_dict() == body              # the protocol's typed CONFIGURE accepts it
