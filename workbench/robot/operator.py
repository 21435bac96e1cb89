"""The operator's controls of a running session: pause, resume and an orderly early end.

Requests come from two places and are taken by the session loop at its next pass (never in
the middle of a frame):

* the HMI's **operator page** (``/operator`` of :class:`workbench.hmi.HmiServer`): every action
  is a ``POST /operator/<action>`` carrying the per-session token (:attr:`OperatorControls.token`,
  printed at the start in the page's address, ``.../operator#token=...``) in the
  ``X-Operator-Token`` header; without it, or with another, the answer is ``403`` and nothing
  happens, so a second screen on the lab network can watch the patient's page but not pause or
  end the session;
* the **terminal**: ``SIGUSR1`` toggles pause and resume, ``SIGUSR2`` ends the session in order
  (:class:`OperatorSignals`). Ctrl-C (SIGINT) and SIGTERM stay what they are: a protective stop.

A **pause** drives the pedal to a safe hold (the machine PID in force holding the reference
angle of the moment the pause began, velocity and acceleration zero, human PD at rest), shows
indicator 0, and stops the session clock and the policy: no decision is taken, the MMAE
posterior and the decision windows keep their values, the reference trajectory and the
session's length wait (:class:`PauseClock`). **Resume** continues the trajectory from where it
stopped (the reference is continuous: the hold is its value at the pause), with the policy's
state as it was, the drive enabled throughout, so nothing steps. An **orderly end** is the
session's normal end taken early: disable, BYE, the summary, exit 0; the robot latches nothing
and accepts the next session. Each action is an event in the session's event log (``pause``,
``resume``, ``operator_end``, with the source and the robot and session times) and in the
summary (``operator``).
"""

from __future__ import annotations

import hmac
import math
import secrets
import signal
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from workbench.robot.safety import CommandProposal

#: The operator's actions (``toggle`` = pause when running, resume when paused).
ACTIONS = ("pause", "resume", "toggle", "end")


class OperatorControls:
    """Thread-safe queue of the operator's requests, with the session's token.

    Parameters
    ----------
    token : str, optional
        The per-session token (default: 128 random bits, URL-safe).

    Notes
    -----
    :meth:`request` may be called from any thread and from a signal handler: it only appends
    to a :class:`collections.deque` (atomic), takes no lock.
    """

    def __init__(self, token: str | None = None):
        self.token = token or secrets.token_urlsafe(16)
        self._pending: deque[tuple[str, str]] = deque()

    def authorised(self, token: str | None) -> bool:
        """Whether ``token`` is this session's (compared in constant time)."""
        return isinstance(token, str) and hmac.compare_digest(token.encode(), self.token.encode())

    def request(self, action: str, source: str) -> dict[str, Any]:
        """Queue ``action`` (one of :data:`ACTIONS`) from ``source``; the session acts on it at its next pass.

        Raises
        ------
        ValueError
            For an unknown action.
        """
        if action not in ACTIONS:
            raise ValueError(f"unknown operator action {action!r} (expected one of {', '.join(ACTIONS)})")
        self._pending.append((action, source))
        return {"accepted": True, "action": action}

    def take(self) -> list[tuple[str, str]]:
        """The requests queued since the last call, oldest first."""
        out = []
        while self._pending:
            out.append(self._pending.popleft())
        return out


class OperatorSignals:
    """``SIGUSR1`` = pause/resume, ``SIGUSR2`` = orderly end, while the session runs (main thread only)."""

    def __init__(self, controls: OperatorControls):
        self.controls = controls
        self._old: dict = {}

    def __enter__(self) -> "OperatorSignals":
        if threading.current_thread() is threading.main_thread():
            for sig, action in ((signal.SIGUSR1, "toggle"), (signal.SIGUSR2, "end")):
                self._old[sig] = signal.signal(sig, lambda *_, a=action, s=sig.name: self.controls.request(a, s))
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


@dataclass
class PauseClock:
    """The session clock: robot time less the time spent paused.

    Attributes
    ----------
    paused : bool
    since_s : float or None
        Robot time at which the pause in progress began [s].
    paused_s : float
        Robot seconds spent in the pauses that ended [s].
    hold_angle_rad : float
        The angle held while paused [rad].
    log : list of dict
        Every pause: ``start_s``, ``end_s`` (robot time; None while it lasts), ``source``.
    """

    paused: bool = False
    since_s: float | None = None
    paused_s: float = 0.0
    hold_angle_rad: float = 0.0
    log: list[dict[str, Any]] = field(default_factory=list)

    def session_time_s(self, robot_time_s: float) -> float:
        """The session time of robot time ``robot_time_s`` (it stands still while paused) [s]."""
        now = self.since_s if self.paused and self.since_s is not None else robot_time_s
        return now - self.paused_s

    def pause(self, robot_time_s: float, hold_angle_rad: float, source: str) -> None:
        self.paused, self.since_s, self.hold_angle_rad = True, robot_time_s, hold_angle_rad
        self.log.append({"start_s": robot_time_s, "end_s": None, "source": source})

    def resume(self, robot_time_s: float, source: str) -> float:
        """End the pause; returns its length [s robot]."""
        length = robot_time_s - (self.since_s or robot_time_s)
        self.paused_s += length
        self.paused, self.since_s = False, None
        self.log[-1].update(end_s=robot_time_s, resumed_by=source)
        return length




def take_requests(runtime: Any, io: Any, st: Any) -> bool:
    """Act on the operator's queued requests in the deployment loop; True when one ended the session.

    ``runtime`` is the :class:`workbench.robot.runtime.DeployRuntime` (its ``operator``, ``pause``,
    ``ended_by`` and markers), ``io`` and ``st`` its session's files and state (the event log, the
    newest sample's robot time and reference).
    """
    pause: PauseClock = runtime.pause
    for action, source in runtime.operator.take():
        if action == "toggle":
            action = "resume" if pause.paused else "pause"
        times = {"robot_time_s": st.last_time_s, "session_time_s": pause.session_time_s(st.last_time_s)}
        if action == "end":
            runtime.ended_by = source
            io.events.write("operator_end", sync=True, source=source, paused=pause.paused, **times)
            runtime._marker("operator_end", source=source, **times)
            return True
        if action == "pause" and not pause.paused and st.last_k >= 0:
            pause.pause(st.last_time_s, math.radians(st.ref_deg), source)
            io.events.write("pause", sync=True, source=source, hold_angle_deg=st.ref_deg, **times)
            runtime._marker("pause", source=source, **times)
        elif action == "resume" and pause.paused:
            length = pause.resume(st.last_time_s, source)
            io.events.write("resume", sync=True, source=source, paused_s=length, **times)
            runtime._marker("resume", source=source, paused_s=length, **times)
        else:
            io.events.write("operator_ignored", action=action, source=source,
                            reason="paused already" if pause.paused else "not paused" if action == "resume"
                            else "no sample yet", **times)
    return False


def hold_proposal(pause: PauseClock, sensor_seq: int, robot_time_s: float, machine_index: int) -> CommandProposal:
    """The command while paused: the machine PID in force holds the pause's angle; indicator 0, human PD at rest."""
    return CommandProposal(sensor_seq_ack=sensor_seq, indicator=0, machine_index=machine_index, human_index=-1,
                           ref_time_s=robot_time_s, ref_angle_rad=pause.hold_angle_rad)


def summary(runtime: Any) -> dict[str, Any]:
    """The summary's ``operator`` entry: the pauses, who ended the session early (None: nobody)."""
    return {"pauses": list(runtime.pause.log), "paused_s": runtime.pause.paused_s, "ended_by": runtime.ended_by}


__all__ = ["ACTIONS", "OperatorControls", "OperatorSignals", "PauseClock", "take_requests", "hold_proposal",
           "summary"]
