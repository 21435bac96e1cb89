"""HTTP server for the HMI page: static assets plus a Server-Sent Events stream of the session state.

Routes (all ``GET``):

``/``
    The page (``workbench/static/hmi.html``), which loads ``/static/hmi.css`` and ``/static/hmi.js``.
    A ``Content-Security-Policy`` header restricts it to this server, so the page cannot load
    anything from the network even by mistake.
``/events``
    ``text/event-stream``. On connect: ``retry``, one ``hello`` event (page configuration) and,
    if any state was published, one ``state`` event. Then a ``state`` event whenever a new state is
    published (at most ``max_event_rate_hz``, latest state only) and a ``heartbeat`` event whenever
    nothing was sent for ``heartbeat_s``. The page treats the connection as stale when no event
    arrived for ``stale_after_s``.
``/state``
    The latest state as JSON (``null`` before the first publish), for scripts and debugging.
``/operator``
    The operator's page (``workbench/static/operator.html``), served only with an ``operator``:
    the session's state and the buttons Pause, Resume and End session. The page takes the
    session's token from its address (``/operator#token=...``, :attr:`HmiServer.operator_url`;
    the fragment never reaches the server or its logs) and sends it with every action.

One route is a ``POST``: ``/operator/<action>`` (``pause``, ``resume``, ``toggle``, ``end``) hands
the action to the operator (:class:`workbench.robot.operator.OperatorControls`) when the request's
``X-Operator-Token`` header is the session's token, and answers ``403`` without touching anything
otherwise (a second screen on the lab network sees the patient's page, read-only, and cannot
pause or end the session); ``404`` when the server has no operator.

The server is :class:`http.server.ThreadingHTTPServer` on a background thread; each event-stream
client has its own thread, which waits on a condition variable that :meth:`HmiServer.publish`
notifies, so publishing never waits for a client.

Hardening: a request whose ``Host`` header names neither this server (an IP address,
``localhost``, the bound host) nor one of ``allowed_hosts`` is answered ``421 Misdirected
Request`` (a page of another site reached through DNS rebinding cannot read ``/state``); at most
``max_connections`` connections are served at once (more get ``503``); a request's line and
headers must arrive within ``request_deadline_s`` (a slow client cannot hold a thread).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import numbers
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Mapping, Sequence

from submodels.errors import InputError

log = logging.getLogger(__name__)

#: Keys of a published state, each required, no others allowed (but :data:`OPTIONAL_STATE_KEYS`).
STATE_KEYS = ("time_s", "indicator", "target_angle_deg", "actual_angle_deg", "status", "cause")
#: Keys a state may have: ``prompt``, an instruction shown instead of the indicator's label (the
#: pre-experiment's "push with your toes as hard as you can"), a string of at most 200 characters or None.
OPTIONAL_STATE_KEYS = ("prompt",)

#: Allowed values of ``state["status"]``.
STATUSES = ("running", "paused", "protective_stop", "finished")

#: Allowed values of ``state["indicator"]``: press heel hard, heel, rest, toes, press toes hard.
INDICATORS = (-2, -1, 0, 1, 2)

# Page assets served from workbench/static/, by URL path.
_ASSETS = {
    "/": ("hmi.html", "text/html; charset=utf-8"),
    "/operator": ("operator.html", "text/html; charset=utf-8"),
    "/static/operator.js": ("operator.js", "text/javascript; charset=utf-8"),
    "/index.html": ("hmi.html", "text/html; charset=utf-8"),
    "/static/hmi.css": ("hmi.css", "text/css; charset=utf-8"),
    "/static/hmi.js": ("hmi.js", "text/javascript; charset=utf-8"),
}

# Everything from this origin only; no inline script, no framing by other sites.
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


def validate_state(state: Mapping[str, Any]) -> dict[str, Any]:
    """Check a session state for the HMI and return it with plain Python types.

    Parameters
    ----------
    state : Mapping
        Exactly the keys of :data:`STATE_KEYS`:

        ``time_s`` : float
            Session time [s], finite.
        ``indicator`` : int
            Visual indicator ``v`` in ``{-2, -1, 0, 1, 2}``; an integral float (``1.0``) is accepted.
        ``target_angle_deg``, ``actual_angle_deg`` : float
            Reference and measured pedal angle [deg], finite (positive in plantarflexion, toes down).
        ``status`` : str
            One of :data:`STATUSES`.
        ``cause`` : str or None
            Why the session is paused or stopped (shown with a protective stop); ``None`` if none.

    Returns
    -------
    dict
        A new dict with ``float``/``int``/``str``/``None`` values, in :data:`STATE_KEYS` order.

    Raises
    ------
    InputError
        If a key is missing or unknown, or a value has the wrong type or range; the error's
        ``column`` names the key.
    """
    if not isinstance(state, Mapping):
        raise InputError(f"HMI state must be a mapping with keys {', '.join(STATE_KEYS)}, "
                         f"got {type(state).__name__}")
    unknown = sorted(str(k) for k in state if k not in STATE_KEYS + OPTIONAL_STATE_KEYS)
    if unknown:
        raise InputError(f"unknown HMI state key(s) {', '.join(map(repr, unknown))}; "
                         f"allowed: {', '.join(STATE_KEYS + OPTIONAL_STATE_KEYS)}", column=unknown[0])
    missing = [k for k in STATE_KEYS if k not in state]
    if missing:
        raise InputError(f"HMI state is missing key(s) {', '.join(map(repr, missing))}", column=missing[0])

    out: dict[str, Any] = {}
    for key in ("time_s", "target_angle_deg", "actual_angle_deg"):
        out[key] = _finite_float(state[key], key)
    out["indicator"] = _indicator(state["indicator"])
    status = state["status"]
    if not isinstance(status, str) or status not in STATUSES:
        raise InputError(f"status must be one of {', '.join(map(repr, STATUSES))}, got {status!r}",
                         column="status")
    out["status"] = status
    cause = state["cause"]
    if cause is not None and not isinstance(cause, str):
        raise InputError(f"cause must be a string or None, got {type(cause).__name__}", column="cause")
    out["cause"] = cause
    prompt = state.get("prompt")
    if prompt is not None and not (isinstance(prompt, str) and len(prompt) <= 200):
        raise InputError(f"prompt must be a string of at most 200 characters or None, got {str(prompt)[:40]!r}",
                         column="prompt")
    clean = {k: out[k] for k in STATE_KEYS}
    if prompt is not None:
        clean["prompt"] = prompt
    return clean


def _finite_float(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{key} must be a real number, got {type(value).__name__} {value!r}", column=key)
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"{key} must be finite, got {x!r}", column=key)
    return x


def _indicator(value: Any) -> int:
    ok_type = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok_type and isinstance(value, numbers.Integral):
        v = int(value)
    elif ok_type and math.isfinite(float(value)) and float(value).is_integer():
        v = int(float(value))
    else:
        raise InputError(f"indicator must be an integer in {{-2, -1, 0, 1, 2}}, got {value!r}", column="indicator")
    if v not in INDICATORS:
        raise InputError(f"indicator must be in {{-2, -1, 0, 1, 2}}, got {v}", column="indicator")
    return v


def _sse(event: str, data: Any, event_id: int | None = None) -> bytes:
    """One Server-Sent Event as bytes (JSON data on a single ``data:`` line)."""
    lines = [f"event: {event}"]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    lines.append("data: " + json.dumps(data, allow_nan=False, separators=(",", ":")))
    return ("\n".join(lines) + "\n\n").encode("utf-8")


class HmiServer:
    """Serve the HMI page and push published session states to every open page.

    Parameters
    ----------
    host : str, default "127.0.0.1"
        Address to listen on. Keep the default unless the tablet is on another machine
        (``"0.0.0.0"`` exposes the page, read-only, to the whole network).
    port : int, default 0
        TCP port; ``0`` picks a free one, readable from :attr:`port` after :meth:`start`.
    heartbeat_s : float, default 0.25
        A ``heartbeat`` event is sent when nothing else was sent for this long (4 Hz).
    stale_after_s : float, default 1.0
        The page shows "connection lost" when no event arrived for this long. Must exceed
        ``heartbeat_s``; with the defaults a dead link is shown within about 1.2 s.
    max_event_rate_hz : float, default 50.0
        Upper bound on ``state`` events per second per client; states published faster are
        coalesced (the page always gets the latest).
    angle_range_deg : tuple of float, default (-30.0, 40.0)
        Range of the pedal-angle gauge [deg]: dorsiflexion stop to plantarflexion stop.
    allowed_hosts : sequence of str, default ()
        Host names (besides IP addresses, ``localhost`` and ``host``) a request's ``Host`` header
        may name; any other name gets ``421``.
    max_connections : int, default 16
        Connections served at once (event streams included); more are answered ``503``.
    request_deadline_s : float, default 5.0
        Time a client has to send its request line and headers [s]; then the connection is closed.
    operator : object, optional
        The session's operator controls (``token``, ``authorised(token)``, ``request(action, source)``,
        as :class:`workbench.robot.operator.OperatorControls`): enables the operator page and its actions.

    Attributes
    ----------
    port : int
        The requested port before :meth:`start`; the bound port after.

    Examples
    --------
    >>> hmi = HmiServer(port=0)
    >>> hmi.start()                                          # doctest: +SKIP
    >>> hmi.publish({"time_s": 0.0, "indicator": 1, "target_angle_deg": 5.0,
    ...              "actual_angle_deg": 4.2, "status": "running", "cause": None})  # doctest: +SKIP
    >>> hmi.url                                              # doctest: +SKIP
    'http://127.0.0.1:40213/'
    >>> hmi.stop()                                           # doctest: +SKIP
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, heartbeat_s: float = 0.25,
                 stale_after_s: float = 1.0, max_event_rate_hz: float = 50.0,
                 angle_range_deg: tuple[float, float] = (-30.0, 40.0), allowed_hosts: Sequence[str] = (),
                 max_connections: int = 16, request_deadline_s: float = 5.0, operator: Any = None):
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
            raise InputError(f"port must be an integer in 0..65535, got {port!r}", column="port")
        if not heartbeat_s > 0:
            raise InputError(f"heartbeat_s must be positive, got {heartbeat_s!r}", column="heartbeat_s")
        if not stale_after_s > heartbeat_s:
            raise InputError(f"stale_after_s ({stale_after_s!r}) must exceed heartbeat_s ({heartbeat_s!r})",
                             column="stale_after_s")
        if not max_event_rate_hz > 0:
            raise InputError(f"max_event_rate_hz must be positive, got {max_event_rate_hz!r}",
                             column="max_event_rate_hz")
        lo, hi = (float(a) for a in angle_range_deg)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"angle_range_deg must be two finite angles, low < high, got {angle_range_deg!r}",
                             column="angle_range_deg")
        if isinstance(max_connections, bool) or not isinstance(max_connections, int) or max_connections < 1:
            raise InputError(f"max_connections must be an integer >= 1, got {max_connections!r}",
                             column="max_connections")
        if not (isinstance(request_deadline_s, (int, float)) and 0 < request_deadline_s <= 3600):
            raise InputError(f"request_deadline_s must be in (0, 3600] s, got {request_deadline_s!r}",
                             column="request_deadline_s")
        self.host = host
        self.port = port
        self.allowed_hosts = frozenset(h.lower() for h in allowed_hosts) | {"localhost"} | (
            {host.lower()} if host not in ("", "0.0.0.0", "::") else set())
        self.max_connections = max_connections
        self.request_deadline_s = float(request_deadline_s)
        self.heartbeat_s = float(heartbeat_s)
        self.stale_after_s = float(stale_after_s)
        self.min_event_interval_s = 1.0 / float(max_event_rate_hz)
        self.angle_range_deg = (lo, hi)
        self.operator = operator

        self._cond = threading.Condition()
        self._state_json: str | None = None   # latest published state, already serialised
        self._version = 0                     # bumped by every publish
        self._published_at = 0.0              # time.monotonic() of the latest publish
        self._generation = 0                  # bumped by disconnect_clients(): streams of older ones end
        self._stopping = False
        self._clients = 0
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._assets = {route: (_read_asset(name), ctype) for route, (name, ctype) in _ASSETS.items()}

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> "HmiServer":
        """Bind the socket and serve on a background thread; returns at once (``self``).

        Raises
        ------
        InputError
            If the address cannot be bound (port in use, unknown host).
        RuntimeError
            If the server is already running.
        """
        if self._httpd is not None:
            raise RuntimeError("HmiServer is already running")
        try:
            httpd = _HttpServer((self.host, self.port), _Handler)
        except OSError as exc:
            raise InputError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}") from None
        httpd.hmi = self
        with self._cond:
            self._stopping = False
        self._httpd = httpd
        self.port = httpd.server_address[1]
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name=f"hmi-server-{self.port}", daemon=True)
        self._thread.start()
        log.info("HMI page at %s", self.url)
        return self

    def stop(self) -> None:
        """End every event stream, stop serving and close the socket. Safe to call twice."""
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        httpd.shutdown()
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> "HmiServer":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """Whether the server is serving."""
        return self._httpd is not None

    @property
    def url(self) -> str:
        """URL of the page, e.g. ``http://127.0.0.1:8765/``."""
        host = self.host if self.host not in ("", "0.0.0.0", "::") else "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    @property
    def operator_url(self) -> str | None:
        """The operator's page with the session's token, ``http://HOST:PORT/operator#token=...`` (None without one)."""
        return None if self.operator is None else f"{self.url}operator#token={self.operator.token}"

    # -- state ------------------------------------------------------------------------------

    def publish(self, state: Mapping[str, Any]) -> None:
        """Make ``state`` the latest session state and wake every event stream.

        Thread-safe and non-blocking: it validates, serialises and swaps one reference under a
        lock that no client holds while writing to its socket. Only the latest state is kept;
        calling it at 100 Hz is fine.

        Parameters
        ----------
        state : Mapping
            See :func:`validate_state`.

        Raises
        ------
        InputError
            If the state is invalid (the previous state stays published).
        """
        clean = validate_state(state)
        text = json.dumps(clean, allow_nan=False, separators=(",", ":"))
        now = time.monotonic()
        with self._cond:
            self._state_json = text
            self._version += 1
            self._published_at = now
            self._cond.notify_all()

    @property
    def latest_state(self) -> dict[str, Any] | None:
        """A copy of the latest published state, or ``None`` before the first publish."""
        with self._cond:
            text = self._state_json
        return None if text is None else json.loads(text)

    @property
    def client_count(self) -> int:
        """Number of open event streams (pages currently connected)."""
        with self._cond:
            return self._clients

    def disconnect_clients(self) -> None:
        """Close every open event stream (the server keeps serving; pages reconnect by themselves)."""
        with self._cond:
            self._generation += 1
            self._cond.notify_all()

    def host_allowed(self, host_header: str | None) -> bool:
        """Whether a request's ``Host`` header names this server: an IP address, ``localhost``, the bound host,
        or one of ``allowed_hosts`` (a missing header, HTTP/1.0, is allowed)."""
        if host_header is None:
            return True
        value = host_header.strip().lower()
        if value.startswith("["):
            name = value[1:value.find("]")] if "]" in value else value
        else:
            name = value.rsplit(":", 1)[0] if value.count(":") == 1 else value
        try:
            ipaddress.ip_address(name)
            return True
        except ValueError:
            return name.rstrip(".") in self.allowed_hosts

    def hello(self) -> dict[str, Any]:
        """The configuration sent to each page as its first event."""
        return {"heartbeat_s": self.heartbeat_s, "stale_after_s": self.stale_after_s,
                "angle_range_deg": list(self.angle_range_deg), "indicators": list(INDICATORS)}

    def _stream(self, write) -> None:
        """Write the event stream to ``write`` until the client goes, the server stops or
        :meth:`disconnect_clients` is called."""
        with self._cond:
            generation = self._generation
            self._clients += 1
        try:
            write(b"retry: 500\n\n" + _sse("hello", self.hello()))
            sent_version = 0
            last_sent = time.monotonic()
            while True:
                with self._cond:
                    # Wait for a new state, a heartbeat deadline, a disconnect or stop.
                    self._cond.wait_for(
                        lambda: (self._version != sent_version or self._stopping
                                 or self._generation != generation),
                        timeout=max(0.0, last_sent + self.heartbeat_s - time.monotonic()))
                    if self._stopping or self._generation != generation:
                        return
                    version, text, published_at = self._version, self._state_json, self._published_at
                now = time.monotonic()
                age_s = round(now - published_at, 3) if text is not None else None
                if version != sent_version and text is not None:
                    data = json.loads(text)
                    data["age_s"] = age_s
                    write(_sse("state", data, event_id=version))
                    sent_version = version
                    last_sent = time.monotonic()
                    # Coalesce faster publishes: the next wait picks up only the latest.
                    time.sleep(self.min_event_interval_s)
                elif now - last_sent >= self.heartbeat_s - 1e-3:
                    write(_sse("heartbeat", {"state_age_s": age_s, "version": version}))
                    last_sent = time.monotonic()
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError):
            return  # the page went away; it will reconnect if it wants to
        finally:
            with self._cond:
                self._clients -= 1


def _read_asset(name: str) -> bytes:
    try:
        return (resources.files("workbench") / "static" / name).read_bytes()
    except FileNotFoundError:  # pragma: no cover - packaging error
        raise RuntimeError(f"HMI page asset workbench/static/{name} is missing from the installation") from None


class _HttpServer(ThreadingHTTPServer):
    daemon_threads = True      # a stuck client never keeps the process alive
    allow_reuse_address = True
    hmi: HmiServer
    _BUSY = (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 13\r\n"
             b"Connection: close\r\n\r\ntoo many tabs")

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._active_lock = threading.Lock()
        self.active = 0

    def process_request(self, request: Any, client_address: Any) -> None:
        """Serve on a new thread, or answer 503 at once when ``max_connections`` are being served."""
        with self._active_lock:
            full = self.active >= self.hmi.max_connections
            if not full:
                self.active += 1
        if full:
            try:
                request.settimeout(0.5)
                request.sendall(self._BUSY)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release()

    def _release(self) -> None:
        with self._active_lock:
            self.active -= 1


class _Handler(BaseHTTPRequestHandler):
    server: _HttpServer
    server_version = "workbench-hmi"
    sys_version = ""
    timeout = 10.0  # socket timeout [s]: a client that stops reading cannot hold a thread forever

    def setup(self) -> None:
        super().setup()
        # the request line and headers must arrive within the deadline (a slowloris cannot hold a thread)
        self._deadline = threading.Timer(self.server.hmi.request_deadline_s, self._expire)
        self._deadline.daemon = True
        self._deadline.start()

    def _expire(self) -> None:
        try:
            self.connection.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def finish(self) -> None:
        self._deadline.cancel()
        super().finish()

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._deadline.cancel()
        hmi = self.server.hmi
        if not hmi.host_allowed(self.headers.get("Host")):
            self._reply(HTTPStatus.MISDIRECTED_REQUEST, b"misdirected request: unknown Host\n",
                        "text/plain; charset=utf-8")
            return
        path = self.path.split("?", 1)[0]
        if path in hmi._assets and (hmi.operator is not None or "operator" not in path):
            body, ctype = hmi._assets[path]
            self._reply(HTTPStatus.OK, body, ctype)
        elif path == "/events":
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream; charset=utf-8")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.close_connection = True

            def write(data: bytes) -> None:
                self.wfile.write(data)
                self.wfile.flush()

            hmi._stream(write)
        elif path == "/state":
            state = hmi.latest_state
            self._reply(HTTPStatus.OK, json.dumps(state).encode("utf-8"), "application/json")
        elif path == "/favicon.ico":
            self._reply(HTTPStatus.NO_CONTENT, b"", None)
        else:
            self._reply(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8")

    def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
        """``/operator/<action>`` with the session's token in ``X-Operator-Token``; 403 without it."""
        self._deadline.cancel()
        hmi = self.server.hmi
        text = "text/plain; charset=utf-8"
        if not hmi.host_allowed(self.headers.get("Host")):
            self._reply(HTTPStatus.MISDIRECTED_REQUEST, b"misdirected request: unknown Host\n", text)
            return
        path = self.path.split("?", 1)[0]
        if hmi.operator is None or not path.startswith("/operator/"):
            self._reply(HTTPStatus.NOT_FOUND, b"not found\n", text)
            return
        if not hmi.operator.authorised(self.headers.get("X-Operator-Token")):
            log.warning("operator action %s refused from %s: no or wrong token", path, self.address_string())
            self._reply(HTTPStatus.FORBIDDEN, b"forbidden: the operator's actions need the session's token\n", text)
            return
        try:
            answer = hmi.operator.request(path[len("/operator/"):], f"hmi {self.address_string()}")
        except ValueError as exc:
            self._reply(HTTPStatus.NOT_FOUND, f"{exc}\n".encode(), text)
            return
        self._reply(HTTPStatus.OK, json.dumps(answer).encode("utf-8"), "application/json")

    def _reply(self, status: HTTPStatus, body: bytes, ctype: str | None) -> None:
        self.send_response(status)
        if ctype is not None:
            self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Content-Security-Policy", _CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's signature)
        log.debug("%s %s", self.address_string(), format % args)
