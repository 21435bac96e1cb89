"""State sources for a standalone HMI: replay of a session log, and a demo cycle.

The live source is the deployment runtime (``workbench deploy --hmi-port P``), which calls
:meth:`workbench.hmi.HmiServer.publish` itself.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from submodels.errors import InputError
from submodels.recording_file import INDICATOR_VALUES, is_indicator, read_table

#: Session-log columns the replay needs (the recording has more; they are ignored).
REPLAY_COLUMNS = ("time_s", "vr_indicator", "ref_angle_deg", "pedal_angle_deg")

Publish = Callable[[dict], None]


@dataclass(frozen=True)
class SessionTrace:
    """The columns of a session log that the HMI shows.

    Attributes
    ----------
    time_s : ndarray, shape (n,)
        Sample times [s], non-decreasing.
    indicator : ndarray of int, shape (n,)
        Visual indicator ``v`` in ``{-2, -1, 0, 1, 2}``.
    ref_angle_deg, pedal_angle_deg : ndarray, shape (n,)
        Reference and measured pedal angle [deg].
    """

    time_s: np.ndarray
    indicator: np.ndarray
    ref_angle_deg: np.ndarray
    pedal_angle_deg: np.ndarray

    def state_at(self, i: int, status: str = "running") -> dict:
        """The HMI state of sample ``i``."""
        return {"time_s": float(self.time_s[i]), "indicator": int(self.indicator[i]),
                "target_angle_deg": float(self.ref_angle_deg[i]),
                "actual_angle_deg": float(self.pedal_angle_deg[i]),
                "status": status, "cause": None}


def read_session_trace(path: str | Path) -> SessionTrace:
    """Read ``time_s``, ``vr_indicator``, ``ref_angle_deg`` and ``pedal_angle_deg`` from a session CSV.

    Parameters
    ----------
    path : str or Path
        A session recording (header line, then one row per sample).

    Returns
    -------
    SessionTrace

    Raises
    ------
    InputError
        Naming the file, line and column of a missing column, a row too short to hold them, a
        non-numeric or non-finite value (:func:`submodels.recording_file.read_table`), an indicator outside
        ``{-2, ..., 2}``, decreasing time, or an empty file.
    """
    table = read_table(path, required=REPLAY_COLUMNS, numeric=REPLAY_COLUMNS, ragged=True)
    if table.n_rows == 0:
        raise InputError("no samples after the header", path=table.path, line=2)
    t, v = table.values["time_s"], table.values["vr_indicator"]
    bad = np.flatnonzero(~is_indicator(v))
    if bad.size:
        i = int(bad[0])
        raise table.error(i, f"indicator must be one of {', '.join(map(str, INDICATOR_VALUES))}, "
                             f"got {table.text('vr_indicator')[i]!r}", column="vr_indicator")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise table.error(i, f"time goes backwards ({float(t[i])} after {float(t[i - 1])})", column="time_s")
    return SessionTrace(t, v.astype(int), table.values["ref_angle_deg"], table.values["pedal_angle_deg"])


def replay(publish: Publish, trace: SessionTrace, *, speed: float = 1.0, tick_s: float = 0.02,
           stop: threading.Event | None = None, clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] | None = None) -> bool:
    """Publish a session trace in (scaled) real time, then its last sample as ``finished``.

    Every ``tick_s`` the sample current at session time ``t0 + speed * elapsed`` is published,
    so a 1 kHz log costs no more than a 50 Hz one.

    Parameters
    ----------
    publish : callable
        Receives each state dict, e.g. :meth:`workbench.hmi.HmiServer.publish`.
    trace : SessionTrace
        What to replay.
    speed : float, default 1.0
        Session seconds per wall-clock second.
    tick_s : float, default 0.02
        Wall-clock publishing period [s].
    stop : threading.Event, optional
        Set it to end the replay early.
    clock, sleep : callable, optional
        Time source and sleep (``stop.wait`` by default); injectable for tests.

    Returns
    -------
    bool
        ``True`` if the replay reached the end, ``False`` if ``stop`` ended it.
    """
    if not (speed > 0 and math.isfinite(speed)):
        raise InputError(f"speed must be a positive number, got {speed!r}", column="speed")
    stop = stop or threading.Event()
    sleep = sleep or stop.wait
    t0, t_end = float(trace.time_s[0]), float(trace.time_s[-1])
    start = clock()
    n = len(trace.time_s)
    while not stop.is_set():
        t_session = t0 + speed * (clock() - start)
        i = int(np.searchsorted(trace.time_s, t_session, side="right")) - 1
        i = min(max(i, 0), n - 1)
        if t_session >= t_end:
            publish(trace.state_at(n - 1, status="finished"))
            return True
        publish(trace.state_at(i))
        sleep(tick_s)
    return False


#: The demo's indicator cycle: rest, toes, toes hard, toes, rest, heel, heel hard, heel.
DEMO_CYCLE = (0, 1, 2, 1, 0, -1, -2, -1)


def demo_state(t_s: float, *, step_s: float = 1.5) -> dict:
    """The demo's state at time ``t_s``: the indicator cycle, then a pause, then a protective stop.

    One period is ``len(DEMO_CYCLE) * step_s`` running (12 s by default), 3 s paused and 3 s in a
    protective stop; the target angle is a slow sine and the actual angle lags it.
    """
    run_s = len(DEMO_CYCLE) * step_s
    period_s = run_s + 6.0
    phase = t_s % period_s
    target = 5.0 + 25.0 * math.sin(2 * math.pi * t_s / 8.0)
    actual = 5.0 + 22.0 * math.sin(2 * math.pi * (t_s - 0.4) / 8.0)
    if phase < run_s:
        status, cause, v = "running", None, DEMO_CYCLE[int(phase // step_s)]
    elif phase < run_s + 3.0:
        status, cause, v = "paused", "demo: paused by the therapist", 0
    else:
        status, cause, v = "protective_stop", "demo: pedal torque above limit", 0
    return {"time_s": t_s, "indicator": v, "target_angle_deg": target, "actual_angle_deg": actual,
            "status": status, "cause": cause}


def run_demo(publish: Publish, *, tick_s: float = 0.02, stop: threading.Event | None = None,
             duration_s: float | None = None, clock: Callable[[], float] = time.monotonic) -> None:
    """Publish :func:`demo_state` every ``tick_s`` until ``stop`` is set or ``duration_s`` passed."""
    stop = stop or threading.Event()
    start = clock()
    while not stop.is_set():
        t = clock() - start
        if duration_s is not None and t >= duration_s:
            return
        publish(demo_state(t))
        stop.wait(tick_s)
