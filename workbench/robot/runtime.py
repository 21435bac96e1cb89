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
import os
import socket
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rl.numpy_policy import ActorsFile
from rl.simulator import (
    HUMAN_OBS_NAMES,
    MACHINE_OBS_NAMES,
    N_INDICATOR_LEVELS,
    DecisionTracker,
    EnvConfig,
    reference_angle_deg,
)
from submodels.controllers import TRACKING_TIME_CONSTANT_S
from submodels.errors import ConfigError, InputError
from submodels.estimation import BatchedMMAE
from submodels.estimation.observers import DEFAULT_ESTIMATOR, make_estimator
from submodels.io import write_json_atomic
from submodels.settings import Setting
from submodels.subject import SubjectModel
from workbench import __version__
from workbench.hmi import HmiServer
from workbench.robot import operator as op
from workbench.robot import protocol as proto
from workbench.robot.deploy_result import DeploymentResult, _SessionState, latency_stats
from workbench.robot.deploy_session import EXIT_OK, EXIT_PROTECTIVE_STOP, _SessionLoop, _StopSignals
from workbench.robot.deploy_step import _SampleStep
from workbench.robot.lsl import SessionStreams
from workbench.robot.safety import SafetyLayer, SafetyLimits
from workbench.robot.session_log import (
    SESSION_COLUMNS,
    EventLog,
    SessionLogWriter,
    sidecar_paths,
)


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


class DeployRuntime(_SessionLoop, _SampleStep):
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
        for name, dim, n_act in (("human", len(HUMAN_OBS_NAMES) + n_obs, N_INDICATOR_LEVELS),
                                 ("machine", len(MACHINE_OBS_NAMES) + n_obs, len(self.setting.machine_pid))):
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
        #: The operator's requests (HMI operator page, SIGUSR1/SIGUSR2), the pause clock, who ended it early.
        self.operator = op.OperatorControls()
        self.pause = op.PauseClock()
        self.ended_by: str | None = None
        #: Called with the operator's instructions at the start (the command prints them).
        self.announce: Callable[[str], None] = lambda message: None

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
                        raise InputError(f"the robot refused the session: {proto.reject_reason(item)}", column="robot")
                    if item.type == want:
                        self._leftover = list(items[i + 1:])   # e.g. the first sample, in the same read
                        return item
                if isinstance(item, proto.Heartbeat) and not item.reply:
                    link.send(proto.Heartbeat(item.time_s, True))

    def _handshake(self, link: proto.Link) -> proto.Welcome:
        link.send(proto.Hello(protocol=proto.PROTOCOL_NAME, versions=(proto.PROTOCOL_VERSION,),
                              client=f"workbench deploy {__version__}",
                              nonce=link.auth.hello_fields()["nonce"] if link.auth else None).frame())
        try:
            welcome = proto.Welcome.from_dict(self._await(link, proto.FrameType.WELCOME).body)
        except ConfigError as exc:
            raise InputError(f"the robot's WELCOME is malformed: {exc}", column="robot") from None
        if welcome.protocol != proto.PROTOCOL_NAME or welcome.version != proto.PROTOCOL_VERSION:
            raise InputError(f"the robot speaks {welcome.protocol[:64]!r} version {welcome.version!r}, "
                             f"this controller {proto.PROTOCOL_NAME!r} version {proto.PROTOCOL_VERSION}",
                             column="robot")
        env = self.env
        for key, want in (("sensor_rate_hz", 1.0 / env.dt_sensor_s), ("servo_rate_hz", 1.0 / env.dt_plant_s)):
            got = getattr(welcome, key)
            if abs(got - want) > 1e-6 * want:
                raise InputError(f"the robot's {key} is {got!r}, the actors were trained at {want:g} Hz",
                                 column="robot")
        mech = welcome.mechanical
        lim = self.config.limits
        if not mech["angle_min_deg"] < lim.angle_min_deg < lim.angle_max_deg < mech["angle_max_deg"]:
            raise InputError(f"the patient's range {lim.angle_min_deg:g} .. {lim.angle_max_deg:g} deg is not "
                             f"inside the robot's stops {mech['angle_min_deg']:g} .. {mech['angle_max_deg']:g} deg",
                             column="angle_min_deg")
        if max(-lim.torque_min_nm, lim.torque_max_nm) > mech["torque_limit_nm"]:
            raise InputError(f"the patient's torque limits exceed the robot's motor limit "
                             f"{mech['torque_limit_nm']:g} N m", column="torque_max_nm")
        return welcome

    def configure_message(self, welcome: proto.Welcome) -> proto.Configure:
        """The CONFIGURE of this session: the banks and their constants as trained, the patient's limits, and
        robot-side watchdogs no longer than the robot's own.

        ``dp_max_n`` is the subject model's ``max_pressure_difference_n`` (what the simulator
        normalised the human PD input with), ``tracking_time_constant_s`` the anti-windup constant
        of the simulator's controller banks (:data:`submodels.controllers.TRACKING_TIME_CONSTANT_S`).
        """
        env = self.env
        lim = self.config.limits
        cfg = self.config
        watchdogs = {"link_timeout_s": cfg.robot_link_timeout_s if cfg.robot_link_timeout_s is not None
                     else lim.link_timeout_s,
                     "max_ack_lag_s": (cfg.robot_max_ack_lag_s if cfg.robot_max_ack_lag_s is not None
                                       else 2.0 * lim.max_backlog_s)}
        robot = welcome.limits
        if robot is not None:                # a robot with hard limits: ask only for what it allows
            for name, value in watchdogs.items():
                own = robot.get(name)
                if own is not None and 0 < own < value:
                    watchdogs[name] = float(own)
        return proto.Configure(
            machine_pid=tuple(self.setting.machine_pid), human_pd=tuple(self.setting.human_pd),
            dp_max_n=self.subject.max_pressure_difference_n, tracking_time_constant_s=TRACKING_TIME_CONSTANT_S,
            derivative_time_constant_s=env.derivative_time_constant_s,
            bumpless_time_constant_s=env.bumpless_time_constant_s, human_torque_limit_nm=env.human_torque_limit_nm,
            pressure_baseline_n=env.pressure_baseline_n, torque_min_nm=lim.torque_min_nm,
            torque_max_nm=lim.torque_max_nm, angle_min_deg=lim.angle_min_deg, angle_max_deg=lim.angle_max_deg,
            velocity_limit_deg_s=lim.velocity_limit_deg_s if robot is not None else None, **watchdogs)

    def _configure(self, link: proto.Link, welcome: proto.Welcome) -> None:
        """Send CONFIGURE (:meth:`configure_message`) and wait for READY."""
        link.send(self.configure_message(welcome).frame())
        self._await(link, proto.FrameType.READY)

    def _warm_up(self) -> None:
        """One throw-away pass through the pure parts of a decision, so the first sample is not slow."""
        self.human_actor.act(np.zeros(self.human_actor.obs_dim))
        self.machine_actor.act(np.zeros(self.machine_actor.obs_dim))
        z = np.zeros(1)
        self.tracker.observations(reference_deg=z, angle_deg=z, velocity_deg_s=z, human_torque_nm=z,
                                  machine_torque_nm=z, prev_indicator=z, prev_machine_action=z)
        reference_angle_deg(0.0, self.env)
        proto.encode(self.safety.disabled_command(0))

    def _start_hmi(self):
        if self.config.hmi_port is None:
            self.announce(f"operator: pause/resume: kill -USR1 {os.getpid()}; orderly end: kill -USR2 "
                          f"{os.getpid()}; Ctrl-C: protective stop")
            return None
        hmi = HmiServer(host="127.0.0.1", port=self.config.hmi_port, operator=self.operator).start()
        self.announce(f"operator: page {hmi.operator_url} (pause, resume, end); or kill -USR1 {os.getpid()} "
                      f"(pause/resume), kill -USR2 {os.getpid()} (orderly end); Ctrl-C: protective stop")
        return hmi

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
        with self._signals, op.OperatorSignals(self.operator):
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
                    events.write("session_start", sync=True, robot=cfg.robot_url, welcome=welcome.to_dict(),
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

    def _write_metadata(self, welcome: proto.Welcome) -> None:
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
            "session": {"robot": self.config.robot_url, "robot_name": welcome.robot,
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


__all__ = ["EXIT_OK", "EXIT_PROTECTIVE_STOP", "DeployConfig", "DeploymentResult", "DeployRuntime", "latency_stats",
           "load_actors"]
