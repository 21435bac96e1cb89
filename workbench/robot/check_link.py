"""The conformance checker's side of the link: its options, one connection (:class:`Probe`), the session steps.

A lab runs it against its own robot end (a CORC app, a real-time Linux PC, a Simulink target,
the C++ reference end, ``workbench robot-sim``) to see that the robot side follows
``docs/protocol.md``: the handshake and its versions, every rejection rule, the hard limits a
client cannot loosen, the watchdogs, STOP and BYE, the latched protective stop, authentication
and the command echo. It speaks the protocol only (the framing of
:mod:`workbench.robot.protocol`, the controller's side); it knows nothing of any robot end's
code. What each check sends and expects is in ``docs/robot-check.md``.

It is safe on real hardware. Every CONFIGURE it sends carries zero-gain sub-controller banks
and torque caps of ``bench_torque_nm`` (default 1 N m), and in the default mode, ``drive-off``,
every command disables the drive; ``bench`` mode also sends enabling commands (zero gains, the
small caps), which the checks of gains, references and torque-mode caps need (in ``drive-off``
they are skipped, each with its reason).

Checks that make the robot latch its protective stop come last. Between them the robot needs
the operator's reset (``reset``, e.g. the command line's prompt or ``--reset-command``); without
one, the first of them runs and the rest are skipped with a line that says why.

The checks and the runner are in :mod:`workbench.robot.check`; this module holds what they
share: the options, the probe (one connection), the checks' CONFIGURE and commands, the
operator reset and the streamed session.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from submodels.errors import ConfigError, InputError
from workbench.robot import protocol as proto

#: WELCOME ``robot`` names of simulated robot ends (a name starting with one of these counts):
#: only they are checked without ``--yes``.
SIMULATED_ROBOTS = ("workbench robot-sim",)
#: The checks' CONFIGURE ``dp_max_n`` [N] and ``tracking_time_constant_s`` [s] (both required).
DP_MAX_N = 50.0
TRACKING_TIME_CONSTANT_S = 0.1
MODES = ("drive-off", "bench")
#: WELCOME ``limits`` entries the checks read (``docs/protocol.md``, the robot's hard limits).
REQUIRED_LIMITS = ("angle_min_deg", "angle_max_deg", "torque_min_nm", "torque_max_nm", "speed_limit_deg_s",
                   "link_timeout_s", "max_ack_lag_s")
#: A robot-side stop must reach the controller within this of the refused frame [s wall] (docs/protocol.md).
STOP_BOUND_S = 0.3
#: After a STOP the robot keeps streaming this long, then closes [s wall].
STOP_LINGER_S = 0.5
NO_COMMAND = 0xFFFFFFFF
CLIENT_NAME = "workbench robot-check"


@dataclass(frozen=True)
class CheckOptions:
    """What ``robot-check`` runs and how.

    Attributes
    ----------
    url : str
        ``tcp://HOST:PORT`` of the robot end.
    key : bytes, optional
        The shared session key (the authentication checks then test a keyed robot; without it, an
        unkeyed one).
    mode : {"drive-off", "bench"}
        ``drive-off``: every command disables the drive; ``bench``: enabling commands too, with
        zero gains and the torque caps at ``bench_torque_nm``.
    bench_torque_nm : float, default 1
        The torque caps (and the human torque limit) of every CONFIGURE the checks send [N m].
    margin_s : float, default 0.3
        Added to each stated time bound (a stop, the watchdog) before a check fails [s wall].
    timeout_s : float, default 2
        Longest wait for an answer the robot owes [s wall].
    only : tuple of str
        Run only these checks (a name, or a prefix such as ``"frame"``); ``handshake`` always runs.
    reset : callable, optional
        ``reset(cause)``: returns once the operator has reset the robot's latched protective stop
        (asked on the terminal, or a command run); None: no reset is possible.
    reset_wait_s : float, default 10
        How long after ``reset`` returns the robot may take to accept a HELLO again [s wall].
    """

    url: str
    key: bytes | None = None
    mode: str = "drive-off"
    bench_torque_nm: float = 1.0
    margin_s: float = 0.3
    timeout_s: float = 2.0
    only: tuple[str, ...] = ()
    reset: Callable[[str], None] | None = None
    reset_wait_s: float = 10.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"must be one of {', '.join(MODES)}, got {self.mode!r}", column="mode")
        for name, lo, hi in (("bench_torque_nm", 1e-3, 5.0), ("margin_s", 0.0, 10.0), ("timeout_s", 0.05, 60.0),
                             ("reset_wait_s", 0.1, 600.0)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and lo <= value <= hi):   # NaN fails too
                raise ConfigError(f"must be a number in {lo:g} .. {hi:g}, got {value!r}", column=name)
        proto.parse_robot_url(self.url)
        proto.require_key_for(proto.parse_robot_url(self.url)[0], self.key, what="robot-check of a robot at")


@dataclass(frozen=True)
class CheckResult:
    """One check's verdict: ``outcome`` PASS, FAIL or SKIP, what was sent and what came back."""

    name: str
    outcome: str
    sent: str
    got: str

    def line(self) -> str:
        return f"{self.outcome:<4}  {self.name:<34} sent: {self.sent}  ->  {self.got}"


@dataclass(frozen=True)
class Reply:
    """What a robot answered: a session frame (``kind`` its type name) or ``closed`` / ``silence`` / ``bad frame``."""

    kind: str
    body: Mapping[str, Any] | None = None
    detail: str = ""

    @property
    def text(self) -> str:
        if self.kind == "REJECT" and self.body is not None:
            return f"REJECT {str(self.body.get('reason'))[:150]!r}"
        if self.kind in ("closed", "silence", "bad frame"):
            return self.kind + (f" ({self.detail[:150]})" if self.detail else "")
        return self.kind


# ---------------------------------------------------------------------------------------------
# One connection
# ---------------------------------------------------------------------------------------------
class Probe:
    """One connection to the robot end, free to send anything (valid frames or broken ones).

    Parameters
    ----------
    url : str
    auth : LinkAuth, optional
        Tags every frame :meth:`send` sends and verifies the robot's (None: an unkeyed link).
    timeout_s : float
        Connect timeout and default answer wait [s].
    """

    def __init__(self, url: str, auth: proto.LinkAuth | None, timeout_s: float):
        host, port = proto.parse_robot_url(url)
        try:
            sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise InputError(f"cannot connect to the robot at {url}: {exc.strerror or exc}", column="robot") from None
        self.auth = auth
        self.link = proto.Link(sock, send_timeout_s=0.5, auth=auth)
        self.timeout_s = timeout_s
        self.samples: list[proto.SensorFrame] = []
        self.bad: list[str] = []
        self.heartbeat_replies = 0
        self.closed = False
        self.last_bytes = b""
        self._pending: list[proto.Item] = []     # received after the frame :meth:`reply` returned, in the same read

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.link.close()

    def send(self, frame: proto.Frame) -> int:
        """Send a valid frame with the next sequence number (its bytes kept in :attr:`last_bytes`)."""
        seq = self.link.next_seq()
        self.last_bytes = proto.encode(frame, seq, auth=self.auth)
        self.link.send_bytes(self.last_bytes)
        return seq

    def send_bytes(self, data: bytes) -> None:
        self.link.send_bytes(data)

    def raw(self, frame_type: int, payload: bytes, **parts: Any) -> bytes:
        """A frame with this link's next sequence number (unless ``seq`` is given) and tag, ``parts`` broken."""
        seq = parts.pop("seq", None)
        return proto.encode_raw(frame_type, self.link.next_seq() if seq is None else seq, payload,
                                auth=parts.pop("auth", self.auth), **parts)

    def hello(self, **fields: Any) -> Reply:
        body = {"protocol": proto.PROTOCOL_NAME, "versions": [proto.PROTOCOL_VERSION], "client": CLIENT_NAME,
                **(self.auth.hello_fields() if self.auth is not None else {}), **fields}
        self.send(proto.JsonMessage(proto.FrameType.HELLO, body))
        return self.reply()

    def configure(self, body: Mapping[str, Any]) -> Reply:
        self.send(proto.JsonMessage(proto.FrameType.CONFIGURE, body))
        return self.reply()

    def receive(self, timeout_s: float) -> list[proto.Item]:
        """Items received within ``timeout_s`` (heartbeat requests answered, samples kept); [] once closed."""
        if self._pending:
            items, self._pending = self._pending, []
            return items
        if self.closed:
            return []
        try:
            items = self.link.receive(timeout_s)
        except proto.LinkClosed:
            self.closed = True
            return []
        for item in items:
            if isinstance(item, proto.SensorFrame):
                self.samples.append(item)
            elif isinstance(item, proto.Heartbeat):
                if item.reply:
                    self.heartbeat_replies += 1
                else:
                    self.send(proto.Heartbeat(item.time_s, True))
            elif isinstance(item, proto.Rejected):
                self.bad.append(item.reason)
        return items

    def reply(self, timeout_s: float | None = None) -> Reply:
        """The robot's next session frame, or ``closed`` / ``silence`` / ``bad frame`` (a frame it sent refused)."""
        deadline = proto.now_s() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            remaining = deadline - proto.now_s()
            if remaining <= 0:
                return Reply("silence", detail=f"nothing within {self.timeout_s:g} s")
            items = self.receive(min(remaining, 0.05))
            for i, item in enumerate(items):
                if isinstance(item, (proto.JsonMessage, proto.Rejected)):
                    self._pending = items[i + 1:]
                    if isinstance(item, proto.Rejected):
                        return Reply("bad frame", detail=item.reason)
                    return Reply(item.type.name, dict(item.body))
            if self.closed:
                return Reply("closed", detail="the robot closed the link")

    def wait_closed(self, timeout_s: float) -> bool:
        """True when the robot closes the link within ``timeout_s`` (everything it sends meanwhile is read)."""
        deadline = proto.now_s() + timeout_s
        while not self.closed and proto.now_s() < deadline:
            self.receive(min(0.05, max(0.0, deadline - proto.now_s())))
        return self.closed


# ---------------------------------------------------------------------------------------------
# WELCOME
# ---------------------------------------------------------------------------------------------
def number(value: Any) -> bool:
    """A finite number that is no bool (what a JSON field holding a number must be; a 400-digit integer is not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def welcome_problems(body: Mapping[str, Any], keyed: bool) -> list[str]:
    """What a WELCOME lacks or gets wrong (``docs/protocol.md``, Session step 2)."""
    problems = []
    if body.get("protocol") != proto.PROTOCOL_NAME or body.get("version") != proto.PROTOCOL_VERSION:
        problems.append(f"protocol {body.get('protocol')!r} version {body.get('version')!r}")
    for name in ("sensor_rate_hz", "servo_rate_hz"):
        if not (number(body.get(name)) and body[name] > 0):
            problems.append(f"{name} {body.get(name)!r}")
    if not (isinstance(body.get("modes"), list) and "selection" in body["modes"]):
        problems.append(f"modes {body.get('modes')!r} (must list 'selection')")
    mech = body.get("mechanical")
    if not (isinstance(mech, dict) and all(number(mech.get(k)) for k in
                                           ("angle_min_deg", "angle_max_deg", "torque_limit_nm"))):
        problems.append(f"mechanical {mech!r}")
    lim = body.get("limits")
    if not (isinstance(lim, dict) and all(number(lim.get(k)) for k in REQUIRED_LIMITS)):
        problems.append(f"limits lacks one of {', '.join(REQUIRED_LIMITS)}")
    elif not (lim["angle_min_deg"] < 0 < lim["angle_max_deg"] and lim["torque_min_nm"] < 0 < lim["torque_max_nm"]):
        problems.append("limits: the range of motion or the torque caps do not straddle 0")
    if body.get("authenticated") is not keyed:
        problems.append(f"authenticated {body.get('authenticated')!r} on a link {'with' if keyed else 'without'} a key")
    return problems


def is_simulated(welcome: Mapping[str, Any]) -> bool:
    """Whether WELCOME's ``robot`` names a simulated robot end (:data:`SIMULATED_ROBOTS`)."""
    name = welcome.get("robot")
    return isinstance(name, str) and any(name.startswith(s) for s in SIMULATED_ROBOTS)


# ---------------------------------------------------------------------------------------------
# CONFIGURE and commands
# ---------------------------------------------------------------------------------------------
def configure_body(limits: Mapping[str, float], *, torque_cap_nm: float) -> dict[str, Any]:
    """The checks' CONFIGURE: zero-gain banks, torque caps ``+-torque_cap_nm``, the rest at the robot's limits.

    The one place where the checks' CONFIGURE is built.
    """
    body: dict[str, Any] = {
        "machine_pid": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], "human_pd": [[0.0, 0.0], [0.0, 0.0]],
        "derivative_time_constant_s": 0.01, "bumpless_time_constant_s": 0.05,
        "human_torque_limit_nm": torque_cap_nm,
        "torque_min_nm": max(-torque_cap_nm, limits["torque_min_nm"]),
        "torque_max_nm": min(torque_cap_nm, limits["torque_max_nm"]),
        "angle_min_deg": limits["angle_min_deg"], "angle_max_deg": limits["angle_max_deg"],
        "velocity_limit_deg_s": limits["speed_limit_deg_s"], "pressure_baseline_n": 20.0,
        "link_timeout_s": limits["link_timeout_s"], "max_ack_lag_s": limits["max_ack_lag_s"],
        "dp_max_n": DP_MAX_N, "tracking_time_constant_s": TRACKING_TIME_CONSTANT_S}
    return body


def valid_command(sample: proto.SensorFrame, *, enable: bool, indicator: int = 0,
                  angle_range_deg: tuple[float, float] = (-math.inf, math.inf)) -> proto.CommandFrame:
    """The checks' command answering ``sample``: machine PID 0 and rest (zero gains), a reference held at the pedal."""
    lo, hi = (math.radians(a) for a in angle_range_deg)
    angle = min(max(sample.angle_rad, lo), hi) if math.isfinite(sample.angle_rad) else 0.0
    return proto.CommandFrame(sensor_seq_ack=sample.seq, enable=enable, indicator=indicator if enable else 0,
                              machine_index=0, human_index=-1, ref_time_s=sample.time_s, ref_angle_rad=angle)


# ---------------------------------------------------------------------------------------------
# The runner
# ---------------------------------------------------------------------------------------------
class SkipRest(Exception):
    """No further latching check can run (the robot stays latched): the reason."""


@dataclass
class StreamRun:
    """What one streamed session showed (wall times from :func:`workbench.robot.protocol.now_s`)."""

    samples: list[proto.SensorFrame] = field(default_factory=list)
    sent: dict[int, int] = field(default_factory=dict)      # command seq -> indicator asked for
    fault_wall_s: float | None = None
    stop_wall_s: float | None = None
    stop_cause: str | None = None
    closed: bool = False
    replies: list[Reply] = field(default_factory=list)
    heartbeat_replies: int = 0
    drive_on_after_stop: bool = False

    def stop_delay_s(self) -> float | None:
        if self.stop_wall_s is None or self.fault_wall_s is None:
            return None
        return self.stop_wall_s - self.fault_wall_s


class Checker:
    """Runs the checks against one robot end and collects the results.

    Parameters
    ----------
    options : CheckOptions
    out : callable
        ``out(line)`` for each result line as it is decided.
    """

    def __init__(self, options: CheckOptions, out: Callable[[str], None] = lambda line: None):
        self.opt = options
        self.out = out
        self.results: list[CheckResult] = []
        self.welcome: dict[str, Any] = {}
        self.limits: dict[str, float] = {}

    # -- results ---------------------------------------------------------------------------
    def wanted(self, name: str) -> bool:
        """Whether ``name`` is selected (``handshake`` always is)."""
        return (not self.opt.only or name == "handshake"
                or any(name == o or name.startswith(o.rstrip(".") + ".") for o in self.opt.only))

    def record(self, name: str, ok: bool | None, sent: str, got: str) -> CheckResult:
        """Record a verdict (``ok`` None: skipped) and print its line; a check not selected is not recorded."""
        result = CheckResult(name, "SKIP" if ok is None else "PASS" if ok else "FAIL", sent, got)
        if self.wanted(name):
            self.results.append(result)
            self.out(result.line())
        return result

    @property
    def failed(self) -> list[CheckResult]:
        return [r for r in self.results if r.outcome == "FAIL"]

    # -- connections -----------------------------------------------------------------------
    def auth(self, key: bytes | None = None) -> proto.LinkAuth | None:
        key = self.opt.key if key is None else key
        return proto.LinkAuth(key, "controller") if key is not None else None

    def probe(self, auth: proto.LinkAuth | None | str = "session") -> Probe:
        """A new connection; ``auth`` "session" (the default): tagged exactly when the options have a key."""
        return Probe(self.opt.url, self.auth() if auth == "session" else auth, self.opt.timeout_s)

    def body(self, **changes: Any) -> dict[str, Any]:
        return {**configure_body(self.limits, torque_cap_nm=self.opt.bench_torque_nm), **changes}

    @property
    def bench(self) -> bool:
        return self.opt.mode == "bench"

    def welcomed(self) -> Probe:
        """A connection past WELCOME (or an error naming what the robot said instead)."""
        probe = self.probe()
        reply = probe.hello()
        if reply.kind != "WELCOME":
            probe.close()
            raise SkipRest(f"HELLO answered by {reply.text}")
        return probe

    def end_orderly(self, probe: Probe, ack: int | None = None) -> Reply:
        """A disabling command (when streaming) and BYE; the robot's answer (it must not latch on this)."""
        try:
            if ack is not None:
                probe.send(proto.CommandFrame(sensor_seq_ack=ack, enable=False))
            probe.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": len(probe.samples)}))
        except proto.LinkClosed:
            return Reply("closed", detail="the robot closed the link before BYE")
        while True:
            reply = probe.reply()
            if reply.kind not in ("STOP", "bad frame"):
                return reply

    def unlatched(self, name: str, cause: str) -> None:
        """Make sure a new session can start: reset the robot's latched stop through the operator if it is latched.

        Raises
        ------
        SkipRest
            The robot stays latched (no reset possible, or the reset did not take).
        """
        with self.probe() as probe:
            first = probe.hello()
        if first.kind == "WELCOME":
            return
        if first.kind != "REJECT":
            raise SkipRest(f"before {name}: HELLO answered by {first.text}")
        if self.opt.reset is None:
            raise SkipRest("the robot's protective stop is latched and no operator reset is available (run "
                           "robot-check on a terminal to be asked for it, or give --reset-command)")
        self.opt.reset(cause)
        deadline = proto.now_s() + self.opt.reset_wait_s
        while proto.now_s() < deadline:
            with self.probe() as probe:
                if probe.hello().kind == "WELCOME":
                    return
            time.sleep(0.1)
        raise SkipRest(f"the robot still refuses a HELLO {self.opt.reset_wait_s:g} s after the operator reset")

    # -- streaming -------------------------------------------------------------------------
    def stream(self, probe: Probe, *, seconds: float, fault: Callable[[Probe, proto.SensorFrame], None] | None = None,
               fault_at: int = 10, answer_after_fault: bool = True, heartbeat_period_s: float | None = None,
               stop_when_stopped: bool = True) -> StreamRun:
        """Answer every sample with the checks' command; call ``fault`` on sample ``fault_at``.

        Streams ``seconds`` after the fault (or in all, without one), or until the robot has stopped
        and closed. A stop is the first STOP frame or the first sample with the protective-stop bit.
        """
        run = StreamRun()
        start = proto.now_s()
        deadline = start + seconds
        next_heartbeat = math.inf
        last = None
        while proto.now_s() < deadline and not probe.closed:
            for item in probe.receive(0.01):
                if isinstance(item, proto.JsonMessage):
                    run.replies.append(Reply(item.type.name, dict(item.body)))
                    if item.type == proto.FrameType.STOP and run.stop_wall_s is None:
                        run.stop_wall_s, run.stop_cause = proto.now_s(), str(item.body.get("cause"))[:200]
                if not isinstance(item, proto.SensorFrame):
                    continue
                last = item
                run.samples.append(item)
                if item.status & proto.Status.PROTECTIVE_STOP and run.stop_wall_s is None:
                    run.stop_wall_s, run.stop_cause = proto.now_s(), "status bit 0x02"
                if run.stop_wall_s is not None:
                    run.drive_on_after_stop |= bool(item.status & proto.Status.DRIVE_ENABLED)
                    continue
                if fault is not None and len(run.samples) == fault_at + 1:
                    run.fault_wall_s = proto.now_s()
                    fault(probe, item)
                    deadline = run.fault_wall_s + seconds
                    if heartbeat_period_s is not None:
                        next_heartbeat = run.fault_wall_s
                elif run.fault_wall_s is None or answer_after_fault:
                    self._answer(probe, item, run)
            if proto.now_s() >= next_heartbeat:
                probe.send(proto.Heartbeat(proto.now_s()))
                next_heartbeat += heartbeat_period_s or math.inf
            if stop_when_stopped and run.stop_wall_s is not None:
                run.closed = probe.wait_closed(STOP_LINGER_S + self.opt.margin_s + 1.0)
                break
        run.closed = run.closed or probe.closed
        run.heartbeat_replies = probe.heartbeat_replies
        if run.stop_wall_s is None and not probe.closed:        # never stopped: end orderly, so nothing latches
            run.replies.append(self.end_orderly(probe, last.seq if last is not None else None))
        return run

    def _answer(self, probe: Probe, sample: proto.SensorFrame, run: StreamRun) -> None:
        indicator = (0, 1, 2, 1, 0, -1, -2, -1)[(len(run.samples) // 5) % 8] if self.bench else 0
        cmd = valid_command(sample, enable=self.bench, indicator=indicator,
                            angle_range_deg=(self.limits["angle_min_deg"], self.limits["angle_max_deg"]))
        try:
            seq = probe.send(cmd)
        except proto.LinkClosed:
            return
        run.sent[seq] = cmd.indicator


__all__ = ["SIMULATED_ROBOTS", "MODES", "CheckOptions", "CheckResult", "Reply", "Probe",
           "Checker", "StreamRun", "SkipRest", "number", "welcome_problems", "is_simulated", "configure_body",
           "valid_command"]
