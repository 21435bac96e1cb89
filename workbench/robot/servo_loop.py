"""The servo loop of one configured session of the simulated robot, its paced clock and its fault injection.

:class:`RobotSimServer <workbench.robot.server.RobotSimServer>` runs a :class:`_ServoLoop` after
the handshake: a sensor frame every sensor period of robot time, :class:`workbench.robot.sim.RobotPhysics`
at the servo rate in between, paced against the wall clock by :class:`_PacedClock`, with the
robot-side protections (command watchdog, acknowledgement lag, dead-man switch, range of motion,
speed limit, refused commands) and the faults of :class:`_FaultInjector`.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from workbench.robot import protocol as proto
from workbench.robot.sim import RobotPhysics, ServoCommand, ServoConfig
from workbench.robot.sim_config import Fault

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
                    link.send(proto.Bye(samples=sess.samples_sent).frame())
                    return True
                if item.type == proto.FrameType.STOP:
                    self._robot_stop(f"controller protective stop: {proto.stop_cause(item)}")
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
                self.link.send(proto.Stop(cause=st.stop_cause[:400], source="robot",
                                          time_s=st.k * self.period_s).frame())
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


__all__ = ["RobotSession"]
