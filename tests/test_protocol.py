"""The robot link protocol: framing, payloads, rejection rules, the socket wrapper on loopback."""

import math
import socket
import struct
import zlib

import pytest

from workbench.robot import protocol as proto

SENSOR = proto.SensorFrame(0, 1.25, 0.1, 21.5, 19.0, 3.5, 3.0, 0.5, int(proto.Status.DRIVE_ENABLED), -2, 17)
COMMAND = proto.CommandFrame(41, True, proto.MODE_SELECTION, 1, 1, 0, 12.0, 1.2, 12.0, 5.0, 0.1, 1.25, 0.2, 0.3, -0.1,
                             0.0)
FRAMES = [SENSOR, COMMAND, proto.Heartbeat(12.5, True),
          proto.JsonMessage(proto.FrameType.HELLO, {"protocol": "dammrl.robot", "versions": [1]})]


def strip_seq(frame):
    return {k: v for k, v in vars(frame).items() if k != "seq"}


@pytest.mark.parametrize("frame", FRAMES, ids=lambda f: proto.FrameType(f.type).name)
def test_round_trip_every_frame_type(frame):
    data = proto.encode(frame, 9)
    (item,) = proto.FrameDecoder().feed(data)
    assert item.seq == 9 and type(item) is type(frame)
    assert strip_seq(item) == strip_seq(frame)


def test_header_layout_is_the_documented_one():
    data = proto.encode(SENSOR, 0x01020304)
    assert data[:2] == b"DM" and data[2] == 1 and data[3] == 0x10
    assert struct.unpack(">H", data[4:6])[0] == proto.SENSOR_PAYLOAD.size == 63
    assert data[6:10] == b"\x01\x02\x03\x04"
    assert struct.unpack(">I", data[-4:])[0] == zlib.crc32(data[:-4])
    assert len(data) == proto.SENSOR_FRAME_BYTES == 77
    assert proto.COMMAND_FRAME_BYTES == 103


def test_byte_by_byte_feeding_gives_the_same_frames():
    stream = b"".join(proto.encode(f, i) for i, f in enumerate(FRAMES))
    dec = proto.FrameDecoder()
    items = []
    for b in stream:
        items.extend(dec.feed(bytes([b])))
    assert [type(i) for i in items] == [type(f) for f in FRAMES]
    assert dec.buffered_bytes == 0 and dec.accepted == 4


def test_bad_crc_is_rejected_and_the_stream_stays_in_step():
    good0, bad, good2 = proto.encode(SENSOR, 0), bytearray(proto.encode(SENSOR, 1)), proto.encode(SENSOR, 2)
    bad[20] ^= 0xFF
    items = proto.FrameDecoder().feed(good0 + bytes(bad) + good2)
    assert isinstance(items[0], proto.SensorFrame)
    assert isinstance(items[1], proto.Rejected) and items[1].kind == "malformed" and not items[1].fatal
    assert "CRC mismatch" in items[1].reason and "seq 1" in items[1].reason
    assert isinstance(items[2], proto.SequenceGap) and items[2].missing == 1
    assert isinstance(items[3], proto.SensorFrame) and items[3].seq == 2


@pytest.mark.parametrize("data, kind, match", [
    (b"XX\x01\x10\x00\x3f\x00\x00\x00\x01" + bytes(67), "desync", "bad magic"),
    (proto.encode_raw(0x10, 1, bytes(63), version=2), "version", "version 2 not supported"),
    (proto.HEADER.pack(b"DM", 1, 0x10, 60000, 1), "oversized", "60000 bytes exceeds the 1024-byte limit"),
])
def test_fatal_rejections_stop_the_decoder(data, kind, match):
    dec = proto.FrameDecoder()
    items = dec.feed(data)
    assert len(items) == 1 and items[0].kind == kind and items[0].fatal
    assert match in items[0].reason
    assert dec.feed(proto.encode(SENSOR, 5)) == []           # nothing after a desync is trusted
    assert dec.fatal is items[0]


@pytest.mark.parametrize("payload, ftype, match", [
    (bytes(40), 0x10, "SENSOR payload is 40 bytes, expected 63"),
    (proto.SENSOR_PAYLOAD.pack(0, 0, 0, 0, 0, 0, 0, 0, 7, 0), 0x10, "'indicator' must be in -2..2"),
    (proto.COMMAND_PAYLOAD.pack(0, 2, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'enable' must be 0 or 1"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 5, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'mode' must be 0"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 0, 3, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'indicator' must be in"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 0, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'human_index' must be >= -1"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 0, 0, 0, -1, math.nan, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'machine_kp'"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 0, 0, 0, -1, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0), 0x11, "'machine_ki'"),
    (proto.COMMAND_PAYLOAD.pack(0, 1, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0, math.inf, 0, 0, 0), 0x11, "'ref_angle_rad'"),
    (proto.HEARTBEAT_PAYLOAD.pack(0.0, 6), 0x12, "unknown bits"),
    (b"[1, 2]", 0x01, "must be a JSON object"),
    (b'{"a": NaN}', 0x01, "not valid JSON"),
    (b"\xff\xfe", 0x13, "not UTF-8"),
    (b"{}", 0x7f, "unknown frame type 0x7f"),
])
def test_malformed_payloads_are_rejected_naming_the_field(payload, ftype, match):
    items = proto.FrameDecoder().feed(proto.encode_raw(ftype, 3, payload) + proto.encode(SENSOR, 4))
    assert isinstance(items[0], proto.Rejected) and items[0].kind == "malformed" and not items[0].fatal
    assert match in items[0].reason
    assert isinstance(items[-1], proto.SensorFrame)          # still in step


def test_out_of_order_and_duplicate_frames_are_rejected():
    stream = b"".join(proto.encode(SENSOR, s) for s in (10, 11, 11, 5, 12))
    items = proto.FrameDecoder().feed(stream)
    kinds = [(type(i).__name__, getattr(i, "seq", None)) for i in items]
    assert kinds == [("SensorFrame", 10), ("SensorFrame", 11), ("Rejected", 11), ("Rejected", 5),
                     ("SensorFrame", 12)]
    assert "seq 5 after seq 11: out of order" in items[3].reason


def test_encode_refuses_oversized_payload():
    with pytest.raises(ValueError, match="exceeds"):
        proto.encode(proto.JsonMessage(proto.FrameType.STOP, {"cause": "x" * 2000}))


@pytest.mark.parametrize("url, expected", [("tcp://127.0.0.1:5555", ("127.0.0.1", 5555)),
                                           ("tcp://[::1]:80", ("::1", 80))])
def test_parse_robot_url(url, expected):
    assert proto.parse_robot_url(url) == expected


@pytest.mark.parametrize("url, match", [("udp://127.0.0.1:1", "tcp://HOST:PORT"), ("tcp://127.0.0.1", "no host or port"),
                                        ("tcp://127.0.0.1:x", "not a number"), ("tcp://127.0.0.1:70000", "outside")])
def test_parse_robot_url_errors(url, match):
    with pytest.raises(ValueError, match=match):
        proto.parse_robot_url(url)


@pytest.fixture
def loopback_pair():
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    client = socket.create_connection(srv.getsockname(), timeout=2)
    peer, _ = srv.accept()
    srv.close()
    a, b = proto.Link(client), proto.Link(peer)
    yield a, b
    a.close()
    b.close()


def test_link_over_loopback_counts_unread_bytes_and_detects_eof(loopback_pair):
    a, b = loopback_pair
    assert a.send(SENSOR) == 0 and a.send(SENSOR) == 1
    deadline = proto.now_s() + 2
    while b.unread_bytes() < 2 * proto.SENSOR_FRAME_BYTES and proto.now_s() < deadline:
        pass
    assert b.unread_bytes() == 2 * proto.SENSOR_FRAME_BYTES
    items = b.receive(1.0)
    assert [i.seq for i in items] == [0, 1] and b.unread_bytes() == 0
    assert b.receive(0.01) == []                                # timeout, nothing there
    a.close()
    with pytest.raises(proto.LinkClosed, match="EOF"):
        b.receive(1.0)


# -- invalid heartbeat content; authenticated framing (issue 16) ---------------------------------------
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_heartbeat_with_a_non_finite_time_is_malformed(value):
    items = proto.FrameDecoder().feed(proto.encode_raw(0x12, 0, proto.HEARTBEAT_PAYLOAD.pack(value, 1))
                                      + proto.encode(SENSOR, 1))
    assert isinstance(items[0], proto.Rejected) and items[0].kind == "malformed" and not items[0].fatal
    assert "HEARTBEAT field 'time_s' is not finite" in items[0].reason
    assert isinstance(items[-1], proto.SensorFrame)


def test_authenticated_frames_carry_a_tag_after_the_crc():
    key = b"k" * 32
    ctl, rob = proto.LinkAuth(key, "controller"), proto.LinkAuth(key, "robot")
    hello = proto.JsonMessage(proto.FrameType.HELLO, {"protocol": "dammrl.robot", "versions": [1], **ctl.hello_fields()})
    data = proto.encode(hello, 0, auth=ctl)
    assert data[3] == proto.FrameType.HELLO | proto.AUTH_FLAG
    assert struct.unpack(">I", data[-20:-16])[0] == zlib.crc32(data[:-20])          # CRC, then the 16-byte tag
    dec = proto.FrameDecoder(auth=rob)
    (item,) = dec.feed(data)
    assert item.body["nonce"] == ctl.client_nonce.hex() and rob.client_nonce == ctl.client_nonce
    welcome = proto.JsonMessage(proto.FrameType.WELCOME, rob.welcome_fields())
    (item,) = proto.FrameDecoder(auth=ctl).feed(proto.encode(welcome, 0, auth=rob))
    assert ctl.established and rob.established
    assert len(proto.encode(SENSOR, 1, auth=rob)) == proto.SENSOR_FRAME_BYTES + proto.TAG_BYTES
    assert proto.FrameDecoder(auth=rob).feed(proto.encode(COMMAND, 1, auth=ctl))[0].type == proto.FrameType.COMMAND


def test_reject_frames_are_read_with_or_without_a_tag():
    key = b"k" * 32
    reject = proto.JsonMessage(proto.FrameType.REJECT, {"reason": "no"})
    assert proto.FrameDecoder(auth=proto.LinkAuth(key, "controller")).feed(proto.encode(reject, 0))[0].body == {
        "reason": "no"}
    tagged = proto.encode(reject, 0, auth=proto.LinkAuth(key, "robot"))
    assert proto.FrameDecoder().feed(tagged)[0].body == {"reason": "no"}
