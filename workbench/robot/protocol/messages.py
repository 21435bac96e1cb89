"""The JSON bodies of the session frames, typed: HELLO, WELCOME, CONFIGURE, READY, REJECT, STOP and BYE.

Each message is a frozen dataclass declared by a tuple of :class:`Field` entries (name, JSON
kind, bounds, unit); :func:`check_body` is the one validator of every body, so
:meth:`Message.from_dict` (what a receiving end calls), the dataclass constructor and
:func:`json_schema` (the ``docs/schemas/*.schema.json`` files) all follow the same rules. A bad
body raises :class:`submodels.errors.ConfigError` whose ``column`` names the field
(``machine_pid[0].ki``, ``mechanical.torque_limit_nm``).

The rules are those of the message alone (a finite number, a sign, a length); what depends on
the robot's own limits (CONFIGURE's caps inside the robot's, gains at most ``max_gain``) is
checked by the robot on top (:mod:`workbench.robot.server`). CONFIGURE refuses unknown fields
(it carries safety limits: a misspelt one must not be ignored); the other bodies ignore fields
they do not know, so a later minor addition does not break an older end.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

from submodels.controllers import PIDGains
from submodels.errors import ConfigError
from workbench.robot.protocol.codec import PROTOCOL_NAME, PROTOCOL_VERSION, FrameType, JsonMessage

#: Identifier of the JSON Schemas of the message bodies (``$id`` prefix).
SCHEMA_ID = "https://dammrl.example/schemas/robot/1/"
#: Smallest non-zero integral gain accepted (its anti-windup gain ``1 / (ki T_t)`` must stay finite).
MIN_INTEGRAL_GAIN = 1e-6
#: Most sub-controllers a CONFIGURE bank may hold.
MAX_BANK_SIZE = 250
_NONCE = re.compile(r"[0-9a-fA-F]{32}")
_DBL_MAX = sys.float_info.max


def checked_number(value: Any, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    """``value`` as a float in ``lo .. hi``; anything else (NaN, a string, a 400-digit integer) raises naming ``name``.

    Raises
    ------
    ConfigError
        With ``column = name``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"must be a number, got {type(value).__name__} {str(value)[:40]!r}", column=name)
    try:
        x = float(value)
    except OverflowError:
        raise ConfigError(f"must be a number in {lo:g} .. {hi:g}, got an integer of {value.bit_length()} bits",
                          column=name) from None
    if not lo <= x <= hi:                        # NaN fails this too
        raise ConfigError(f"must be a number in {lo:g} .. {hi:g}, got {x!r}", column=name)
    return x


@dataclass(frozen=True)
class Field:
    """One field of a message body.

    Attributes
    ----------
    name : str
    kind : str
        ``"string"``, ``"integer"``, ``"number"``, ``"boolean"``, ``"nonce"`` (32 hex digits),
        ``"integers"`` / ``"strings"`` (a non-empty list of them), ``"numbers"`` (an object of
        named numbers), ``"object"`` (the sub-fields ``fields``) or ``"gains"`` (a bank of
        1..:data:`MAX_BANK_SIZE` gain sets, each ``[kp, kd]``, ``[kp, ki, kd]`` or
        ``{"kp", "ki", "kd"}``, every gain finite and >= 0, ``ki`` 0 or at least :data:`MIN_INTEGRAL_GAIN`).
    doc : str
        Meaning, with the unit.
    required : bool
    lo, hi : float
        Inclusive bounds of a number or an integer.
    positive, negative : bool
        A number strictly above (below) 0.
    nullable : bool
        JSON ``null`` is allowed (read as None).
    enum : tuple of str, optional
        The allowed strings.
    max_length : int, optional
        Longest string [characters].
    fields : tuple of Field
        Sub-fields of an ``"object"``.
    default : object
        Value taken when an optional field is absent (None: absent).
    """

    name: str
    kind: str
    doc: str
    required: bool = True
    lo: float = -math.inf
    hi: float = math.inf
    positive: bool = False
    negative: bool = False
    nullable: bool = False
    enum: tuple[str, ...] | None = None
    max_length: int | None = None
    fields: tuple["Field", ...] = ()
    default: Any = None


def nonce_bytes(value: Any) -> bytes | None:
    """The 16 bytes a nonce field encodes (32 hex digits on the wire), or None when ``value`` is not one."""
    return bytes.fromhex(value) if isinstance(value, str) and _NONCE.fullmatch(value) else None


def _fail(where: str, why: str) -> None:
    raise ConfigError(why, column=where)


def _check_number(f: Field, value: Any, where: str) -> float:
    x = checked_number(value, where, f.lo, f.hi)
    if f.positive and not x > 0:
        _fail(where, f"must be a finite number > 0, got {x!r}")
    if f.negative and not x < 0:
        _fail(where, f"must be a finite number < 0, got {x!r}")
    return x


def _check_integer(f: Field, value: Any, where: str) -> int:
    if isinstance(value, float) and value.is_integer():     # JSON has one number type: 1.0 is the integer 1
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(where, f"must be an integer, got {type(value).__name__} {str(value)[:40]!r}")
    if not f.lo <= value <= f.hi:
        _fail(where, f"must be an integer in {f.lo:g} .. {f.hi:g}, got {value if abs(value) < 1e18 else '(huge)'}")
    return int(value)


def _check_string(f: Field, value: Any, where: str) -> str:
    if not isinstance(value, str):
        _fail(where, f"must be a string, got {type(value).__name__}")
    if f.max_length is not None and len(value) > f.max_length:
        _fail(where, f"must be at most {f.max_length} characters, got {len(value)}")
    if f.enum is not None and value not in f.enum:
        _fail(where, f"must be one of {list(f.enum)}, got {value[:40]!r}")
    return value


def _check_gain_set(value: Any, where: str) -> PIDGains:
    if isinstance(value, dict):
        for key in value:
            if key not in ("kp", "ki", "kd"):
                _fail(f"{where}.{str(key)[:20]}", "unknown gain (expected kp, ki, kd)")
        if "kp" not in value:
            _fail(f"{where}.kp", "missing (a required gain)")
        names, values = list(value), list(value.values())
    elif isinstance(value, list) and len(value) in (2, 3):
        names, values = (["kp", "kd"] if len(value) == 2 else ["kp", "ki", "kd"]), value
    else:
        raise ConfigError(f"expected [kp, kd], [kp, ki, kd] or {{kp, ki, kd}}, got {str(value)[:60]}", column=where)
    gains = {n: checked_number(v, where, 0.0, math.inf) for n, v in zip(names, values)}
    ki = gains.get("ki", 0.0)
    if 0.0 < ki < MIN_INTEGRAL_GAIN:
        _fail(f"{where}.ki", f"ki must be 0 or at least {MIN_INTEGRAL_GAIN:g}, got {ki!r}")
    return PIDGains(**gains)


def _check_value(f: Field, value: Any, where: str) -> Any:
    if value is None and f.nullable:
        return None
    kind = f.kind
    if kind == "number":
        return _check_number(f, value, where)
    if kind == "integer":
        return _check_integer(f, value, where)
    if kind == "string":
        return _check_string(f, value, where)
    if kind == "boolean":
        if not isinstance(value, bool):
            _fail(where, f"must be true or false, got {type(value).__name__}")
        return value
    if kind == "nonce":
        if nonce_bytes(value) is None:
            _fail(where, "must be 32 hex digits (16 bytes)")
        return value.lower()
    if kind in ("integers", "strings", "gains"):
        longest = MAX_BANK_SIZE if kind == "gains" else 64
        if not isinstance(value, list) or not 1 <= len(value) <= longest:
            _fail(where, f"must be a list of 1..{longest} entries" + (" (gain sets)" if kind == "gains" else ""))
        if kind == "gains":
            return tuple(_check_gain_set(v, f"{where}[{i}]") for i, v in enumerate(value))
        one = dataclasses.replace(f, kind=kind[:-1])
        return tuple(_check_value(one, v, f"{where}[{i}]") for i, v in enumerate(value))
    if not isinstance(value, dict):
        _fail(where, f"must be a JSON object, got {type(value).__name__}")
    if kind == "numbers":
        return {str(k): checked_number(v, f"{where}.{str(k)[:40]}") for k, v in value.items()}
    return check_body(f.fields, value, where=where + ".", strict=False)


def check_body(fields: tuple[Field, ...], body: Mapping[str, Any], *, where: str = "", strict: bool) -> dict[str, Any]:
    """Validate ``body`` against ``fields``: the checked values by field name (absent optional fields: their default).

    ``strict`` refuses fields not in ``fields``; otherwise they are dropped.

    Raises
    ------
    ConfigError
        Naming the field (``column``), prefixed by ``where``.
    """
    if not isinstance(body, Mapping):
        _fail(where.rstrip(".") or "body", f"must be a JSON object, got {type(body).__name__}")
    names = {f.name for f in fields}
    if strict:
        for key in body:
            if key not in names:
                _fail(where + str(key)[:40], f"unknown field (expected one of {sorted(names)})")
    out = {}
    for f in fields:
        if f.name not in body:
            if f.required:
                _fail(where + f.name, "missing (a required field)")
            out[f.name] = f.default
            continue
        out[f.name] = _check_value(f, body[f.name], where + f.name)
    return out


class Message:
    """A session frame's body: a frame type, its :attr:`FIELDS`, and the conversions."""

    TYPE: ClassVar[FrameType]
    FIELDS: ClassVar[tuple[Field, ...]]
    #: Unknown fields are refused (True) or ignored (False).
    STRICT: ClassVar[bool] = False

    def __post_init__(self) -> None:
        checked = check_body(self.FIELDS, self._raw(), strict=True)
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def _raw(self) -> dict[str, Any]:
        out = {}
        for f in self.FIELDS:
            value = getattr(self, f.name)
            if value is None and not f.nullable:
                continue
            out[f.name] = _jsonable(f, value)
        return out

    @classmethod
    def from_dict(cls, body: Mapping[str, Any]):
        """The typed message of a received body.

        Raises
        ------
        ConfigError
            The body breaks a rule; ``column`` names the field.
        """
        return cls(**check_body(cls.FIELDS, body, strict=cls.STRICT))

    def to_dict(self) -> dict[str, Any]:
        """The JSON body (absent optional fields left out)."""
        return self._raw()

    def frame(self, seq: int = 0) -> JsonMessage:
        """The session frame carrying this body."""
        return JsonMessage(self.TYPE, self.to_dict(), seq)


def _jsonable(f: Field, value: Any) -> Any:
    if f.kind == "gains":
        return [[g.kp, g.kd] if g.ki == 0.0 and f.name == "human_pd" else [g.kp, g.ki, g.kd] for g in value]
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return dict(value)
    return value


_NUM = "number"
_MECHANICAL = (Field("angle_min_deg", _NUM, "mechanical stop, dorsiflexion side [deg]"),
               Field("angle_max_deg", _NUM, "mechanical stop, plantarflexion side [deg]"),
               Field("torque_limit_nm", _NUM, "motor torque limit [N m]", positive=True))


@dataclass(frozen=True)
class Hello(Message):
    """HELLO (controller -> robot): the protocol and the versions the controller speaks."""

    protocol: str
    versions: tuple[int, ...]
    client: str | None = None
    nonce: str | None = None

    TYPE: ClassVar[FrameType] = FrameType.HELLO
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("protocol", "string", f"protocol name, {PROTOCOL_NAME!r}", max_length=64),
        Field("versions", "integers", "protocol versions the controller speaks", lo=0, hi=255),
        Field("client", "string", "controller software and version", required=False, max_length=200),
        Field("nonce", "nonce", "controller nonce, 32 hex digits; required on an authenticated link "
                                "(the key derivation uses the 16 bytes they encode)", required=False),
    )


@dataclass(frozen=True)
class Welcome(Message):
    """WELCOME (robot -> controller): the chosen version, the rates, the mechanical and hard limits."""

    protocol: str
    version: int
    sensor_rate_hz: float
    servo_rate_hz: float
    mechanical: Mapping[str, float]
    robot: str | None = None
    speed: float | None = None
    modes: tuple[str, ...] | None = None
    limits: Mapping[str, float] | None = None
    authenticated: bool | None = None
    subject: str | None = None
    client_nonce: str | None = None
    nonce: str | None = None

    TYPE: ClassVar[FrameType] = FrameType.WELCOME
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("protocol", "string", f"protocol name, {PROTOCOL_NAME!r}", max_length=64),
        Field("version", "integer", "the protocol version chosen", lo=0, hi=255),
        Field("sensor_rate_hz", _NUM, "sensor frame rate [Hz]", positive=True),
        Field("servo_rate_hz", _NUM, "servo rate [Hz]", positive=True),
        Field("mechanical", "object", "the pedal's mechanical stops and motor limit", fields=_MECHANICAL),
        Field("robot", "string", "robot software and version", required=False, max_length=200),
        Field("speed", _NUM, "robot time per wall time (1 on hardware)", required=False, positive=True),
        Field("modes", "strings", "command modes supported", required=False, enum=("selection", "torque")),
        Field("limits", "numbers", "the robot's hard limits (a dammrl.robot_limits/1 table)", required=False),
        Field("authenticated", "boolean", "whether the link is authenticated", required=False),
        Field("subject", "string", "simulated subject (robot-sim only)", required=False, max_length=200),
        Field("client_nonce", "nonce", "the HELLO's nonce, echoed (authenticated link)", required=False),
        Field("nonce", "nonce", "robot nonce, 32 hex digits (authenticated link)", required=False),
    )


@dataclass(frozen=True)
class Configure(Message):
    """CONFIGURE (controller -> robot): the sub-controller banks, their constants and the patient's limits.

    The fields left None are the robot's own limits (a client may ask for tighter ones only).
    ``dp_max_n`` and ``tracking_time_constant_s`` are required: the human PD runs on
    ``dp / dp_max_n`` and the anti-windup of every loop tracks with ``tracking_time_constant_s``,
    exactly as in training.
    """

    machine_pid: tuple[PIDGains, ...]
    human_pd: tuple[PIDGains, ...]
    dp_max_n: float
    tracking_time_constant_s: float
    derivative_time_constant_s: float = 0.01
    bumpless_time_constant_s: float = 0.05
    human_torque_limit_nm: float = 30.0
    pressure_baseline_n: float = 20.0
    torque_min_nm: float | None = None
    torque_max_nm: float | None = None
    angle_min_deg: float | None = None
    angle_max_deg: float | None = None
    velocity_limit_deg_s: float | None = None
    link_timeout_s: float | None = None
    max_ack_lag_s: float | None = None

    TYPE: ClassVar[FrameType] = FrameType.CONFIGURE
    STRICT: ClassVar[bool] = True
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("machine_pid", "gains", "machine PID bank, [kp, ki, kd] each [N m/rad, N m/(rad s), N m s/rad]"),
        Field("human_pd", "gains", "human PD bank on dp / dp_max_n, [kp, kd] each [N m, N m s]"),
        Field("dp_max_n", _NUM, "pressure-difference normaliser of the human PD [N]", positive=True),
        Field("tracking_time_constant_s", _NUM, "back-calculation anti-windup tracking time constant [s]",
              positive=True),
        Field("derivative_time_constant_s", _NUM, "derivative filter time constant [s]", required=False,
              lo=0.0, hi=1.0, default=0.01),
        Field("bumpless_time_constant_s", _NUM, "bumpless-switching decay time constant [s]", required=False,
              lo=0.0, hi=10.0, default=0.05),
        Field("human_torque_limit_nm", _NUM, "saturation of the human PD [N m]", required=False, positive=True,
              default=30.0),
        Field("pressure_baseline_n", _NUM, "resting load on each pressure sensor [N]", required=False,
              lo=0.0, hi=1e4, default=20.0),
        Field("torque_min_nm", _NUM, "the patient's lower torque cap [N m]", required=False, negative=True),
        Field("torque_max_nm", _NUM, "the patient's upper torque cap [N m]", required=False, positive=True),
        Field("angle_min_deg", _NUM, "the patient's range of motion, lower end [deg]", required=False),
        Field("angle_max_deg", _NUM, "the patient's range of motion, upper end [deg]", required=False),
        Field("velocity_limit_deg_s", _NUM, "the patient's speed limit [deg/s]", required=False, positive=True),
        Field("link_timeout_s", _NUM, "robot-side command watchdog [s]", required=False, positive=True),
        Field("max_ack_lag_s", _NUM, "robot-side acknowledgement lag limit [s]", required=False, positive=True),
    )


@dataclass(frozen=True)
class Ready(Message):
    """READY (robot -> controller): the configuration is accepted; the sensor stream starts."""

    start_time_s: float

    TYPE: ClassVar[FrameType] = FrameType.READY
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("start_time_s", _NUM, "robot time of the first sensor sample [s]"),)


@dataclass(frozen=True)
class Reject(Message):
    """REJECT (either way): the handshake or the configuration is refused; the sender closes."""

    reason: str

    TYPE: ClassVar[FrameType] = FrameType.REJECT
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("reason", "string", "why, naming the field", max_length=1000),)


@dataclass(frozen=True)
class Stop(Message):
    """STOP (either way): a protective stop with its cause; the drive is disabled."""

    cause: str
    source: str
    time_s: float | None = None

    TYPE: ClassVar[FrameType] = FrameType.STOP
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("cause", "string", "what tripped", max_length=1000),
        Field("source", "string", "which side stopped", enum=("robot", "controller")),
        Field("time_s", _NUM, "robot time of the stop [s] (null: unknown)", required=False, nullable=True),
    )


@dataclass(frozen=True)
class Bye(Message):
    """BYE (either way): orderly end of the session."""

    samples: int

    TYPE: ClassVar[FrameType] = FrameType.BYE
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("samples", "integer", "sensor samples sent (robot) or logged (controller)", lo=0, hi=2 ** 53),)


#: The message class of each session frame type.
MESSAGES: dict[FrameType, type[Message]] = {m.TYPE: m for m in (Hello, Welcome, Configure, Ready, Reject, Stop, Bye)}


def parse_message(frame: JsonMessage) -> Message:
    """The typed body of a received session frame.

    Raises
    ------
    ConfigError
        The body breaks its message's rules (naming the frame type and the field).
    """
    return MESSAGES[frame.type].from_dict(frame.body)


def _text_of(message: type[Message], frame: JsonMessage, name: str) -> str:
    try:
        return getattr(message.from_dict(frame.body), name)
    except ConfigError as exc:
        return f"? (malformed {message.TYPE.name} body: {exc})"


def stop_cause(frame: JsonMessage) -> str:
    """The cause of a received STOP; a STOP whose body is malformed still stops, its cause then says so."""
    return _text_of(Stop, frame, "cause")


def reject_reason(frame: JsonMessage) -> str:
    """The reason of a received REJECT; a malformed body still ends the session, the reason then says so."""
    return _text_of(Reject, frame, "reason")


def _field_schema(f: Field) -> dict[str, Any]:
    s: dict[str, Any]
    if f.kind == "number":
        # bounded by the largest double at least: a number JSON can write but a double cannot hold is refused
        s = {"type": "number", "minimum": max(f.lo, -_DBL_MAX), "maximum": min(f.hi, _DBL_MAX)}
        if f.positive:
            del s["minimum"]
            s["exclusiveMinimum"] = 0
        if f.negative:
            del s["maximum"]
            s["exclusiveMaximum"] = 0
    elif f.kind == "integer":
        s = {"type": "integer", "minimum": int(f.lo), "maximum": int(f.hi)}
    elif f.kind == "string":
        s = {"type": "string"} if f.enum is None else {"enum": list(f.enum)}
        if f.max_length is not None:
            s["maxLength"] = f.max_length
    elif f.kind == "boolean":
        s = {"type": "boolean"}
    elif f.kind == "nonce":
        s = {"type": "string", "pattern": "^[0-9a-fA-F]{32}$"}
    elif f.kind in ("integers", "strings"):
        s = {"type": "array", "minItems": 1, "maxItems": 64,
             "items": _field_schema(dataclasses.replace(f, kind=f.kind[:-1]))}
    elif f.kind == "numbers":
        s = {"type": "object", "additionalProperties": {"type": "number", "minimum": -_DBL_MAX, "maximum": _DBL_MAX}}
    elif f.kind == "gains":
        s = {"type": "array", "minItems": 1, "maxItems": MAX_BANK_SIZE, "items": {"$ref": "#/$defs/gain_set"}}
    else:
        s = _object_schema(f.fields, strict=False)
    if f.nullable:
        s = {"anyOf": [s, {"type": "null"}]}
    if f.default is not None:
        s["default"] = f.default
    return {"description": f.doc, **s}


def _object_schema(fields: tuple[Field, ...], *, strict: bool) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "object", "properties": {f.name: _field_schema(f) for f in fields},
                         "required": [f.name for f in fields if f.required]}
    if strict:
        s["additionalProperties"] = False
    return s


_GAIN = {"type": "number", "minimum": 0, "maximum": _DBL_MAX}
_KI = {"anyOf": [{"const": 0}, {"type": "number", "minimum": MIN_INTEGRAL_GAIN, "maximum": _DBL_MAX}]}
_GAIN_SET = {"oneOf": [
    {"type": "array", "prefixItems": [_GAIN, _GAIN], "minItems": 2, "maxItems": 2, "description": "[kp, kd]"},
    {"type": "array", "prefixItems": [_GAIN, _KI, _GAIN], "minItems": 3, "maxItems": 3,
     "description": "[kp, ki, kd]"},
    {"type": "object", "properties": {"kp": _GAIN, "ki": _KI, "kd": _GAIN}, "required": ["kp"],
     "additionalProperties": False},
]}


def json_schema(message: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of ``message``'s body, made from its :attr:`Message.FIELDS`."""
    name = message.TYPE.name.lower()
    s = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"{SCHEMA_ID}{name}.schema.json",
         "title": f"dammrl.robot/{PROTOCOL_VERSION} {message.TYPE.name} body",
         "description": " ".join((message.__doc__ or "").split("\n\n")[0].split()),
         **_object_schema(message.FIELDS, strict=message.STRICT)}
    if any(f.kind == "gains" for f in message.FIELDS):
        s["$defs"] = {"gain_set": _GAIN_SET}
    return s


__all__ = ["SCHEMA_ID", "MIN_INTEGRAL_GAIN", "MAX_BANK_SIZE", "checked_number", "nonce_bytes", "Field", "check_body",
           "Message", "Hello", "Welcome", "Configure", "Ready", "Reject", "Stop", "Bye", "MESSAGES", "parse_message",
           "stop_cause", "reject_reason", "json_schema"]
