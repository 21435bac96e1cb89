"""Golden test vectors of ``dammrl.robot/1``: every frame type, plain and authenticated, made by this codec.

:func:`build_vectors` returns the ``dammrl.robot-vectors/1`` document (``docs/protocol-vectors.json``,
written by ``scripts/protocol_vectors.py``): a fixed shared key and two fixed nonces, the six
session keys derived from them, and one frame of each type in a plausible session order, each
with its payload and whole frame in hex. A second implementation of the protocol checks itself
against it: it must decode every ``frame_hex`` (CRC, tag under the key of the frame's direction
and phase) to the payload, and encode the payload back to the same bytes.

Layout of each entry of ``frames``: ``name``, ``type`` (the frame type's name), ``type_byte``
(the header's type byte, :data:`~workbench.robot.protocol.codec.AUTH_FLAG` included),
``seq``, ``authenticated``, ``direction`` (``c2r`` controller to robot, ``r2c`` robot to
controller), ``phase`` (the key's phase, null without authentication), ``payload_hex``,
``frame_hex``. JSON payloads are this codec's encoding (keys sorted, no spaces); a decoder must
accept any valid JSON, only the bytes of these vectors are fixed.
"""

from __future__ import annotations

from typing import Any

from workbench.robot.protocol.auth import LinkAuth
from workbench.robot.protocol.codec import (
    AUTH_FLAG,
    MODE_SELECTION,
    CommandFrame,
    FrameType,
    Heartbeat,
    SensorFrame,
    encode,
)
from workbench.robot.protocol.messages import (
    MESSAGES,
    Bye,
    Configure,
    Hello,
    Ready,
    Reject,
    Stop,
    Welcome,
    json_schema,
)

VECTORS_SCHEMA = "dammrl.robot-vectors/1"
#: The shared key of the vectors (32 ASCII bytes; any key of at least 16 bytes works the same way).
KEY = b"dammrl-robot-test-vector-key-v01"
#: The controller's nonce (HELLO ``nonce``) and the robot's (WELCOME ``nonce``), 16 bytes each.
CLIENT_NONCE = bytes(range(0x00, 0x10))
SERVER_NONCE = bytes(range(0xF0, 0x100))
_PHASES = ("hello", "welcome", "session")


def _auth_pair(phase: str) -> tuple[LinkAuth, LinkAuth]:
    """A controller's and a robot's LinkAuth with the fixed nonces known up to ``phase``."""
    ctl, rob = LinkAuth(KEY, "controller"), LinkAuth(KEY, "robot")
    for a in (ctl, rob):
        a.client_nonce = CLIENT_NONCE if phase != "hello" else (CLIENT_NONCE if a is ctl else None)
        a.server_nonce = SERVER_NONCE if phase == "session" else None
    return ctl, rob


def derived_keys() -> list[dict[str, str]]:
    """The six session keys (direction x phase) of :data:`KEY` and the two nonces."""
    out = []
    for direction in ("c2r", "r2c"):
        for phase, ftype in zip(_PHASES, (FrameType.HELLO, FrameType.WELCOME, FrameType.BYE)):
            ctl, _ = _auth_pair(phase)
            out.append({"direction": direction, "phase": phase,
                        "key_hex": ctl.key(direction.encode(), ftype).hex()})
    return out


def _configure() -> Configure:
    return Configure.from_dict({
        "machine_pid": [[12.0, 1.2, 12.0], [6.0, 0.6, 6.0]], "human_pd": [[5.0, 0.1], [2.5, 0.05]],
        "dp_max_n": 50.0, "tracking_time_constant_s": 0.1, "derivative_time_constant_s": 0.01,
        "bumpless_time_constant_s": 0.05, "human_torque_limit_nm": 30.0, "pressure_baseline_n": 20.0,
        "torque_min_nm": -20.0, "torque_max_nm": 30.0, "angle_min_deg": -25.0, "angle_max_deg": 35.0,
        "velocity_limit_deg_s": 120.0, "link_timeout_s": 0.25, "max_ack_lag_s": 0.5})


def _welcome(authenticated: bool) -> Welcome:
    nonces = {"client_nonce": CLIENT_NONCE.hex(), "nonce": SERVER_NONCE.hex()} if authenticated else {}
    return Welcome.from_dict({
        "protocol": "dammrl.robot", "version": 1, "robot": "test vectors", "sensor_rate_hz": 100.0,
        "servo_rate_hz": 1000.0, "speed": 1.0, "modes": ["selection", "torque"],
        "mechanical": {"angle_min_deg": -30.0, "angle_max_deg": 40.0, "torque_limit_nm": 43.7},
        "limits": {"link_timeout_s": 0.25, "max_ack_lag_s": 0.5}, "authenticated": authenticated,
        "subject": "default", **nonces})


def _session(authenticated: bool) -> list[tuple[str, str, int, Any]]:
    """(name, direction, seq, frame) of one session in order; each direction numbers its own frames."""
    hello = Hello(protocol="dammrl.robot", versions=(1,), client="test vectors",
                  nonce=CLIENT_NONCE.hex() if authenticated else None)
    sensor = SensorFrame(2, 0.01, 0.0125, 21.5, 19.25, 0.75, 0.5, 0.25, 0x05, 1, 2)
    command = CommandFrame(2, True, MODE_SELECTION, 1, 0, 1, 12.0, 1.2, 12.0, 2.5, 0.05, 0.01, 0.0125, 0.25,
                           -0.5, 0.0)
    return [("hello", "c2r", 0, hello.frame()), ("welcome", "r2c", 0, _welcome(authenticated).frame()),
            ("configure", "c2r", 1, _configure().frame()), ("ready", "r2c", 1, Ready(start_time_s=0.0).frame()),
            ("sensor", "r2c", 2, sensor), ("command", "c2r", 2, command),
            ("heartbeat_request", "c2r", 3, Heartbeat(1234.5)), ("heartbeat_reply", "r2c", 3, Heartbeat(1234.5, True)),
            ("stop", "r2c", 4, Stop(cause="enable (dead-man) switch released", source="robot", time_s=0.04).frame()),
            ("bye_controller", "c2r", 4, Bye(samples=5).frame()), ("bye_robot", "r2c", 5, Bye(samples=5).frame()),
            ("reject_configure", "r2c", 1, Reject(reason="CONFIGURE refused: column 'dp_max_n': missing "
                                                          "(a required field)").frame()),
            ("reject_hello", "r2c", 0, Reject(reason="no common protocol version").frame())]


def _phase(name: str, frame: Any) -> str:
    if frame.type == FrameType.HELLO:
        return "hello"
    if frame.type == FrameType.WELCOME or name == "reject_hello":
        return "welcome"        # a robot's REJECT of a HELLO: the controller's nonce is known, the robot's not
    return "session"


def frames() -> list[dict[str, Any]]:
    """Every frame of :func:`_session`, unauthenticated then authenticated."""
    out = []
    for authenticated in (False, True):
        for name, direction, seq, frame in _session(authenticated):
            phase = _phase(name, frame) if authenticated else None
            auth = None
            if authenticated:
                ctl, rob = _auth_pair(phase)
                auth = ctl if direction == "c2r" else rob
            data = encode(frame, seq, auth=auth)
            out.append({"name": name + ("_auth" if authenticated else ""), "type": FrameType(frame.type).name,
                        "type_byte": int(frame.type) | (AUTH_FLAG if authenticated else 0), "seq": seq,
                        "authenticated": authenticated, "direction": direction, "phase": phase,
                        "payload_hex": frame.payload().hex(), "frame_hex": data.hex()})
    return out


def build_vectors() -> dict[str, Any]:
    """The ``dammrl.robot-vectors/1`` document."""
    return {"schema": VECTORS_SCHEMA, "key_hex": KEY.hex(), "client_nonce_hex": CLIENT_NONCE.hex(),
            "server_nonce_hex": SERVER_NONCE.hex(), "derived_keys": derived_keys(), "frames": frames()}


def schema_files() -> dict[str, dict[str, Any]]:
    """File name -> JSON Schema of each session message (``docs/schemas/``)."""
    return {f"{t.name.lower()}.schema.json": json_schema(m) for t, m in MESSAGES.items()}


def markdown(vectors: dict[str, Any]) -> str:
    """The vectors as the Markdown block of ``docs/protocol.md`` (between its ``vectors`` markers)."""
    lines = [f"Shared key `{vectors['key_hex']}` (hex of the ASCII `{bytes.fromhex(vectors['key_hex']).decode()}`), "
             f"controller nonce `{vectors['client_nonce_hex']}`, robot nonce `{vectors['server_nonce_hex']}` "
             f"(on the wire the 32 hex digits; the derivation uses the 16 bytes they encode).", "",
             "| direction | phase | derived key (hex) |", "|---|---|---|"]
    lines += [f"| {k['direction']} | {k['phase']} | `{k['key_hex']}` |" for k in vectors["derived_keys"]]
    lines += ["", "| frame | type byte | seq | dir | phase | CRC-32 | tag | frame (hex) |",
              "|---|---|---|---|---|---|---|---|"]
    for f in vectors["frames"]:
        data = bytes.fromhex(f["frame_hex"])
        n = len(bytes.fromhex(f["payload_hex"]))
        crc, tag = data[10 + n:14 + n].hex(), data[14 + n:].hex() or "-"
        lines.append(f"| {f['name']} | 0x{f['type_byte']:02x} | {f['seq']} | {f['direction']} | {f['phase'] or '-'} "
                     f"| `{crc}` | `{tag}` | `{f['frame_hex']}` |")
    return "\n".join(lines) + "\n"


__all__ = ["VECTORS_SCHEMA", "KEY", "CLIENT_NONCE", "SERVER_NONCE", "derived_keys", "frames", "build_vectors",
           "schema_files", "markdown"]
