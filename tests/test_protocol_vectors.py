"""Golden vectors and JSON Schemas of the robot protocol (docs/protocol.md, *Test vectors and schemas*).

The vectors are checked against an independent transcription of the spec (zlib's CRC-32 and
``hmac`` over the bytes, the key derivation typed from the doc), the Python codec must decode and
re-encode every one, the committed files must equal what ``scripts/protocol_vectors.py`` writes,
and every message the Python ends send in real sessions must validate against its schema; bodies
the typed messages refuse, the schemas refuse too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import importlib.util
import json
import zlib
from pathlib import Path

import jsonschema
import pytest

from fuzz_link import BANKS, RawClient
from robot_helpers import coach_actors_file
from submodels.errors import ConfigError
from workbench.robot import protocol as proto
from workbench.robot.protocol import vectors as vec
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
from workbench.robot.server import RobotSimOptions, RobotSimServer

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[1]
VECTORS = json.loads((ROOT / "docs" / "protocol-vectors.json").read_text())
SCHEMAS = {t: json.loads((ROOT / "docs" / "schemas" / f"{t.name.lower()}.schema.json").read_text())
           for t in proto.MESSAGES}


def validator(ftype: proto.FrameType) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(SCHEMAS[ftype])


def spec_key(direction: str, phase: str) -> bytes:
    """K(dir, phase) as docs/protocol.md writes it, with the nonces' 16 raw bytes."""
    key = bytes.fromhex(VECTORS["key_hex"])
    cn = bytes.fromhex(VECTORS["client_nonce_hex"]) if phase in ("welcome", "session") else b""
    sn = bytes.fromhex(VECTORS["server_nonce_hex"]) if phase == "session" else b""
    label = b"dammrl.robot/1|" + direction.encode() + b"|" + phase.encode() + b"|" + cn + b"|" + sn
    return hmac.new(key, label, hashlib.sha256).digest()


# -- the vectors --------------------------------------------------------------------------------
def test_vectors_file_has_the_documented_layout():
    assert VECTORS["schema"] == "dammrl.robot-vectors/1"
    assert len(VECTORS["client_nonce_hex"]) == len(VECTORS["server_nonce_hex"]) == 32
    assert {(k["direction"], k["phase"]) for k in VECTORS["derived_keys"]} == \
        {(d, p) for d in ("c2r", "r2c") for p in ("hello", "welcome", "session")}
    covered = {(f["type"], f["authenticated"]) for f in VECTORS["frames"]}
    assert covered == {(t.name, a) for t in proto.FrameType for a in (False, True)}   # every type, both ways
    for f in VECTORS["frames"]:
        assert set(f) == {"name", "type", "type_byte", "seq", "authenticated", "direction", "phase", "payload_hex",
                          "frame_hex"}
        assert f["type_byte"] == proto.FrameType[f["type"]] | (0x80 if f["authenticated"] else 0)
        assert (f["phase"] is None) == (not f["authenticated"])
    configure = next(f for f in VECTORS["frames"] if f["type"] == "CONFIGURE")
    body = json.loads(bytes.fromhex(configure["payload_hex"]))
    assert body["dp_max_n"] == 50.0 and body["tracking_time_constant_s"] == 0.1


def test_derived_keys_follow_the_documented_formula():
    for k in VECTORS["derived_keys"]:
        assert k["key_hex"] == spec_key(k["direction"], k["phase"]).hex(), k
    # the HELLO key by hand: both nonces empty, the separators kept
    hello = hmac.new(bytes.fromhex(VECTORS["key_hex"]), b"dammrl.robot/1|c2r|hello||", hashlib.sha256).hexdigest()
    assert hello == VECTORS["derived_keys"][0]["key_hex"]


@pytest.mark.parametrize("f", VECTORS["frames"], ids=[f["name"] for f in VECTORS["frames"]])
def test_every_vector_is_a_valid_frame_by_the_spec(f):
    data, payload = bytes.fromhex(f["frame_hex"]), bytes.fromhex(f["payload_hex"])
    n = len(payload)
    assert data[:2] == b"DM" and data[2] == 1 and data[3] == f["type_byte"]
    assert int.from_bytes(data[4:6], "big") == n and int.from_bytes(data[6:10], "big") == f["seq"]
    assert data[10:10 + n] == payload
    assert int.from_bytes(data[10 + n:14 + n], "big") == zlib.crc32(data[:10 + n])
    if f["authenticated"]:
        tag = hmac.new(spec_key(f["direction"], f["phase"]), data[:10 + n], hashlib.sha256).digest()[:16]
        assert data[14 + n:] == tag and len(data) == 30 + n
    else:
        assert len(data) == 14 + n


def _receiver(f: dict) -> proto.FrameDecoder:
    """A decoder on the receiving side of ``f``, its LinkAuth holding the vectors' nonces of ``f``'s phase."""
    if not f["authenticated"]:
        return proto.FrameDecoder(check_sequence=False)
    auth = proto.LinkAuth(bytes.fromhex(VECTORS["key_hex"]), "robot" if f["direction"] == "c2r" else "controller")
    if f["phase"] in ("welcome", "session"):
        auth.client_nonce = bytes.fromhex(VECTORS["client_nonce_hex"])
    if f["phase"] == "session":
        auth.server_nonce = bytes.fromhex(VECTORS["server_nonce_hex"])
    if f["type"] == "WELCOME":           # the controller learns the robot's nonce from this very frame
        auth.server_nonce = None
    return proto.FrameDecoder(check_sequence=False, auth=auth)


@pytest.mark.parametrize("f", VECTORS["frames"], ids=[f["name"] for f in VECTORS["frames"]])
def test_the_python_codec_decodes_and_reencodes_every_vector(f):
    items = _receiver(f).feed(bytes.fromhex(f["frame_hex"]))
    assert len(items) == 1 and not isinstance(items[0], proto.Rejected), items
    frame = items[0]
    assert frame.type.name == f["type"] and frame.seq == f["seq"]
    assert frame.payload().hex() == f["payload_hex"]
    ctl, rob = vec._auth_pair(f["phase"]) if f["authenticated"] else (None, None)
    sender = ctl if f["direction"] == "c2r" else rob
    assert proto.encode(frame, f["seq"], auth=sender).hex() == f["frame_hex"]
    if isinstance(frame, proto.JsonMessage):
        body = json.loads(bytes.fromhex(f["payload_hex"]))
        assert proto.parse_message(frame).to_dict() == body          # typed, and back to the same body
        validator(frame.type).validate(body)


def test_a_flipped_bit_fails_the_crc_and_the_tag():
    f = next(f for f in VECTORS["frames"] if f["name"] == "command_auth")
    data = bytearray.fromhex(f["frame_hex"])
    data[20] ^= 0x01
    (item,) = _receiver(f).feed(bytes(data))
    assert isinstance(item, proto.Rejected) and "CRC" in item.reason
    crc_fixed = bytes(data[:-20]) + zlib.crc32(bytes(data[:-20])).to_bytes(4, "big") + bytes(data[-16:])
    (item,) = _receiver(f).feed(crc_fixed)
    assert isinstance(item, proto.Rejected) and item.kind == "unauthenticated"


def _load_script():
    spec = importlib.util.spec_from_file_location("protocol_vectors", ROOT / "scripts" / "protocol_vectors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_vectors_schemas_and_doc_equal_what_the_script_writes():
    for path, text in _load_script().outputs(ROOT).items():
        assert path.read_text(encoding="utf-8") == text, f"{path} is stale: run scripts/protocol_vectors.py"


# -- the schemas against the typed messages -------------------------------------------------------
VALID = [
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [1]}),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [1, 2], "nonce": "AB" * 16, "extra": "ignored"}),
    (proto.Welcome, {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100, "servo_rate_hz": 1000.0,
                     "mechanical": {"angle_min_deg": -30, "angle_max_deg": 40, "torque_limit_nm": 43.7}}),
    (proto.Configure, BANKS),
    (proto.Configure, {**BANKS, "machine_pid": [{"kp": 1.0, "ki": 0.0}], "human_pd": [[1.0, 0.0, 2.0]]}),
    (proto.Ready, {"start_time_s": 0}),
    (proto.Reject, {"reason": "no"}),
    (proto.Stop, {"cause": "x", "source": "controller", "time_s": None}),
    (proto.Stop, {"cause": "x", "source": "robot"}),
    (proto.Bye, {"samples": 0}),
    (proto.Bye, {"samples": 3.0}),
]

INVALID = [
    (proto.Hello, {"versions": [1]}, "protocol"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": []}, "versions"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": "1"}, "versions"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [1.5]}, "versions[0]"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [256]}, "versions[0]"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [1], "nonce": "ab" * 15}, "nonce"),
    (proto.Hello, {"protocol": "dammrl.robot", "versions": [1], "nonce": "zz" * 16}, "nonce"),
    (proto.Hello, {"protocol": 7, "versions": [1]}, "protocol"),
    (proto.Welcome, {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100, "servo_rate_hz": 1000},
     "mechanical"),
    (proto.Welcome, {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 0, "servo_rate_hz": 1000,
                     "mechanical": {"angle_min_deg": -30, "angle_max_deg": 40, "torque_limit_nm": 43.7}},
     "sensor_rate_hz"),
    (proto.Welcome, {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100, "servo_rate_hz": 1000,
                     "mechanical": {"angle_min_deg": -30, "angle_max_deg": 40}}, "mechanical.torque_limit_nm"),
    (proto.Welcome, {"protocol": "dammrl.robot", "version": 1, "sensor_rate_hz": 100, "servo_rate_hz": 1000,
                     "mechanical": {"angle_min_deg": -30, "angle_max_deg": 40, "torque_limit_nm": 43.7},
                     "modes": ["dance"]}, "modes[0]"),
    (proto.Configure, {k: v for k, v in BANKS.items() if k != "dp_max_n"}, "dp_max_n"),
    (proto.Configure, {k: v for k, v in BANKS.items() if k != "tracking_time_constant_s"}, "tracking_time_constant_s"),
    (proto.Configure, {**BANKS, "dp_max_n": 0.0}, "dp_max_n"),
    (proto.Configure, {**BANKS, "dp_max_n": -50.0}, "dp_max_n"),
    (proto.Configure, {**BANKS, "dp_max_n": "50"}, "dp_max_n"),
    (proto.Configure, {**BANKS, "tracking_time_constant_s": 0}, "tracking_time_constant_s"),
    (proto.Configure, {**BANKS, "tracking_time_constant_s": True}, "tracking_time_constant_s"),
    (proto.Configure, {**BANKS, "link_timeout_s": 10 ** 400}, "link_timeout_s"),
    (proto.Configure, {**BANKS, "colour": "red"}, "colour"),
    (proto.Configure, {**BANKS, "machine_pid": []}, "machine_pid"),
    (proto.Configure, {**BANKS, "machine_pid": [[1, 2, 3, 4]]}, "machine_pid[0]"),
    (proto.Configure, {**BANKS, "machine_pid": [[12, 1e-308, 12]]}, "machine_pid[0].ki"),
    (proto.Configure, {**BANKS, "machine_pid": [[10 ** 400, 0, 0]]}, "machine_pid[0]"),
    (proto.Configure, {**BANKS, "human_pd": [[5, -0.1]]}, "human_pd[0]"),
    (proto.Configure, {**BANKS, "human_pd": [{"kd": 1.0}]}, "human_pd[0].kp"),
    (proto.Configure, {**BANKS, "human_pd": [{"kp": 1.0, "kx": 1.0}]}, "human_pd[0].kx"),
    (proto.Configure, {**BANKS, "torque_min_nm": 0.0}, "torque_min_nm"),
    (proto.Configure, {**BANKS, "derivative_time_constant_s": 1e300}, "derivative_time_constant_s"),
    (proto.Ready, {}, "start_time_s"),
    (proto.Reject, {"reason": None}, "reason"),
    (proto.Reject, {"reason": "x" * 1001}, "reason"),
    (proto.Stop, {"cause": "x", "source": "nobody"}, "source"),
    (proto.Stop, {"cause": "x", "source": "robot", "time_s": "now"}, "time_s"),
    (proto.Bye, {"samples": -1}, "samples"),
    (proto.Bye, {"samples": 1.5}, "samples"),
    (proto.Bye, {"samples": False}, "samples"),
]


@pytest.mark.parametrize("message, body", VALID, ids=[f"{m.TYPE.name}-{i}" for i, (m, _) in enumerate(VALID)])
def test_bodies_the_typed_messages_accept_the_schema_accepts(message, body):
    message.from_dict(body)
    validator(message.TYPE).validate(body)


@pytest.mark.parametrize("message, body, field", INVALID,
                         ids=[f"{m.TYPE.name}-{f}-{i}" for i, (m, _, f) in enumerate(INVALID)])
def test_bodies_the_typed_messages_refuse_the_schema_refuses(message, body, field):
    with pytest.raises(ConfigError) as err:
        message.from_dict(body)
    assert err.value.column == field
    assert not validator(message.TYPE).is_valid(body)


def test_a_typed_message_refuses_a_bad_value_at_construction():
    with pytest.raises(ConfigError) as err:
        proto.Configure(machine_pid=(), human_pd=(), dp_max_n=50.0, tracking_time_constant_s=0.1)
    assert err.value.column == "machine_pid"
    with pytest.raises(ConfigError) as err:
        proto.Stop(cause="x", source="robot", time_s=float("nan"))
    assert err.value.column == "time_s"


# -- what the Python ends really send -------------------------------------------------------------
@pytest.fixture()
def sent_bodies(monkeypatch):
    """Every session frame any Link sends during the test, as (type, body)."""
    sent = []
    original = proto.Link.send

    def recording(self, frame):
        if isinstance(frame, proto.JsonMessage):
            sent.append((frame.type, json.loads(frame.payload())))
        return original(self, frame)

    monkeypatch.setattr(proto.Link, "send", recording)
    return sent


def deploy_session(server_cls, tmp_path, key):
    """A 0.5 s deploy session of a coach's actors against a robot end of ``server_cls``; its result."""
    run = tmp_path / "run"
    run.mkdir()
    coach_actors_file(run / "actors.json", setting=3)
    actors, path = load_actors(run)
    with server_cls(options=RobotSimOptions(speed=5.0), key=key) as srv:
        result = DeployRuntime(actors, DeployConfig(srv.url, 0.5, tmp_path / "s.csv", session_key=key),
                               actors_path=str(path)).run()
        srv.join(5)
    return result


@pytest.mark.parametrize("key", [None, b"k" * 32], ids=["plain", "keyed"])
def test_every_message_of_a_deploy_session_validates_against_its_schema(sent_bodies, tmp_path, key):
    result = deploy_session(RobotSimServer, tmp_path, key)
    assert result.exit_code == 0, result.report()
    types = [t for t, _ in sent_bodies]
    assert {proto.FrameType.HELLO, proto.FrameType.WELCOME, proto.FrameType.CONFIGURE, proto.FrameType.READY,
            proto.FrameType.BYE} <= set(types)
    for ftype, body in sent_bodies:
        validator(ftype).validate(body)
    configure = next(b for t, b in sent_bodies if t == proto.FrameType.CONFIGURE)
    assert configure["dp_max_n"] == 50.0 and configure["tracking_time_constant_s"] == 0.1   # the default subject's


@pytest.mark.parametrize("missing", ["dp_max_n", "tracking_time_constant_s"])
def test_the_robot_rejects_a_configure_without_a_required_constant_and_its_reject_validates(sent_bodies, missing):
    with RobotSimServer(options=RobotSimOptions(speed=1.0, sessions=1)) as srv:
        client = RawClient(srv.url)
        assert client.hello().type == proto.FrameType.WELCOME
        reply = client.configure({k: v for k, v in BANKS.items() if k != missing})
        client.link.close()
        srv.join(3)
    assert reply.type == proto.FrameType.REJECT and f"column '{missing}'" in reply.body["reason"]
    assert srv.sessions[0].outcome == "rejected"
    rejects = [b for t, b in sent_bodies if t == proto.FrameType.REJECT]
    assert rejects and all(validator(proto.FrameType.REJECT).is_valid(b) for b in rejects)


def test_the_robots_stop_validates_against_its_schema(sent_bodies):
    with RobotSimServer(options=RobotSimOptions(speed=1.0, sessions=1, stop_linger_s=0.05)) as srv:
        client = RawClient(srv.url)
        client.hello()
        assert client.configure(BANKS).type == proto.FrameType.READY
        stop = client.await_json(proto.FrameType.STOP, timeout_s=5.0)    # never commands: the watchdog stops it
        client.link.close()
        srv.join(3)
    assert stop.body["source"] == "robot"
    stops = [b for t, b in sent_bodies if t == proto.FrameType.STOP]
    assert stops and all(validator(proto.FrameType.STOP).is_valid(b) for b in stops)


@pytest.mark.parametrize("message", list(proto.MESSAGES.values()), ids=[t.name for t in proto.MESSAGES])
def test_each_message_declares_every_attribute_as_a_field(message):
    assert [f.name for f in dataclasses.fields(message)] == [f.name for f in message.FIELDS]
    assert list(SCHEMAS[message.TYPE]["properties"]) == [f.name for f in message.FIELDS]


@pytest.mark.parametrize("key", [None, b"k" * 32], ids=["plain", "keyed"])
def test_every_message_a_robot_end_sends_validates_against_its_schema(robot_server_cls, monkeypatch, tmp_path, key):
    """What each robot end (the Python reference and the C++ end) sends in a deploy session, as received."""
    received = []
    original = proto.Link.receive

    def recording(self, timeout_s):
        items = original(self, timeout_s)
        received.extend((i.type, dict(i.body)) for i in items if isinstance(i, proto.JsonMessage))
        return items

    monkeypatch.setattr(proto.Link, "receive", recording)
    result = deploy_session(robot_server_cls, tmp_path, key)
    assert result.exit_code == 0, result.report()
    assert {t for t, _ in received} >= {proto.FrameType.WELCOME, proto.FrameType.READY, proto.FrameType.BYE}
    for ftype, body in received:
        validator(ftype).validate(body)
