"""Authentication of the robot link: session keys derived per direction and phase, truncated HMAC-SHA256 tags.

With a shared key (:func:`load_session_key`, a file or the ``DAMMRL_ROBOT_KEY`` environment
variable) every frame carries a tag over its header (type, length, sequence number) and payload.
The keys are derived per direction and per session from the shared key and two nonces (the
controller's in HELLO, the robot's in WELCOME), so a frame cannot be forged, reflected back to
its sender, or replayed into another session; a replay within the session fails the sequence
check. A side without a key accepts no tagged frame, a side with one no untagged frame (REJECT
excepted: it can only end a session). Without a key only loopback peers are allowed
(:func:`require_key_for`).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import stat
from pathlib import Path
from typing import Mapping

from submodels.errors import InputError
from workbench.robot.protocol.codec import TAG_BYTES, FrameType, JsonMessage, LinkClosed
from workbench.robot.protocol.messages import nonce_bytes

#: Environment variable holding the shared session key (when no key file is given).
KEY_ENV = "DAMMRL_ROBOT_KEY"
#: Shortest shared key accepted [bytes].
MIN_KEY_BYTES = 16
#: The tags' hash: SHA-256, named so that :func:`hmac.digest` takes OpenSSL's one-shot path.
_DIGEST = hashlib.sha256().name


class LinkAuth:
    """Per-frame authentication of one end of a link: HMAC-SHA256 under keys derived from a shared key.

    Keys, each ``HMAC-SHA256(shared_key, b"dammrl.robot/1|" + dir + b"|" + phase + b"|" + cn + b"|" + sn)``
    with ``dir`` ``c2r`` (controller to robot) or ``r2c`` and ``phase`` in ASCII: HELLO uses phase
    ``hello`` (``cn``, ``sn`` empty), WELCOME phase ``welcome`` with the controller's nonce ``cn``
    (``sn`` empty; so a WELCOME answers this HELLO only), every later frame phase ``session`` with
    both nonces (``sn`` the robot's, from WELCOME). ``cn`` and ``sn`` are the **16 raw bytes** of
    each nonce: on the wire a nonce is 32 hex digits in the JSON body (HELLO ``nonce``; WELCOME
    ``client_nonce`` and ``nonce``), which the derivation decodes first. A REJECT takes the most
    specific key there is and is accepted unverified (it only ends a session). The tag of a frame
    is the first :data:`TAG_BYTES` bytes of ``HMAC-SHA256(key, header + payload)``. See
    :meth:`hello_fields`, :meth:`welcome_fields`.

    Parameters
    ----------
    key : bytes
        The shared session key (at least :data:`MIN_KEY_BYTES`).
    role : {"controller", "robot"}
    """

    def __init__(self, key: bytes, role: str):
        if role not in ("controller", "robot"):
            raise ValueError(f"role must be 'controller' or 'robot', got {role!r}")
        if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
            raise ValueError(f"a session key needs at least {MIN_KEY_BYTES} bytes")
        self._key = bytes(key)
        self.role = role
        self.tx_dir, self.rx_dir = (b"c2r", b"r2c") if role == "controller" else (b"r2c", b"c2r")
        self.client_nonce: bytes | None = os.urandom(16) if role == "controller" else None
        self.server_nonce: bytes | None = None
        self._cache: dict[tuple, bytes] = {}

    def __repr__(self) -> str:
        return f"LinkAuth(role={self.role!r}, established={self.established})"

    @property
    def established(self) -> bool:
        """True once both nonces are known (the session keys exist)."""
        return self.client_nonce is not None and self.server_nonce is not None

    def _derive(self, direction: bytes, phase: bytes, cn: bytes, sn: bytes) -> bytes:
        k = (direction, phase, cn, sn)
        key = self._cache.get(k)
        if key is None:
            key = self._cache[k] = hmac.digest(self._key, b"dammrl.robot/1|" + b"|".join(k), _DIGEST)
        return key

    def key(self, direction: bytes, frame_type: int) -> bytes | None:
        """The key of a frame of ``frame_type`` in ``direction`` now (None: not established yet)."""
        cn, sn = self.client_nonce, self.server_nonce
        if frame_type == FrameType.HELLO:
            return self._derive(direction, b"hello", b"", b"")
        if frame_type == FrameType.WELCOME:
            return None if cn is None else self._derive(direction, b"welcome", cn, b"")
        if cn is not None and sn is not None:
            return self._derive(direction, b"session", cn, sn)
        if frame_type == FrameType.REJECT:
            return self._derive(direction, b"welcome", cn, b"") if cn else self._derive(direction, b"hello", b"", b"")
        return None

    def tag(self, frame_type: int, data: bytes) -> bytes:
        """Tag of an outgoing frame (``data``: its header and payload)."""
        key = self.key(self.tx_dir, frame_type)
        if key is None:
            raise LinkClosed(f"cannot send {FrameType(frame_type).name} before the session keys exist")
        return hmac.digest(key, data, _DIGEST)[:TAG_BYTES]

    def verify(self, frame_type: int, data: bytes, tag: bytes) -> str | None:
        """Why an incoming frame's tag is refused, or None when it is authentic."""
        key = self.key(self.rx_dir, frame_type)
        if key is None:
            return "no session key yet (a session frame before the handshake)"
        if not hmac.compare_digest(hmac.digest(key, data, _DIGEST)[:TAG_BYTES], tag):
            return "authentication failed (wrong key, forged or from another session)"
        return None

    def hello_fields(self) -> dict[str, str]:
        """Fields the controller adds to its HELLO."""
        return {"nonce": (self.client_nonce or b"").hex()}

    def welcome_fields(self) -> dict[str, str]:
        """Fields the robot adds to its WELCOME; the session keys exist from here on."""
        if self.client_nonce is None:
            raise ValueError("WELCOME before an authenticated HELLO")
        self.server_nonce = os.urandom(16)
        self._cache.clear()
        return {"client_nonce": self.client_nonce.hex(), "nonce": self.server_nonce.hex()}

    def observe(self, frame: JsonMessage) -> str | None:
        """Take the nonces from a received HELLO (robot) or WELCOME (controller); a reason to refuse it, or None."""
        body = frame.body
        if frame.type == FrameType.HELLO and self.role == "robot":
            if self.client_nonce is not None:
                return "a second HELLO in one session"
            nonce = nonce_bytes(body.get("nonce"))
            if nonce is None:
                return "HELLO field 'nonce' must be 32 hex digits on an authenticated link"
            self.client_nonce = nonce
        elif frame.type == FrameType.WELCOME and self.role == "controller":
            if self.server_nonce is not None:
                return "a second WELCOME in one session"
            if nonce_bytes(body.get("client_nonce")) != self.client_nonce:
                return "WELCOME field 'client_nonce' does not answer this session's HELLO (replayed?)"
            nonce = nonce_bytes(body.get("nonce"))
            if nonce is None:
                return "WELCOME field 'nonce' must be 32 hex digits on an authenticated link"
            self.server_nonce = nonce
            self._cache.clear()
        return None


def load_session_key(path: str | Path | None = None, *, environ: Mapping[str, str] | None = None) -> bytes | None:
    """The shared session key: from the file ``path``, else the :data:`KEY_ENV` variable, else None.

    The file holds the key as text (surrounding whitespace ignored) and must be readable by its
    owner only (like an ssh key); either source needs at least :data:`MIN_KEY_BYTES` bytes.

    Raises
    ------
    InputError
        The file is missing, unreadable, readable by others, or the key is too short.
    """
    if path is not None:
        p = Path(path)
        try:
            mode = p.stat().st_mode
            key = p.read_bytes().strip()
        except OSError as exc:
            raise InputError(f"cannot read the session key: {exc.strerror or exc}", path=p) from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise InputError("the session key file is accessible by other users (chmod 600 it)", path=p)
        where = str(p)
    else:
        env = os.environ if environ is None else environ
        text = env.get(KEY_ENV)
        if not text:
            return None
        key, where = text.strip().encode("utf-8"), KEY_ENV
    if len(key) < MIN_KEY_BYTES:
        raise InputError(f"the session key in {where} has {len(key)} bytes; at least {MIN_KEY_BYTES} are needed")
    return key


def is_loopback(host: str) -> bool:
    """True for a loopback address (127.0.0.0/8, ::1, an IPv4-mapped loopback) or the name ``localhost``."""
    name = str(host).strip("[]").split("%", 1)[0]
    if name.lower() in ("localhost", "localhost."):
        return True
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def require_key_for(host: str, key: bytes | None, *, what: str = "a robot link with") -> None:
    """The link policy: without a session key only loopback peers are allowed.

    Raises
    ------
    InputError
        ``host`` is not a loopback address (or ``localhost``) and ``key`` is None.
    """
    if key is None and not is_loopback(host):
        raise InputError(f"{what} {host} is not on loopback: it needs the shared session key "
                         f"(--key-file or the {KEY_ENV} environment variable)", column="key")


__all__ = ["KEY_ENV", "MIN_KEY_BYTES", "LinkAuth", "load_session_key", "is_loopback", "require_key_for"]
