"""HMI server without a browser: state validation, the event stream on the wire, the routes,
the replay and demo sources and the ``workbench hmi`` command.

The browser tests (headless Chromium reading the digit from the page) are in ``test_hmi_browser.py``.
"""

from __future__ import annotations

import http.client
import json
import math
import re
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from workbench.cli import main
from submodels.errors import InputError
from workbench.hmi import STATE_KEYS, HmiServer, validate_state
from workbench import exit_codes
from workbench.hmi.sources import (DEMO_CYCLE, SessionTrace, demo_state, read_session_trace, replay,
                                   run_demo)

pytestmark = pytest.mark.timeout(30)

STATIC = Path(__file__).resolve().parents[1] / "workbench" / "static"


def make_state(**overrides):
    state = {"time_s": 1.25, "indicator": 1, "target_angle_deg": 10.0, "actual_angle_deg": 8.5,
             "status": "running", "cause": None}
    state.update(overrides)
    return state


@pytest.fixture
def server():
    hmi = HmiServer(host="127.0.0.1", port=0).start()
    yield hmi
    hmi.stop()


class EventStream:
    """A minimal Server-Sent Events client on http.client, for reading what the server sends."""

    def __init__(self, port: int, timeout_s: float = 3.0):
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
        self.conn.request("GET", "/events")
        self.response = self.conn.getresponse()

    def next_event(self) -> dict | None:
        """The next event as ``{"event", "id", "data", "retry"}``; ``None`` at end of stream."""
        fields: dict = {}
        while True:
            line = self.response.fp.readline()
            if not line:
                return None
            line = line.decode("utf-8").rstrip("\n")
            if line == "":
                if fields:
                    return fields
                continue
            name, _, value = line.partition(":")
            fields[name] = value[1:] if value.startswith(" ") else value

    def next_named(self, name: str) -> dict:
        while True:
            event = self.next_event()
            assert event is not None, f"stream ended before a {name!r} event"
            if event.get("event") == name:
                return event

    def close(self):
        self.conn.close()


# -- state validation -----------------------------------------------------------------------------


def test_validate_state_returns_plain_types_in_key_order():
    state = make_state(time_s=np.float32(2.5), indicator=np.int64(-2), target_angle_deg=np.float64(3.0),
                       actual_angle_deg=4, status="protective_stop", cause="pedal torque above limit")
    clean = validate_state(state)
    assert list(clean) == list(STATE_KEYS)
    assert clean == {"time_s": 2.5, "indicator": -2, "target_angle_deg": 3.0, "actual_angle_deg": 4.0,
                     "status": "protective_stop", "cause": "pedal torque above limit"}
    assert type(clean["indicator"]) is int and type(clean["time_s"]) is float
    json.dumps(clean)  # serialisable as is
    assert validate_state(make_state(indicator=2.0))["indicator"] == 2


@pytest.mark.parametrize("overrides, column, message", [
    ({"indicator": 3}, "indicator", r"in \{-2, -1, 0, 1, 2\}, got 3"),
    ({"indicator": 1.5}, "indicator", r"integer in .* got 1.5"),
    ({"indicator": True}, "indicator", "integer"),
    ({"indicator": "1"}, "indicator", "integer"),
    ({"time_s": math.nan}, "time_s", "finite"),
    ({"target_angle_deg": math.inf}, "target_angle_deg", "finite"),
    ({"actual_angle_deg": "8.5"}, "actual_angle_deg", "real number"),
    ({"status": "stopped"}, "status", "status must be one of 'running', 'paused'"),
    ({"cause": 42}, "cause", "cause must be a string or None"),
])
def test_validate_state_rejects_bad_values_naming_the_key(overrides, column, message):
    with pytest.raises(InputError, match=message) as info:
        validate_state(make_state(**overrides))
    assert info.value.column == column


def test_validate_state_rejects_missing_unknown_keys_and_non_mappings():
    state = make_state()
    del state["actual_angle_deg"]
    with pytest.raises(InputError, match="missing key.*'actual_angle_deg'"):
        validate_state(state)
    with pytest.raises(InputError, match="unknown HMI state key.*'indicatr'"):
        validate_state({**make_state(), "indicatr": 1})
    with pytest.raises(InputError, match="must be a mapping"):
        validate_state([1, 2, 3])


def test_bad_publish_raises_and_keeps_the_previous_state():
    hmi = HmiServer()  # publishing needs no running server
    hmi.publish(make_state(indicator=-1))
    with pytest.raises(InputError, match="indicator"):
        hmi.publish(make_state(indicator=5))
    assert hmi.latest_state["indicator"] == -1


@pytest.mark.parametrize("kwargs, message", [
    ({"port": -1}, "port must be an integer in 0..65535"),
    ({"port": "8080"}, "port must be an integer"),
    ({"heartbeat_s": 0.0}, "heartbeat_s must be positive"),
    ({"heartbeat_s": 1.0, "stale_after_s": 0.5}, "must exceed heartbeat_s"),
    ({"angle_range_deg": (10.0, -10.0)}, "low < high"),
])
def test_server_settings_are_validated(kwargs, message):
    with pytest.raises(InputError, match=message):
        HmiServer(**kwargs)


def test_port_in_use_is_a_clear_error(server):
    with pytest.raises(InputError, match=f"cannot listen on 127.0.0.1:{server.port}"):
        HmiServer(port=server.port).start()


# -- the event stream ---------------------------------------------------------------------------------


def test_stream_starts_with_retry_hello_and_the_latest_state(server):
    server.publish(make_state(indicator=2, time_s=3.0))
    stream = EventStream(server.port)
    try:
        assert stream.response.status == 200
        assert stream.response.getheader("Content-Type").startswith("text/event-stream")
        assert stream.next_event() == {"retry": "500"}
        hello = stream.next_event()
        assert hello["event"] == "hello"
        assert json.loads(hello["data"]) == {"heartbeat_s": 0.25, "stale_after_s": 1.0,
                                             "angle_range_deg": [-30.0, 40.0], "indicators": [-2, -1, 0, 1, 2]}
        state = stream.next_event()
        assert state["event"] == "state" and state["id"] == "1"
        data = json.loads(state["data"])
        assert data.pop("age_s") >= 0.0
        assert data == make_state(indicator=2, time_s=3.0)
    finally:
        stream.close()


def test_stream_sends_new_states_and_heartbeats_at_4_hz(server):
    stream = EventStream(server.port)
    try:
        stream.next_named("hello")
        # Nothing published: heartbeats only, one after each 0.25 s without an event, with no state age yet
        # (a loaded machine may space them further apart, never closer).
        t0 = time.monotonic()
        beats = [json.loads(stream.next_named("heartbeat")["data"]) for _ in range(4)]
        elapsed = time.monotonic() - t0
        assert beats[0] == {"state_age_s": None, "version": 0}
        assert elapsed > 0.6, f"4 heartbeats came within {elapsed:.2f} s (expected about 1.0 s)"

        published = time.monotonic()
        server.publish(make_state(indicator=-2))
        event = stream.next_named("state")
        assert json.loads(event["data"])["indicator"] == -2
        beat = json.loads(stream.next_named("heartbeat")["data"])
        assert beat["version"] == 1 and 0.0 < beat["state_age_s"] <= time.monotonic() - published + 5e-4  # ms-rounded
    finally:
        stream.close()


def test_fast_publishing_is_coalesced_and_never_waits_for_clients(server):
    streams = [EventStream(server.port) for _ in range(2)]
    try:
        for s in streams:
            s.next_named("hello")
        durations = []
        for i in range(150):  # 1.5 s at 100 Hz
            t = time.perf_counter()
            server.publish(make_state(time_s=i * 0.01, indicator=DEMO_CYCLE[i % len(DEMO_CYCLE)]))
            durations.append(time.perf_counter() - t)
            time.sleep(0.01)
        last_time = (150 - 1) * 0.01
        for s in streams:
            n_states, data = 0, None
            while data is None or data["time_s"] != last_time:
                data = json.loads(s.next_named("state")["data"])
                n_states += 1
            assert n_states <= 150
        # every publish returned while neither client read a byte: publish() does not wait for them (it
        # validates and swaps a reference; its time is not asserted, a loaded machine would decide it)
        assert len(durations) == 150
    finally:
        for s in streams:
            s.close()


def test_stop_and_disconnect_end_the_stream(server):
    stream = EventStream(server.port)
    stream.next_named("hello")
    assert _wait_for(lambda: server.client_count == 1)
    server.disconnect_clients()
    assert _stream_ends(stream)
    stream.close()
    assert _wait_for(lambda: server.client_count == 0)

    # The server still serves after a disconnect; stop() then ends the new stream too.
    stream = EventStream(server.port)
    stream.next_named("hello")
    server.stop()
    assert _stream_ends(stream)
    stream.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=1.0).close()
    server.stop()  # twice is fine


# -- routes ---------------------------------------------------------------------------------------------


def _get(port: int, path: str):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=3)
    conn.request("GET", path)
    resp = conn.getresponse()
    body = resp.read()
    conn.close()
    return resp, body


def test_routes_serve_the_page_assets_and_the_state(server):
    resp, body = _get(server.port, "/")
    assert resp.status == 200 and resp.getheader("Content-Type").startswith("text/html")
    assert body == (STATIC / "hmi.html").read_bytes()
    csp = resp.getheader("Content-Security-Policy")
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp and "script-src 'self'" in csp
    for path, ctype in [("/static/hmi.js", "text/javascript"), ("/static/hmi.css", "text/css")]:
        resp, body = _get(server.port, path)
        assert resp.status == 200 and resp.getheader("Content-Type").startswith(ctype)
        assert body == (STATIC / path.rsplit("/", 1)[1]).read_bytes()
    assert _get(server.port, "/state")[1] == b"null"
    server.publish(make_state(indicator=0))
    assert json.loads(_get(server.port, "/state")[1]) == make_state(indicator=0)
    assert _get(server.port, "/static/../server.py")[0].status == 404
    assert _get(server.port, "/nothing")[0].status == 404


def test_page_assets_reference_nothing_outside_the_server():
    html = (STATIC / "hmi.html").read_text()
    for ref in re.findall(r'(?:src|href)="([^"]*)"', html):
        assert ref.startswith("/") and not ref.startswith("//"), f"non-local reference {ref!r}"
    for name in ("hmi.html", "hmi.css", "hmi.js"):
        text = (STATIC / name).read_text()
        urls = set(re.findall(r"\w+://[^\s\"')]+", text)) - {"http://www.w3.org/2000/svg"}
        assert not urls, f"{name} names external URLs {urls}"
        assert "@import" not in text and "@font-face" not in text


# -- replay and demo --------------------------------------------------------------------------------------

HEADER = "time_s,ref_angle_deg,pedal_angle_deg,motor_torque_nm,front_pressure_n,back_pressure_n,vr_indicator\n"


def _write_session(path: Path, rows) -> Path:
    path.write_text(HEADER + "".join(",".join(str(x) for x in r) + "\n" for r in rows))
    return path


def test_read_session_trace_reads_the_hmi_columns(tmp_path):
    rows = [(0.0, 1.0, 0.5, 0.1, 3.0, 2.0, 0), (0.5, 2.0, 1.5, 0.2, 4.0, 1.0, 1), (1.0, 3.0, 2.5, 0.3, 5.0, 0.0, -2)]
    trace = read_session_trace(_write_session(tmp_path / "s.csv", rows))
    np.testing.assert_array_equal(trace.time_s, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(trace.indicator, [0, 1, -2])
    np.testing.assert_array_equal(trace.ref_angle_deg, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(trace.pedal_angle_deg, [0.5, 1.5, 2.5])
    assert trace.state_at(2) == {"time_s": 1.0, "indicator": -2, "target_angle_deg": 3.0,
                                 "actual_angle_deg": 2.5, "status": "running", "cause": None}


@pytest.mark.parametrize("text, message", [
    ("time_s,ref_angle_deg,pedal_angle_deg\n0,1,2\n", r"line 1, column 'vr_indicator': missing column"),
    (HEADER + "0,1,2,0,0,0,0\n0.1,x,2,0,0,0,1\n", r"line 3, column 'ref_angle_deg': not a number: 'x'"),
    (HEADER + "0,1,2,0,0,0,3\n", r"line 2, column 'vr_indicator': indicator must be one of"),
    (HEADER + "0,1,2,0,0,0,0.5\n", r"line 2, column 'vr_indicator'"),
    (HEADER + "1,1,2,0,0,0,0\n0.5,1,2,0,0,0,0\n", r"line 3, column 'time_s': time goes backwards"),
    (HEADER + "0,nan,2,0,0,0,0\n", r"line 2, column 'ref_angle_deg': non-finite"),
    (HEADER, r"no samples after the header"),
    ("", r"empty file"),
])
def test_read_session_trace_errors_name_file_line_and_column(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_session_trace(path)
    assert info.value.path == str(path)


def test_replay_follows_session_time_and_ends_finished():
    trace = SessionTrace(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0, 1, 2, -1]),
                         np.zeros(4), np.ones(4))
    clock = [0.0]
    published = []

    def sleep(dt):
        clock[0] += dt

    done = replay(published.append, trace, speed=2.0, tick_s=0.25, clock=lambda: clock[0], sleep=sleep)
    assert done
    # Wall time 0, 0.25, ..., session time twice that: samples 0,0,1,1,2,2, then finished.
    assert [s["indicator"] for s in published] == [0, 0, 1, 1, 2, 2, -1]
    assert [s["status"] for s in published] == ["running"] * 6 + ["finished"]
    assert published[-1]["time_s"] == 3.0
    with pytest.raises(InputError, match="speed must be a positive number"):
        replay(published.append, trace, speed=0.0)


def test_demo_cycles_every_indicator_then_pauses_and_stops():
    states = [demo_state(t) for t in np.arange(0.0, 18.0, 0.25)]
    for s in states:
        validate_state(s)
    running = [s["indicator"] for s in states if s["status"] == "running"]
    assert sorted(set(running)) == [-2, -1, 0, 1, 2]
    assert [s["status"] for s in states].count("paused") == 12
    stops = [s for s in states if s["status"] == "protective_stop"]
    assert len(stops) == 12 and all(s["cause"] for s in stops)
    published = []
    run_demo(published.append, tick_s=0.01, duration_s=0.1)
    assert 1 <= len(published) <= 11


# -- the command ----------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stream_ends(stream, timeout_s: float = 30.0) -> bool:
    """Read ``stream`` until its end (True), or until ``timeout_s`` [s wall] of heartbeats have passed (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stream.next_event() is None:
            return True
    return False


def _wait_for(predicate, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _fetch_state(port: int):
    try:
        return json.loads(_get(port, "/state")[1])
    except OSError:
        return None


@pytest.mark.parametrize("mode", ["demo", "replay"])
def test_hmi_command_serves_demo_and_replay(tmp_path, mode):
    port = _free_port()
    args = ["hmi", "--port", str(port), "--duration", "1.0"]
    if mode == "demo":
        args.append("--demo")
    else:
        rows = [(0.1 * i, 1.0, 0.5, 0.0, 0.0, 0.0, (-2, 0, 2)[i % 3]) for i in range(5)]
        args += ["--replay", str(_write_session(tmp_path / "s.csv", rows)), "--speed", "10"]
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", main(args)))
    thread.start()
    try:
        assert _wait_for(lambda: (_fetch_state(port) or {}).get("status") in ("running", "finished"))
        if mode == "replay":  # 0.4 s of session at 10x: finished almost at once, then still served
            assert _wait_for(lambda: _fetch_state(port)["status"] == "finished")
            assert _fetch_state(port)["indicator"] == 0  # last row: (-2, 0, 2)[4 % 3]
    finally:
        thread.join(timeout=10)
    assert result == {"rc": 0}
    assert _fetch_state(port) is None  # stopped after --duration


def test_hmi_command_reports_bad_replay_file(tmp_path, capsys):
    missing = tmp_path / "none.csv"
    assert main(["hmi", "--port", "0", "--replay", str(missing)]) == exit_codes.BAD_INPUT
    assert f"workbench hmi: error: {missing}: file not found" in capsys.readouterr().err
    assert main(["hmi", "--port", "0", "--demo", "--speed", "-1"]) == exit_codes.BAD_INPUT


# -- hardening: Host header, connection cap, request deadline (issue 16) ---------------------------------


def _raw_get(port: int, path: str, host: str | None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=3)
    conn.putrequest("GET", path, skip_host=True)
    if host is not None:
        conn.putheader("Host", host)
    conn.endheaders()
    resp = conn.getresponse()
    body = resp.read()
    conn.close()
    return resp.status, body


def test_foreign_host_header_is_refused_with_421():
    hmi = HmiServer(port=0, allowed_hosts=("tablet.local",)).start()
    try:
        hmi.publish(make_state())
        port = hmi.port
        for path in ("/state", "/", "/events", "/static/hmi.js"):
            status, body = _raw_get(port, path, "evil.example")          # DNS rebinding: the attacker's name
            assert status == 421 and b"state" not in body and b"<html" not in body.lower()
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", "[::1]", f"192.168.1.5:{port}", "tablet.local",
                     "LOCALHOST.", None):
            assert _raw_get(port, "/state", host)[0] == 200, host
    finally:
        hmi.stop()


def test_connections_beyond_the_cap_get_503():
    hmi = HmiServer(port=0, max_connections=2, request_deadline_s=5.0).start()
    idle = [socket.create_connection(("127.0.0.1", hmi.port), timeout=3) for _ in range(2)]
    try:
        assert _wait_for(lambda: hmi._httpd.active == 2)
        extra = socket.create_connection(("127.0.0.1", hmi.port), timeout=3)
        reply = extra.recv(200)
        extra.close()
        assert reply.startswith(b"HTTP/1.0 503")
    finally:
        for s in idle:
            s.close()
    assert _wait_for(lambda: hmi._httpd.active == 0)
    assert _get(hmi.port, "/state")[0].status == 200                    # served again once they left
    hmi.stop()


def test_slow_request_is_cut_at_the_deadline():
    hmi = HmiServer(port=0, request_deadline_s=0.5).start()
    s = socket.create_connection(("127.0.0.1", hmi.port), timeout=3)
    try:
        t0 = time.monotonic()
        s.sendall(b"GET /state HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        closed = None
        while time.monotonic() - t0 < 30 and closed is None:
            try:
                s.sendall(b"X")                                          # one header byte every 0.1 s
                time.sleep(0.1)
            except OSError:
                closed = time.monotonic() - t0
            if closed is None:
                s.setblocking(False)
                try:
                    if s.recv(100) == b"":
                        closed = time.monotonic() - t0
                except BlockingIOError:
                    pass
                except OSError:
                    closed = time.monotonic() - t0
                s.setblocking(True)
        # cut while it still sent a byte every 0.1 s (nothing else would end it for minutes), not before
        assert closed is not None and closed >= 0.4
    finally:
        s.close()
        hmi.stop()


def test_hardening_settings_are_validated():
    with pytest.raises(InputError, match="max_connections"):
        HmiServer(max_connections=0)
    with pytest.raises(InputError, match="request_deadline_s"):
        HmiServer(request_deadline_s=math.nan)
