"""The deployment runtime (``workbench deploy``): exported actors driving the robot through the safety layer.

Per sensor sample (100 Hz), in one thread, driven by the robot's stream:

1. receive and decode the frame (:mod:`workbench.robot.protocol`); rejected frames and gaps go
   to the event log and the safety layer's counters;
2. update the pedal-state estimator (:func:`submodels.estimation.observers.make_estimator`, the project default);
3. check the sample (:meth:`workbench.robot.safety.SafetyLayer.check_sample`);
4. every decision period (0.1 s) build both observations with the simulator's own
   :class:`rl.simulator.DecisionTracker` (same windows, same formulas as training), run both
   exported actors (greedy action), map the human action to the indicator and human PD and
   the machine action to the machine PID exactly as :class:`rl.simulator.BatchedRehabSim` does;
5. send one command, built by the safety layer from the agents' proposal
   (:class:`workbench.robot.safety.SafeCommandChannel`);
6. append the sample to the session log (flushed per block), stamped with its receive time
   ``lsl_time_s``; with ``--lsl`` also push it, the decision and the markers to the Lab
   Streaming Layer outlets (:mod:`workbench.robot.lsl`) with the same time stamp.

Between samples the link watchdog runs; after each sample the backlog check and the check of
the robot's echo of the commands. Every way out of a session goes through one protective-stop
path: a trip of the safety layer, the link lost, an invalid frame, SIGTERM or SIGINT (taken as a
flag, acted on at the next loop pass), a full disk or failed ``fsync`` of the log, or any
exception of the controller's own (an estimator, a bug). It sends a disabling command and a
STOP frame, waits briefly for the robot to confirm the drive is off, writes the trip with its
cause to the event log, writes the summary and closes every file: the exit code is 3.
"""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
import traceback
from array import array
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rl.numpy_policy import ActorsFile
from rl.simulator import (
    N_INDICATOR_LEVELS,
    DecisionTracker,
    EnvConfig,
    reference_angle_deg,
)
from submodels.errors import ConfigError, InputError
from submodels.estimation import BatchedMMAE
from submodels.estimation.observers import DEFAULT_ESTIMATOR, make_estimator
from submodels.io import jsonable, write_json_atomic
from submodels.settings import Setting
from submodels.subject import SubjectModel
from workbench import __version__
from workbench.hmi import HmiServer
from workbench.robot import protocol as proto
from workbench.robot.lsl import SessionStreams
from workbench.robot.safety import (
    CommandProposal,
    SafeCommandChannel,
    SafetyLayer,
    SafetyLimits,
    Trip,
)
from workbench.robot.session_log import (
    SESSION_COLUMNS,
    EventLog,
    SessionLogWriter,
    sidecar_paths,
)

EXIT_OK = 0
EXIT_PROTECTIVE_STOP = 3


@dataclass(frozen=True)
class DeployConfig:
    """Settings of one deployment session.

    Attributes
    ----------
    robot_url : str
        ``tcp://HOST:PORT`` of the robot.
    duration_s : float
        Session length in robot time [s]; the log gets ``duration_s / dt_sensor_s`` rows.
    log_path : Path
        Session CSV; the event log and summary go beside it (:func:`sidecar_paths`).
    limits : SafetyLimits
        The patient's limits and the watchdog settings.
    block_rows : int, default 10
        Log rows per flushed block (10 = one decision period).
    fsync_every_blocks : int, default 10
        ``fsync`` the log every this many blocks.
    overwrite : bool, default False
        Allow replacing an existing session log.
    connect_timeout_s, handshake_timeout_s : float
        Limits for connecting and for each handshake reply [s].
    heartbeat_period_s : float, default 1.0
        Round-trip probes to the robot [s wall].
    robot_link_timeout_s : float or None
        Robot-side command watchdog asked for in CONFIGURE (default: ``limits.link_timeout_s``).
    robot_max_ack_lag_s : float or None
        Robot-side acknowledgement lag limit (default: twice ``limits.max_backlog_s``).
    hmi_port : int or None
        Serve the patient's indicator page on this port (:class:`workbench.hmi.HmiServer`).
    hmi_rate_hz : float, default 20
        HMI publish rate [Hz wall].
    stop_confirm_s : float, default 0.3
        After a trip, how long to wait for a sample showing the drive disabled [s wall].
    session_key : bytes or None
        The shared session key (:func:`workbench.robot.protocol.load_session_key`): every frame
        authenticated. Without it only a loopback robot is allowed.
    lsl : bool, default False
        Publish the session over Lab Streaming Layer (:class:`workbench.robot.lsl.SessionStreams`;
        pylsl, the extra ``[lsl]``).
    lsl_wait_s : float, default 0
        With ``lsl``: before connecting to the robot, wait up to this long [s wall] for a consumer
        (e.g. LabRecorder recording) of every stream.
    """

    robot_url: str
    duration_s: float
    log_path: Path
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    block_rows: int = 10
    fsync_every_blocks: int = 10
    overwrite: bool = False
    connect_timeout_s: float = 5.0
    handshake_timeout_s: float = 5.0
    heartbeat_period_s: float = 1.0
    robot_link_timeout_s: float | None = None
    robot_max_ack_lag_s: float | None = None
    hmi_port: int | None = None
    hmi_rate_hz: float = 20.0
    stop_confirm_s: float = 0.3
    session_key: bytes | None = field(default=None, repr=False)
    lsl: bool = False
    lsl_wait_s: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"must be a finite number of seconds > 0, got {self.duration_s!r}", column="duration")
        try:
            proto.parse_robot_url(self.robot_url)
        except ValueError as exc:
            raise ConfigError(str(exc), column="robot") from None
        if self.hmi_port is not None and not 0 <= self.hmi_port <= 65535:
            raise ConfigError(f"must be in 0..65535, got {self.hmi_port!r}", column="hmi_port")
        if not (isinstance(self.lsl_wait_s, (int, float)) and math.isfinite(self.lsl_wait_s) and self.lsl_wait_s >= 0):
            raise ConfigError(f"must be a finite number of seconds >= 0, got {self.lsl_wait_s!r}", column="lsl_wait")


def latency_stats(values_s: Any) -> dict[str, float]:
    """Count, mean, p50, p90, p99 and max of durations given in seconds, reported in microseconds."""
    v = np.asarray(values_s, dtype=float)
    if v.size == 0:
        return {"count": 0}
    us = v * 1e6
    return {"count": int(v.size), "mean_us": float(us.mean()), "p50_us": float(np.percentile(us, 50)),
            "p90_us": float(np.percentile(us, 90)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


@dataclass
class DeploymentResult:
    """Outcome of a session (also written to ``SESSION.summary.json``).

    Attributes
    ----------
    outcome : str
        ``"finished"`` or ``"protective_stop"``.
    exit_code : int
        0 or 3.
    rows : int
        Samples written to the session log.
    trip : Trip or None
    latency : dict
        ``step`` (compute per sample), ``decision`` (samples with an actor decision),
        ``round_trip`` (heartbeat RTT), ``inter_arrival`` (wall time between samples); each
        from :func:`latency_stats`.
    """

    outcome: str
    exit_code: int
    rows: int
    trip: Trip | None
    latency: dict[str, dict[str, float]]
    rejected_frames: int
    sequence_gaps: int
    log_path: Path
    events_path: Path
    summary_path: Path
    wall_duration_s: float
    robot_time_s: float | None
    drive_disabled_confirmed: bool | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.session_summary/1", "outcome": self.outcome, "exit_code": self.exit_code,
                "rows": self.rows, "trip": None if self.trip is None else self.trip.to_dict(),
                "drive_disabled_confirmed": self.drive_disabled_confirmed,
                "latency": self.latency, "rejected_frames": self.rejected_frames,
                "sequence_gaps": self.sequence_gaps, "log": str(self.log_path), "events": str(self.events_path),
                "wall_duration_s": self.wall_duration_s, "robot_time_s": self.robot_time_s, "notes": self.notes}

    def report(self) -> str:
        """Lines for the terminal: outcome, rows, latency statistics."""
        lines = []
        if self.trip is None:
            lines.append(f"session finished: {self.rows} samples logged to {self.log_path}")
        else:
            lines.append(f"PROTECTIVE STOP ({self.trip.check}): {self.trip.cause}")
            confirm = {True: "robot confirmed the drive disabled", False: "no confirmation from the robot "
                       "(link down)", None: ""}[self.drive_disabled_confirmed]
            lines.append(f"  drive disable sent; {confirm}; {self.rows} samples logged to {self.log_path}")
        for name in ("step", "decision", "inter_arrival", "round_trip"):
            s = self.latency.get(name, {})
            if s.get("count"):
                lines.append(f"  latency {name:13s} n={s['count']:6d}  p50 {s['p50_us']:9.1f} us  "
                             f"p99 {s['p99_us']:9.1f} us  max {s['max_us']:9.1f} us")
        if self.rejected_frames or self.sequence_gaps:
            lines.append(f"  rejected frames: {self.rejected_frames}, sequence gaps: {self.sequence_gaps} "
                         f"(reasons in {self.events_path})")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


def load_actors(path: str | Path) -> tuple[ActorsFile, Path]:
    """Load ``RUN/actors.json`` (``path`` a run directory) or ``path`` itself (an actors file)."""
    p = Path(path)
    if p.is_dir():
        p = p / "actors.json"
        if not p.exists():
            raise InputError("run directory has no actors.json (export the trained actors first)", path=p)
    return ActorsFile.load(p), p


def _iso_utc(when: datetime) -> str:
    """ISO 8601 in UTC to the microsecond, with the designator ``Z`` (``2026-12-17T06:55:24.318271Z``)."""
    return when.astimezone(timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")


class _Stop(Exception):
    """Internal: the session ends (normally or by a trip)."""


class _Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT before the session streams (the command then exits as for Ctrl-C)."""

    def __init__(self, signame: str):
        super().__init__(signame)
        self.signame = signame


class _StopSignals:
    """SIGTERM and SIGINT as protective stops (installed in the main thread only).

    ``mode`` ``"raise"`` (handshake): a signal raises :class:`_Interrupted`; ``"flag"`` (the
    stream): it is recorded in :attr:`pending` and the loop trips at its next pass, so no frame
    is cut in half; ``"ignore"`` (the stop path): recorded only, nothing cuts the stop short.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.mode = "raise"
        self.pending: str | None = None
        self._old: dict = {}

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.pending is None:
            self.pending = name
        if self.mode == "raise":
            self.mode = "ignore"
            raise _Interrupted(name)

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


class DeployRuntime:
    """Runs one session of the exported actors against a robot.

    Parameters
    ----------
    actors : ActorsFile
        Exported actors with the setting and environment configuration they were trained on.
    config : DeployConfig
    subject : SubjectModel, optional
        The subject's model (lever arm, ``dp_max``, pedal model for the estimator); default
        :class:`SubjectModel`.
    estimator : object, optional
        A pedal-state estimator with the :mod:`submodels.estimation.observers` interface, built for one episode
        (default: ``make_estimator(env_config.estimator or DEFAULT_ESTIMATOR, ...)``).
    actors_path : str, optional
        For error messages.
    clock : callable, default :func:`workbench.robot.protocol.now_s`

    Examples
    --------
    >>> actors, path = load_actors("runs/setting4")                              # doctest: +SKIP
    >>> cfg = DeployConfig("tcp://127.0.0.1:5555", 60.0, Path("session.csv"))    # doctest: +SKIP
    >>> result = DeployRuntime(actors, cfg).run()                                 # doctest: +SKIP
    >>> result.exit_code, result.rows                                             # doctest: +SKIP
    (0, 6000)
    """

    def __init__(self, actors: ActorsFile, config: DeployConfig, *, subject: SubjectModel | None = None,
                 estimator: Any = None, actors_path: str = "actors file",
                 clock: Callable[[], float] = proto.now_s):
        self.config = config
        self.clock = clock
        where = actors_path
        if not actors.setting:
            raise InputError("the actors file has no 'setting' (the banks it was trained with)", path=where,
                             column="setting")
        try:
            self.setting = Setting.from_dict(dict(actors.setting), where=where)
            self.env = EnvConfig.from_dict(dict(actors.env_config or {}))
        except ConfigError as exc:
            raise InputError(exc.reason, path=where, column=exc.column) from None
        try:
            self.observed_models = self.env.observed_biofeedback()   # the MMAE bank the policy observes, if any
        except InputError as exc:
            raise InputError(exc.reason, path=where, column=f"env_config.{exc.column}") from None
        n_obs = len(self.observed_models)
        for name, dim, n_act in (("human", 5 + n_obs, N_INDICATOR_LEVELS),
                                 ("machine", 6 + n_obs, len(self.setting.machine_pid))):
            if name not in actors.actors:
                raise InputError(f"missing the {name} agent's actor", path=where, column=f"agents.{name}")
            a = actors.actors[name]
            if a.obs_dim != dim or a.n_actions != n_act:
                raise InputError(f"{name} actor takes {a.obs_dim} observations and gives {a.n_actions} actions; "
                                 f"deployment needs {dim} and {n_act}", path=where, column=f"agents.{name}")
        self.human_actor = actors.actors["human"]
        self.machine_actor = actors.actors["machine"]
        self.subject = subject or SubjectModel()
        config.limits.check_against(self.subject.plant)
        # a trained run stores its resolved timing; a hand-written file takes the subject's response time
        self.env = env = self.env.resolved(self.subject)
        self.dt_sensor_s = env.dt_sensor_s
        self.decision_every = int(round(env.dt_agent_s / env.dt_sensor_s))
        self.n_samples = int(round(config.duration_s / env.dt_sensor_s))
        if self.n_samples < 1:
            raise ConfigError("duration is shorter than one sensor period", column="duration")
        self.estimator_name = env.estimator or DEFAULT_ESTIMATOR
        self.estimator = estimator if estimator is not None else make_estimator(
            self.estimator_name, self.subject, env.dt_sensor_s, 1)
        self.tracker = DecisionTracker(1, env, self.setting)
        # the multiple-model posterior over the trained-on bank, updated online exactly as the simulator does
        self.mmae = (BatchedMMAE(self.observed_models, self.subject.noise, env.dt_sensor_s)
                     if self.observed_models else None)
        self.safety = SafetyLayer(config.limits, sensor_period_s=env.dt_sensor_s,
                                  machine_gains=self.setting.machine_pid, human_gains=self.setting.human_pd,
                                  clock=clock)
        self.indicator_pd_index = tuple(env.indicator_pd_index)
        self.events_path, self.summary_path, self.metadata_path = sidecar_paths(config.log_path)
        self._amp_rad = math.radians(env.amplitude_deg)
        self._omega = 2.0 * math.pi * env.frequency_hz
        self.notes: list[str] = []
        self._leftover: list = []
        self._signals = _StopSignals()
        self.actors_path = str(actors_path)
        #: The session's LSL outlets while it runs (``config.lsl``), else None.
        self.streams: SessionStreams | None = None
        #: The clock of the ``lsl_time_s`` column: LSL's with ``config.lsl``, else :func:`time.monotonic`
        #: (on Linux the same clock, ``CLOCK_MONOTONIC``).
        self.lsl_clock: Callable[[], float] = time.monotonic
        self.start_utc: str | None = None
        self.start_lsl_time_s: float | None = None
        self._metadata: dict[str, Any] = {}

    # ---------------------------------------------------------------------------------------
    def _check_outputs_free(self) -> None:
        if self.config.overwrite:
            return
        for p in (self.config.log_path, self.events_path, self.summary_path, self.metadata_path):
            if Path(p).exists():
                raise InputError("exists already; a session log is never overwritten (choose a new --log or "
                                 "pass --overwrite)", path=p)

    def _connect(self) -> proto.Link:
        """Connect (without a session key only to loopback, checked before any byte is sent and again on the peer)."""
        host, port = proto.parse_robot_url(self.config.robot_url)
        key = self.config.session_key
        proto.require_key_for(host, key, what="a robot link with")
        try:
            sock = socket.create_connection((host, port), timeout=self.config.connect_timeout_s)
        except OSError as exc:
            raise InputError(f"cannot connect to the robot at {self.config.robot_url}: {exc.strerror or exc}",
                             column="robot") from None
        try:
            proto.require_key_for(sock.getpeername()[0], key, what="a robot link with")
        except InputError:
            sock.close()
            raise
        return proto.Link(sock, send_timeout_s=0.2,
                          auth=proto.LinkAuth(key, "controller") if key is not None else None)

    def _await(self, link: proto.Link, want: proto.FrameType) -> proto.JsonMessage:
        deadline = self.clock() + self.config.handshake_timeout_s
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                raise InputError(f"the robot at {self.config.robot_url} sent no {want.name} within "
                                 f"{self.config.handshake_timeout_s:g} s", column="robot")
            try:
                items = link.receive(remaining)
            except proto.LinkClosed as exc:
                raise InputError(f"the robot closed the link during the handshake: {exc}", column="robot") from None
            for i, item in enumerate(items):
                if isinstance(item, proto.Rejected):
                    raise InputError(f"bad frame from the robot during the handshake: {item.reason}", column="robot")
                if isinstance(item, proto.JsonMessage):
                    if item.type == proto.FrameType.REJECT:
                        raise InputError(f"the robot refused the session: {item.body.get('reason')}", column="robot")
                    if item.type == want:
                        self._leftover = list(items[i + 1:])   # e.g. the first sample, in the same read
                        return item
                if isinstance(item, proto.Heartbeat) and not item.reply:
                    link.send(proto.Heartbeat(item.time_s, True))

    def _handshake(self, link: proto.Link) -> dict[str, Any]:
        link.send(proto.JsonMessage(proto.FrameType.HELLO, {"protocol": proto.PROTOCOL_NAME,
                                                            "versions": [proto.PROTOCOL_VERSION],
                                                            "client": f"workbench deploy {__version__}",
                                                            **(link.auth.hello_fields() if link.auth else {})}))
        welcome = self._await(link, proto.FrameType.WELCOME).body
        if welcome.get("protocol") != proto.PROTOCOL_NAME or welcome.get("version") != proto.PROTOCOL_VERSION:
            raise InputError(f"the robot speaks {welcome.get('protocol')!r} version {welcome.get('version')!r}, "
                             f"this controller {proto.PROTOCOL_NAME!r} version {proto.PROTOCOL_VERSION}",
                             column="robot")
        env = self.env
        for key, want in (("sensor_rate_hz", 1.0 / env.dt_sensor_s), ("servo_rate_hz", 1.0 / env.dt_plant_s)):
            got = welcome.get(key)
            if not isinstance(got, (int, float)) or abs(got - want) > 1e-6 * want:
                raise InputError(f"the robot's {key} is {got!r}, the actors were trained at {want:g} Hz",
                                 column="robot")
        mech = welcome.get("mechanical", {})
        lim = self.config.limits
        try:
            if not mech["angle_min_deg"] < lim.angle_min_deg < lim.angle_max_deg < mech["angle_max_deg"]:
                raise InputError(f"the patient's range {lim.angle_min_deg:g} .. {lim.angle_max_deg:g} deg is not "
                                 f"inside the robot's stops {mech['angle_min_deg']:g} .. {mech['angle_max_deg']:g} deg",
                                 column="angle_min_deg")
            if max(-lim.torque_min_nm, lim.torque_max_nm) > mech["torque_limit_nm"]:
                raise InputError(f"the patient's torque limits exceed the robot's motor limit "
                                 f"{mech['torque_limit_nm']:g} N m", column="torque_max_nm")
        except (KeyError, TypeError):
            raise InputError(f"the robot's WELCOME lacks its mechanical limits: {mech!r}", column="robot") from None
        return welcome

    def _configure(self, link: proto.Link, welcome: dict[str, Any]) -> None:
        """CONFIGURE: the banks, the patient's limits, and robot-side watchdogs no longer than the robot's own."""
        env = self.env
        lim = self.config.limits
        cfg = self.config
        body = {
            "machine_pid": [[g.kp, g.ki, g.kd] for g in self.setting.machine_pid],
            "human_pd": [[g.kp, g.kd] for g in self.setting.human_pd],
            "derivative_time_constant_s": env.derivative_time_constant_s,
            "bumpless_time_constant_s": env.bumpless_time_constant_s,
            "human_torque_limit_nm": env.human_torque_limit_nm,
            "torque_min_nm": lim.torque_min_nm, "torque_max_nm": lim.torque_max_nm,
            "angle_min_deg": lim.angle_min_deg, "angle_max_deg": lim.angle_max_deg,
            "pressure_baseline_n": env.pressure_baseline_n,
            "link_timeout_s": cfg.robot_link_timeout_s if cfg.robot_link_timeout_s is not None else lim.link_timeout_s,
            "max_ack_lag_s": (cfg.robot_max_ack_lag_s if cfg.robot_max_ack_lag_s is not None
                              else 2.0 * lim.max_backlog_s)}
        robot = welcome.get("limits")
        if isinstance(robot, dict):          # a robot with hard limits: ask only for what it allows
            for name in ("link_timeout_s", "max_ack_lag_s"):
                own = robot.get(name)
                if isinstance(own, (int, float)) and not isinstance(own, bool) and 0 < own < body[name]:
                    body[name] = float(own)
            body["velocity_limit_deg_s"] = lim.velocity_limit_deg_s
        link.send(proto.JsonMessage(proto.FrameType.CONFIGURE, body))
        self._await(link, proto.FrameType.READY)

    def _warm_up(self) -> None:
        """One throw-away pass through the pure parts of a decision, so the first sample is not slow."""
        self.human_actor.act(np.zeros(5))
        self.machine_actor.act(np.zeros(6))
        z = np.zeros(1)
        self.tracker.observations(reference_deg=z, angle_deg=z, velocity_deg_s=z, human_torque_nm=z,
                                  machine_torque_nm=z, prev_indicator=z, prev_machine_action=z)
        reference_angle_deg(0.0, self.env)
        proto.encode(self.safety.disabled_command(0))

    def _start_hmi(self):
        if self.config.hmi_port is None:
            return None
        return HmiServer(host="127.0.0.1", port=self.config.hmi_port).start()

    # ---------------------------------------------------------------------------------------
    def run(self) -> DeploymentResult:
        """Connect, run the session, close every file; returns the result (exit code 0 or 3).

        SIGTERM and SIGINT are handled while it runs (main thread): during the session each is a
        protective stop (exit code 3); before it, they end the command as Ctrl-C does.

        Raises
        ------
        InputError
            Before the session starts: the log exists, the robot cannot be reached or refuses
            the handshake, the rates or limits do not match, a non-loopback robot without a key.
        """
        with self._signals:
            self._check_outputs_free()
            try:
                self._open_streams()
                return self._run()
            finally:
                self._close_streams()

    def _open_streams(self) -> None:
        """With ``config.lsl``: the session's LSL outlets, before connecting; waits for their consumers."""
        cfg = self.config
        if not cfg.lsl:
            return
        self.streams = SessionStreams(subject=self.subject.subject, setting=self.setting.number, run=self.actors_path,
                                      session_file=Path(cfg.log_path).name, sensor_rate_hz=1.0 / self.dt_sensor_s,
                                      decision_rate_hz=1.0 / self.env.dt_agent_s,
                                      position_unit=getattr(self.env, "reward_position_unit", "deg"))
        self.lsl_clock = self.streams.clock
        if cfg.lsl_wait_s > 0 and not self.streams.wait_for_consumers(cfg.lsl_wait_s):
            self.notes.append(f"LSL: not every stream had a consumer after {cfg.lsl_wait_s:g} s; streamed anyway")

    def _close_streams(self) -> None:
        if self.streams is not None:
            self.streams.close()
            self.notes.append("LSL: published " + ", ".join(f"{n} samples on {name}"
                                                           for name, n in self.streams.pushed.items()))
            if any(self.streams.dropped.values()) or self.streams.errors:
                self.notes.append(f"LSL: dropped {self.streams.dropped} (publishing queue full or closed); "
                                  f"push errors {self.streams.errors[:3]}")
            self.streams = None

    def _marker(self, event: str, time_s: float | None = None, **fields: Any) -> None:
        """A ``dammrl-markers`` marker (with ``config.lsl``): a failure is noted, never raised (stop path)."""
        if self.streams is None:
            return
        try:
            self.streams.marker(event, time_s, **fields)
        except Exception as exc:          # the stop path goes on whatever the outlet does
            self.notes.append(f"LSL marker {event!r} not sent: {type(exc).__name__}: {exc}")

    def _run(self) -> DeploymentResult:
        hmi = self._start_hmi()
        wall_start = self.clock()
        cfg = self.config
        try:
            link = self._connect()
            try:
                welcome = self._handshake(link)
                self._warm_up()
                # the files exist before the stream starts, so opening them cannot delay the first sample
                log = SessionLogWriter(cfg.log_path, SESSION_COLUMNS, block_rows=cfg.block_rows,
                                       fsync_every_blocks=cfg.fsync_every_blocks, overwrite=cfg.overwrite)
                try:
                    events = EventLog(self.events_path, overwrite=cfg.overwrite, clock=self.clock)
                except BaseException:
                    log.close()
                    cfg.log_path.unlink(missing_ok=True)
                    raise
                try:
                    self._write_metadata(welcome)
                    events.write("session_start", sync=True, robot=cfg.robot_url, welcome=welcome,
                                 duration_s=cfg.duration_s, samples=self.n_samples, setting=self.setting.number,
                                 estimator=self.estimator_name, limits=cfg.limits.to_dict(),
                                 subject=self.subject.subject, start_utc=self.start_utc,
                                 start_lsl_time_s=self.start_lsl_time_s)
                    self._configure(link, welcome)
                except BaseException:
                    # no session took place: remove the empty files rather than leave a header-only log
                    log.close()
                    events.close()
                    for p in (cfg.log_path, self.events_path, self.metadata_path):
                        p.unlink(missing_ok=True)
                    raise
                return self._session(link, welcome, hmi, wall_start, log, events)
            finally:
                link.close()
        finally:
            if hmi is not None:
                hmi.stop()

    def _write_metadata(self, welcome: dict[str, Any]) -> None:
        """The recording sidecar ``SESSION.json`` (keys the identification loader accepts).

        ``session.start_utc`` (ISO 8601, UTC) and ``session.start_lsl_time_s`` (the ``lsl_time_s``
        clock, read at the same moment) map every row's ``lsl_time_s`` to absolute time; at the
        end :meth:`_finish_metadata` adds the recording's ``start_time_utc``.
        """
        subj = self.subject
        self.start_utc = _iso_utc(datetime.now(timezone.utc))
        self.start_lsl_time_s = round(self.lsl_clock(), 6)
        self._metadata = {
            "subject": subj.subject,
            "calibration": {"max_pressure_difference_n": subj.max_pressure_difference_n,
                            "lever_arm_m": subj.lever_arm_m,
                            "encoder_counts_per_rev": subj.noise.encoder_counts_per_rev},
            "generator": f"workbench deploy {__version__}",
            "session": {"robot": self.config.robot_url, "robot_name": welcome.get("robot"),
                        "setting": self.setting.number, "duration_s": self.config.duration_s,
                        "estimator": self.estimator_name, "events": self.events_path.name,
                        "summary": self.summary_path.name, "start_utc": self.start_utc,
                        "start_lsl_time_s": self.start_lsl_time_s, "lsl": self.config.lsl},
        }
        write_json_atomic(self.metadata_path, self._metadata)

    def _finish_metadata(self, st: "_SessionState") -> None:
        """At the end: ``start_time_utc``, the absolute time of the ``time_s = 0`` sample (the recording format's key).

        That sample's ``lsl_time_s`` mapped through the start pair; nothing when the log does not
        begin with it. A failing disk is noted (the stop path).
        """
        if st.first_time_s != 0.0 or st.first_lsl_time_s is None:
            return
        when = datetime.fromisoformat(self.start_utc) + timedelta(seconds=st.first_lsl_time_s - self.start_lsl_time_s)
        try:
            write_json_atomic(self.metadata_path, {**self._metadata, "start_time_utc": _iso_utc(when)})
        except OSError as exc:
            self.notes.append(f"start_time_utc not written to {self.metadata_path.name}: {exc}")

    def _session(self, link: proto.Link, welcome: dict[str, Any], hmi, wall_start: float,
                 log: SessionLogWriter, events: EventLog) -> DeploymentResult:
        """Run the configured session to its end or a trip, stop or end it, and write the summary.

        Whatever ended the stream, the same path follows: the stop (or BYE), the trip event, the
        summary; a failing disk on this path is noted, never an exception.
        """
        cfg = self.config
        io = _SessionIO(link, SafeCommandChannel(link, self.safety), log, events, hmi, deque(self._leftover),
                        hb_next_s=self.clock() + cfg.heartbeat_period_s, hmi_period_s=1.0 / cfg.hmi_rate_hz,
                        first_deadline_s=self.clock() + cfg.limits.link_timeout_s + cfg.handshake_timeout_s,
                        wall_start_s=wall_start)
        st = _SessionState()
        st.queued_samples = sum(1 for it in io.queue if isinstance(it, proto.SensorFrame))
        self._signals.mode = "flag"
        self._marker("session_start", session_file=Path(cfg.log_path).name, subject=self.subject.subject,
                     setting=self.setting.number, robot=cfg.robot_url, duration_s=cfg.duration_s,
                     start_utc=self.start_utc)
        trip = self._stream(io, st)
        self._signals.mode = "ignore"          # nothing interrupts the stop path
        wall_end, lsl_end = self.clock(), self.lsl_clock()
        try:
            confirmed = self._end_session(io, st, trip)
        except Exception as exc:               # the stop frames went out first; record what failed after
            confirmed = None if trip is None else False
            self.notes.append(f"ending the session failed: {type(exc).__name__}: {exc}")
        if st.fault_traceback:
            self._stop_path_event(events, "controller_fault", traceback=st.fault_traceback)
        self._finish_metadata(st)
        self._publish_end(io, st, trip)
        if trip is not None:
            self._marker("trip", lsl_end, check=trip.check, cause=trip.cause, robot_time_s=trip.robot_time_s,
                         drive_disabled_confirmed=confirmed)
            for later in self.safety.later_trips:
                self._marker("later_trip", check=later.check, cause=later.cause)
        result = self._result(io, st, trip, confirmed, wall_end - wall_start)
        self._marker("session_end", outcome=result.outcome, rows=result.rows, exit_code=result.exit_code)
        if self.streams is not None and any(self.streams.dropped.values()):
            self._stop_path_event(events, "lsl_dropped", samples=self.streams.dropped, runs=self.streams.drop_runs)
        self._stop_path_event(events, "session_end", outcome=result.outcome, rows=result.rows,
                              exit_code=result.exit_code)
        try:
            events.close()
            write_json_atomic(self.summary_path, jsonable(result.to_dict(), non_finite="name"))
        except OSError as exc:
            result.notes.append(f"summary not written: {exc}")
        return result

    def _publish_end(self, io: "_SessionIO", st: "_SessionState", trip: Trip | None) -> None:
        if io.hmi is None:
            return
        try:
            io.hmi.publish({"time_s": st.last_time_s, "indicator": 0, "target_angle_deg": st.ref_deg,
                            "actual_angle_deg": st.last_angle_deg,
                            "status": "finished" if trip is None else "protective_stop",
                            "cause": None if trip is None else trip.cause})
        except InputError as exc:
            self.notes.append(f"HMI not told of the end: {exc}")

    def _stop_path_event(self, events: EventLog, kind: str, **fields: Any) -> None:
        """An event written on the stop path: a failing disk is noted, never raised."""
        try:
            events.write(kind, sync=True, **fields)
        except (OSError, ValueError) as exc:
            self.notes.append(f"event {kind!r} not written: {exc}")

    def _stream(self, io: "_SessionIO", st: "_SessionState") -> Trip | None:
        """Take the robot's stream until the session's last sample or a trip; closes the log.

        Every way out is a trip: the safety layer's, the link lost, SIGTERM/SIGINT, the log's disk
        (write or fsync), or any exception of the controller's own.
        """
        trip: Trip | None = None
        try:
            while st.last_k < self.n_samples - 1:
                if self._signals.pending is not None:
                    trip = self._signal_trip(self._signals.pending)
                    break
                if not io.queue:
                    trip = self._receive(io, st)
                    if trip is not None:
                        break
                    if not io.queue:
                        continue
                trip = self._handle(io.queue.popleft(), io, st)
                if trip is not None:
                    break
        except proto.LinkClosed as exc:
            trip = self.safety.trip("link_lost", f"link to the robot lost while sending: {exc}")
        except KeyboardInterrupt as exc:
            trip = self._signal_trip(getattr(exc, "signame", "SIGINT"))
        except OSError as exc:                   # the session log: disk full, I/O error, failed fsync
            trip = self.safety.trip("log", f"session log failed: {exc}")
        except Exception as exc:                 # the estimator, the actors, a bug: the same protective stop
            trip = self.safety.trip("controller_fault", f"controller fault: {type(exc).__name__}: {exc}")
            st.fault_traceback = traceback.format_exc(limit=8)[-4000:]      # logged after the stop frames
        try:
            io.log.close()     # everything accepted so far is on disk before anything else happens
        except OSError as exc:
            closing = self.safety.trip("log", f"session log failed while closing: {exc}")
            trip = trip or closing
        return trip

    def _signal_trip(self, signame: str) -> Trip:
        if signame == "SIGINT":
            return self.safety.trip("operator", "interrupted by the operator (Ctrl-C)")
        return self.safety.trip("operator", f"terminated by {signame}")

    def _receive(self, io: "_SessionIO", st: "_SessionState") -> Trip | None:
        """Wait for the robot's next items (queued in ``io.queue``), probing it with heartbeats; a watchdog trip."""
        link = io.link
        now = self.clock()
        deadline = self.safety.deadline_s() or io.first_deadline_s
        if now >= deadline:
            return self.safety.check_link(now) or self.safety.trip(
                "link_watchdog", f"no first sensor sample within {io.first_deadline_s - io.wall_start_s:.2f} s")
        if now >= io.hb_next_s:
            link.send(proto.Heartbeat(now))
            io.hb_sent.append(now)
            io.hb_next_s = now + self.config.heartbeat_period_s
        try:
            items = link.receive(min(deadline, io.hb_next_s) - now)
        except proto.LinkClosed as exc:
            return self.safety.trip("link_lost", f"link to the robot lost: {exc} (last sample "
                                                 f"t = {st.last_time_s:.2f} s)")
        if not items:
            return self.safety.check_link()
        io.queue.extend(items)
        st.queued_samples += sum(1 for it in items if isinstance(it, proto.SensorFrame))
        return None

    def _handle(self, item: Any, io: "_SessionIO", st: "_SessionState") -> Trip | None:
        """One item from the robot: a sample to act on, a rejected frame, a gap, a heartbeat, a STOP or BYE."""
        events = io.events
        if isinstance(item, proto.SensorFrame):
            st.queued_samples -= 1
            trip = self._on_sample(item, st, io.channel, io.log, io.link)
            if trip:
                return trip
            if io.hmi is not None and self.clock() >= io.hmi_next_s:
                io.hmi_next_s = self.clock() + io.hmi_period_s
                io.hmi.publish({"time_s": item.time_s, "indicator": st.indicator,
                                "target_angle_deg": st.ref_deg, "actual_angle_deg": math.degrees(item.angle_rad),
                                "status": "running", "cause": None})
        elif isinstance(item, proto.Rejected):
            st.rejected += 1
            events.write("rejected", kind=item.kind, reason=item.reason, seq=item.seq, fatal=item.fatal)
            return self.safety.note_rejected(item)
        elif isinstance(item, proto.SequenceGap):
            st.gaps += 1
            events.write("sequence_gap", expected=item.expected, received=item.received,
                         missing=item.missing)
        elif isinstance(item, proto.Heartbeat):
            if not item.reply:
                io.link.send(proto.Heartbeat(item.time_s, True))
            elif item.time_s in io.hb_sent:          # the echo of a request of ours: a round trip
                io.hb_sent.remove(item.time_s)
                st.rtt.append(self.clock() - item.time_s)
            else:                                    # invalid content: rejected like a malformed frame
                bad = proto.Rejected("malformed", f"HEARTBEAT reply seq {item.seq} echoes time_s = "
                                                  f"{item.time_s!r}, not a request of this controller", False,
                                     item.seq)
                st.rejected += 1
                events.write("rejected", kind=bad.kind, reason=bad.reason, seq=bad.seq, fatal=False)
                return self.safety.note_rejected(bad)
        elif isinstance(item, proto.JsonMessage):
            if item.type == proto.FrameType.STOP:
                return self.safety.trip("robot_stop", f"the robot stopped: {item.body.get('cause', '?')}")
            if item.type == proto.FrameType.BYE:
                return self.safety.trip("link_lost", "the robot ended the session early (BYE)")
            st.rejected += 1
            events.write("rejected", kind="unexpected", reason=f"unexpected {item.type.name} frame "
                                                               f"seq {item.seq} during the session")
        else:
            st.rejected += 1
            events.write("rejected", kind="unexpected",
                         reason=f"unexpected {type(item).__name__} from the robot")
        return None

    def _end_session(self, io: "_SessionIO", st: "_SessionState", trip: Trip | None) -> bool | None:
        """After a trip: stop the drive, wait for the robot's confirmation, log the trip; else end with BYE.

        Returns whether the robot confirmed the drive disabled (None when there was no trip).
        """
        if trip is None:
            try:
                io.link.send(self.safety.disabled_command(st.last_seq, st.last_time_s))
                io.link.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": io.log.rows_written}))
                self._drain_until_bye(io.link)
            except proto.LinkClosed as exc:
                self.notes.append(f"link closed during the orderly end: {exc}")
            return None
        sent = io.channel.stop(trip.cause, st.last_seq, st.last_time_s)
        confirmed = self._confirm_disabled(io.link) if sent else False
        self._stop_path_event(io.events, "trip", check=trip.check, cause=trip.cause, robot_time_s=trip.robot_time_s,
                              sample_seq=trip.sample_seq, drive_disabled_confirmed=confirmed)
        for later in self.safety.later_trips:
            self._stop_path_event(io.events, "later_trip", check=later.check, cause=later.cause)
        return confirmed

    def _result(self, io: "_SessionIO", st: "_SessionState", trip: Trip | None, confirmed: bool | None,
                wall_duration_s: float) -> DeploymentResult:
        return DeploymentResult(
            outcome="finished" if trip is None else "protective_stop",
            exit_code=EXIT_OK if trip is None else EXIT_PROTECTIVE_STOP, rows=io.log.rows_written, trip=trip,
            latency={"step": latency_stats(st.step), "decision": latency_stats(st.decision_step),
                     "inter_arrival": latency_stats(np.diff(st.arrivals) if len(st.arrivals) > 1 else []),
                     "round_trip": latency_stats(st.rtt)},
            rejected_frames=st.rejected, sequence_gaps=st.gaps, log_path=Path(self.config.log_path),
            events_path=self.events_path, summary_path=self.summary_path, wall_duration_s=wall_duration_s,
            robot_time_s=st.last_time_s if st.last_k >= 0 else None, drive_disabled_confirmed=confirmed,
            notes=self.notes)

    def _confirm_disabled(self, link: proto.Link) -> bool:
        """After a trip: wait briefly for a sample whose status shows the drive off."""
        deadline = self.clock() + self.config.stop_confirm_s
        while self.clock() < deadline:
            try:
                items = link.receive(deadline - self.clock())
            except proto.LinkClosed:
                return False
            for it in items:
                if isinstance(it, proto.SensorFrame) and not it.status & proto.Status.DRIVE_ENABLED \
                        and abs(it.motor_torque_nm) <= self.config.limits.torque_tolerance_nm:
                    return True
                if isinstance(it, proto.Rejected) and it.fatal:
                    return False
        return False

    def _drain_until_bye(self, link: proto.Link, timeout_s: float = 1.0) -> None:
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            for it in link.receive(deadline - self.clock()):
                if isinstance(it, proto.JsonMessage) and it.type == proto.FrameType.BYE:
                    return
        self.notes.append("the robot did not answer BYE within 1 s")

    # ---------------------------------------------------------------------------------------
    def _on_sample(self, frame: proto.SensorFrame, st: "_SessionState", channel: SafeCommandChannel,
                   log: SessionLogWriter, link: proto.Link) -> Trip | None:
        t0 = time.perf_counter()
        st.lsl_time_s = round(self.lsl_clock(), 6)      # the stamp of its row and its LSL samples
        if st.first_lsl_time_s is None:
            st.first_lsl_time_s, st.first_time_s = st.lsl_time_s, frame.time_s
        st.arrivals.append(self.clock())
        theta = frame.angle_rad
        dp = frame.front_pressure_n - frame.back_pressure_n
        k = int(round(frame.time_s / self.dt_sensor_s)) if math.isfinite(frame.time_s) else st.last_k
        if st.last_k < 0:
            self.estimator.reset_envs(np.ones(1, dtype=bool), np.array([theta]))
            est_angle, est_vel, est_h = theta, 0.0, 0.0
        else:
            a, v, h = self.estimator.update(np.array([theta]), np.array([frame.motor_torque_nm]), np.array([dp]))
            est_angle, est_vel, est_h = float(a[0]), float(v[0]), float(h[0])
        trip = self.safety.check_sample(frame, est_vel) or self.safety.check_echo(frame, channel.sent)
        if trip is not None:
            if trip.check != "non_finite" and trip.check != "stale":
                self._log_row(log, st, frame, est_angle, est_vel, est_h, drive=0, latency_s=time.perf_counter() - t0,
                              ref_deg=float(reference_angle_deg(frame.time_s, self.env)))
            return trip
        t = frame.time_s
        ref_deg = float(reference_angle_deg(t, self.env))
        st.ref_deg = ref_deg
        if st.last_k >= 0:
            st.sum_machine += frame.machine_torque_nm
            st.sum_human += frame.human_pd_torque_nm
            st.n_sum += 1
        else:
            self.tracker.reset_envs(np.ones(1, dtype=bool), np.array([math.degrees(theta)]), np.array([ref_deg]))
        if self.mmae is not None:
            self._update_posterior(st, dp)
        decided = False
        decision_index = k // self.decision_every
        if decision_index > st.decision_index:
            st.decision_index = decision_index
            shown = st.indicator
            self._decide(st, math.degrees(theta), ref_deg, est_angle, est_vel, est_h)
            decided = True
            if self.streams is not None:
                self._publish_decision(st, shown, est_vel, t)
        st.last_k, st.last_seq, st.last_time_s = k, frame.seq, t
        st.last_angle_deg = math.degrees(theta)
        proposal = CommandProposal(sensor_seq_ack=frame.seq, indicator=st.indicator, machine_index=st.machine_action,
                                   human_index=st.human_index, ref_time_s=t, ref_angle_rad=math.radians(ref_deg),
                                   ref_velocity_rad_s=self._amp_rad * self._omega * math.cos(self._omega * t),
                                   ref_acceleration_rad_s2=-self._amp_rad * self._omega ** 2 * math.sin(self._omega * t))
        sent = channel.send(proposal)
        latency = time.perf_counter() - t0
        st.step.append(latency)
        if decided:
            st.decision_step.append(latency)
        self._log_row(log, st, frame, est_angle, est_vel, est_h, drive=int(sent.enable), latency_s=latency,
                      ref_deg=ref_deg)
        unread = st.queued_samples + link.unread_bytes() / (proto.SENSOR_FRAME_BYTES + link.tag_bytes)
        return self.safety.check_backlog(unread)

    def _update_posterior(self, st: "_SessionState", dp_n: float) -> None:
        """The MMAE posterior after this sample: the first sample starts at the prior; each later one
        updates with the indicator shown over the sensor interval just ended and the measured ``dp``."""
        if st.probabilities is None:
            self.mmae.reset(1)
            st.probabilities = self.mmae.probabilities[0].copy()
        else:
            st.probabilities = self.mmae.update(np.array([float(st.indicator)]), np.array([dp_n]))[0].copy()

    def _decide(self, st: "_SessionState", theta_meas_deg: float, ref_deg: float, est_angle: float,
                est_vel: float, est_h: float) -> None:
        """One decision of both agents, observing exactly as :class:`rl.simulator.BatchedRehabSim` does."""
        if st.n_decisions > 0:
            self.tracker.push(np.array([theta_meas_deg]), np.array([ref_deg]), np.array([float(st.indicator)]))
        mean_m = st.sum_machine / st.n_sum if st.n_sum else 0.0
        mean_h = st.sum_human / st.n_sum if st.n_sum else 0.0
        obs_h, obs_m = self.tracker.observations(
            reference_deg=np.array([ref_deg]), angle_deg=np.array([math.degrees(est_angle)]),
            velocity_deg_s=np.array([math.degrees(est_vel)]), human_torque_nm=np.array([mean_h + est_h]),
            machine_torque_nm=np.array([mean_m]), prev_indicator=np.array([float(st.indicator)]),
            prev_machine_action=np.array([float(st.machine_action)]),
            probabilities=None if self.mmae is None else st.probabilities[None, :])
        # the indicator level the policy asks for takes effect only after the minimum hold of the
        # level on show (EnvConfig.human_min_hold_s), exactly as in training
        a_h = int(self.tracker.shown_human_action(np.array([int(self.human_actor.act(obs_h[0]))]))[0])
        a_m = int(self.machine_actor.act(obs_m[0]))
        st.human_action = a_h
        st.indicator = a_h - 2
        st.human_index = self.indicator_pd_index[a_h]
        st.machine_action = a_m
        st.sum_machine = st.sum_human = 0.0
        st.n_sum = 0
        st.n_decisions += 1

    def _log_row(self, log: SessionLogWriter, st: "_SessionState", frame: proto.SensorFrame, est_angle: float,
                 est_vel: float, est_h: float, *, drive: int, latency_s: float, ref_deg: float) -> None:
        """The sample's row of the session log and (with ``config.lsl``) its ``dammrl-pedal`` sample, stamped alike."""
        angle_deg, vel_deg = math.degrees(frame.angle_rad), math.degrees(est_vel)
        log.append((frame.time_s, ref_deg, angle_deg, frame.motor_torque_nm,
                    frame.front_pressure_n, frame.back_pressure_n, frame.indicator, st.human_action,
                    st.machine_action, frame.machine_torque_nm, frame.human_pd_torque_nm, math.degrees(est_angle),
                    vel_deg, est_h, frame.seq, frame.status, drive, latency_s * 1e6, st.lsl_time_s))
        if self.streams is not None:
            self.streams.push_pedal((frame.time_s, ref_deg, angle_deg, vel_deg, frame.motor_torque_nm,
                                     frame.front_pressure_n, frame.back_pressure_n,
                                     frame.front_pressure_n - frame.back_pressure_n, est_h), st.lsl_time_s)

    def _publish_decision(self, st: "_SessionState", shown_before: int, est_vel: float, time_s: float) -> None:
        """The decision on ``dammrl-decisions``, and an ``indicator`` marker when the level shown changed.

        The reward is the one of the decision period that ended at this sample (the windows after
        this decision's push, as :meth:`rl.simulator.BatchedRehabSim.step` rewards a step); at the
        first decision, that of the windows as reset (filled with the first sample).
        """
        reward, (r_m, r_c, r_e) = self.tracker.reward(np.array([math.degrees(est_vel)]))
        self.streams.push_decision((float(st.indicator), float(st.machine_action), float(r_m[0]), float(r_c[0]),
                                    float(r_e[0]), float(reward[0])), st.lsl_time_s)
        if st.indicator != shown_before:
            self.streams.marker("indicator", st.lsl_time_s, indicator=st.indicator, previous=shown_before,
                                robot_time_s=time_s)


@dataclass
class _SessionState:
    last_k: int = -1
    last_seq: int = 0
    last_time_s: float = 0.0
    last_angle_deg: float = 0.0
    ref_deg: float = 0.0
    decision_index: int = -1
    n_decisions: int = 0
    indicator: int = 0
    human_action: int = 2
    human_index: int = -1
    machine_action: int = 0
    sum_machine: float = 0.0
    sum_human: float = 0.0
    n_sum: int = 0
    queued_samples: int = 0
    rejected: int = 0
    gaps: int = 0
    # per-sample times as packed doubles (8 bytes a sample, not a list's 32: a 40-minute session holds 240,000)
    step: array = field(default_factory=lambda: array("d"))
    decision_step: array = field(default_factory=lambda: array("d"))
    arrivals: array = field(default_factory=lambda: array("d"))
    rtt: array = field(default_factory=lambda: array("d"))
    fault_traceback: str | None = None
    lsl_time_s: float = 0.0                    # receive time of the sample in hand (the lsl_time_s column) [s]
    first_lsl_time_s: float | None = None      # ... of the session's first sample, and its robot time [s]
    first_time_s: float | None = None
    probabilities: np.ndarray | None = None    # MMAE posterior over the observed bank (None: not started)


@dataclass
class _SessionIO:
    """The link, files and timers of a running session (what the steps of :meth:`DeployRuntime._session` share)."""

    link: proto.Link
    channel: SafeCommandChannel
    log: SessionLogWriter
    events: EventLog
    hmi: Any                                   # HmiServer or None
    queue: deque                               # items received and not yet handled
    hb_next_s: float                           # next heartbeat probe [s wall]
    hmi_period_s: float
    first_deadline_s: float                    # the first sample is due by then [s wall]
    wall_start_s: float
    hmi_next_s: float = 0.0
    hb_sent: deque = field(default_factory=lambda: deque(maxlen=16))   # heartbeat requests awaiting their echo


__all__ = ["EXIT_OK", "EXIT_PROTECTIVE_STOP", "DeployConfig", "DeploymentResult", "DeployRuntime", "latency_stats",
           "load_actors"]
