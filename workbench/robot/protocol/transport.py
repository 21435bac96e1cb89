"""The socket end of a robot link: :class:`Link` (framed send and receive over TCP), addresses and the link clock."""

from __future__ import annotations

import fcntl
import select
import socket
import struct
import termios
import time

from workbench.robot.protocol.auth import LinkAuth
from workbench.robot.protocol.codec import (
    MAX_PAYLOAD_BYTES,
    TAG_BYTES,
    Frame,
    FrameDecoder,
    Item,
    LinkClosed,
    encode,
)


class Link:
    """One end of a robot link over a connected TCP socket.

    Parameters
    ----------
    sock : socket.socket
        Connected stream socket (``TCP_NODELAY`` is set).
    send_timeout_s : float
        Longest a blocking :meth:`send` may wait for the peer to drain its buffer [s].
    max_payload_bytes : int
        Decoder limit (see :class:`FrameDecoder`).
    auth : LinkAuth, optional
        Tag every frame sent and verify every frame received (see :class:`LinkAuth`).
    """

    def __init__(self, sock: socket.socket, *, send_timeout_s: float = 0.5,
                 max_payload_bytes: int = MAX_PAYLOAD_BYTES, auth: LinkAuth | None = None):
        self.sock = sock
        with _suppress_oserror():
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.send_timeout_s = float(send_timeout_s)
        self.auth = auth
        #: Bytes a tag adds to every frame on this link.
        self.tag_bytes = TAG_BYTES if auth is not None else 0
        self.decoder = FrameDecoder(max_payload_bytes, auth=auth)
        self.tx_seq = 0
        self.closed = False
        self.bytes_sent = 0
        self.bytes_received = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def next_seq(self) -> int:
        seq = self.tx_seq
        self.tx_seq = (self.tx_seq + 1) & 0xFFFFFFFF
        return seq

    def send(self, frame: Frame) -> int:
        """Send one frame with the next sequence number; returns that number.

        Raises
        ------
        LinkClosed
            If the peer is gone or does not take the bytes within ``send_timeout_s``.
        """
        seq = self.next_seq()
        self.send_bytes(encode(frame, seq, auth=self.auth))
        return seq

    def send_bytes(self, data: bytes) -> None:
        """Send raw bytes (already framed), blocking at most ``send_timeout_s``."""
        if self.closed:
            raise LinkClosed("link already closed")
        try:
            self.sock.settimeout(self.send_timeout_s)
            self.sock.sendall(data)
        except socket.timeout:
            raise LinkClosed(f"peer did not take {len(data)} bytes within {self.send_timeout_s:g} s") from None
        except OSError as exc:
            raise LinkClosed(f"send failed: {exc.strerror or exc}") from None
        self.bytes_sent += len(data)

    def receive(self, timeout_s: float) -> list[Item]:
        """Wait up to ``timeout_s`` for bytes and return the items they complete ([] on timeout).

        Raises
        ------
        LinkClosed
            If the peer closed the connection (EOF) or the socket failed.
        """
        if self.closed:
            raise LinkClosed("link already closed")
        try:
            ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError) as exc:
            raise LinkClosed(f"select failed: {exc}") from None
        if not ready:
            return []
        try:
            self.sock.setblocking(False)
            data = self.sock.recv(65536)
        except BlockingIOError:
            return []
        except OSError as exc:
            raise LinkClosed(f"connection failed: {exc.strerror or exc}") from None
        if not data:
            raise LinkClosed("connection closed by the peer (EOF)")
        self.bytes_received += len(data)
        return self.decoder.feed(data)

    def unread_bytes(self) -> int:
        """Bytes waiting in the kernel receive buffer plus bytes buffered in the decoder."""
        try:
            buf = fcntl.ioctl(self.sock.fileno(), termios.FIONREAD, b"\0\0\0\0")
            pending = struct.unpack("i", buf)[0]
        except OSError:
            pending = 0
        return pending + self.decoder.buffered_bytes

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        with _suppress_oserror():
            self.sock.shutdown(socket.SHUT_RDWR)
        with _suppress_oserror():
            self.sock.close()


class _suppress_oserror:
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        return exc_type is not None and issubclass(exc_type, OSError)


def parse_robot_url(url: str) -> tuple[str, int]:
    """Split ``tcp://HOST:PORT`` into ``(host, port)``; raises ``ValueError`` naming the problem."""
    if not isinstance(url, str) or not url.startswith("tcp://"):
        raise ValueError(f"robot address must look like tcp://HOST:PORT, got {url!r}")
    rest = url[len("tcp://"):]
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"robot address {url!r} has no host or port (expected tcp://HOST:PORT)")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"robot address {url!r}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"robot address {url!r}: port {port} is outside 1..65535")
    return host, port


def now_s() -> float:
    """Monotonic wall clock [s] used for every link timing."""
    return time.monotonic()


__all__ = ["Link", "parse_robot_url", "now_s"]
