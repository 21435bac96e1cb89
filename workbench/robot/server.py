"""The simulated robot server (``workbench robot-sim``): the pedal, its servo loop and a synthetic subject behind the link.

It listens on 127.0.0.1 by default (another address only with a session key), serves one
controller at a time, and speaks the protocol of
:mod:`workbench.robot.protocol` exactly as the hardware side would: handshake, configuration
(the sub-controller banks and the patient's torque caps), then a sensor frame every 10 ms of
robot time while it runs :class:`workbench.robot.sim.RobotPhysics` at 1 kHz, paced at
``speed`` times real time.

Faster than real time the simulated clock is *elastic* by default: from the stream's first
sample on, it never runs more than one sample ahead of the controller's acknowledgements (see
``elastic``), so a 20x session keeps the latency, in robot time, of a real-time one. At
``speed = 1`` it never waits.

Commands take effect at the servo sample after they arrive (their arrival is mapped from the
wall clock to robot time), as on a real servo that polls its network buffer every sample.
The robot keeps its own protections, independent of the controller's safety layer, within
hard limits of its own (:class:`RobotLimits`, the robot's configuration file; CONFIGURE may
tighten them, never loosen them): a command watchdog (fed by commands only), an
acknowledgement-lag limit (the controller must keep up with the sensor stream), rejection of
malformed, unauthenticated, out-of-order or unconfigured commands and of references beyond
their time window, rate or acceleration bound, the range of motion and the speed limit on
every servo sample in every mode, non-finite servo values, torque caps, and the enable
(dead-man) switch. Any of them is a robot-side protective stop: the drive is disabled, a STOP
frame with the cause goes out, and the session ends. The stop stays *latched*: the robot
refuses every new session until an operator resets it locally (:meth:`RobotSimServer.operator_reset`;
``SIGUSR1`` to ``workbench robot-sim``); no message on the link can clear it.

Faults for testing the controller are injected with :class:`Fault` (``--fault KIND@T[:ARG]``,
``T`` in robot seconds): ``stall`` (the robot hangs for ARG wall seconds), ``malformed`` (ARG
frames with a bad CRC), ``garbage`` (bytes without framing), ``oversized`` (a frame announcing
a 60000-byte payload), ``nan`` (a NaN in field ARG of the next sample), ``out_of_order`` (ARG
old frames replayed), ``freeze`` (pressure sensors stuck), ``deadman`` (switch released),
``disconnect`` (connection reset).
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import struct
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from submodels.controllers import PIDGains
from submodels.errors import ConfigError, InputError
from submodels.plant import PedalParams
from submodels.subject import SubjectModel
from workbench.robot import protocol as proto
from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig

ROBOT_NAME = "workbench robot-sim"
FAULT_KINDS = ("stall", "malformed", "garbage", "oversized", "nan", "out_of_order", "freeze", "deadman",
               "disconnect")
_SENSOR_FIELDS = ("time_s", "angle_rad", "front_pressure_n", "back_pressure_n", "motor_torque_nm",
                  "machine_torque_nm", "human_pd_torque_nm")
ROBOT_LIMITS_SCHEMA = "dammrl.robot_limits/1"
#: Smallest non-zero integral gain accepted (its anti-windup gain ``1 / (ki T_t)`` must stay finite).
MIN_INTEGRAL_GAIN = 1e-6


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


#: Range of each robot limit (a limits file outside it is refused).
_LIMIT_RANGES = {"angle_min_deg": (-180.0, 0.0), "angle_max_deg": (0.0, 180.0), "torque_min_nm": (-1e4, 0.0),
                 "torque_max_nm": (0.0, 1e4), "speed_limit_deg_s": (1e-3, 1e4),
                 "reference_rate_limit_deg_s": (1e-3, 1e4), "reference_acceleration_limit_deg_s2": (1e-3, 1e6),
                 "reference_lead_s": (0.0, 1.0), "reference_age_s": (1e-3, 10.0), "link_timeout_s": (1e-3, 10.0),
                 "max_ack_lag_s": (1e-3, 10.0), "max_gain": (1e-6, 1e6)}


@dataclass(frozen=True)
class RobotLimits:
    """The robot's own hard limits: its configuration file, never the link (a client may only tighten them).

    Attributes
    ----------
    angle_min_deg, angle_max_deg : float
        Range of motion enforced on every servo sample, in every mode [deg]; inside the
        mechanical stops (default: the stops). The patient's range in CONFIGURE must lie inside.
    torque_min_nm, torque_max_nm : float
        Motor torque caps [N m] (default: the motor limit).
    speed_limit_deg_s : float, default 150
        Largest pedal speed [deg/s]; the robot stops when the speed, extrapolated one servo
        sample ahead, exceeds it.
    reference_rate_limit_deg_s : float, default 150
        Slew-rate limit of the reference the servo follows, and the largest ``ref_velocity`` a
        command may carry [deg/s].
    reference_acceleration_limit_deg_s2 : float, default 600
        Largest ``ref_acceleration`` a command may carry [deg/s^2].
    reference_lead_s, reference_age_s : float, default 0.05, 1.0
        A command's ``ref_time_s`` must lie within ``[t - age, t + lead]`` of the robot time ``t``
        of its arrival [s].
    link_timeout_s : float, default 0.25
        Command watchdog [s wall]: longest time without a COMMAND frame.
    max_ack_lag_s : float, default 0.5
        Longest lag of the controller's acknowledgements behind the stream [s robot].
    max_gain : float, default 1000
        Largest sub-controller gain CONFIGURE may carry.
    """

    angle_min_deg: float
    angle_max_deg: float
    torque_min_nm: float
    torque_max_nm: float
    speed_limit_deg_s: float = 150.0
    reference_rate_limit_deg_s: float = 150.0
    reference_acceleration_limit_deg_s2: float = 600.0
    reference_lead_s: float = 0.05
    reference_age_s: float = 1.0
    link_timeout_s: float = 0.25
    max_ack_lag_s: float = 0.5
    max_gain: float = 1000.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            lo, hi = _LIMIT_RANGES[f.name]
            object.__setattr__(self, f.name, checked_number(getattr(self, f.name), f.name, lo, hi))
        if not self.angle_min_deg < 0.0 < self.angle_max_deg:
            raise ConfigError("the range of motion must contain 0 deg", column="angle_min_deg")
        if not self.torque_min_nm < 0.0 < self.torque_max_nm:
            raise ConfigError("the torque caps must straddle 0 N m", column="torque_min_nm")

    @classmethod
    def for_plant(cls, plant: PedalParams, **overrides: Any) -> "RobotLimits":
        """The built-in limits of ``plant``: its mechanical stops and motor limit, the defaults above."""
        # in whole nano-degrees, so that a client asking for exactly the stop (-30 deg) is not refused
        # for the 4e-15 deg a radian round trip loses
        lo, hi = (round(math.degrees(a), 9) for a in plant.angle_limits_rad)
        base = {"angle_min_deg": lo, "angle_max_deg": hi, "torque_min_nm": -plant.torque_limit_nm,
                "torque_max_nm": plant.torque_limit_nm}
        return cls(**{**base, **overrides})

    def check_against(self, plant: PedalParams, *, where: str | None = None) -> None:
        """Refuse limits beyond the pedal's mechanical stops or its motor limit."""
        lo, hi = (math.degrees(a) for a in plant.angle_limits_rad)
        motor = f"beyond the motor limit {plant.torque_limit_nm:g} N m"
        for name, ok, text in (("angle_min_deg", self.angle_min_deg >= lo - 1e-9, f"below the mechanical stop {lo:g} deg"),
                               ("angle_max_deg", self.angle_max_deg <= hi + 1e-9, f"beyond the mechanical stop {hi:g} deg"),
                               ("torque_min_nm", -self.torque_min_nm <= plant.torque_limit_nm, motor),
                               ("torque_max_nm", self.torque_max_nm <= plant.torque_limit_nm, motor)):
            if not ok:
                raise ConfigError(f"{getattr(self, name):g} is {text}", path=where, column=name)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], plant: PedalParams, *, where: str | None = None) -> "RobotLimits":
        """The built-in limits of ``plant`` with the entries of ``data`` (a ``dammrl.robot_limits/1`` table)."""
        if data.get("schema", ROBOT_LIMITS_SCHEMA) != ROBOT_LIMITS_SCHEMA:
            raise InputError(f"'schema' must be {ROBOT_LIMITS_SCHEMA!r}", path=where, column="schema")
        values = {k: v for k, v in data.items() if k != "schema"}
        for key in values:
            if key not in _LIMIT_RANGES:
                raise InputError(f"unknown robot limit (expected one of {sorted(_LIMIT_RANGES)})", path=where,
                                 column=key)
        try:
            limits = cls.for_plant(plant, **values)
            limits.check_against(plant, where=where)
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None
        return limits

    @classmethod
    def load(cls, path: str | Path, plant: PedalParams) -> "RobotLimits":
        """Read the robot's limits file (TOML, ``dammrl.robot_limits/1``); missing entries take the built-in values."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"cannot read the robot limits file: {exc.strerror or exc}", path=p) from None
        except (tomllib.TOMLDecodeError, ValueError, UnicodeDecodeError) as exc:
            raise InputError(f"invalid TOML: {exc}", path=p) from None
        return cls.from_mapping(data, plant, where=str(p))

    def to_dict(self) -> dict[str, Any]:
        return {"schema": ROBOT_LIMITS_SCHEMA, **dataclasses.asdict(self)}


@dataclass(frozen=True)
class Fault:
    """A fault to inject at robot time ``at_s``.

    Attributes
    ----------
    kind : str
        One of :data:`FAULT_KINDS`.
    at_s : float
        Robot time [s] from the start of the sensor stream.
    arg : str or None
        Kind-specific argument (duration in wall seconds, a count, a field name).
    """

    kind: str
    at_s: float
    arg: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault {self.kind!r} (expected one of {', '.join(FAULT_KINDS)})",
                              column="fault")
        if not math.isfinite(self.at_s) or self.at_s < 0:
            raise ConfigError(f"fault time must be >= 0 s, got {self.at_s!r}", column="fault")
        if self.kind == "nan" and self.arg is not None and self.arg not in _SENSOR_FIELDS:
            raise ConfigError(f"nan fault field must be one of {', '.join(_SENSOR_FIELDS)}, got {self.arg!r}",
                              column="fault")
        if self.kind in ("stall", "malformed", "out_of_order") and self.arg is not None:
            try:
                v = float(self.arg)
            except ValueError:
                raise ConfigError(f"{self.kind} fault argument must be a number, got {self.arg!r}",
                                  column="fault") from None
            if not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{self.kind} fault argument must be > 0, got {self.arg!r}", column="fault")

    @classmethod
    def parse(cls, spec: str) -> "Fault":
        """Parse ``KIND@TIME[:ARG]``, e.g. ``stall@2.0:1.5`` or ``nan@3:angle_rad``."""
        kind, sep, rest = spec.partition("@")
        if not sep:
            raise ConfigError(f"fault {spec!r} must look like KIND@TIME[:ARG]", column="fault")
        t, _, arg = rest.partition(":")
        try:
            at = float(t)
        except ValueError:
            raise ConfigError(f"fault {spec!r}: time {t!r} is not a number", column="fault") from None
        return cls(kind.strip(), at, arg or None)

    def number(self, default: float) -> float:
        return default if self.arg is None else float(self.arg)


@dataclass
class RobotSession:
    """What happened in one served session (robot side)."""

    outcome: str = "running"          # "finished", "protective_stop", "link_lost", "rejected"
    stop_cause: str | None = None
    samples_sent: int = 0
    commands_applied: int = 0
    rejected: list[str] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    overruns: int = 0
    wall_start_s: float = 0.0
    wall_end_s: float = 0.0
    faults_injected: list[dict[str, Any]] = field(default_factory=list)
    configured: bool = False          # READY was sent: the sensor stream (and the drive's readiness) began


class _RobotStop(Exception):
    pass


class RobotSimServer:
    """Simulated robot serving the link protocol (on ``127.0.0.1`` unless given a key and another ``host``).

    Parameters
    ----------
    subject : SubjectModel, optional
        Simulated subject and pedal (default :class:`SubjectModel`).
    port : int, default 0
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`bind`).
    speed : float, default 1.0
        Robot time per wall time; 20 runs a 60 s session in 3 s if the CPU keeps up.
    seed : int, default 0
        Seed of the subject's and sensors' noise (session ``i`` uses ``seed + i``).
    faults : sequence of Fault
    sessions : int or None, default 1
        Sessions to serve before :meth:`serve` returns; None serves until :meth:`stop`.
    sensor_period_s : float, default 0.01
        Robot time between sensor frames [s].
    servo_dt_s : float, default 1e-3
        Servo sample time [s].
    link_timeout_s : float, optional
        Robot-side command watchdog [s wall] (replaces ``limits.link_timeout_s``); the controller
        may ask for a shorter one in CONFIGURE, never a longer one.
    max_ack_lag_s : float, optional
        Robot time the controller's acknowledgements may lag the stream before the robot stops
        (replaces ``limits.max_ack_lag_s``; CONFIGURE may only shorten it).
    limits : RobotLimits, optional
        The robot's hard limits (default :meth:`RobotLimits.for_plant` of the subject's pedal).
    key : bytes, optional
        Shared session key: every frame is authenticated (:class:`workbench.robot.protocol.LinkAuth`).
    host : str, default "127.0.0.1"
        Address to listen on; anything but loopback needs ``key``.
    stop_linger_s : float, default 0.5
        After a protective stop, sensor frames keep flowing this long [s wall] so the controller sees it.
    elastic : bool, default True
        Faster than real time (``speed > 1``) the simulated clock never runs more than
        ``max_lead_s`` ahead of the controller's acknowledgements: it waits for the controller
        (at most the command watchdog) instead of letting a CPU hiccup become, at 20x, a
        fraction of a second of stale commands. Hardware cannot wait, and at ``speed = 1`` this
        server does not either; nor after the first injected fault, so that the controller
        meets every fault with hardware timing.
    max_lead_s : float, default 0.01
        Largest lead of robot time over the newest acknowledged sample in elastic mode [s robot].
    log : callable, optional
        ``log(str)`` for one-line messages (the command prints them to stderr).
    truth : callable, optional
        ``truth(values)`` with the true state at every sensor frame sent, in
        :data:`workbench.robot.lsl.SIM_TRUTH_CHANNELS` order (``robot-sim --lsl`` publishes it as
        ``dammrl-sim-truth``, :class:`workbench.robot.lsl.SimTruthStream`); it may also be set
        after construction, before :meth:`serve`.
    """

    def __init__(self, subject: SubjectModel | None = None, *, port: int = 0, speed: float = 1.0, seed: int = 0,
                 faults: Sequence[Fault] = (), sessions: int | None = 1, sensor_period_s: float = 0.01,
                 servo_dt_s: float = 1e-3, link_timeout_s: float | None = None, max_ack_lag_s: float | None = None,
                 limits: RobotLimits | None = None, key: bytes | None = None, host: str = "127.0.0.1",
                 stop_linger_s: float = 0.5, elastic: bool = True, max_lead_s: float = 0.01,
                 log: Callable[[str], None] | None = None, truth: Callable[[tuple], None] | None = None):
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and 0 < speed <= 1000):
            raise ConfigError(f"speed must be in (0, 1000], got {speed!r}", column="speed")
        ratio = sensor_period_s / servo_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError("sensor_period_s must be a whole multiple of servo_dt_s", column="sensor_period_s")
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError(f"port must be in 0..65535, got {port!r}", column="port")
        proto.require_key_for(host, key, what="listening on")
        self.subject = subject or SubjectModel()
        base = limits or RobotLimits.for_plant(self.subject.plant)
        overrides = {k: v for k, v in (("link_timeout_s", link_timeout_s), ("max_ack_lag_s", max_ack_lag_s))
                     if v is not None}
        self.limits = dataclasses.replace(base, **overrides) if overrides else base
        self.limits.check_against(self.subject.plant)
        self.key = key
        self.host = host
        #: Cause of the latched protective stop (None: none latched); only :meth:`operator_reset` clears it.
        self.latched_stop: str | None = None
        self.port = port
        self.speed = float(speed)
        self.seed = int(seed)
        self.faults = tuple(sorted(faults, key=lambda f: f.at_s))
        self.max_sessions = sessions
        self.sensor_period_s = float(sensor_period_s)
        self.servo_dt_s = float(servo_dt_s)
        self.decimation = int(round(ratio))
        self.stop_linger_s = float(stop_linger_s)
        self.elastic = bool(elastic)
        self.max_lead_samples = max(0, int(round(max_lead_s / self.sensor_period_s)))
        self._log = log or (lambda msg: None)
        self.truth = truth
        self.sessions: list[RobotSession] = []
        self._listener: socket.socket | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._active: proto.Link | None = None

    # -- life cycle --------------------------------------------------------------------------
    def bind(self) -> int:
        """Listen on ``host`` (127.0.0.1 by default) and return the bound port."""
        if self._listener is None:
            s = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((self.host, self.port))
            except OSError as exc:
                s.close()
                raise InputError(f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}",
                                 column="port") from None
            s.listen(1)
            self._listener = s
            self.port = s.getsockname()[1]
        return self.port

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("", "0.0.0.0") else self.host
        return f"tcp://[{host}]:{self.port}" if ":" in host else f"tcp://{host}:{self.port}"

    def operator_reset(self) -> str | None:
        """The operator's local reset of a latched protective stop (the reset button; no link message does this).

        Returns the cause that was cleared, or None if no stop was latched.
        """
        cause, self.latched_stop = self.latched_stop, None
        if cause is not None:
            self._log(f"robot-sim: operator reset of the protective stop ({cause})")
        return cause

    def start(self) -> "RobotSimServer":
        """Serve on a background thread (for tests and embedding); returns at once."""
        self.bind()
        self._thread = threading.Thread(target=self.serve, name=f"robot-sim-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving: close the listener and any session, then join the thread."""
        self._stopping.set()
        if self._active is not None:
            self._active.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self) -> "RobotSimServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def serve(self) -> int:
        """Accept and serve sessions; returns 0 if the last one finished cleanly, 3 after a protective stop."""
        self.bind()
        assert self._listener is not None
        self._listener.settimeout(0.2)
        index = 0
        while not self._stopping.is_set() and (self.max_sessions is None or index < self.max_sessions):
            try:
                sock, addr = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            sess = RobotSession(wall_start_s=proto.now_s())
            self.sessions.append(sess)
            if self.key is None and not proto.is_loopback(addr[0]):
                sess.outcome, sess.stop_cause = "rejected", f"peer {addr[0]} is not on loopback and has no key"
                sock.close()
                index += 1
                continue
            link = proto.Link(sock, send_timeout_s=0.5,
                              auth=proto.LinkAuth(self.key, "robot") if self.key is not None else None)
            self._active = link
            try:
                self._serve_session(link, sess, seed=self.seed + index)
            except proto.LinkClosed as exc:
                if sess.outcome == "running":
                    sess.outcome = "link_lost"
                    sess.stop_cause = f"link lost: {exc}"
            except Exception as exc:        # a fault of the robot's own: a protective stop; keep serving
                self._fault_stop(link, sess, exc)
            finally:
                self._end_served(link, sess, index)
            index += 1
        if not self.sessions:
            return 1
        return 0 if self.sessions[-1].outcome == "finished" else 3

    def _fault_stop(self, link: proto.Link, sess: RobotSession, exc: Exception) -> None:
        sess.outcome = "protective_stop"
        sess.stop_cause = f"robot fault: {type(exc).__name__}: {exc}"
        self._log(f"robot-sim: {sess.stop_cause}")
        try:
            link.send(proto.JsonMessage(proto.FrameType.STOP, {"cause": sess.stop_cause[:400], "source": "robot",
                                                               "time_s": None}))
        except (proto.LinkClosed, ValueError):
            pass

    def _end_served(self, link: proto.Link, sess: RobotSession, index: int) -> None:
        """Close a served session; a protective stop or a lost link after READY latches (operator reset needed)."""
        link.close()
        self._active = None
        if sess.configured and sess.outcome in ("protective_stop", "link_lost") and self.latched_stop is None:
            self.latched_stop = sess.stop_cause or sess.outcome
        sess.wall_end_s = proto.now_s()          # last: who waits for the end sees the latch
        self._log(f"robot-sim: session {index} ended: {sess.outcome}"
                  + (f" ({sess.stop_cause})" if sess.stop_cause else "")
                  + f"; {sess.samples_sent} samples sent, {sess.commands_applied} commands applied"
                  + ("; protective stop latched until an operator reset" if self.latched_stop else ""))

    # -- one session -------------------------------------------------------------------------
    def _event(self, sess: RobotSession, kind: str, **fields: Any) -> None:
        rec = {"event": kind, "wall_time_s": proto.now_s() - sess.wall_start_s, **fields}
        sess.events.append(rec)

    def _await_json(self, link: proto.Link, sess: RobotSession, want: proto.FrameType,
                    timeout_s: float) -> proto.JsonMessage:
        deadline = proto.now_s() + timeout_s
        while True:
            remaining = deadline - proto.now_s()
            if remaining <= 0 or self._stopping.is_set():
                raise proto.LinkClosed(f"no {want.name} within {timeout_s:g} s")
            for item in link.receive(min(remaining, 0.2)):
                if isinstance(item, proto.Rejected):
                    sess.rejected.append(item.reason)
                    self._reject(link, sess, f"handshake frame rejected: {item.reason}")
                if isinstance(item, proto.JsonMessage) and item.type == want:
                    return item
                if isinstance(item, (proto.JsonMessage, proto.CommandFrame, proto.SensorFrame)):
                    self._reject(link, sess, f"expected {want.name}, got {proto.FrameType(item.type).name}")

    def _reject(self, link: proto.Link, sess: RobotSession, reason: str) -> None:
        sess.outcome = "rejected"
        sess.stop_cause = reason
        try:
            link.send(proto.JsonMessage(proto.FrameType.REJECT, {"reason": reason}))
        except proto.LinkClosed:
            pass
        raise proto.LinkClosed(reason)

    def _handshake(self, link: proto.Link, sess: RobotSession) -> tuple[ServoConfig, dict[str, Any]]:
        hello = self._await_json(link, sess, proto.FrameType.HELLO, 5.0).body
        if hello.get("protocol") != proto.PROTOCOL_NAME:
            self._reject(link, sess, f"unknown protocol {hello.get('protocol')!r} (this robot speaks "
                                     f"{proto.PROTOCOL_NAME!r})")
        versions = hello.get("versions")
        if not isinstance(versions, list) or proto.PROTOCOL_VERSION not in versions:
            self._reject(link, sess, f"no common protocol version: controller offers {str(versions)[:80]}, robot "
                                     f"speaks [{proto.PROTOCOL_VERSION}]")
        if self.latched_stop is not None:
            self._reject(link, sess, f"protective stop latched ({self.latched_stop[:300]}): an operator must reset "
                                     f"the robot first")
        plant = self.subject.plant
        lo, hi = plant.angle_limits_rad
        lim = self.limits
        link.send(proto.JsonMessage(proto.FrameType.WELCOME, {
            "protocol": proto.PROTOCOL_NAME, "version": proto.PROTOCOL_VERSION, "robot": ROBOT_NAME,
            "sensor_rate_hz": 1.0 / self.sensor_period_s, "servo_rate_hz": 1.0 / self.servo_dt_s,
            "speed": self.speed, "modes": ["selection", "torque"],
            "mechanical": {"angle_min_deg": math.degrees(lo), "angle_max_deg": math.degrees(hi),
                           "torque_limit_nm": plant.torque_limit_nm},
            "limits": {k: v for k, v in dataclasses.asdict(lim).items() if k != "max_gain"},
            "authenticated": link.auth is not None,
            "subject": self.subject.subject[:100], **(link.auth.welcome_fields() if link.auth else {})}))
        body = self._await_json(link, sess, proto.FrameType.CONFIGURE, 5.0).body
        try:
            cfg, extra = self._parse_configure(body)
        except (ValueError, TypeError, ArithmeticError) as exc:     # ConfigError names the field
            self._reject(link, sess, f"CONFIGURE refused: {str(exc)[:600]}")
        return cfg, extra

    def _parse_banks(self, body: dict[str, Any]) -> dict[str, tuple[PIDGains, ...]]:
        """The sub-controller banks of CONFIGURE: 1..250 gain sets, each gain in 0 .. ``max_gain``."""
        banks = {}
        for name in ("machine_pid", "human_pd"):
            raw = body.get(name)
            if not isinstance(raw, list) or not raw or len(raw) > 250:
                raise ConfigError("must be a list of 1..250 gain sets", column=name)
            gains = []
            for i, g in enumerate(raw):
                where = f"{name}[{i}]"
                for v in (g.values() if isinstance(g, dict) else g if isinstance(g, list) else ()):
                    checked_number(v, where, 0.0, self.limits.max_gain)
                gain = PIDGains.from_any(g, field=where)
                if 0.0 < gain.ki < MIN_INTEGRAL_GAIN:
                    raise ConfigError(f"ki must be 0 or at least {MIN_INTEGRAL_GAIN:g}, got {gain.ki!r}",
                                      column=f"{where}.ki")
                gains.append(gain)
            banks[name] = tuple(gains)
        return banks

    def _parse_configure(self, body: dict[str, Any]) -> tuple[ServoConfig, dict[str, Any]]:
        """Validate CONFIGURE against the robot's hard limits: every value inside them (tighter is fine)."""
        lim = self.limits
        known = {"machine_pid", "human_pd", "derivative_time_constant_s", "bumpless_time_constant_s",
                 "human_torque_limit_nm", "torque_min_nm", "torque_max_nm", "pressure_baseline_n",
                 "link_timeout_s", "max_ack_lag_s", "angle_min_deg", "angle_max_deg", "velocity_limit_deg_s"}
        for key in body:
            if key not in known:
                raise ConfigError(f"unknown field (expected one of {sorted(known)})", column=str(key)[:40])
        banks = self._parse_banks(body)
        motor = self.subject.plant.torque_limit_nm
        nums = {}
        for name, default, lo, hi in (
                ("derivative_time_constant_s", 0.01, 0.0, 1.0), ("bumpless_time_constant_s", 0.05, 0.0, 10.0),
                ("human_torque_limit_nm", 30.0, 1e-9, motor), ("pressure_baseline_n", 20.0, 0.0, 1e4),
                ("link_timeout_s", lim.link_timeout_s, 1e-3, lim.link_timeout_s),
                ("max_ack_lag_s", lim.max_ack_lag_s, self.sensor_period_s, lim.max_ack_lag_s),
                ("velocity_limit_deg_s", lim.speed_limit_deg_s, 1e-3, lim.speed_limit_deg_s),
                ("torque_max_nm", lim.torque_max_nm, 1e-9, math.inf), ("torque_min_nm", lim.torque_min_nm, -math.inf,
                                                                       -1e-9),
                ("angle_min_deg", lim.angle_min_deg, lim.angle_min_deg, lim.angle_max_deg),
                ("angle_max_deg", lim.angle_max_deg, lim.angle_min_deg, lim.angle_max_deg)):
            nums[name] = checked_number(body.get(name, default), name, lo, hi)
        tmin, tmax = nums["torque_min_nm"], nums["torque_max_nm"]
        if tmax > lim.torque_max_nm or tmin < lim.torque_min_nm:
            beyond = (f"exceed the motor limit {motor:g} N m" if max(tmax, -tmin) > motor else
                      f"exceed the robot's limits {lim.torque_min_nm:g} .. {lim.torque_max_nm:g} N m")
            raise ConfigError(f"torque caps {tmin:g} .. {tmax:g} N m {beyond}",
                              column="torque_max_nm" if tmax > lim.torque_max_nm else "torque_min_nm")
        if nums["angle_min_deg"] >= nums["angle_max_deg"]:
            raise ConfigError("angle_min_deg must be below angle_max_deg", column="angle_min_deg")
        cfg = ServoConfig(banks["machine_pid"], banks["human_pd"], nums["derivative_time_constant_s"],
                          nums["bumpless_time_constant_s"], nums["human_torque_limit_nm"], tmin, tmax,
                          nums["pressure_baseline_n"], math.radians(nums["angle_min_deg"]),
                          math.radians(nums["angle_max_deg"]),
                          math.radians(min(lim.reference_rate_limit_deg_s, nums["velocity_limit_deg_s"])))
        return cfg, {"link_timeout_s": nums["link_timeout_s"], "max_ack_lag_s": nums["max_ack_lag_s"],
                     "speed_limit_rad_s": math.radians(nums["velocity_limit_deg_s"])}

    def _check_command(self, cmd: proto.CommandFrame, cfg: ServoConfig) -> str | None:
        """Why the robot refuses a command (it was never configured for it), or None."""
        if cmd.mode == proto.MODE_SELECTION or cmd.enable:
            if cmd.machine_index >= len(cfg.machine_pid):
                return f"COMMAND seq {cmd.seq}: machine_index {cmd.machine_index} not configured"
            if cmd.human_index >= len(cfg.human_pd):
                return f"COMMAND seq {cmd.seq}: human_index {cmd.human_index} not configured"
        if cmd.enable and cmd.mode == proto.MODE_SELECTION:
            g = cfg.machine_pid[cmd.machine_index]
            if (cmd.machine_kp, cmd.machine_ki, cmd.machine_kd) != (g.kp, g.ki, g.kd):
                return (f"COMMAND seq {cmd.seq}: machine gains {cmd.machine_kp:g}, {cmd.machine_ki:g}, "
                        f"{cmd.machine_kd:g} differ from configured machine_pid[{cmd.machine_index}]")
            hg = cfg.human_pd[cmd.human_index] if cmd.human_index >= 0 else PIDGains(0.0)
            if (cmd.human_kp, cmd.human_kd) != (hg.kp, hg.kd):
                return (f"COMMAND seq {cmd.seq}: human gains {cmd.human_kp:g}, {cmd.human_kd:g} differ from "
                        f"configured human_pd[{cmd.human_index}]")
        if cmd.enable and cmd.mode == proto.MODE_TORQUE and not cfg.torque_min_nm <= cmd.torque_nm <= cfg.torque_max_nm:
            return f"COMMAND seq {cmd.seq}: torque {cmd.torque_nm:g} N m outside the configured caps"
        return None

    def _check_reference(self, cmd: proto.CommandFrame, cfg: ServoConfig, arrival_s: float) -> str | None:
        """Why the robot refuses an enabling command's reference (time window, rate, acceleration), or None."""
        if not cmd.enable:
            return None
        lim = self.limits
        lead = cmd.ref_time_s - arrival_s
        if not -lim.reference_age_s <= lead <= lim.reference_lead_s:
            return (f"COMMAND seq {cmd.seq}: ref_time_s {cmd.ref_time_s:.4g} s is {lead:+.4g} s from robot time "
                    f"{arrival_s:.3f} s (allowed {-lim.reference_age_s:g} .. +{lim.reference_lead_s:g} s)")
        rate = cfg.reference_rate_limit_rad_s
        if rate is not None and not abs(cmd.ref_velocity_rad_s) <= rate:
            return (f"COMMAND seq {cmd.seq}: ref_velocity_rad_s {cmd.ref_velocity_rad_s:.4g} rad/s beyond the "
                    f"reference rate limit {math.degrees(rate):g} deg/s")
        if not abs(cmd.ref_acceleration_rad_s2) <= math.radians(lim.reference_acceleration_limit_deg_s2):
            return (f"COMMAND seq {cmd.seq}: ref_acceleration_rad_s2 {cmd.ref_acceleration_rad_s2:.4g} rad/s^2 "
                    f"beyond the limit {lim.reference_acceleration_limit_deg_s2:g} deg/s^2")
        return None

    def _serve_session(self, link: proto.Link, sess: RobotSession, seed: int) -> None:
        """Handshake and configure, then run the servo loop until BYE, a protective stop or a reset link."""
        cfg, extra = self._handshake(link, sess)
        physics = RobotPhysics(self.subject, cfg, dt_s=self.servo_dt_s, seed=seed)
        link.send(proto.JsonMessage(proto.FrameType.READY, {"start_time_s": 0.0}))
        sess.configured = True
        self._event(sess, "ready", config={"machine_pid": len(cfg.machine_pid), "human_pd": len(cfg.human_pd)})
        _ServoLoop(self, link, sess, cfg, physics, link_timeout_s=extra["link_timeout_s"],
                   max_lag_samples=extra["max_ack_lag_s"] / self.sensor_period_s,
                   speed_limit_rad_s=extra["speed_limit_rad_s"]).run()

    @staticmethod
    def _status(cmd: ServoCommand, deadman: bool, stop_cause: str | None, physics: RobotPhysics) -> int:
        s = proto.Status(0)
        if cmd.enable and deadman and stop_cause is None:
            s |= proto.Status.DRIVE_ENABLED
        if stop_cause is not None:
            s |= proto.Status.PROTECTIVE_STOP
        if deadman:
            s |= proto.Status.DEADMAN_PRESSED
        if physics.stop_flag:
            s |= proto.Status.AT_STOP
        if physics.sat_flag:
            s |= proto.Status.TORQUE_SATURATED
        return int(s)


class _PacedClock:
    """Robot time paced against the wall clock: sample ``k`` is due at ``wall0 + k * period / speed``."""

    def __init__(self, period_s: float, speed: float):
        self.period_s = period_s
        self.speed = speed
        self.wall0_s = proto.now_s()

    def due_s(self, k: int) -> float:
        """Wall time [s] at which sample ``k`` is due."""
        return self.wall0_s + k * self.period_s / self.speed

    def robot_time_s(self, wall_s: float) -> float:
        """Robot time [s] of the wall time ``wall_s``."""
        return (wall_s - self.wall0_s) * self.speed

    def resync(self, k: int, wall_s: float) -> None:
        """Make sample ``k`` due at ``wall_s`` (after a wait, a stall or an overrun: no burst to catch up)."""
        self.wall0_s = wall_s - k * self.period_s / self.speed


class _FaultInjector:
    """The fault schedule of one session, and the faults' lasting effects on the sensor stream.

    The servo loop calls :meth:`inject_due` once per sample, after simulating the period, and
    passes every outgoing sample through :meth:`corrupt_values` and :meth:`wire_bytes`; the
    dead-man switch it reads is :attr:`deadman_pressed`.
    """

    def __init__(self, faults: Sequence[Fault], link: proto.Link, sess: RobotSession, physics: RobotPhysics,
                 clock: _PacedClock, log: Callable[[str], None]):
        self.due = list(faults)
        self.link = link
        self.sess = sess
        self.physics = physics
        self.clock = clock
        self._log = log
        self.deadman_pressed = True
        self.frozen_n: tuple[float, float] | None = None     # pressures stuck at (front, back)
        self.nan_field: str | None = None
        self.malformed_left = 0
        self.recent: list[bytes] = []                         # last frames sent (for the out-of-order replay)

    def inject_due(self, k: int) -> bool:
        """Inject the faults due at sample ``k``; True when one ended the session (connection reset)."""
        period = self.clock.period_s
        while self.due and self.due[0].at_s <= k * period + 1e-9:
            f = self.due.pop(0)
            self.sess.faults_injected.append({"kind": f.kind, "robot_time_s": k * period, "wall_s": proto.now_s(),
                                              "arg": f.arg})
            self._log(f"robot-sim: injecting fault {f.kind} at t = {k * period:.2f} s "
                      f"(monotonic {proto.now_s():.6f} s)")
            if self._inject(f, k):
                return True
        return False

    def _inject(self, f: Fault, k: int) -> bool:
        link = self.link
        if f.kind == "stall":
            time.sleep(f.number(2.0))
            self.clock.resync(k, proto.now_s())
        elif f.kind == "malformed":
            self.malformed_left = int(f.number(3))
        elif f.kind == "garbage":
            link.send_bytes(b"\x00\x13garbage-bytes\xff\xfe")
        elif f.kind == "oversized":
            link.send_bytes(proto.HEADER.pack(proto.MAGIC, proto.PROTOCOL_VERSION, proto.FrameType.SENSOR,
                                              60000, link.next_seq()) + os.urandom(64))
        elif f.kind == "nan":
            self.nan_field = f.arg or "angle_rad"
        elif f.kind == "out_of_order":
            n = int(f.number(5))
            for data in self.recent[-n - 1:-1][:n]:
                link.send_bytes(data)
        elif f.kind == "freeze":
            self.frozen_n = (self.physics.front_n, self.physics.back_n)
        elif f.kind == "deadman":
            self.deadman_pressed = False
        elif f.kind == "disconnect":
            with proto._suppress_oserror():
                link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            link.close()
            self.sess.outcome = "protective_stop"
            self.sess.stop_cause = "fault injection: connection reset"
            return True
        return False

    def corrupt_values(self, vals: dict[str, float]) -> None:
        """Apply stuck pressure sensors and a pending NaN to one sample's values (in place)."""
        if self.frozen_n is not None:
            vals["front_pressure_n"], vals["back_pressure_n"] = self.frozen_n
        if self.nan_field is not None:
            vals[self.nan_field] = math.nan
            self.nan_field = None

    def wire_bytes(self, data: bytes) -> bytes:
        """The encoded sample as sent: with a bad CRC while ``malformed`` lasts, else kept for a replay."""
        if self.malformed_left > 0:
            self.malformed_left -= 1
            at = len(data) - proto.TRAILER.size - self.link.tag_bytes         # the CRC (a tag, if any, follows)
            crc = struct.unpack_from(">I", data, at)[0] ^ 0xDEADBEEF
            return data[:at] + struct.pack(">I", crc) + data[at + proto.TRAILER.size:]
        self.recent.append(data)
        del self.recent[:-64]
        return data


@dataclass
class _ServoState:
    """What the servo loop carries from one sensor sample to the next."""

    k: int = 0                                     # index of the sample being simulated
    cmd: ServoCommand = field(default_factory=ServoCommand)   # drive disabled until the first command
    cmd_seq: int = 0xFFFFFFFF
    last_ack: int | None = None
    last_rx_s: float = 0.0                         # wall time of the last COMMAND (the command watchdog's input)
    last_arrival_s: float = 0.0                    # robot time of the last arrival
    pending: list[tuple[float, proto.CommandFrame]] = field(default_factory=list)
    sums: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    sample_seqs: dict[int, int] = field(default_factory=dict)   # sequence number -> sample index, recent samples
    status_bits: int = 0
    stop_cause: str | None = None
    stop_wall_s: float | None = None
    stop_announced: bool = False


class _ServoLoop:
    """One configured session of :class:`RobotSimServer`: the paced servo loop and the robot-side protections."""

    def __init__(self, server: RobotSimServer, link: proto.Link, sess: RobotSession, cfg: ServoConfig,
                 physics: RobotPhysics, *, link_timeout_s: float, max_lag_samples: float, speed_limit_rad_s: float):
        self.server = server
        self.link = link
        self.sess = sess
        self.cfg = cfg
        self.physics = physics
        self.link_timeout_s = link_timeout_s
        self.max_lag_samples = max_lag_samples
        self.speed_limit_rad_s = speed_limit_rad_s
        self.rom_rad = (physics.ref_lo, physics.ref_hi)   # the patient's range inside the robot's
        self._omega_prev = 0.0
        self.period_s = server.sensor_period_s
        self.elastic = server.elastic and server.speed > 1.0
        self.clock = _PacedClock(self.period_s, server.speed)
        self.st = _ServoState(last_rx_s=self.clock.wall0_s)
        self.faults = _FaultInjector(server.faults, link, sess, physics, self.clock, server._log)

    def run(self) -> None:
        """Stream samples until BYE, the end of a protective stop's linger, a reset link or the server's stop."""
        st, sess = self.st, self.sess
        self._refresh_status()
        self._send_sample()
        while not self.server._stopping.is_set():
            target_s = self.clock.due_s(st.k + 1)
            if self._await_sample_time(target_s) or self._follow_controller():
                return                                   # the controller ended the session
            now = proto.now_s()
            if now - target_s > 0.05:                    # fell behind real time: do not burst to catch up
                self.clock.resync(st.k + 1, now)
                sess.overruns += 1
            self._check_protections(now)
            self._announce_stop()
            if st.stop_cause is not None and now - (st.stop_wall_s or now) > self.server.stop_linger_s:
                sess.outcome = "protective_stop"
                return
            self._simulate_period()
            st.k += 1              # commands that arrived after this period's last sample apply from the next one
            if self.faults.inject_due(st.k):
                return
            self._refresh_status()
            self._send_sample()

    # -- the link ---------------------------------------------------------------------------
    def _await_sample_time(self, target_s: float) -> bool:
        """Wait for the next sample time, taking commands as they come; True on BYE."""
        st, period = self.st, self.period_s
        t_k = st.k * period
        while True:
            now = proto.now_s()
            remaining = target_s - now
            items = self.link.receive(remaining if remaining > 0 else 0.0)
            # robot time of arrival, within the period being waited for (when the simulation runs
            # late, wall time maps beyond it, but the commands still arrived during this period)
            arrival_robot = min(max(self.clock.robot_time_s(proto.now_s()), t_k, st.last_arrival_s), t_k + period)
            st.last_arrival_s = arrival_robot
            if self._take(items, arrival_robot):
                return True
            if remaining <= 0:
                return False

    def _follow_controller(self) -> bool:
        """Faster than real time: never run more than max_lead ahead of the controller; True on BYE."""
        st, sess = self.st, self.sess
        if not (self.elastic and st.stop_cause is None and not sess.faults_injected):
            return False
        t_k = st.k * self.period_s
        waited = False
        # before the first acknowledgement the lead is over "sample -1": the stream's start waits too
        while (st.k - (-1 if st.last_ack is None else st.sample_seqs.get(st.last_ack, st.k))
               > self.server.max_lead_samples and st.stop_cause is None):
            if proto.now_s() - st.last_rx_s > self.link_timeout_s:
                break                                   # the watchdog trips
            waited = True
            if self._take(self.link.receive(min(0.01, self.link_timeout_s)), t_k):
                return True
        if waited:
            self.clock.resync(st.k + 1, proto.now_s())
        return False

    def _take(self, items: list, arrival_robot: float) -> bool:
        """Handle received items; True when the controller ended the session (BYE)."""
        st, sess, link = self.st, self.sess, self.link
        for item in items:
            if isinstance(item, proto.CommandFrame):
                st.last_rx_s = proto.now_s()          # only commands feed the command watchdog
                why = (self.server._check_command(item, self.cfg)
                       or self.server._check_reference(item, self.cfg, arrival_robot)
                       or (None if item.sensor_seq_ack in st.sample_seqs else
                           f"COMMAND seq {item.seq} acknowledges sensor seq {item.sensor_seq_ack}, which this robot "
                           f"did not send (recently)"))
                if why is not None:
                    sess.rejected.append(why)
                    self.server._event(sess, "rejected", reason=why)
                    self._robot_stop(f"refused command: {why}")
                    continue
                st.pending.append((arrival_robot, item))
                st.last_ack = item.sensor_seq_ack
            elif isinstance(item, proto.Heartbeat):
                if not item.reply:
                    link.send(proto.Heartbeat(item.time_s, True))
            elif isinstance(item, proto.Rejected):
                sess.rejected.append(item.reason)
                self.server._event(sess, "rejected", reason=item.reason)
                self._robot_stop(f"frame from controller rejected: {item.reason}")
                if item.fatal:                  # the stream cannot be read any more: say why, then close
                    self._announce_stop()
                    raise proto.LinkClosed(item.reason)
            elif isinstance(item, proto.JsonMessage):
                if item.type == proto.FrameType.BYE:
                    self.physics.disable()
                    sess.outcome = "finished" if st.stop_cause is None else "protective_stop"
                    link.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": sess.samples_sent}))
                    return True
                if item.type == proto.FrameType.STOP:
                    self._robot_stop(f"controller protective stop: {item.body.get('cause', '?')}")
                    st.stop_announced = True   # the controller knows; no need to tell it
            # SequenceGap: TCP delivers everything, so a gap is the controller's business
        return False

    def _send_sample(self) -> None:
        st, physics, dec = self.st, self.physics, self.server.decimation
        k, sums = st.k, st.sums
        vals = {"time_s": k * self.period_s, "angle_rad": physics.theta_meas,
                "front_pressure_n": physics.front_n, "back_pressure_n": physics.back_n,
                "motor_torque_nm": sums[0] / dec if k else 0.0,
                "machine_torque_nm": sums[1] / dec if k else 0.0,
                "human_pd_torque_nm": sums[2] / dec if k else 0.0}
        cmd = st.cmd
        if self.server.truth is not None:            # what really happened, before any injected fault
            self.server.truth((vals["time_s"], math.degrees(physics.theta), math.degrees(physics.omega),
                               vals["motor_torque_nm"], physics.dp_true, physics.lever * physics.dp_true,
                               float(cmd.indicator if cmd.enable else 0),
                               float(bool(st.status_bits & proto.Status.DRIVE_ENABLED))))
        self.faults.corrupt_values(vals)
        frame = proto.SensorFrame(0, vals["time_s"], vals["angle_rad"], vals["front_pressure_n"],
                                  vals["back_pressure_n"], vals["motor_torque_nm"], vals["machine_torque_nm"],
                                  vals["human_pd_torque_nm"], st.status_bits, cmd.indicator if cmd.enable else 0,
                                  st.cmd_seq)
        seq = self.link.next_seq()
        st.sample_seqs[seq] = k
        if len(st.sample_seqs) > 4096:
            del st.sample_seqs[next(iter(st.sample_seqs))]
        self.link.send_bytes(self.faults.wire_bytes(proto.encode(frame, seq, auth=self.link.auth)))
        self.sess.samples_sent += 1

    # -- robot-side protections ---------------------------------------------------------------
    def _robot_stop(self, cause: str) -> None:
        st = self.st
        if st.stop_cause is None:
            st.stop_cause, st.stop_wall_s = cause, proto.now_s()
            self.sess.stop_cause = cause
            self.sess.outcome = "protective_stop"
            self.physics.disable()
            t_s = st.k * self.period_s
            self.server._event(self.sess, "protective_stop", cause=cause, robot_time_s=t_s)
            self.server._log(f"robot-sim: protective stop at t = {t_s:.2f} s: {cause}")

    def _check_protections(self, now: float) -> None:
        """Command watchdog, acknowledgement lag and the dead-man switch."""
        st = self.st
        if st.stop_cause is not None:
            return
        k, last_ack, max_lag = st.k, st.last_ack, self.max_lag_samples
        if now - st.last_rx_s > self.link_timeout_s:
            self._robot_stop(f"command watchdog: nothing from the controller for {now - st.last_rx_s:.3f} s")
        elif last_ack is not None and k - st.sample_seqs.get(last_ack, -1) > max_lag:
            acked = st.sample_seqs.get(last_ack)
            self._robot_stop(f"controller lags: sample {k} sent, last acknowledged "
                             + (f"sample {acked} ({(k - acked) * self.period_s:.2f} s behind)" if acked is not None
                                else f"frame seq {last_ack}, not a recent sample"))
        elif last_ack is None and k > max_lag:
            self._robot_stop(f"no command acknowledged {k * self.period_s:.2f} s into the stream")
        elif not self.faults.deadman_pressed:
            self._robot_stop("enable (dead-man) switch released")

    def _announce_stop(self) -> None:
        """Tell the controller of a robot-side protective stop (once)."""
        st = self.st
        if st.stop_cause is not None and not st.stop_announced:
            st.stop_announced = True
            try:
                self.link.send(proto.JsonMessage(proto.FrameType.STOP, {"cause": st.stop_cause, "source": "robot",
                                                                        "time_s": st.k * self.period_s}))
            except proto.LinkClosed:
                pass

    def _refresh_status(self) -> None:
        st = self.st
        st.status_bits = self.server._status(st.cmd, self.faults.deadman_pressed, st.stop_cause, self.physics)

    # -- the servo ----------------------------------------------------------------------------
    def _simulate_period(self) -> None:
        """One sensor period of servo samples, each applying the commands that arrived before it."""
        st, physics = self.st, self.physics
        st.sums = sums = [0.0, 0.0, 0.0]
        physics.sat_flag = physics.stop_flag = False
        st.pending.sort(key=lambda p: p[0])
        t_k = st.k * self.period_s
        for j in range(self.server.decimation):
            self._apply_commands_due(t_k + j * self.server.servo_dt_s)
            if st.stop_cause is not None or not self.faults.deadman_pressed:
                if st.cmd.enable:
                    st.cmd = ServoCommand(ref_time_s=st.cmd.ref_time_s)
                    physics.disable()
            motor, tau_m, tau_h = physics.step(st.cmd)
            sums[0] += motor
            sums[1] += tau_m
            sums[2] += tau_h
            if st.stop_cause is None:
                self._check_servo(t_k + (j + 1) * self.server.servo_dt_s)

    def _check_servo(self, t_s: float) -> None:
        """Every servo sample, in every mode: non-finite servo values, the range of motion, the speed limit.

        The speed, and the speed extrapolated one servo sample ahead (``w + (w - w_prev)``), must
        stay under the limit, so the drive is off before the limit is crossed while the
        acceleration is steady. NaN fails every check.
        """
        physics = self.physics
        omega = physics.omega
        ahead = omega + (omega - self._omega_prev)
        self._omega_prev = omega
        lo, hi = self.rom_rad
        theta = physics.theta_meas
        if physics.fault is not None:
            self._robot_stop(f"servo fault at t = {t_s:.3f} s: {physics.fault}")
        elif not lo <= theta <= hi:
            self._robot_stop(f"range of motion: pedal at {math.degrees(theta):.2f} deg outside "
                             f"{math.degrees(lo):g} .. {math.degrees(hi):g} deg at t = {t_s:.3f} s")
        elif not (abs(omega) <= self.speed_limit_rad_s and abs(ahead) <= self.speed_limit_rad_s):
            self._robot_stop(f"speed limit: pedal at {math.degrees(omega):.1f} deg/s (heading for "
                             f"{math.degrees(ahead):.1f}) beyond {math.degrees(self.speed_limit_rad_s):g} deg/s at "
                             f"t = {t_s:.3f} s")

    def _apply_commands_due(self, t_j: float) -> None:
        st = self.st
        while st.pending and st.pending[0][0] <= t_j + 1e-12:
            _, c = st.pending.pop(0)
            st.cmd = ServoCommand(c.enable, c.mode, c.indicator, c.machine_index, c.human_index, c.ref_time_s,
                                  c.ref_angle_rad, c.ref_velocity_rad_s, c.ref_acceleration_rad_s2, c.torque_nm)
            st.cmd_seq = c.seq
            self.sess.commands_applied += 1
            if not c.enable:
                self.physics.disable()


__all__ = ["ROBOT_NAME", "FAULT_KINDS", "Fault", "RobotSession", "RobotSimServer"]
