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
setting, run and session file. Outlets use LSL's default asynchronous transport: a push copies
the sample into each consumer's queue (6 minutes of data, the oldest dropped first) and returns,
so a slow or absent consumer is never waited for (``benchmarks/bench_deploy.py`` measures the
step with no consumer, a reading one and a stopped one).

pylsl is the optional extra ``[lsl]`` and is imported on first use (:func:`import_pylsl`); the
network configuration is liblsl's own (``LSLAPICFG``, ``lsl_api.cfg``; see ``docs/lab.md``).
"""

from __future__ import annotations

import json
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


class _Outlets:
    """Named outlets sharing one clock, a consumer wait and a closing grace period."""

    def __init__(self) -> None:
        self._pylsl = import_pylsl()
        #: LSL's clock (:func:`pylsl.local_clock`) [s].
        self.clock = self._pylsl.local_clock
        self._outlets: dict[str, Any] = {}

    def _open(self, name: str, content_type: str, channels: Sequence[Channel], rate_hz: float, fmt: str,
              source_id: str, program: str, session: Mapping[str, Any]) -> None:
        info = stream_info(self._pylsl, name, content_type, channels, rate_hz, fmt, source_id, program=program,
                           session=session)
        self._outlets[name] = self._pylsl.StreamOutlet(info)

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
        """Destroy the outlets; with consumers connected, first ``linger_s`` [s wall] for the last samples to go out."""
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

    Raises
    ------
    ModuleNotFoundError, InputError
        See :func:`import_pylsl`.
    """

    def __init__(self, *, subject: str, setting: Any, run: str, session_file: str, sensor_rate_hz: float,
                 decision_rate_hz: float, position_unit: str = "deg"):
        super().__init__()
        meta = {"subject": subject, "setting": setting, "run": run, "session_file": session_file}
        src = f"dammrl-deploy:{session_file}"
        program = "workbench deploy"
        self._open(PEDAL_STREAM, "MoCap", PEDAL_CHANNELS, sensor_rate_hz, "double64", f"{src}:pedal", program,
                   meta)
        self._open(DECISIONS_STREAM, "Control", decision_channels(position_unit), decision_rate_hz, "double64",
                   f"{src}:decisions", program, meta)
        self._open(MARKERS_STREAM, "Markers", MARKER_CHANNELS, 0.0, "string", f"{src}:markers", program, meta)
        #: Samples pushed so far, per stream name.
        self.pushed = dict.fromkeys(self._outlets, 0)

    def push_pedal(self, values: Sequence[float], time_s: float) -> None:
        """One ``dammrl-pedal`` sample (:data:`PEDAL_CHANNELS` order) stamped ``time_s`` (LSL clock)."""
        self._outlets[PEDAL_STREAM].push_sample(values, time_s)
        self.pushed[PEDAL_STREAM] += 1

    def push_decision(self, values: Sequence[float], time_s: float) -> None:
        """One ``dammrl-decisions`` sample (:data:`DECISION_CHANNELS` order) stamped ``time_s`` (LSL clock)."""
        self._outlets[DECISIONS_STREAM].push_sample(values, time_s)
        self.pushed[DECISIONS_STREAM] += 1

    def marker(self, event: str, time_s: float | None = None, **fields: Any) -> None:
        """One ``dammrl-markers`` sample (:func:`marker_text`) stamped ``time_s`` (default: now)."""
        self._outlets[MARKERS_STREAM].push_sample([marker_text(event, **fields)],
                                                  self.clock() if time_s is None else time_s)
        self.pushed[MARKERS_STREAM] += 1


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
        self._outlets[MARKERS_STREAM].push_sample([marker_text(event, **fields)],
                                                  self.clock() if time_s is None else time_s)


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
        self._outlets[SIM_TRUTH_STREAM].push_sample(values, round(self.clock(), 6))


__all__ = ["PEDAL_STREAM", "DECISIONS_STREAM", "MARKERS_STREAM", "SIM_TRUTH_STREAM", "Channel", "PEDAL_CHANNELS",
           "DECISION_CHANNELS", "SIM_TRUTH_CHANNELS", "MARKER_CHANNELS", "decision_channels", "import_pylsl",
           "marker_text", "stream_info",
           "SessionStreams", "MarkerStream", "SimTruthStream"]
