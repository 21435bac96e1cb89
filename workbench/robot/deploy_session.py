"""The session loop of :class:`workbench.robot.runtime.DeployRuntime`: the stream, its one stop path and the result.

:class:`_SessionLoop` holds the methods that run a configured session (mixed into
``DeployRuntime``, whose attributes they use): take the robot's stream until the last sample or
a trip (:meth:`_SessionLoop._stream`), hand each item to its handler, and end every session the
same way (the stop or BYE, the trip event, the summary). SIGTERM and SIGINT reach it through
:class:`_StopSignals`.
"""

from __future__ import annotations

import math
import signal
import threading
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from submodels.errors import InputError
from submodels.io import jsonable, write_json_atomic
from workbench.robot import operator as op
from workbench.robot import protocol as proto
from workbench.robot.deploy_result import DeploymentResult, _SessionState, latency_stats
from workbench.robot.safety import SafeCommandChannel, Trip
from workbench.robot.session_log import EventLog, SessionLogWriter

EXIT_OK = 0
EXIT_PROTECTIVE_STOP = 3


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


class _SessionLoop:
    """The session loop and stop path of :class:`workbench.robot.runtime.DeployRuntime` (a mixin of its methods)."""

    def _session(self, link: proto.Link, welcome: proto.Welcome, hmi, wall_start: float,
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
                if op.take_requests(self, io, st):   # the operator's pause, resume or orderly end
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
                io.hmi.publish({"time_s": item.time_s, "indicator": 0 if self.pause.paused else st.indicator,
                                "target_angle_deg": st.ref_deg, "actual_angle_deg": math.degrees(item.angle_rad),
                                "status": "paused" if self.pause.paused else "running",
                                "cause": "paused by the operator" if self.pause.paused else None})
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
                return self.safety.trip("robot_stop", f"the robot stopped: {proto.stop_cause(item)}")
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
                io.link.send(proto.Bye(samples=io.log.rows_written).frame())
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
            outcome=("ended_by_operator" if self.ended_by else "finished") if trip is None else "protective_stop",
            exit_code=EXIT_OK if trip is None else EXIT_PROTECTIVE_STOP, rows=io.log.rows_written, trip=trip,
            latency={"step": latency_stats(st.step), "decision": latency_stats(st.decision_step),
                     "inter_arrival": latency_stats(np.diff(st.arrivals) if len(st.arrivals) > 1 else []),
                     "round_trip": latency_stats(st.rtt)},
            rejected_frames=st.rejected, sequence_gaps=st.gaps, log_path=Path(self.config.log_path),
            events_path=self.events_path, summary_path=self.summary_path, wall_duration_s=wall_duration_s,
            robot_time_s=st.last_time_s if st.last_k >= 0 else None, drive_disabled_confirmed=confirmed,
            notes=self.notes, operator=op.summary(self))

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


__all__ = ["EXIT_OK", "EXIT_PROTECTIVE_STOP"]
