"""Lab Streaming Layer (LSL) outlets: a deployment session and the simulated robot, published by stream name.

``workbench deploy --lsl`` publishes, from the moment the session starts until it ends:

``dammrl-pedal`` (type ``MoCap``, ``double64``, at the sensor rate)
    one sample per logged row of the session CSV: :data:`PEDAL_CHANNELS`;
``dammrl-decisions`` (type ``Control``, ``double64``, at the decision rate)
    one sample per decision of the agents: :data:`DECISION_CHANNELS`;
``dammrl-markers`` (type ``Markers``, ``string``, irregular)
    one JSON object per marker (:func:`marker_text`): ``session_start``, ``indicator`` (every
    change of the indicator shown), ``trip`` (every protective stop, with its check and cause),
    ``later_trip``, ``session_end``; ``workbench redesign --lsl`` publishes ``spec_verdict``.

``workbench robot-sim --lsl`` publishes ``dammrl-sim-truth`` (:data:`SIM_TRUTH_CHANNELS`), the
simulated robot's true state, one sample per sensor frame it sends.

Every sample's timestamp is :func:`pylsl.local_clock` at the moment the sample was received (the
controller taking it up) or sent (the simulated robot), and the session CSV holds the same time
in its ``lsl_time_s`` column, so log and streams align to the sample. Timestamps are rounded to
the microsecond, the precision the CSV prints, so the two are equal, not merely close.

Channel labels, units and types are in each stream's ``desc/channels`` as the XDF meta-data
conventions lay out; ``desc/acquisition`` names the program, ``desc/session`` the subject,
setting, run and session file.

A push never waits in the caller: it puts the sample into a bounded queue (:class:`OutletPublisher`,
:data:`QUEUE_SAMPLES` samples, about half a minute of a session's streams) and returns; one thread per
set of outlets takes the samples out and pushes them to liblsl, whose asynchronous transport copies
each into every consumer's queue (6 minutes of data, the oldest dropped first). Should liblsl stall
(a stalled consumer, a lost CPU), the queue fills and later samples are dropped, counted per stream
(``dropped``, with the runs of consecutive drops in ``drop_runs``) and never waited for: the
deployment writes them to its event log (``lsl_dropped``) and its notes. ``benchmarks/bench_deploy.py``
measures the step with no consumer, a reading one and a stopped one, ``benchmarks/bench_soak.py`` a
consumer that stalls for 10 s in a 30-minute session.

pylsl is the optional extra ``[lsl]`` and is imported on first use (:func:`import_pylsl`); the
network configuration is liblsl's own (``LSLAPICFG``, ``lsl_api.cfg``; see ``docs/lab.md``).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from submodels.errors import InputError
from submodels.io import jsonable
from workbench import __version__

PEDAL_STREAM = "dammrl-pedal"
DECISIONS_STREAM = "dammrl-decisions"
MARKERS_STREAM = "dammrl-markers"
SIM_TRUTH_STREAM = "dammrl-sim-truth"


@dataclass(frozen=True)
class Channel:
    """One channel of a stream as its ``desc/channels/channel`` entry describes it.

    Attributes
    ----------
    label : str
        The channel's label (for the pedal stream: the session CSV column it equals, where there is one).
    unit : str
    type : str
        The XDF channel type.
    """

    label: str
    unit: str
    type: str


#: ``dammrl-pedal``: the sensor sample as the controller logged it (CSV columns of the same name).
PEDAL_CHANNELS = (
    Channel("time_s", "seconds", "Time"),                           # time on the robot
    Channel("ref_angle_deg", "degrees", "AngleReference"),
    Channel("pedal_angle_deg", "degrees", "Angle"),
    Channel("est_velocity_deg_s", "degrees/second", "AngularVelocity"),
    Channel("motor_torque_nm", "newton meters", "Torque"),
    Channel("front_pressure_n", "newtons", "Force"),
    Channel("back_pressure_n", "newtons", "Force"),
    Channel("pressure_difference_n", "newtons", "Force"),           # front - back (no CSV column)
    Channel("est_human_torque_nm", "newton meters", "Torque"),
)
#: ``dammrl-decisions``: the decision taken at the sample (indicator shown, machine PID) and the
#: reward of the decision period that ended there (eqs. 2-5, the simulator's step reward). The
#: units are for positions in degrees (the default; :func:`decision_channels` for another unit).
DECISION_CHANNELS = (
    Channel("indicator", "indicator units", "Indicator"),
    Channel("machine_pid_index", "index", "ControllerIndex"),
    Channel("reward_tracking", "degrees^2", "Reward"),               # r_m, eq. (2), a penalty
    Channel("reward_comfort", "degrees", "Reward"),                  # r_c, eq. (3), a penalty
    Channel("reward_effort", "indicator units^2", "Reward"),         # r_e, eq. (4)
    Channel("reward", "arbitrary", "Reward"),                        # eq. (5) with the SPEC's signs
)
#: ``dammrl-sim-truth``: the simulated robot's true state at each sensor frame it sends.
SIM_TRUTH_CHANNELS = (
    Channel("time_s", "seconds", "Time"),
    Channel("true_angle_deg", "degrees", "Angle"),
    Channel("true_velocity_deg_s", "degrees/second", "AngularVelocity"),
    Channel("motor_torque_nm", "newton meters", "Torque"),           # applied, mean over the sensor period
    Channel("true_pressure_difference_n", "newtons", "Force"),       # the subject's, before the load cells
    Channel("true_human_torque_nm", "newton meters", "Torque"),      # lever arm x true pressure difference
    Channel("indicator", "indicator units", "Indicator"),            # displayed to the subject
    Channel("drive_enabled", "boolean", "Status"),
)
MARKER_CHANNELS = (Channel("marker", "JSON object", "Marker"),)
_POSITION_UNITS = {"deg": "degrees", "rad": "radians", "amplitude": "reference amplitudes"}


def decision_channels(position_unit: str = "deg") -> tuple[Channel, ...]:
    """:data:`DECISION_CHANNELS` with the reward units of ``EnvConfig.reward_position_unit`` (``deg``, ``rad``, ...)."""
    name = _POSITION_UNITS.get(position_unit, position_unit)
    units = {"reward_tracking": f"{name}^2", "reward_comfort": name}
    return tuple(Channel(c.label, units.get(c.label, c.unit), c.type) for c in DECISION_CHANNELS)


def import_pylsl() -> Any:
    """``pylsl``, imported on first use.

    Raises
    ------
    ModuleNotFoundError
        pylsl is not installed (the command line names the extra ``[lsl]``,
        :data:`workbench.extras.EXTRA_OF_MODULE`).
    InputError
        pylsl is installed but its liblsl cannot be loaded.
    """
    try:
        import pylsl
    except (OSError, RuntimeError) as exc:       # the wheel is there, its bundled liblsl is not usable
        raise InputError(f"pylsl is installed but cannot load liblsl: {exc}", column="lsl") from None
    return pylsl


def marker_text(event: str, **fields: Any) -> str:
    """One marker: the JSON object ``{"event": event, **fields}`` (non-finite numbers as names)."""
    record = {"event": event, **{k: jsonable(v, non_finite="name") for k, v in fields.items()}}
    return json.dumps(record, allow_nan=False, separators=(",", ":"))


def stream_info(pylsl: Any, name: str, content_type: str, channels: Sequence[Channel], rate_hz: float,
                channel_format: str, source_id: str, *, program: str, session: Mapping[str, Any]) -> Any:
    """A :class:`pylsl.StreamInfo` with the channels, acquisition and session in its ``desc``."""
    info = pylsl.StreamInfo(name, content_type, len(channels), rate_hz, channel_format, source_id)
    desc = info.desc()
    chans = desc.append_child("channels")
    for c in channels:
        ch = chans.append_child("channel")
        ch.append_child_value("label", c.label)
        ch.append_child_value("unit", c.unit)
        ch.append_child_value("type", c.type)
    acq = desc.append_child("acquisition")
    acq.append_child_value("manufacturer", "DAMMRL workbench")
    acq.append_child_value("model", program)
    acq.append_child_value("version", __version__)
    sess = desc.append_child("session")
    for key, value in session.items():
        sess.append_child_value(key, str(value))
    return info


#: Capacity of an :class:`OutletPublisher`'s queue [samples]: 30 s of a session's streams (110 samples/s).
QUEUE_SAMPLES = 3300


class OutletPublisher:
    """Pushes samples to their outlets from its own thread; :meth:`put` never waits.

    Parameters
    ----------
    capacity : int, default :data:`QUEUE_SAMPLES`
        Samples the queue holds; a sample put while it is full is dropped and counted.

    Attributes
    ----------
    pushed : dict of str to int
        Samples handed to each outlet (by name), counted by the publishing thread.
    dropped : dict of str to int
        Samples dropped per outlet: the queue was full, or the publisher had closed.
    drop_runs : list of dict
        Each run of consecutive drops: ``stream``, ``first_time_s`` and ``last_time_s`` (the samples'
        time stamps) and ``samples``; at most :attr:`MAX_RUNS` runs are kept (``dropped`` counts all).
    errors : list of str
        Exceptions of the outlets' pushes (the first :attr:`MAX_RUNS`), as ``"stream: Type: message"``.
    """

    MAX_RUNS = 100

    def __init__(self, capacity: int = QUEUE_SAMPLES):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, not {capacity}")
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.pushed: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.drop_runs: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self._in_run: set[str] = set()
        self._closed = False
        self._thread = threading.Thread(target=self._publish, name="lsl-publisher", daemon=True)
        self._thread.start()

    def put(self, outlet: Any, name: str, values: Sequence[Any], time_s: float) -> bool:
        """Queue ``values`` stamped ``time_s`` for ``outlet.push_sample``; False (counted) if dropped."""
        if not self._closed:
            try:
                self._queue.put_nowait((outlet, name, values, time_s))
                self._in_run.discard(name)
                return True
            except queue.Full:
                pass
        self._drop(name, time_s)
        return False

    def _drop(self, name: str, time_s: float) -> None:
        self.dropped[name] = self.dropped.get(name, 0) + 1
        if name in self._in_run:
            run = next(r for r in reversed(self.drop_runs) if r["stream"] == name)
            run["last_time_s"] = time_s
            run["samples"] += 1
        elif len(self.drop_runs) < self.MAX_RUNS:
            self._in_run.add(name)
            self.drop_runs.append({"stream": name, "first_time_s": time_s, "last_time_s": time_s, "samples": 1})

    def _publish(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            outlet, name, values, time_s = item
            try:
                outlet.push_sample(values, time_s)
            except Exception as exc:        # an outlet's failure is reported, never raised into the session
                if len(self.errors) < self.MAX_RUNS:
                    self.errors.append(f"{name}: {type(exc).__name__}: {exc}")
                continue
            self.pushed[name] = self.pushed.get(name, 0) + 1

    def close(self, timeout_s: float = 2.0) -> bool:
        """Publish what is queued (waiting up to ``timeout_s`` [s wall]), then stop; True if it all went out.

        Samples still queued when the time is up (an outlet that does not return) are counted as dropped.
        """
        self._closed = True
        deadline = time.monotonic() + timeout_s
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if not self._thread.is_alive():
            return True
        while True:                             # the thread is stuck in a push: what is left is lost
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return False
            if item is not None:
                self._drop(item[1], item[3])


class _Outlets:
    """Named outlets sharing one clock, a consumer wait, one publishing thread and a closing grace period."""

    def __init__(self, capacity: int = QUEUE_SAMPLES) -> None:
        self._pylsl = import_pylsl()
        #: LSL's clock (:func:`pylsl.local_clock`) [s].
        self.clock = self._pylsl.local_clock
        self._outlets: dict[str, Any] = {}
        self._names: list[str] = []           # every stream opened (the counts outlive the outlets)
        self._publisher = OutletPublisher(capacity)

    def _open(self, name: str, content_type: str, channels: Sequence[Channel], rate_hz: float, fmt: str,
              source_id: str, program: str, session: Mapping[str, Any]) -> None:
        info = stream_info(self._pylsl, name, content_type, channels, rate_hz, fmt, source_id, program=program,
                           session=session)
        self._outlets[name] = self._pylsl.StreamOutlet(info)
        self._names.append(name)

    def _push(self, name: str, values: Sequence[Any], time_s: float) -> None:
        self._publisher.put(self._outlets[name], name, values, time_s)

    @property
    def pushed(self) -> dict[str, int]:
        """Samples handed to liblsl so far, per stream name."""
        return {name: self._publisher.pushed.get(name, 0) for name in self._names}

    @property
    def dropped(self) -> dict[str, int]:
        """Samples dropped so far (the publishing queue was full), per stream name."""
        return {name: self._publisher.dropped.get(name, 0) for name in self._names}

    @property
    def drop_runs(self) -> list[dict[str, Any]]:
        """The runs of consecutive drops (:attr:`OutletPublisher.drop_runs`)."""
        return [dict(r) for r in self._publisher.drop_runs]

    @property
    def errors(self) -> list[str]:
        """The outlets' push failures (:attr:`OutletPublisher.errors`)."""
        return list(self._publisher.errors)

    def wait_for_consumers(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s wall] until every outlet has a consumer; True if they all have."""
        deadline = time.monotonic() + timeout_s
        for outlet in self._outlets.values():
            if not outlet.wait_for_consumers(max(0.0, deadline - time.monotonic())):
                return False
        return True

    def have_consumers(self) -> bool:
        """Whether any outlet has a consumer now."""
        return any(o.have_consumers() for o in self._outlets.values())

    def close(self, linger_s: float = 0.5) -> None:
        """Publish what is queued, then destroy the outlets; with consumers connected, first ``linger_s``
        [s wall] for the last samples to go out."""
        self._publisher.close()
        if self._outlets and linger_s > 0 and self.have_consumers():
            time.sleep(linger_s)
        self._outlets.clear()         # the only references: pylsl destroys each outlet now


class SessionStreams(_Outlets):
    """The outlets of one deployment session: ``dammrl-pedal``, ``dammrl-decisions``, ``dammrl-markers``.

    Parameters
    ----------
    subject : str
    setting : int or str
        The paper setting (banks) the actors were trained with.
    run : str
        The run directory or actors file deployed.
    session_file : str
        The session CSV's file name (also in each stream's source id).
    sensor_rate_hz, decision_rate_hz : float
        Nominal rates in robot time [Hz].
    position_unit : str, default "deg"
        The unit of pedal positions in the rewards (``EnvConfig.reward_position_unit``).
    capacity : int, default :data:`QUEUE_SAMPLES`
        The publishing queue's size [samples] (:class:`OutletPublisher`).

    Raises
    ------
    ModuleNotFoundError, InputError
        See :func:`import_pylsl`.
    """

    def __init__(self, *, subject: str, setting: Any, run: str, session_file: str, sensor_rate_hz: float,
                 decision_rate_hz: float, position_unit: str = "deg", capacity: int = QUEUE_SAMPLES):
        super().__init__(capacity)
        meta = {"subject": subject, "setting": setting, "run": run, "session_file": session_file}
        src = f"dammrl-deploy:{session_file}"
        program = "workbench deploy"
        self._open(PEDAL_STREAM, "MoCap", PEDAL_CHANNELS, sensor_rate_hz, "double64", f"{src}:pedal", program,
                   meta)
        self._open(DECISIONS_STREAM, "Control", decision_channels(position_unit), decision_rate_hz, "double64",
                   f"{src}:decisions", program, meta)
        self._open(MARKERS_STREAM, "Markers", MARKER_CHANNELS, 0.0, "string", f"{src}:markers", program, meta)

    def push_pedal(self, values: Sequence[float], time_s: float) -> None:
        """One ``dammrl-pedal`` sample (:data:`PEDAL_CHANNELS` order) stamped ``time_s`` (LSL clock)."""
        self._push(PEDAL_STREAM, values, time_s)

    def push_decision(self, values: Sequence[float], time_s: float) -> None:
        """One ``dammrl-decisions`` sample (:data:`DECISION_CHANNELS` order) stamped ``time_s`` (LSL clock)."""
        self._push(DECISIONS_STREAM, values, time_s)

    def marker(self, event: str, time_s: float | None = None, **fields: Any) -> None:
        """One ``dammrl-markers`` sample (:func:`marker_text`) stamped ``time_s`` (default: now)."""
        self._push(MARKERS_STREAM, [marker_text(event, **fields)], self.clock() if time_s is None else time_s)


class MarkerStream(_Outlets):
    """A ``dammrl-markers`` outlet alone (``workbench redesign --lsl``: the specification's verdicts).

    Parameters
    ----------
    program : str
        The command publishing (``desc/acquisition/model``).
    session_file : str
        The session replayed (``desc/session/session_file`` and the source id).
    subject : str, optional
    """

    def __init__(self, *, program: str, session_file: str, subject: str = ""):
        super().__init__()
        self._open(MARKERS_STREAM, "Markers", MARKER_CHANNELS, 0.0, "string",
                   f"dammrl-{program.split()[-1]}:{session_file}:markers", program,
                   {"subject": subject, "session_file": session_file})

    def marker(self, event: str, time_s: float | None = None, **fields: Any) -> None:
        """One marker (:func:`marker_text`) stamped ``time_s`` (default: now)."""
        self._push(MARKERS_STREAM, [marker_text(event, **fields)], self.clock() if time_s is None else time_s)


class SimTruthStream(_Outlets):
    """``dammrl-sim-truth``: the simulated robot's true state (``workbench robot-sim --lsl``).

    Parameters
    ----------
    subject : str
        The simulated subject.
    sensor_rate_hz : float
        Sensor frames per robot second [Hz].
    speed : float
        Robot time per wall time; the nominal rate is ``sensor_rate_hz * speed`` samples per wall second.
    port : int, optional
        The robot's port (in the source id, so two simulated robots on one machine stay apart).
    """

    def __init__(self, *, subject: str, sensor_rate_hz: float, speed: float = 1.0, port: int = 0):
        super().__init__()
        self._open(SIM_TRUTH_STREAM, "MoCap", SIM_TRUTH_CHANNELS, sensor_rate_hz * speed, "double64",
                   f"dammrl-robot-sim:{port}:truth", "workbench robot-sim", {"subject": subject, "speed": speed})

    def push(self, values: Sequence[float]) -> None:
        """One sample (:data:`SIM_TRUTH_CHANNELS` order), stamped now (the moment its frame is sent)."""
        self._push(SIM_TRUTH_STREAM, values, round(self.clock(), 6))


__all__ = ["PEDAL_STREAM", "DECISIONS_STREAM", "MARKERS_STREAM", "SIM_TRUTH_STREAM", "Channel", "PEDAL_CHANNELS",
           "DECISION_CHANNELS", "SIM_TRUTH_CHANNELS", "MARKER_CHANNELS", "QUEUE_SAMPLES", "decision_channels",
           "import_pylsl", "marker_text", "stream_info", "OutletPublisher",
           "SessionStreams", "MarkerStream", "SimTruthStream"]
