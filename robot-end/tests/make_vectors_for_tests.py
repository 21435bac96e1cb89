"""Writes robot-end/tests/protocol-vectors.json (dammrl.robot-vectors/1) from the Python codec.

The C++ test's own vectors until docs/protocol-vectors.json exists (ctest reads both):
``PYTHONPATH=. python robot-end/tests/make_vectors_for_tests.py > robot-end/tests/protocol-vectors.json``.
A fixed key and nonces; every frame type, plain and authenticated.
"""
import json

from workbench.robot import protocol as proto
key = b"0123456789abcdef-golden-key"
cn = bytes(range(16)); sn = bytes(range(16, 32))
def derive(d, ph, c, s):
    return proto.LinkAuth(key, "robot")._derive(d, ph, c, s)
dk = []
for d in (b"c2r", b"r2c"):
    dk += [{"direction": d.decode(), "phase": "hello", "key_hex": derive(d, b"hello", b"", b"").hex()},
           {"direction": d.decode(), "phase": "welcome", "key_hex": derive(d, b"welcome", cn, b"").hex()},
           {"direction": d.decode(), "phase": "session", "key_hex": derive(d, b"session", cn, sn).hex()}]
ctrl = proto.LinkAuth(key, "controller"); ctrl.client_nonce = cn
robot = proto.LinkAuth(key, "robot"); robot.client_nonce = cn
frames = []
def add(name, frame, seq, direction, phase, auth):
    data = proto.encode(frame, seq, auth=auth)
    frames.append({"name": name, "type": proto.FrameType(frame.type).name, "type_byte": data[3], "seq": seq,
                   "authenticated": auth is not None, "direction": direction, "phase": phase,
                   "payload_hex": frame.payload().hex(), "frame_hex": data.hex()})
J = proto.JsonMessage; T = proto.FrameType
hello = J(T.HELLO, {"protocol": "dammrl.robot", "versions": [1], "client": "golden", "nonce": cn.hex()})
welcome = J(T.WELCOME, {"protocol": "dammrl.robot", "version": 1, "client_nonce": cn.hex(), "nonce": sn.hex()})
cfg = J(T.CONFIGURE, {"machine_pid": [[12, 1.2, 12]], "human_pd": [[5, 0.1]], "dp_max_n": 50.0, "tracking_time_constant_s": 0.1})
sensor = proto.SensorFrame(0, 0.01, 0.1, 20.5, 19.5, 1.25, 1.0, 0.25, 0x05, 1, 7)
command = proto.CommandFrame(3, True, 0, 1, 1, 0, 12.0, 1.2, 12.0, 5.0, 0.1, 0.02, 0.05, 0.1, 0.0, 0.0)
hb = proto.Heartbeat(12.5, False)
for auth_on in (False, True):
    sfx = "_auth" if auth_on else ""
    c = ctrl if auth_on else None; r = robot if auth_on else None
    if auth_on:
        ctrl.server_nonce = None; robot.server_nonce = None
    add("hello" + sfx, hello, 0, "c2r", "hello" if auth_on else None, c)
    add("welcome" + sfx, welcome, 0, "r2c", "welcome" if auth_on else None, r)
    if auth_on:
        ctrl.server_nonce = sn; robot.server_nonce = sn; ctrl._cache.clear(); robot._cache.clear()
    ph = "session" if auth_on else None
    add("configure" + sfx, cfg, 1, "c2r", ph, c)
    add("ready" + sfx, J(T.READY, {"start_time_s": 0.0}), 1, "r2c", ph, r)
    add("sensor" + sfx, sensor, 2, "r2c", ph, r)
    add("command" + sfx, command, 2, "c2r", ph, c)
    add("heartbeat" + sfx, hb, 3, "c2r", ph, c)
    add("heartbeat_reply" + sfx, proto.Heartbeat(12.5, True), 3, "r2c", ph, r)
    add("stop" + sfx, J(T.STOP, {"cause": "golden", "source": "robot", "time_s": 1.0}), 4, "r2c", ph, r)
    add("bye" + sfx, J(T.BYE, {"samples": 3}), 4, "c2r", ph, c)
    add("reject" + sfx, J(T.REJECT, {"reason": "golden"}), 5, "r2c", ph, r)
out = {"schema": "dammrl.robot-vectors/1", "key_hex": key.hex(), "client_nonce_hex": cn.hex(),
       "server_nonce_hex": sn.hex(), "derived_keys": dk, "frames": frames}
print(json.dumps(out, indent=1))
