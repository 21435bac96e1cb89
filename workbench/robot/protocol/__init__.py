"""The robot link protocol ``dammrl.robot``, version 1: framing, messages, authentication and a socket wrapper.

``docs/protocol.md`` describes the session and the meaning of every field; this package is its
executable form, one module per topic:

* :mod:`~workbench.robot.protocol.codec`: the frame layout (header, CRC-32, tag), the binary
  real-time payloads (SENSOR, COMMAND, HEARTBEAT), :func:`encode` and the incremental
  :class:`FrameDecoder` with its rejection rules;
* :mod:`~workbench.robot.protocol.messages`: the typed JSON bodies of the session frames
  (:class:`Hello`, :class:`Welcome`, :class:`Configure`, :class:`Ready`, :class:`Reject`,
  :class:`Stop`, :class:`Bye`), validated in one place, and their JSON Schemas;
* :mod:`~workbench.robot.protocol.auth`: :class:`LinkAuth` (session keys per direction and
  phase, HMAC-SHA256 tags), the key file and the loopback policy;
* :mod:`~workbench.robot.protocol.transport`: :class:`Link`, one end of a link over TCP.

Every public name is importable from here (``from workbench.robot import protocol as proto``).
"""

from workbench.robot.protocol.auth import (
    KEY_ENV,
    MIN_KEY_BYTES,
    LinkAuth,
    is_loopback,
    load_session_key,
    require_key_for,
)
from workbench.robot.protocol.codec import (
    AUTH_FLAG,
    COMMAND_FRAME_BYTES,
    COMMAND_PAYLOAD,
    HEADER,
    HEARTBEAT_PAYLOAD,
    INDICATOR_RANGE,
    JSON_TYPES,
    MAGIC,
    MAX_PAYLOAD_BYTES,
    MODE_SELECTION,
    MODE_TORQUE,
    PROTOCOL_NAME,
    PROTOCOL_VERSION,
    SENSOR_FRAME_BYTES,
    SENSOR_PAYLOAD,
    TAG_BYTES,
    TRAILER,
    CommandFrame,
    Frame,
    FrameDecoder,
    FrameType,
    Heartbeat,
    Item,
    JsonMessage,
    LinkClosed,
    Rejected,
    SensorFrame,
    SequenceGap,
    Status,
    decode_payload,
    encode,
    encode_raw,
)
from workbench.robot.protocol.messages import (
    MESSAGES,
    Bye,
    Configure,
    Hello,
    Message,
    Ready,
    Reject,
    Stop,
    Welcome,
    json_schema,
    parse_message,
    reject_reason,
    stop_cause,
)
from workbench.robot.protocol.transport import (
    Link,
    _suppress_oserror,
    now_s,
    parse_robot_url,
)

__all__ = [
    "PROTOCOL_NAME", "PROTOCOL_VERSION", "MAGIC", "HEADER", "TRAILER", "MAX_PAYLOAD_BYTES", "AUTH_FLAG", "TAG_BYTES",
    "KEY_ENV", "MIN_KEY_BYTES", "LinkAuth", "load_session_key", "is_loopback", "require_key_for", "FrameType",
    "SENSOR_PAYLOAD", "COMMAND_PAYLOAD", "HEARTBEAT_PAYLOAD", "MODE_SELECTION", "MODE_TORQUE", "Status",
    "SensorFrame", "CommandFrame", "Heartbeat", "JsonMessage", "Frame", "Rejected", "SequenceGap", "Item",
    "encode", "encode_raw", "decode_payload", "FrameDecoder", "LinkClosed", "Link", "SENSOR_FRAME_BYTES",
    "COMMAND_FRAME_BYTES", "parse_robot_url", "now_s", "Message", "Hello", "Welcome", "Configure",
    "Ready", "Reject", "Stop", "Bye", "MESSAGES", "parse_message", "stop_cause", "reject_reason",
    "json_schema",
]
