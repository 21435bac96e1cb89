"""Procedure Step 0 on the robot (``workbench pre-experiment``): calibration, biofeedback and plant experiments.

One robot session, through the same link (:mod:`workbench.robot.protocol`), handshake and
safety layer (:class:`workbench.robot.safety.SafetyLayer`, the patient's limits on every sample
and every command) as ``workbench deploy``; the phases follow one another on the robot's
stream (sample times in robot seconds):

``baseline``
    Rest, indicator 0, the pedal held at 0 deg: the pressure baseline at rest.
``push_toes``, ``rest_toes``, ``push_heel``, ``rest_heel``
    Calibration: the HMI prompts the maximal toe push, then the maximal heel push (each
    :attr:`PreExperimentPlan.prompt_s`), with the indicator at +2 / -2 while prompting; the
    largest 1 s mean of ``|dp - dp_rest|`` is ``dp_max`` (the larger of toes and heel), and
    the rise of the toe push after the prompt gives the person's reaction time (10 %) and
    rise time (10-90 %). On ``workbench robot-sim`` the prompt *is* the indicator level: the
    synthetic subject (:class:`workbench.robot.sim.RobotPhysics`) answers the displayed +-2
    with its biofeedback response, so there the calibrated ``dp_max`` is about twice the
    biofeedback gain (not the model file's ``max_pressure_difference_n``); a person answers
    the prompt with a maximal push.
``biofeedback``
    The pedal held at 0 deg by the **machine PID position hold** (the robot's selection mode
    with the hold gains :attr:`PreExperimentPlan.hold_gains` and the human PD at rest; a robot
    end without a mechanical lock holds the pedal this way), the indicator stepping through
    the seeded schedule of :func:`identification.synthetic.indicator_sequence` (the generator
    of the bundled recordings), each level held at least ``max(0.8 s, reaction + rise)``.
``gap``
    Rest, the pedal still held; the subject relaxes.
``probe``
    The first quick estimate of the pedal: position-mode ramps to +-``probe_angle_deg`` and
    back; a least-squares fit of ``tau_motor + r dp = k theta + b omega`` over them gives the
    stiffness and damping that size the excitation.
``plant`` and ``tail``
    Indicator 0, the subject relaxed, the pedal released: an open-loop multilevel random
    torque (:func:`identification.synthetic.torque_sequence`) in the robot's **torque mode**
    (WELCOME ``modes``), of amplitude ``min(k theta_a, margin b omega_max / 2, torque caps / 2)``
    (``theta_a``: 0.2 rad or 40 % of the patient's range, ``omega_max`` the patient's velocity
    limit) so that the angle stays inside the range and the speed under the limit. A robot end
    without a torque mode gets a **position-mode excitation** instead: the same levels as
    static angles (``tau / k``, within ``theta_a``), slew-limited to half that margin of the
    velocity limit, through the hold PID (the fit uses the measured motor torque either way).

The recording is written in the recording format (``time_s, ref_angle_deg, pedal_angle_deg,
motor_torque_nm, front_pressure_n, back_pressure_n, vr_indicator`` plus ``sample_seq,
robot_status, drive_enabled, lsl_time_s``): row ``k`` has the sample ``k`` readings, and the
motor torque and indicator of the interval ``[t_k, t_k+1)`` as the robot reports them in
sample ``k + 1`` (the mean torque applied over it, the indicator in force at its end), so the
row is complete when the next sample arrives. The sidecar ``NAME.json`` holds the calibration,
the segments (biofeedback and plant, as :func:`identification.recording.load_recording` reads
them), ``start_time_utc`` and the session facts (``session.start_lsl_time_s`` with the
``lsl_time_s`` clock: LSL's with ``--lsl``); the events go to ``NAME.events.jsonl``.

Every way out is the deployment runtime's protective-stop path (a trip of the safety layer, the
link lost, SIGINT/SIGTERM, a failed disk, an exception of its own: disable, STOP, the trip
event); an interrupted pre-experiment keeps the rows recorded and its sidecar names the complete
segments only (``extra.pre_experiment.complete``).
"""

from __future__ import annotations

import math
import time
import traceback
from collections import deque
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from identification.synthetic import Protocol, indicator_sequence, torque_sequence
from rl.simulator import EnvConfig
from submodels.controllers import PIDGains
from submodels.io import write_json_atomic
from submodels.recording_file import RECORDING_COLUMNS
from submodels.subject import SubjectModel
from workbench import __version__
from workbench.hmi import HmiServer
from workbench.robot import protocol as proto
from workbench.robot.preexperiment_plan import (
    PROMPTS,
    PreExperimentPlan,
    PreExperimentResult,
    _Phase,
    _ramp_profile,
    _rest,
    analyse_calibration,
    quick_plant_estimate,
)
from workbench.robot.runtime import DeployConfig, DeployRuntime, _iso_utc, _StopSignals
from workbench.robot.safety import CommandProposal, SafeCommandChannel, SafetyLayer, Trip
from workbench.robot.session_log import EventLog, SessionLogWriter, sidecar_paths

#: Columns of a pre-experiment recording: the recording format, then the robot's bookkeeping.
PRE_EXPERIMENT_COLUMNS = RECORDING_COLUMNS + ("sample_seq", "robot_status", "drive_enabled", "lsl_time_s")
class PreExperiment:
    """Runs the pre-experiment on a robot and writes the recording (see the module docstring).

    Parameters
    ----------
    config : DeployConfig
        Robot address, the recording's path (``log_path``), the patient's limits, HMI port,
        session key, LSL; ``duration_s`` is ignored (the plan sets the length).
    plan : PreExperimentPlan
    subject : str
        The subject's id (the sidecar's ``subject``).
    prior : SubjectModel, optional
        A model of the subject or pedal, if one exists: its lever arm goes to the calibration
        (default 0.1 m), its ``dp_max`` to the robot's configuration.
    clock : callable, default :func:`workbench.robot.protocol.now_s`
    """

    # the handshake, configuration and stop confirmation of the deployment runtime, shared
    _connect = DeployRuntime._connect
    _await = DeployRuntime._await
    _handshake = DeployRuntime._handshake
    _configure = DeployRuntime._configure
    configure_message = DeployRuntime.configure_message
    _confirm_disabled = DeployRuntime._confirm_disabled
    _check_outputs_free = DeployRuntime._check_outputs_free
    _drain_until_bye = DeployRuntime._drain_until_bye

    def __init__(self, config: DeployConfig, plan: PreExperimentPlan, *, subject: str,
                 prior: SubjectModel | None = None, clock: Callable[[], float] = proto.now_s):
        self.config = config
        self.plan = plan
        self.clock = clock
        self.subject = prior or SubjectModel(subject=subject)
        self.subject_id = subject
        self.env = EnvConfig()
        self.dt_s = self.env.dt_sensor_s
        config.limits.check_against(self.subject.plant)
        self.setting = SimpleNamespace(machine_pid=(plan.hold_gains,), human_pd=(PIDGains(0.0, 0.0, 0.0),))
        self.safety = SafetyLayer(config.limits, sensor_period_s=self.dt_s, machine_gains=self.setting.machine_pid,
                                  human_gains=self.setting.human_pd, clock=clock)
        self.events_path, self.summary_path, self.metadata_path = sidecar_paths(config.log_path)
        self.notes: list[str] = []
        self._leftover: list = []
        self._signals = _StopSignals()
        self.rng = np.random.default_rng([plan.seed, 20240228])
        self.phases: list[_Phase] = []
        self.complete: list[str] = []
        self.results: dict[str, Any] = {}
        self.torque_mode = True
        self.lsl_clock: Callable[[], float] = time.monotonic
        self._raw: dict[str, list[float]] = {n: [] for n in ("time_s", "angle_rad", "front_n", "back_n", "torque_nm")}
        self._prev: tuple | None = None          # the previous sample's row, completed by this one
        self._k = -1
        self._phase_index = 0
        self.start_time_utc: str | None = None
        self.start_utc: str | None = None
        self.start_lsl_time_s: float | None = None
        self.welcome: proto.Welcome | None = None
        #: Called with what the operator needs to know at the start (the command prints it).
        self.announce: Callable[[str], None] = lambda message: None

    # -- the plan ---------------------------------------------------------------------------
    def _n(self, seconds: float) -> int:
        return int(round(seconds / self.dt_s))

    def _calibration_phases(self) -> list[_Phase]:
        p = self.plan
        return [_rest("baseline", self._n(p.baseline_s)), _rest("push_toes", self._n(p.prompt_s), 2),
                _rest("rest_toes", self._n(p.recover_s)), _rest("push_heel", self._n(p.prompt_s), -2),
                _rest("rest_heel", self._n(p.recover_s))]

    def _biofeedback_phases(self) -> list[_Phase]:
        """The schedule, each level held at least the person's reaction plus rise time (from the calibration)."""
        proto_ = self.plan.protocol
        cal = self.results["calibration"]
        response_s = cal["reaction_time_s"] + cal["rise_time_s"]
        lo, hi = proto_.hold_range_s
        if math.isfinite(response_s) and response_s > lo:
            lo, hi = response_s, max(hi, response_s + (hi - lo))
        timing = Protocol(hold_range_s=(lo, hi), log_dt_s=self.dt_s)
        levels = indicator_sequence(self._n(proto_.biofeedback_s), self.rng, timing)
        changes = np.nonzero(np.diff(levels))[0]
        if changes.size >= 2 and changes[-1] - changes[-2] < self._n(lo):
            levels[changes[-2] + 1:] = 0           # the level the closing rest cut short becomes rest too
        schedule = np.concatenate([np.zeros(self._n(proto_.rest_s)), levels])
        self.results["schedule"] = {"seed": self.plan.seed, "hold_range_s": [lo, hi],
                                    "levels": int(np.count_nonzero(np.diff(schedule)))}
        bio = _Phase("biofeedback", schedule.astype(int), np.zeros(schedule.size), np.zeros(schedule.size))
        angle, vel = _ramp_profile(math.radians(self.plan.probe_angle_deg), math.radians(self.plan.probe_rate_deg_s),
                                   self.plan.probe_hold_s, self.dt_s)
        probe = _Phase("probe", np.zeros(angle.size, dtype=int), angle, vel)
        return [bio, _rest("gap", self._n(proto_.gap_s)), probe]

    def _plant_phases(self, estimate: dict[str, float]) -> list[_Phase]:
        """The excitation, sized from the quick estimate so that angle and speed stay inside the limits."""
        p, lim = self.plan.protocol, self.config.limits
        k = max(estimate["stiffness_nm_per_rad"], 0.5)
        b = max(estimate["damping_nm_s_per_rad"], 0.1)
        theta_a = min(p.angle_amplitude_rad, 0.4 * min(-lim.angle_min_rad, lim.angle_max_rad))
        cap = 0.5 * min(-lim.torque_min_nm, lim.torque_max_nm)
        amp = min(k * theta_a, self.plan.velocity_margin * b * lim.velocity_limit_rad_s / 2.0, cap)
        n = self._n(p.plant_s)
        seq = torque_sequence(n, amp, self.rng, Protocol(torque_hold_range_s=p.torque_hold_range_s,
                                                         log_dt_s=self.dt_s))
        tail = self._n(p.tail_s)
        if self.torque_mode:
            self.results["plant_excitation"] = {"mode": "torque", "amplitude_nm": amp, "quick_estimate": estimate}
            return [_Phase("plant", np.zeros(n, dtype=int), np.zeros(n), np.zeros(n), seq),
                    _Phase("tail", np.zeros(tail, dtype=int), np.zeros(tail), np.zeros(tail), np.zeros(tail))]
        # the same levels as static angles, slew-limited, through the hold PID
        # (the tail returns to 0 deg at the same rate)
        levels = np.concatenate([np.clip(seq / k, -theta_a, theta_a), np.zeros(tail)])
        # half the margin: the hold PID overshoots a ramp's start in speed (about 1.6 times on the default pedal)
        step = 0.5 * self.plan.velocity_margin * lim.velocity_limit_rad_s * self.dt_s
        ref = np.empty(levels.size)
        x = 0.0
        for i, target in enumerate(levels):
            x += min(max(target - x, -step), step)
            ref[i] = x
        vel = np.diff(ref, append=ref[-1]) / self.dt_s
        self.results["plant_excitation"] = {"mode": "position", "amplitude_rad": float(np.max(np.abs(ref))),
                                            "quick_estimate": estimate}
        return [_Phase("plant", np.zeros(n, dtype=int), ref[:n], vel[:n]),
                _Phase("tail", np.zeros(tail, dtype=int), ref[n:], vel[n:])]

    def _span(self, name: str) -> tuple[int, int]:
        ph = next(ph for ph in self.phases if ph.name == name)
        return ph.start_k, ph.start_k + ph.n

    def _phase_done(self, ph: _Phase) -> None:
        """Analyse a finished phase; append the phases that depend on it."""
        self.complete.append(ph.name)
        raw = {n: np.asarray(v) for n, v in self._raw.items()}
        dp = raw["front_n"] - raw["back_n"]
        if ph.name == "rest_heel":
            # at rest: the baseline after its first quarter and the second half of each rest after a push
            rest = np.concatenate([np.arange(a + (b - a) * q // 4, b) for (a, b), q in
                                   ((self._span("baseline"), 1), (self._span("rest_toes"), 2),
                                    (self._span("rest_heel"), 2))])
            t0, t1 = self._span("push_toes")
            h0, h1 = self._span("push_heel")
            self.results["calibration"] = cal = analyse_calibration(dp[rest], dp[t0:t1], dp[h0:h1], raw["front_n"][rest],
                                                                    raw["back_n"][rest], self.dt_s)
            if not cal["max_pressure_difference_n"] > 1.0:
                raise _Abort("calibration", f"no push measured (largest |dp - dp_rest| "
                                            f"{cal['max_pressure_difference_n']:.2f} N): check the pressure sensors")
            self._add(self._biofeedback_phases())
        elif ph.name == "probe":
            s0, s1 = self._span("probe")
            # row j's torque (the interval after sample j) is reported in sample j + 1
            torque = raw["torque_nm"][s0 + 1:s1 + 1] + self.subject.lever_arm_m * dp[s0:s1]
            estimate = quick_plant_estimate(raw["angle_rad"][s0:s1], torque, self.dt_s)
            self._add(self._plant_phases(estimate))

    def _add(self, phases: list[_Phase]) -> None:
        start = self.phases[-1].start_k + self.phases[-1].n if self.phases else 0
        for ph in phases:
            ph.start_k = start
            start += ph.n
            self.phases.append(ph)

    # -- the session -------------------------------------------------------------------------
    def run(self) -> "PreExperimentResult":
        """Connect, run every phase, write the recording and its sidecar; the result (exit code 0 or 3)."""
        cfg = self.config
        with self._signals:
            self._check_outputs_free()
            if cfg.lsl:
                from workbench.robot.lsl import import_pylsl
                self.lsl_clock = import_pylsl().local_clock
            hmi = HmiServer(host="127.0.0.1", port=cfg.hmi_port).start() if cfg.hmi_port is not None else None
            if hmi is not None:
                self.announce(f"the patient's page: {hmi.url}")
            try:
                link = self._connect()
                try:
                    self.welcome = self._handshake(link)
                    self.torque_mode = "torque" in (self.welcome.modes or ())
                    log = SessionLogWriter(cfg.log_path, PRE_EXPERIMENT_COLUMNS, block_rows=cfg.block_rows,
                                           fsync_every_blocks=cfg.fsync_every_blocks, overwrite=cfg.overwrite)
                    events = EventLog(self.events_path, overwrite=cfg.overwrite, clock=self.clock)
                    try:
                        self.start_utc = _iso_utc(datetime.now(timezone.utc))
                        self.start_lsl_time_s = round(self.lsl_clock(), 6)
                        events.write("session_start", sync=True, robot=cfg.robot_url, welcome=self.welcome.to_dict(),
                                     limits=cfg.limits.to_dict(), subject=self.subject_id, plan=repr(self.plan),
                                     torque_mode=self.torque_mode)
                        self._configure(link, self.welcome)
                    except BaseException:
                        # nothing was recorded: no empty files are left behind
                        log.close()
                        events.close()
                        for p in (cfg.log_path, self.events_path):
                            p.unlink(missing_ok=True)
                        raise
                    return self._session(link, log, events, hmi)
                finally:
                    link.close()
            finally:
                if hmi is not None:
                    hmi.stop()

    def _session(self, link: proto.Link, log: SessionLogWriter, events: EventLog, hmi) -> "PreExperimentResult":
        self._add(self._calibration_phases())
        channel = SafeCommandChannel(link, self.safety)
        queue = deque(self._leftover)
        self._signals.mode = "flag"
        trip, fault = None, None
        wall0 = self.clock()
        try:
            trip = self._stream(link, channel, queue, log, events, hmi)
        except _Abort as exc:
            trip = self.safety.trip(exc.check, exc.cause)
        except proto.LinkClosed as exc:
            trip = self.safety.trip("link_lost", f"link to the robot lost while sending: {exc}")
        except KeyboardInterrupt as exc:
            trip = self.safety.trip("operator", f"interrupted by {getattr(exc, 'signame', 'SIGINT')}")
        except OSError as exc:
            trip = self.safety.trip("log", f"recording failed: {exc}")
        except Exception as exc:                 # a bug of its own: the same protective stop
            trip = self.safety.trip("controller_fault", f"controller fault: {type(exc).__name__}: {exc}")
            fault = traceback.format_exc(limit=8)[-4000:]
        self._signals.mode = "ignore"
        try:
            log.close()
        except OSError as exc:
            trip = trip or self.safety.trip("log", f"recording failed while closing: {exc}")
        confirmed = self._end(link, channel, events, trip)
        if fault:
            events.write("controller_fault", sync=True, traceback=fault)
        self._write_sidecar(trip)
        self._publish(hmi, "finished" if trip is None else "protective_stop", None if trip is None else trip.cause)
        result = PreExperimentResult(trip=trip, rows=log.rows_written, complete=list(self.complete),
                                     path=Path(self.config.log_path), results=self.results,
                                     drive_disabled_confirmed=confirmed, wall_duration_s=self.clock() - wall0,
                                     notes=self.notes)
        events.write("session_end", sync=True, outcome=result.outcome, rows=result.rows, complete=result.complete)
        events.close()
        return result

    def _end(self, link: proto.Link, channel: SafeCommandChannel, events: EventLog, trip: Trip | None) -> bool | None:
        """The orderly end (disable, BYE) or the protective-stop path (disable, STOP, the trip event)."""
        last_seq, last_t = self.safety.last_seq or 0, self.safety.last_time_s or 0.0
        if trip is None:
            try:
                link.send(self.safety.disabled_command(last_seq, last_t))
                link.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": self._k + 1}))
                self._drain_until_bye(link)
            except proto.LinkClosed as exc:
                self.notes.append(f"link closed during the orderly end: {exc}")
            return None
        sent = channel.stop(trip.cause, last_seq, last_t)
        confirmed = self._confirm_disabled(link) if sent else False
        events.write("trip", sync=True, check=trip.check, cause=trip.cause, robot_time_s=trip.robot_time_s,
                     sample_seq=trip.sample_seq, drive_disabled_confirmed=confirmed)
        return confirmed

    def _stream(self, link, channel, queue: deque, log: SessionLogWriter, events: EventLog, hmi) -> Trip | None:
        """Take the robot's samples until the last phase ends or a trip."""
        hb_next = self.clock() + self.config.heartbeat_period_s
        first_deadline = self.clock() + self.config.limits.link_timeout_s + self.config.handshake_timeout_s
        hmi_next = 0.0
        while self._phase_index < len(self.phases):
            if self._signals.pending is not None:
                name = self._signals.pending
                return self.safety.trip("operator", "interrupted by the operator (Ctrl-C)" if name == "SIGINT"
                                        else f"terminated by {name}")
            if not queue:
                now = self.clock()
                deadline = self.safety.deadline_s() or first_deadline
                if now >= deadline:
                    return self.safety.check_link(now) or self.safety.trip("link_watchdog", "no first sensor sample")
                if now >= hb_next:
                    link.send(proto.Heartbeat(now))
                    hb_next = now + self.config.heartbeat_period_s
                try:
                    items = link.receive(min(deadline, hb_next) - now)
                except proto.LinkClosed as exc:
                    return self.safety.trip("link_lost", f"link to the robot lost: {exc}")
                if not items:
                    trip = self.safety.check_link()
                    if trip:
                        return trip
                queue.extend(items)
                continue
            item = queue.popleft()
            trip = self._item(item, link, channel, log, events, queue)
            if trip is not None:
                return trip
            if isinstance(item, proto.SensorFrame) and hmi is not None and self.clock() >= hmi_next:
                hmi_next = self.clock() + 0.05
                self._publish(hmi, "running", None, item)
        return None

    def _item(self, item, link, channel, log, events, queue: deque) -> Trip | None:
        if isinstance(item, proto.SensorFrame):
            return self._on_sample(item, channel, log, queue)
        if isinstance(item, proto.Rejected):
            events.write("rejected", kind=item.kind, reason=item.reason, seq=item.seq, fatal=item.fatal)
            return self.safety.note_rejected(item)
        if isinstance(item, proto.Heartbeat):
            if not item.reply:
                link.send(proto.Heartbeat(item.time_s, True))
            return None
        if isinstance(item, proto.SequenceGap):
            events.write("sequence_gap", expected=item.expected, received=item.received)
            return None
        if isinstance(item, proto.JsonMessage) and item.type == proto.FrameType.STOP:
            return self.safety.trip("robot_stop", f"the robot stopped: {item.body.get('cause', '?')}")
        if isinstance(item, proto.JsonMessage) and item.type == proto.FrameType.BYE:
            return self.safety.trip("link_lost", "the robot ended the session early (BYE)")
        events.write("rejected", kind="unexpected", reason=f"unexpected {type(item).__name__} during the session")
        return None

    def _on_sample(self, frame: proto.SensorFrame, channel: SafeCommandChannel, log: SessionLogWriter,
                   queue: deque) -> Trip | None:
        lsl_time_s = round(self.lsl_clock(), 6)
        if self._k < 0 and frame.time_s == 0.0:
            self.start_time_utc = _iso_utc(datetime.now(timezone.utc))
        velocity = 0.0 if self._prev is None else (frame.angle_rad - self._prev[2]) / self.dt_s
        trip = self.safety.check_sample(frame, velocity) or self.safety.check_echo(frame, channel.sent)
        if trip is not None:
            return trip
        if self._prev is not None:
            t, ref, angle, front, back, seq, status, drive, lsl = self._prev
            log.append((t, math.degrees(ref), math.degrees(angle), frame.motor_torque_nm, front, back,
                        frame.indicator, seq, status, drive, lsl))
        self._k += 1
        for name, value in (("time_s", frame.time_s), ("angle_rad", frame.angle_rad), ("front_n", frame.front_pressure_n),
                            ("back_n", frame.back_pressure_n), ("torque_nm", frame.motor_torque_nm)):
            self._raw[name].append(value)
        ph = self.phases[self._phase_index]
        if self._k >= ph.start_k + ph.n:
            self._phase_done(ph)
            self._phase_index += 1
            if self._phase_index >= len(self.phases):
                return None
            ph = self.phases[self._phase_index]
        i = self._k - ph.start_k
        torque = None if ph.torque_nm is None else float(ph.torque_nm[i])
        sent = channel.send(CommandProposal(sensor_seq_ack=frame.seq, indicator=int(ph.indicator[i]),
                                            ref_time_s=frame.time_s, ref_angle_rad=float(ph.ref_rad[i]),
                                            ref_velocity_rad_s=float(ph.ref_vel[i]), torque_nm=torque))
        self._prev = (frame.time_s, float(ph.ref_rad[i]), frame.angle_rad, frame.front_pressure_n,
                      frame.back_pressure_n, frame.seq, frame.status, int(sent.enable), lsl_time_s)
        unread = sum(1 for it in queue if isinstance(it, proto.SensorFrame))
        return self.safety.check_backlog(unread)

    def _publish(self, hmi, status: str, cause: str | None, frame: proto.SensorFrame | None = None) -> None:
        if hmi is None:
            return
        ph = self.phases[min(self._phase_index, len(self.phases) - 1)] if self.phases else None
        i = 0 if ph is None else min(max(self._k - ph.start_k, 0), ph.n - 1)
        angle = math.degrees(frame.angle_rad) if frame is not None else 0.0
        prompt = PROMPTS.get(ph.name) if ph is not None and status == "running" else None
        hmi.publish({"time_s": frame.time_s if frame is not None else 0.0,
                     "indicator": int(ph.indicator[i]) if ph is not None and status == "running" else 0,
                     "target_angle_deg": math.degrees(ph.ref_rad[i]) if ph is not None else 0.0,
                     "actual_angle_deg": angle, "status": status, "cause": cause, "prompt": prompt})

    # -- the sidecar -------------------------------------------------------------------------
    def _segments(self) -> dict[str, list[list[float]]]:
        dt = self.dt_s
        segs: dict[str, list[list[float]]] = {}
        if "biofeedback" in self.complete:
            b0, b1 = self._span("biofeedback")
            segs["biofeedback"] = [[b0 * dt, (b1 - 1) * dt]]
        if "plant" in self.complete:
            p0, p1 = self._span("plant")
            segs["plant"] = [[p0 * dt, (p1 - 1) * dt]]
        return segs

    def _write_sidecar(self, trip: Trip | None) -> None:
        """``NAME.json``: calibration, the complete segments, start times, the session facts."""
        cal = self.results.get("calibration")
        side: dict[str, Any] = {
            "subject": self.subject_id, "generator": f"workbench pre-experiment {__version__}",
            "calibration": {"lever_arm_m": self.subject.lever_arm_m},
            "notes": "Procedure Step 0 recorded on the robot (workbench pre-experiment)"
                     + ("" if trip is None else f"; interrupted: {trip.cause}"),
            "session": {"robot": self.config.robot_url, "robot_name": None if self.welcome is None else self.welcome.robot,
                        "start_utc": self.start_utc, "start_lsl_time_s": self.start_lsl_time_s,
                        "lsl": self.config.lsl, "events": self.events_path.name},
            "extra": {"pre_experiment": {
                "complete": list(self.complete), "interrupted": None if trip is None else trip.cause,
                "phases": {ph.name: [ph.start_k * self.dt_s, (ph.start_k + ph.n) * self.dt_s] for ph in self.phases},
                "pedal_hold": "machine PID position hold (selection mode, human PD at rest)",
                **{k: v for k, v in self.results.items() if k != "calibration"},
                "calibration": cal}},
        }
        if cal is not None:
            side["calibration"]["max_pressure_difference_n"] = cal["max_pressure_difference_n"]
        segs = self._segments()
        if segs:
            side["segments"] = segs
        if self.start_time_utc is not None:
            side["start_time_utc"] = self.start_time_utc
        try:
            write_json_atomic(self.metadata_path, side)
        except OSError as exc:
            self.notes.append(f"sidecar not written: {exc}")


class _Abort(Exception):
    """A phase cannot go on (e.g. no push measured in the calibration): a protective stop with this check."""

    def __init__(self, check: str, cause: str):
        super().__init__(cause)
        self.check, self.cause = check, cause


__all__ = ["PRE_EXPERIMENT_COLUMNS", "PreExperiment", "PreExperimentPlan", "PreExperimentResult"]
