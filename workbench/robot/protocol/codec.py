"""The wire format of ``dammrl.robot/1``: frame header, CRC, the binary real-time payloads, encoding and decoding.

Every message is one length-prefixed binary frame (all integers big-endian)::

    offset  size  field
    0       2     magic  b"DM"
    2       1     protocol version (1)
    3       1     frame type (:class:`FrameType`)
    4       2     payload length N [bytes], at most :data:`MAX_PAYLOAD_BYTES`
    6       4     sequence number (per direction, +1 per frame, first frame 0)
    10      N     payload
    10+N    4     CRC-32 (zlib) of bytes 0 .. 10+N-1
    14+N    16    authentication tag (only when the type byte has :data:`AUTH_FLAG`): the first
                  16 bytes of HMAC-SHA256 of bytes 0 .. 10+N-1 under the link's session key

Real-time frames (``SENSOR``, ``COMMAND``, ``HEARTBEAT``) have fixed binary payloads
(:data:`SENSOR_PAYLOAD`, :data:`COMMAND_PAYLOAD`, :data:`HEARTBEAT_PAYLOAD`); session frames
(``HELLO``, ``WELCOME``, ``CONFIGURE``, ``READY``, ``REJECT``, ``STOP``, ``BYE``) carry one UTF-8
JSON object (NaN and infinities refused), a :class:`JsonMessage`.

Rejection rules (:class:`FrameDecoder`): a frame whose CRC, payload size, JSON or field values
are wrong is *malformed* and rejected, the stream staying in step because its length is known;
a bad magic, an unknown protocol version or a length beyond the limit (*oversized*) means the
stream can no longer be split into frames, so the rejection is *fatal*; a sequence number not
greater than the last accepted one is *out of order* and rejected. Every rejection carries a
reason that names the frame and the field.

The tags are made and checked by a :class:`~workbench.robot.protocol.auth.LinkAuth` passed in as
``auth`` (this module does not import it: authentication sits above the codec).
"""

from __future__ import annotations

import enum
import json
import math
import struct
import zlib
from dataclasses import dataclass
from typing import Any, Mapping, Union

PROTOCOL_NAME = "dammrl.robot"
#: Protocol version spoken by this module (the header's version byte).
PROTOCOL_VERSION = 1
MAGIC = b"DM"
#: Header: magic, version, type, payload length, sequence number.
HEADER = struct.Struct(">2sBBHI")
#: Trailer: CRC-32 of header and payload.
TRAILER = struct.Struct(">I")
#: Largest payload accepted [bytes]; longer frames are *oversized* (fatal).
MAX_PAYLOAD_BYTES = 1024
#: Bit of the header's type byte: an authentication tag follows the CRC.
AUTH_FLAG = 0x80
#: Bytes of the authentication tag (HMAC-SHA256, truncated).
TAG_BYTES = 16


class FrameType(enum.IntEnum):
    """Frame types. Session frames carry JSON, real-time frames a fixed binary payload."""

    HELLO = 0x01        #: controller -> robot: protocol name and the versions the controller speaks
    WELCOME = 0x02      #: robot -> controller: chosen version, rates, mechanical limits
    CONFIGURE = 0x03    #: controller -> robot: sub-controller banks and per-patient safety limits
    READY = 0x04        #: robot -> controller: configuration accepted, sensor stream starts
    REJECT = 0x05       #: either way: handshake or configuration refused (reason), then close
    SENSOR = 0x10       #: robot -> controller at the sensor rate (100 Hz)
    COMMAND = 0x11      #: controller -> robot, one per sensor frame
    HEARTBEAT = 0x12    #: either way; a request is echoed with the reply flag set
    STOP = 0x13         #: either way: protective stop, with its cause; the drive is disabled
    BYE = 0x14          #: either way: orderly end of the session


JSON_TYPES = frozenset({FrameType.HELLO, FrameType.WELCOME, FrameType.CONFIGURE, FrameType.READY,
                        FrameType.REJECT, FrameType.STOP, FrameType.BYE})

#: SENSOR payload: time_s, angle_rad, front_pressure_n, back_pressure_n, motor_torque_nm,
#: machine_torque_nm, human_pd_torque_nm (f64 each), status (u16), indicator (i8),
#: command_seq (u32).
SENSOR_PAYLOAD = struct.Struct(">dddddddHbI")
#: COMMAND payload: sensor_seq_ack (u32), enable, mode (u8), indicator (i8), machine_index (u8),
#: human_index (i8), machine_kp, machine_ki, machine_kd, human_kp, human_kd, ref_time_s,
#: ref_angle_rad, ref_velocity_rad_s, ref_acceleration_rad_s2, torque_nm (f64 each).
COMMAND_PAYLOAD = struct.Struct(">IBBbBbdddddddddd")
#: HEARTBEAT payload: time_s (f64, the requester's clock), flags (u8; bit 0 = reply).
HEARTBEAT_PAYLOAD = struct.Struct(">dB")

MODE_SELECTION = 0  #: the robot runs the selected machine PID and human PD at its servo rate
MODE_TORQUE = 1     #: the robot applies ``torque_nm`` (held) as the motor command
INDICATOR_RANGE = (-2, 2)


class Status(enum.IntFlag):
    """Bits of :attr:`SensorFrame.status`."""

    DRIVE_ENABLED = 0x01     #: motor drive powered and following commands
    PROTECTIVE_STOP = 0x02   #: a robot-side protective stop is latched (drive disabled)
    DEADMAN_PRESSED = 0x04   #: the therapist's enable (dead-man) switch is held
    AT_STOP = 0x08           #: the pedal touched a mechanical stop during the last interval
    TORQUE_SATURATED = 0x10  #: the motor command was clipped at a torque limit during the interval
    SENSOR_FAULT = 0x20      #: the robot's own sensor self-check failed


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorFrame:
    """One robot -> controller sample (sensor rate).

    Attributes
    ----------
    seq : int
        Frame sequence number.
    time_s : float
        Robot time of the sample [s], from the start of the sensor stream.
    angle_rad : float
        Encoder pedal angle [rad], positive in plantarflexion.
    front_pressure_n, back_pressure_n : float
        Toe and heel pressure sensors [N].
    motor_torque_nm : float
        Mean motor torque applied over the last sensor interval [N m].
    machine_torque_nm : float
        Mean machine PID output over the interval [N m] (0 in torque mode).
    human_pd_torque_nm : float
        Mean human PD output over the interval [N m] (0 in torque mode).
    status : int
        :class:`Status` bits.
    indicator : int
        Indicator displayed to the patient during the interval, -2..2.
    command_seq : int
        Sequence number of the last command applied (0xFFFFFFFF before the first).
    """

    seq: int
    time_s: float
    angle_rad: float
    front_pressure_n: float
    back_pressure_n: float
    motor_torque_nm: float
    machine_torque_nm: float
    human_pd_torque_nm: float
    status: int
    indicator: int
    command_seq: int

    type = FrameType.SENSOR

    def payload(self) -> bytes:
        return SENSOR_PAYLOAD.pack(self.time_s, self.angle_rad, self.front_pressure_n, self.back_pressure_n,
                                   self.motor_torque_nm, self.machine_torque_nm, self.human_pd_torque_nm,
                                   self.status, self.indicator, self.command_seq)

    @property
    def values(self) -> dict[str, float]:
        """The physical readings by name (what the safety layer checks for finiteness)."""
        return {"time_s": self.time_s, "angle_rad": self.angle_rad, "front_pressure_n": self.front_pressure_n,
                "back_pressure_n": self.back_pressure_n, "motor_torque_nm": self.motor_torque_nm,
                "machine_torque_nm": self.machine_torque_nm, "human_pd_torque_nm": self.human_pd_torque_nm}


@dataclass(frozen=True)
class CommandFrame:
    """One controller -> robot command.

    Attributes
    ----------
    seq : int
        Frame sequence number (set by :meth:`Link.send`; 0 until then).
    sensor_seq_ack : int
        Sequence number of the newest sensor frame the controller has processed.
    enable : bool
        Drive enable; False disables the motor (zero torque).
    mode : int
        :data:`MODE_SELECTION` or :data:`MODE_TORQUE`.
    indicator : int
        Indicator to display, -2..2.
    machine_index : int
        Selected machine PID (index into the configured bank).
    human_index : int
        Selected human PD (index into the configured bank), -1 for rest (no drive).
    machine_kp, machine_ki, machine_kd : float
        Gains of the selected machine PID [N m/rad, N m/(rad s), N m s/rad]; must equal the
        configured bank entry (the robot refuses gains it was not configured with).
    human_kp, human_kd : float
        Gains of the selected human PD [N m, N m s]; 0 for rest.
    ref_time_s : float
        Robot time at which ``ref_angle_rad`` holds [s].
    ref_angle_rad, ref_velocity_rad_s, ref_acceleration_rad_s2 : float
        Reference angle [rad] and its first two derivatives [rad/s, rad/s^2] at ``ref_time_s``;
        until the next command the robot follows the second-order hold
        ``r + r' (t - t0) + r'' (t - t0)^2 / 2`` (so link latency does not step the reference).
    torque_nm : float
        Motor torque [N m] in torque mode (ignored in selection mode).
    """

    sensor_seq_ack: int
    enable: bool
    mode: int = MODE_SELECTION
    indicator: int = 0
    machine_index: int = 0
    human_index: int = -1
    machine_kp: float = 0.0
    machine_ki: float = 0.0
    machine_kd: float = 0.0
    human_kp: float = 0.0
    human_kd: float = 0.0
    ref_time_s: float = 0.0
    ref_angle_rad: float = 0.0
    ref_velocity_rad_s: float = 0.0
    ref_acceleration_rad_s2: float = 0.0
    torque_nm: float = 0.0
    seq: int = 0

    type = FrameType.COMMAND

    def payload(self) -> bytes:
        return COMMAND_PAYLOAD.pack(self.sensor_seq_ack, int(bool(self.enable)), self.mode, self.indicator,
                                    self.machine_index, self.human_index, self.machine_kp, self.machine_ki,
                                    self.machine_kd, self.human_kp, self.human_kd, self.ref_time_s,
                                    self.ref_angle_rad, self.ref_velocity_rad_s, self.ref_acceleration_rad_s2,
                                    self.torque_nm)

    def reference_rad(self, time_s: float) -> float:
        """Reference angle at robot time ``time_s`` [rad] (second-order hold from the command)."""
        dt = time_s - self.ref_time_s
        return self.ref_angle_rad + dt * (self.ref_velocity_rad_s + 0.5 * dt * self.ref_acceleration_rad_s2)


@dataclass(frozen=True)
class Heartbeat:
    """Link liveness and round-trip probe; a request (``reply=False``) is echoed unchanged with ``reply=True``.

    Attributes
    ----------
    seq : int
    time_s : float
        The requester's clock when it sent the request [s].
    reply : bool
    """

    time_s: float
    reply: bool = False
    seq: int = 0

    type = FrameType.HEARTBEAT

    def payload(self) -> bytes:
        return HEARTBEAT_PAYLOAD.pack(self.time_s, 1 if self.reply else 0)


@dataclass(frozen=True)
class JsonMessage:
    """A session frame: a frame type and one JSON object."""

    type: FrameType
    body: Mapping[str, Any]
    seq: int = 0

    def payload(self) -> bytes:
        return json.dumps(dict(self.body), allow_nan=False, separators=(",", ":"), sort_keys=True).encode("utf-8")


Frame = Union[SensorFrame, CommandFrame, Heartbeat, JsonMessage]


@dataclass(frozen=True)
class Rejected:
    """A frame (or byte run) the decoder refused.

    Attributes
    ----------
    kind : str
        ``"malformed"``, ``"unauthenticated"`` (tag missing, unexpected or wrong), ``"oversized"``,
        ``"out_of_order"``, ``"desync"`` (bad magic) or ``"version"``.
    reason : str
        Human-readable reason naming the frame and field.
    fatal : bool
        True when the byte stream can no longer be split into frames (the link must be closed).
    seq : int or None
        The frame's sequence number, when the header was readable.
    """

    kind: str
    reason: str
    fatal: bool = False
    seq: int | None = None


@dataclass(frozen=True)
class SequenceGap:
    """Frames were skipped by the sender: ``received`` arrived when ``expected`` was next."""

    expected: int
    received: int

    @property
    def missing(self) -> int:
        return self.received - self.expected


Item = Union[SensorFrame, CommandFrame, Heartbeat, JsonMessage, Rejected, SequenceGap]


class LinkClosed(ConnectionError):
    """The peer closed the connection or the socket failed."""


#: Bytes of one encoded SENSOR frame (header, payload, CRC).
SENSOR_FRAME_BYTES = HEADER.size + SENSOR_PAYLOAD.size + TRAILER.size
#: Bytes of one encoded COMMAND frame.
COMMAND_FRAME_BYTES = HEADER.size + COMMAND_PAYLOAD.size + TRAILER.size

# ---------------------------------------------------------------------------------------------
# Encoding and decoding
# ---------------------------------------------------------------------------------------------
def encode(frame: Frame, seq: int | None = None, *, version: int = PROTOCOL_VERSION,
           auth: LinkAuth | None = None) -> bytes:
    """Serialise one frame (header, payload, CRC, and the tag when ``auth`` is given); ``seq`` overrides ``frame.seq``."""
    payload = frame.payload()
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"{FrameType(frame.type).name} payload of {len(payload)} bytes exceeds "
                         f"the {MAX_PAYLOAD_BYTES}-byte limit")
    ftype = int(frame.type)
    head = HEADER.pack(MAGIC, version, ftype | AUTH_FLAG if auth is not None else ftype, len(payload),
                       (frame.seq if seq is None else seq) & 0xFFFFFFFF)
    body = head + payload
    data = body + TRAILER.pack(zlib.crc32(body))
    return data if auth is None else data + auth.tag(ftype, body)


def encode_raw(frame_type: int, seq: int, payload: bytes, *, version: int = PROTOCOL_VERSION,
               magic: bytes = MAGIC, crc: int | None = None, length: int | None = None,
               auth: LinkAuth | None = None) -> bytes:
    """Build a frame from raw parts, valid or not (for fault injection and tests); ``auth`` appends a valid tag."""
    ftype = frame_type | AUTH_FLAG if auth is not None else frame_type
    head = HEADER.pack(magic, version, ftype, len(payload) if length is None else length, seq & 0xFFFFFFFF)
    if crc is None:
        crc = zlib.crc32(payload, zlib.crc32(head))
    data = head + payload + TRAILER.pack(crc & 0xFFFFFFFF)
    return data if auth is None else data + auth.tag(frame_type & ~AUTH_FLAG, head + payload)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def _check_finite_gain(value: float, name: str) -> None:
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"field '{name}' must be a finite number >= 0, got {value!r}")


def decode_payload(frame_type: int, seq: int, payload: bytes) -> Frame:
    """Decode a payload whose framing and CRC are valid; raises ``ValueError`` naming the field."""
    try:
        ftype = FrameType(frame_type)
    except ValueError:
        raise ValueError(f"unknown frame type 0x{frame_type:02x}") from None
    if ftype in JSON_TYPES:
        try:
            body = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
        except UnicodeDecodeError:
            raise ValueError(f"{ftype.name} payload is not UTF-8") from None
        except ValueError as exc:
            raise ValueError(f"{ftype.name} payload is not valid JSON: {exc}") from None
        if not isinstance(body, dict):
            raise ValueError(f"{ftype.name} payload must be a JSON object, got {type(body).__name__}")
        return JsonMessage(ftype, body, seq)
    layout = {FrameType.SENSOR: SENSOR_PAYLOAD, FrameType.COMMAND: COMMAND_PAYLOAD,
              FrameType.HEARTBEAT: HEARTBEAT_PAYLOAD}[ftype]
    if len(payload) != layout.size:
        raise ValueError(f"{ftype.name} payload is {len(payload)} bytes, expected {layout.size}")
    fields = layout.unpack(payload)
    if ftype is FrameType.SENSOR:
        frame = SensorFrame(seq, *fields)
        if not INDICATOR_RANGE[0] <= frame.indicator <= INDICATOR_RANGE[1]:
            raise ValueError(f"SENSOR field 'indicator' must be in -2..2, got {frame.indicator}")
        return frame
    if ftype is FrameType.HEARTBEAT:
        time_s, flags = fields
        if flags & ~1:
            raise ValueError(f"HEARTBEAT field 'flags' has unknown bits 0x{flags:02x}")
        if not math.isfinite(time_s):
            raise ValueError(f"HEARTBEAT field 'time_s' is not finite ({time_s!r})")
        return Heartbeat(time_s, bool(flags & 1), seq)
    (ack, enable, mode, indicator, m_idx, h_idx, mkp, mki, mkd, hkp, hkd, rt, ra, rv, racc, tq) = fields
    if enable not in (0, 1):
        raise ValueError(f"COMMAND field 'enable' must be 0 or 1, got {enable}")
    if mode not in (MODE_SELECTION, MODE_TORQUE):
        raise ValueError(f"COMMAND field 'mode' must be 0 (selection) or 1 (torque), got {mode}")
    if not INDICATOR_RANGE[0] <= indicator <= INDICATOR_RANGE[1]:
        raise ValueError(f"COMMAND field 'indicator' must be in -2..2, got {indicator}")
    if h_idx < -1:
        raise ValueError(f"COMMAND field 'human_index' must be >= -1, got {h_idx}")
    for name, value in (("machine_kp", mkp), ("machine_ki", mki), ("machine_kd", mkd),
                        ("human_kp", hkp), ("human_kd", hkd)):
        _check_finite_gain(value, name)
    for name, value in (("ref_time_s", rt), ("ref_angle_rad", ra), ("ref_velocity_rad_s", rv),
                        ("ref_acceleration_rad_s2", racc), ("torque_nm", tq)):
        if not math.isfinite(value):
            raise ValueError(f"COMMAND field '{name}' is not finite ({value!r})")
    return CommandFrame(ack, bool(enable), mode, indicator, m_idx, h_idx, mkp, mki, mkd, hkp, hkd, rt, ra, rv, racc,
                        tq, seq)


class FrameDecoder:
    """Incremental decoder of one direction of the byte stream, with sequence checking.

    Parameters
    ----------
    max_payload_bytes : int
        Payload length beyond which a frame is *oversized* (fatal).
    check_sequence : bool
        Reject frames whose sequence number does not exceed the last accepted one.
    auth : LinkAuth, optional
        Verify every frame's tag (untagged frames are refused); without it tagged frames are refused.

    Notes
    -----
    After a fatal rejection the decoder ignores all further bytes (:attr:`fatal` holds it).
    """

    def __init__(self, max_payload_bytes: int = MAX_PAYLOAD_BYTES, *, check_sequence: bool = True,
                 auth: LinkAuth | None = None):
        self.max_payload_bytes = int(max_payload_bytes)
        self.check_sequence = check_sequence
        self.auth = auth
        self._buf = bytearray()
        self.last_seq: int | None = None
        self.fatal: Rejected | None = None
        self.accepted = 0
        self.rejected = 0

    @property
    def buffered_bytes(self) -> int:
        """Bytes received but not yet forming a complete frame."""
        return len(self._buf)

    def _header_fault(self, magic: bytes, version: int, ftype: int, length: int, seq: int) -> Rejected | None:
        if magic != MAGIC:
            return Rejected("desync", f"bad magic {bytes(magic)!r} (expected {MAGIC!r}): stream out of step", True, None)
        if version != PROTOCOL_VERSION:
            return Rejected("version", f"frame seq {seq}: protocol version {version} not supported "
                                       f"(this side speaks {PROTOCOL_VERSION})", True, seq)
        if length > self.max_payload_bytes:
            return Rejected("oversized", f"frame seq {seq} type 0x{ftype:02x}: payload of {length} bytes "
                                         f"exceeds the {self.max_payload_bytes}-byte limit", True, seq)
        return None

    def _auth_fault(self, ftype: int, seq: int, body: bytes, tag: bytes | None) -> str | None:
        base = ftype & ~AUTH_FLAG
        if base == FrameType.REJECT:
            return None                        # accepted either way: it can only end the session
        if self.auth is None:
            if tag is not None:
                return (f"frame seq {seq} type 0x{base:02x} carries an authentication tag, but this side has "
                        f"no session key")
            return None
        if tag is None:
            return f"frame seq {seq} type 0x{base:02x}: unauthenticated frame refused (this link needs the key)"
        why = self.auth.verify(base, body, tag)
        return None if why is None else f"frame seq {seq} type 0x{base:02x}: {why}"

    def feed(self, data: bytes) -> list[Item]:
        """Add received bytes; return the frames, rejections and sequence gaps they complete."""
        if self.fatal is not None:
            return []
        self._buf += data
        out: list[Item] = []
        buf = self._buf
        pos = 0
        while len(buf) - pos >= HEADER.size:
            magic, version, ftype, length, seq = HEADER.unpack_from(buf, pos)
            self.fatal = self._header_fault(magic, version, ftype, length, seq)
            if self.fatal is not None:
                self.rejected += 1
                out.append(self.fatal)
                self._buf = bytearray()
                return out
            tag_len = TAG_BYTES if ftype & AUTH_FLAG else 0
            body_end = pos + HEADER.size + length
            end = body_end + TRAILER.size + tag_len
            if len(buf) < end:
                break
            (crc,) = TRAILER.unpack_from(buf, body_end)
            body = bytes(buf[pos:body_end])
            tag = bytes(buf[end - tag_len:end]) if tag_len else None
            pos = end
            item = self._frame(ftype, seq, body, crc, tag)
            if isinstance(item, Rejected):
                self.rejected += 1
            elif isinstance(item, tuple):       # (gap, frame)
                out.append(item[0])
                item = item[1]
            out.append(item)
        del buf[:pos]
        return out

    def _frame(self, ftype: int, seq: int, body: bytes, crc: int, tag: bytes | None):
        """One complete frame: the decoded frame, a (gap, frame) pair, or a rejection."""
        if zlib.crc32(body) != crc:
            return Rejected("malformed", f"frame seq {seq} type 0x{ftype & ~AUTH_FLAG:02x}: CRC mismatch", False, seq)
        why = self._auth_fault(ftype, seq, body, tag)
        if why is not None:
            return Rejected("unauthenticated", why, False, seq)
        base = ftype & ~AUTH_FLAG
        try:
            frame = decode_payload(base, seq, body[HEADER.size:])
        except ValueError as exc:
            return Rejected("malformed", f"frame seq {seq}: {exc}", False, seq)
        gap = None
        if self.check_sequence and self.last_seq is not None:
            if seq <= self.last_seq:
                return Rejected("out_of_order", f"{FrameType(base).name} frame seq {seq} after seq "
                                                f"{self.last_seq}: out of order", False, seq)
            if seq != self.last_seq + 1:
                gap = SequenceGap(self.last_seq + 1, seq)
        if self.auth is not None and isinstance(frame, JsonMessage):
            why = self.auth.observe(frame)
            if why is not None:
                return Rejected("unauthenticated", f"frame seq {seq}: {why}", False, seq)
        self.last_seq = seq
        self.accepted += 1
        return frame if gap is None else (gap, frame)


__all__ = [
    "PROTOCOL_NAME", "PROTOCOL_VERSION", "MAGIC", "HEADER", "TRAILER", "MAX_PAYLOAD_BYTES", "AUTH_FLAG", "TAG_BYTES",
    "FrameType", "JSON_TYPES", "SENSOR_PAYLOAD", "COMMAND_PAYLOAD", "HEARTBEAT_PAYLOAD", "MODE_SELECTION",
    "MODE_TORQUE", "INDICATOR_RANGE", "Status", "SensorFrame", "CommandFrame", "Heartbeat", "JsonMessage", "Frame",
    "Rejected", "SequenceGap", "Item", "LinkClosed", "SENSOR_FRAME_BYTES", "COMMAND_FRAME_BYTES", "encode",
    "encode_raw", "decode_payload", "FrameDecoder",
]
