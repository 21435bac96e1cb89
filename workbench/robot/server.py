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
import socket
import threading
from typing import Any, Callable

from submodels.controllers import PIDGains
from submodels.errors import ConfigError, InputError
from submodels.subject import SubjectModel
from workbench.robot import protocol as proto
from workbench.robot.protocol.messages import Configure, Hello, Ready, Reject, Stop, Welcome, checked_number
from workbench.robot.servo_loop import RobotSession, _ServoLoop
from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig
from workbench.robot.sim_config import FAULT_KINDS, ROBOT_LIMITS_SCHEMA, Fault, RobotLimits, RobotSimOptions

ROBOT_NAME = "workbench robot-sim"


class RobotSimServer:
    """Simulated robot serving the link protocol (on ``127.0.0.1`` unless given a key and another ``host``).

    Parameters
    ----------
    subject : SubjectModel, optional
        Simulated subject and pedal (default :class:`SubjectModel`).
    limits : RobotLimits, optional
        The robot's hard limits (default :meth:`RobotLimits.for_plant` of the subject's pedal),
        watchdogs included: CONFIGURE may only tighten them.
    options : RobotSimOptions, optional
        Address, pace, rates, sessions and faults (default :class:`RobotSimOptions`).
    key : bytes, optional
        Shared session key: every frame is authenticated (:class:`workbench.robot.protocol.LinkAuth`).
    log : callable, optional
        ``log(str)`` for one-line messages (the command prints them to stderr).
    truth : callable, optional
        ``truth(values)`` with the true state at every sensor frame sent, in
        :data:`workbench.robot.lsl.SIM_TRUTH_CHANNELS` order (``robot-sim --lsl`` publishes it as
        ``dammrl-sim-truth``, :class:`workbench.robot.lsl.SimTruthStream`); it may also be set
        after construction, before :meth:`serve`.

    Examples
    --------
    >>> srv = RobotSimServer(options=RobotSimOptions(speed=5.0, sessions=None)).start()   # doctest: +SKIP
    >>> srv.url                                                                          # doctest: +SKIP
    'tcp://127.0.0.1:40123'
    """

    def __init__(self, subject: SubjectModel | None = None, *, limits: RobotLimits | None = None,
                 options: RobotSimOptions | None = None, key: bytes | None = None,
                 log: Callable[[str], None] | None = None, truth: Callable[[tuple], None] | None = None):
        opt = options if options is not None else RobotSimOptions()
        proto.require_key_for(opt.host, key, what="listening on")
        self.subject = subject or SubjectModel()
        self.limits = limits or RobotLimits.for_plant(self.subject.plant)
        self.limits.check_against(self.subject.plant)
        self.options = opt
        self.key = key
        self.host = opt.host
        #: Cause of the latched protective stop (None: none latched); only :meth:`operator_reset` clears it.
        self.latched_stop: str | None = None
        self.port = opt.port
        self.speed = float(opt.speed)
        self.seed = int(opt.seed)
        self.faults = opt.faults
        self.max_sessions = opt.sessions
        self.sensor_period_s = float(opt.sensor_period_s)
        self.servo_dt_s = float(opt.servo_dt_s)
        self.decimation = opt.decimation
        self.stop_linger_s = float(opt.stop_linger_s)
        self.elastic = bool(opt.elastic)
        self.max_lead_samples = max(0, int(round(opt.max_lead_s / self.sensor_period_s)))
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
            link.send(Stop(cause=sess.stop_cause[:400], source="robot", time_s=None).frame())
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
            link.send(Reject(reason[:1000]).frame())
        except proto.LinkClosed:
            pass
        raise proto.LinkClosed(reason)

    def _handshake(self, link: proto.Link, sess: RobotSession) -> tuple[ServoConfig, dict[str, Any]]:
        try:
            hello = Hello.from_dict(self._await_json(link, sess, proto.FrameType.HELLO, 5.0).body)
        except ConfigError as exc:
            self._reject(link, sess, f"HELLO refused: {str(exc)[:600]}")
        if hello.protocol != proto.PROTOCOL_NAME:
            self._reject(link, sess, f"unknown protocol {hello.protocol[:64]!r} (this robot speaks "
                                     f"{proto.PROTOCOL_NAME!r})")
        if proto.PROTOCOL_VERSION not in hello.versions:
            self._reject(link, sess, f"no common protocol version: controller offers {str(list(hello.versions))[:80]}, "
                                     f"robot speaks [{proto.PROTOCOL_VERSION}]")
        if self.latched_stop is not None:
            self._reject(link, sess, f"protective stop latched ({self.latched_stop[:300]}): an operator must reset "
                                     f"the robot first")
        link.send(self._welcome(link).frame())
        body = self._await_json(link, sess, proto.FrameType.CONFIGURE, 5.0).body
        try:
            cfg, extra = self._parse_configure(Configure.from_dict(body))
        except (ValueError, TypeError, ArithmeticError) as exc:     # ConfigError names the field
            self._reject(link, sess, f"CONFIGURE refused: {str(exc)[:600]}")
        return cfg, extra

    def _welcome(self, link: proto.Link) -> Welcome:
        """The WELCOME of this robot: rates, mechanical stops and motor limit, hard limits (and the nonces)."""
        plant = self.subject.plant
        lo, hi = plant.angle_limits_rad
        nonces = link.auth.welcome_fields() if link.auth else {}
        return Welcome(protocol=proto.PROTOCOL_NAME, version=proto.PROTOCOL_VERSION, robot=ROBOT_NAME,
                       sensor_rate_hz=1.0 / self.sensor_period_s, servo_rate_hz=1.0 / self.servo_dt_s,
                       mechanical={"angle_min_deg": math.degrees(lo), "angle_max_deg": math.degrees(hi),
                                   "torque_limit_nm": plant.torque_limit_nm},
                       speed=self.speed, modes=("selection", "torque"),
                       limits={k: v for k, v in dataclasses.asdict(self.limits).items() if k != "max_gain"},
                       authenticated=link.auth is not None, subject=self.subject.subject[:100],
                       client_nonce=nonces.get("client_nonce"), nonce=nonces.get("nonce"))

    def _parse_configure(self, msg: Configure) -> tuple[ServoConfig, dict[str, Any]]:
        """Check a well-formed CONFIGURE against the robot's hard limits: every value inside them (tighter is fine)."""
        lim = self.limits
        for name in ("machine_pid", "human_pd"):
            for i, g in enumerate(getattr(msg, name)):
                for v in (g.kp, g.ki, g.kd):
                    checked_number(v, f"{name}[{i}]", 0.0, lim.max_gain)
        motor = self.subject.plant.torque_limit_nm
        checked_number(msg.human_torque_limit_nm, "human_torque_limit_nm", 1e-9, motor)
        nums = {}
        for name, default, lo, hi in (
                ("link_timeout_s", lim.link_timeout_s, 1e-3, lim.link_timeout_s),
                ("max_ack_lag_s", lim.max_ack_lag_s, self.sensor_period_s, lim.max_ack_lag_s),
                ("velocity_limit_deg_s", lim.speed_limit_deg_s, 1e-3, lim.speed_limit_deg_s),
                ("torque_max_nm", lim.torque_max_nm, 1e-9, math.inf),
                ("torque_min_nm", lim.torque_min_nm, -math.inf, -1e-9),
                ("angle_min_deg", lim.angle_min_deg, lim.angle_min_deg, lim.angle_max_deg),
                ("angle_max_deg", lim.angle_max_deg, lim.angle_min_deg, lim.angle_max_deg)):
            value = getattr(msg, name)
            nums[name] = checked_number(default if value is None else value, name, lo, hi)
        tmin, tmax = nums["torque_min_nm"], nums["torque_max_nm"]
        if tmax > lim.torque_max_nm or tmin < lim.torque_min_nm:
            beyond = (f"exceed the motor limit {motor:g} N m" if max(tmax, -tmin) > motor else
                      f"exceed the robot's limits {lim.torque_min_nm:g} .. {lim.torque_max_nm:g} N m")
            raise ConfigError(f"torque caps {tmin:g} .. {tmax:g} N m {beyond}",
                              column="torque_max_nm" if tmax > lim.torque_max_nm else "torque_min_nm")
        if nums["angle_min_deg"] >= nums["angle_max_deg"]:
            raise ConfigError("angle_min_deg must be below angle_max_deg", column="angle_min_deg")
        cfg = ServoConfig(msg.machine_pid, msg.human_pd, msg.derivative_time_constant_s,
                          msg.bumpless_time_constant_s, msg.human_torque_limit_nm, tmin, tmax,
                          msg.pressure_baseline_n, math.radians(nums["angle_min_deg"]),
                          math.radians(nums["angle_max_deg"]),
                          math.radians(min(lim.reference_rate_limit_deg_s, nums["velocity_limit_deg_s"])),
                          dp_max_n=msg.dp_max_n, tracking_time_constant_s=msg.tracking_time_constant_s)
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
        link.send(Ready(start_time_s=0.0).frame())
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


__all__ = ["ROBOT_NAME", "FAULT_KINDS", "ROBOT_LIMITS_SCHEMA", "Fault", "RobotLimits", "RobotSimOptions",
           "RobotSession", "RobotSimServer", "checked_number"]
