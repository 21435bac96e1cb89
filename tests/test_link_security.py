"""The authenticated link (issue 16, Build 3): a shared key, per-frame HMAC, loopback-only without a key.

Every test stays on loopback (127.0.0.0/8); the non-loopback refusals are checked on the policy
itself and before any connection is attempted.
"""

import math
import socket
import stat
import time

import pytest

from fuzz_link import BANKS, ControllerCase, RawClient, deploy_against_fake, key_for_tests
from robot_helpers import coach_actors_file
from submodels.errors import InputError
from workbench.cli import main
from workbench.robot import protocol as proto
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
from workbench import exit_codes
from workbench.robot.server import RobotSimOptions, RobotSimServer

pytestmark = pytest.mark.timeout(60)
KEY = key_for_tests()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    coach_actors_file(d / "actors.json", setting=3)
    return d


def key_file(tmp_path, key=KEY, mode=0o600):
    p = tmp_path / "robot.key"
    p.write_bytes(key + b"\n")
    p.chmod(mode)
    return p


def stop_of(items):
    return next((i.body["cause"] for i in items if isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.STOP),
                None)


def keyed_session(srv, key=KEY):
    client = RawClient(srv.url, key)
    assert client.hello().type == proto.FrameType.WELCOME
    assert client.configure(BANKS).type == proto.FrameType.READY
    return client


#: The longest wait for a condition a test waits on [s wall] (the tests wait for the condition, not a time).
PATIENCE_S = 30.0


def answer_until(client, n, items, extra=None):
    """Answer samples with commands until ``n`` were sent (``extra(sample)`` then runs once); the bytes sent."""
    sent = []
    deadline = time.monotonic() + PATIENCE_S
    while len(sent) < n and time.monotonic() < deadline:
        got = client.link.receive(0.02)
        items += got
        for s in (i for i in got if isinstance(i, proto.SensorFrame)):
            sent.append(client.command(s))
            if len(sent) == n and extra is not None:
                extra(s)
                break
    return sent


def collect(client, seconds, items, until=None):
    """Add what ``client`` receives for ``seconds`` [s wall] to ``items``; with ``until``, until ``until(items)``
    holds instead (at most :data:`PATIENCE_S`)."""
    deadline = time.monotonic() + (seconds if until is None else PATIENCE_S)
    try:
        while time.monotonic() < deadline and not (until is not None and until(items)):
            items += client.link.receive(0.02)
    except proto.LinkClosed:
        pass


# -- an authenticated session end to end -----------------------------------------------------------
def test_keyed_deploy_session_runs_end_to_end(capsys, run_dir, tmp_path, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=5.0), key=KEY) as srv:
        code = main(["deploy", str(run_dir), "--robot", srv.url, "--log", str(tmp_path / "s.csv"), "--duration", "2",
                     "--key-file", str(key_file(tmp_path))])
        srv.join(5)
    out = capsys.readouterr()
    assert code == 0, out.out + out.err
    assert "session finished: 200 samples" in out.out and srv.sessions[0].outcome == "finished"


def test_key_from_the_environment(run_dir, tmp_path, monkeypatch):
    monkeypatch.setenv(proto.KEY_ENV, KEY.decode())
    assert proto.load_session_key() == KEY
    result, robot = deploy_against_fake(run_dir / "actors.json", tmp_path / "s.csv",
                                        ControllerCase("none", None, 5, False), 30, session_key=proto.load_session_key())
    assert result.exit_code == 0 and result.rows == 30


# -- a wrong key: every frame rejected --------------------------------------------------------------
def test_wrong_key_is_refused_at_the_first_frame(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=3), key=KEY) as srv:
        for key, match in ((key_for_tests(), "authentication failed"), (None, "unauthenticated frame refused")):
            client = RawClient(srv.url, key)
            reply = client.hello()
            client.close()
            assert reply.type == proto.FrameType.REJECT and match in reply.body["reason"]
        client = keyed_session(srv)                          # the robot keeps serving the right key
        client.close()
    assert [s.outcome for s in srv.sessions][:2] == ["rejected", "rejected"]
    assert not any(s.configured for s in srv.sessions[:2])             # never configured: no drive, no latch


def test_deploy_with_a_wrong_key_is_refused(capsys, run_dir, tmp_path, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0), key=KEY) as srv:
        code = main(["deploy", str(run_dir), "--robot", srv.url, "--log", str(tmp_path / "s.csv"),
                     "--key-file", str(key_file(tmp_path, key_for_tests()))])
    assert code == exit_codes.BAD_INPUT and "authentication failed" in capsys.readouterr().err
    assert not (tmp_path / "s.csv").exists()


def test_keyed_client_and_keyless_robot_refuse_each_other(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=1)) as srv:
        client = RawClient(srv.url, KEY)
        reply = client.hello()
        client.close()
    assert reply.type == proto.FrameType.REJECT and "carries an authentication tag" in reply.body["reason"]


def test_forged_command_mid_session_stops_the_robot(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0), key=KEY) as srv:
        client = keyed_session(srv)
        items = []
        forger = proto.LinkAuth(key_for_tests(), "controller")
        forger.client_nonce, forger.server_nonce = client.link.auth.client_nonce, client.link.auth.server_nonce

        def forge(sample):
            frame = proto.CommandFrame(sample.seq, True, proto.MODE_TORQUE, torque_nm=20.0)
            client.link.send_bytes(proto.encode(frame, client.link.next_seq(), auth=forger))

        answer_until(client, 10, items, forge)
        collect(client, 0, items, until=stop_of)
        client.close()
    assert "authentication failed" in stop_of(items)
    assert all(not s.status & proto.Status.DRIVE_ENABLED or s.motor_torque_nm < 20.0 for s in items
               if isinstance(s, proto.SensorFrame))


# -- replayed frames ----------------------------------------------------------------------------------
def test_replayed_frame_within_a_session_is_rejected(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0), key=KEY) as srv:
        client = keyed_session(srv)
        items = []
        sent = answer_until(client, 10, items)
        client.link.send_bytes(sent[3])                       # a captured frame, byte for byte
        collect(client, 0, items, until=stop_of)
        client.close()
    assert "out of order" in stop_of(items)


def test_frame_captured_in_another_session_is_rejected(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=None), key=KEY) as srv:
        client = keyed_session(srv)
        captured = answer_until(client, 5, [])
        client.close()
        deadline = time.monotonic() + PATIENCE_S
        while srv.latched_stop is None and time.monotonic() < deadline:
            time.sleep(0.01)
        srv.operator_reset()
        client = keyed_session(srv)                            # HELLO seq 0, CONFIGURE seq 1: the next is seq 2
        items = []
        collect(client, 0.05, items)
        client.link.send_bytes(captured[0])                    # seq 2 of the first session
        collect(client, 0, items, until=stop_of)
        client.close()
    assert "authentication failed" in stop_of(items)


def test_decoder_rejects_tampered_reflected_and_foreign_frames():
    ctl, rob = proto.LinkAuth(KEY, "controller"), proto.LinkAuth(KEY, "robot")
    hello = proto.JsonMessage(proto.FrameType.HELLO, {"protocol": "dammrl.robot", "versions": [1], **ctl.hello_fields()})
    at_robot, at_ctl = proto.FrameDecoder(auth=rob), proto.FrameDecoder(auth=ctl)
    assert isinstance(at_robot.feed(proto.encode(hello, 0, auth=ctl))[0], proto.JsonMessage)
    welcome = proto.JsonMessage(proto.FrameType.WELCOME, {"version": 1, **rob.welcome_fields()})
    assert isinstance(at_ctl.feed(proto.encode(welcome, 0, auth=rob))[0], proto.JsonMessage)
    sample = proto.SensorFrame(0, 0.0, 0.0, 20.0, 20.0, 0.0, 0.0, 0.0, 5, 0, 0xFFFFFFFF)
    good = proto.encode(sample, 1, auth=rob)
    assert isinstance(at_ctl.feed(good)[0], proto.SensorFrame)
    tampered = bytearray(good)
    tampered[20] ^= 1
    body = bytes(tampered[:-20])
    tampered = body + proto.TRAILER.pack(__import__("zlib").crc32(body)) + bytes(good[-16:])   # CRC fixed up
    other = proto.LinkAuth(KEY, "controller")                  # the same key, another session's nonces
    other.server_nonce = rob.server_nonce
    cases = [(tampered, "authentication failed"), (proto.encode(sample, 2), "unauthenticated frame refused"),
             (proto.encode(sample, 3, auth=ctl), "authentication failed"),          # reflected: wrong direction
             (proto.encode(proto.CommandFrame(0, False), 4, auth=other), "authentication failed"),
             (good, "out of order")]
    for data, match in cases:
        (item,) = [i for i in at_ctl.feed(data) if isinstance(i, proto.Rejected)]
        assert match in item.reason and not item.fatal
    assert "carries an authentication tag" in proto.FrameDecoder().feed(good)[0].reason


def test_welcome_must_answer_this_hello():
    ctl = proto.LinkAuth(KEY, "controller")
    replayed = proto.JsonMessage(proto.FrameType.WELCOME, {"client_nonce": "00" * 16, "nonce": "11" * 16})
    assert "does not answer this session's HELLO" in ctl.observe(replayed)
    assert not ctl.established


# -- the policy: without a key, loopback only ------------------------------------------------------------
@pytest.mark.parametrize("host, allowed", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True),
                                           ("localhost", True), ("::ffff:127.0.0.1", True), ("10.0.0.5", False),
                                           ("192.168.1.20", False), ("2001:db8::1", False), ("0.0.0.0", False),
                                           ("robot.example", False)])
def test_without_a_key_only_loopback_is_allowed(host, allowed):
    if allowed:
        proto.require_key_for(host, None)
    else:
        with pytest.raises(InputError, match="not on loopback: it needs the shared session key"):
            proto.require_key_for(host, None)
    proto.require_key_for(host, KEY)                           # with the key, any address


def test_deploy_to_a_non_loopback_robot_without_a_key_is_refused_before_connecting(run_dir, tmp_path, monkeypatch):
    def no_connection(*a, **k):
        raise AssertionError("a connection was attempted")

    monkeypatch.setattr(socket, "create_connection", no_connection)
    actors, _ = load_actors(run_dir)
    with pytest.raises(InputError, match="10.255.0.1 is not on loopback") as err:
        DeployRuntime(actors, DeployConfig("tcp://10.255.0.1:5555", 1.0, tmp_path / "s.csv")).run()
    assert err.value.column == "key" and not (tmp_path / "s.csv").exists()


def test_robot_sim_off_loopback_needs_a_key():
    with pytest.raises(InputError, match="listening on 0.0.0.0 is not on loopback"):
        RobotSimServer(options=RobotSimOptions(host="0.0.0.0"))
    RobotSimServer(options=RobotSimOptions(host="0.0.0.0"), key=KEY)   # allowed with a key (not bound here)
    # the rest of 127.0.0.0/8 is loopback too
    with RobotSimServer(options=RobotSimOptions(host="127.0.0.2", speed=1.0)) as srv:
        assert srv.url.startswith("tcp://127.0.0.2:")
        client = RawClient(srv.url)
        assert client.hello().type == proto.FrameType.WELCOME
        client.close()


def test_key_file_must_be_private_and_long_enough(tmp_path, monkeypatch):
    monkeypatch.delenv(proto.KEY_ENV, raising=False)
    assert proto.load_session_key() is None
    assert proto.load_session_key(key_file(tmp_path)) == KEY
    with pytest.raises(InputError, match="accessible by other users"):
        proto.load_session_key(key_file(tmp_path, mode=stat.S_IRUSR | stat.S_IWUSR | stat.S_IRGRP))
    with pytest.raises(InputError, match="at least 16 are needed"):
        proto.load_session_key(key_file(tmp_path, key=b"short"))
    with pytest.raises(InputError, match="cannot read the session key"):
        proto.load_session_key(tmp_path / "missing.key")
    assert "LinkAuth(role='robot'" in repr(proto.LinkAuth(KEY, "robot")) and KEY.decode() not in repr(
        proto.LinkAuth(KEY, "robot"))
    assert math.isfinite(proto.TAG_BYTES)
