"""The safety layer (SPEC section 7): every command to the motor passes through it.

Following IEC 80601-2-78 (rehabilitation robots), ISO 14971 risk management and the practice
of the Fourier M1 controller (CANOpenRobotController), the layer holds per-patient limits
(:class:`SafetyLimits`) and checks, on every sensor sample and every link event:

* range of motion: the measured angle inside the patient's range, itself inside the mechanical stops;
* torque: the motor torque the robot reports inside the patient's strength caps (and zero
  while the drive is disabled); commanded torques are clamped to them;
* velocity: the estimated angular velocity below the limit;
* watchdogs: a sensor sample at least every ``link_timeout_s`` (link stall), sensor time that
  advances by the sensor period (stale or replayed samples), pressure readings that change
  (a frozen sensor), a controller that keeps up with the stream (backlog);
* NaN/inf in any reading;
* the enable (dead-man) switch held, no robot-side protective stop, no sensor fault;
* the link itself: a closed connection, a desynchronised stream, too many rejected frames;
* the robot's echo of the commands (:meth:`SafetyLayer.check_echo`): the ``command_seq`` it
  reports applying is one this controller sent, never going back, and the indicator it
  displays is the one that command asked for.

A failed check *trips* the layer: the trip (its cause, the check's name, the sample) is
latched, and from then on :meth:`SafetyLayer.authorise` returns only commands that disable
the drive. The agents never build commands themselves: the runtime hands the layer a
:class:`CommandProposal` (the agents' choices) and sends only what :meth:`authorise` returns,
which fills the gains from the configured banks, checks every index and the reference time
and acknowledgement, and clamps the reference, its rate and acceleration, and torque into the limits. :class:`SafeCommandChannel` is the only path from the runtime to
the link's command stream.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from submodels.controllers import PIDGains
from submodels.errors import ConfigError, InputError
from submodels.io import read_mapping
from submodels.plant import PedalParams
from workbench.robot import protocol as proto

SCHEMA = "dammrl.safety/1"
#: ``command_seq`` of a sensor sample before the robot applied any command.
NO_COMMAND = 0xFFFFFFFF
#: Oldest reference time a command may carry, before the newest sample's time [s robot].
REFERENCE_MAX_AGE_S = 0.5
#: Commands remembered for checking the robot's echo of them.
ECHO_WINDOW = 256


@dataclass(frozen=True)
class SafetyLimits:
    """Per-patient safety limits and watchdog settings (validated on construction).

    Angles are in degrees here because a therapist writes them; the properties give radians.

    Attributes
    ----------
    angle_min_deg : float, default -25
        Lowest allowed pedal angle (dorsiflexion is negative) [deg]; inside the mechanical stop
        (-30 deg on the default pedal).
    angle_max_deg : float, default 35
        Highest allowed pedal angle (plantarflexion) [deg]; inside the mechanical stop (+40 deg).
    torque_min_nm : float, default -20
        Most negative (dorsiflexing) motor torque [N m]; the M1's per-user dorsiflexion cap.
    torque_max_nm : float, default 30
        Most positive (plantarflexing) motor torque [N m]; the M1's per-user plantarflexion cap.
    velocity_limit_deg_s : float, default 120
        Largest allowed |angular velocity| [deg/s] (the 0.2 Hz, 15 deg exercise peaks at 19 deg/s).
    acceleration_limit_deg_s2 : float, default 300
        Largest |reference acceleration| a command carries [deg/s^2] (the exercise peaks at 24).
    link_timeout_s : float, default 0.25
        Longest wall-clock gap between two sensor samples before the link watchdog trips [s].
    max_sample_gap : int, default 5
        Largest allowed advance of sensor time, in sensor periods, between two samples
        (samples skipped by the robot); a time that does not advance is always a trip.
    frozen_samples : int, default 30
        Consecutive bit-identical readings of a pressure sensor that count as frozen (0.3 s at
        100 Hz; live load cells are never bit-identical that long). The encoder is exempt: a
        pedal at rest legitimately reads the same count.
    max_rejected_frames : int, default 3
        Rejected frames (malformed, out of order) within ``rejected_window_s`` that trip.
    rejected_window_s : float, default 1.0
        Window for ``max_rejected_frames`` [s, wall clock].
    max_backlog_s : float, default 0.25
        Sensor data waiting unread at the controller, in robot seconds, that trips (the
        controller cannot keep up).
    torque_tolerance_nm : float, default 0.05
        Margin on reported torques before the torque check trips [N m].
    """

    angle_min_deg: float = -25.0
    angle_max_deg: float = 35.0
    torque_min_nm: float = -20.0
    torque_max_nm: float = 30.0
    velocity_limit_deg_s: float = 120.0
    acceleration_limit_deg_s2: float = 300.0
    link_timeout_s: float = 0.25
    max_sample_gap: int = 5
    frozen_samples: int = 30
    max_rejected_frames: int = 3
    rejected_window_s: float = 1.0
    max_backlog_s: float = 0.25
    torque_tolerance_nm: float = 0.05

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"must be a finite number, got {v!r}", column=f.name)
        for name in ("max_sample_gap", "frozen_samples", "max_rejected_frames"):
            v = getattr(self, name)
            if not float(v).is_integer() or v < 1:
                raise ConfigError(f"must be an integer >= 1, got {v!r}", column=name)
        for name in ("velocity_limit_deg_s", "acceleration_limit_deg_s2", "link_timeout_s", "rejected_window_s",
                     "max_backlog_s"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"must be > 0, got {getattr(self, name)!r}", column=name)
        if self.torque_tolerance_nm < 0:
            raise ConfigError("must be >= 0", column="torque_tolerance_nm")
        if not self.angle_min_deg < 0 < self.angle_max_deg:
            raise ConfigError(f"the range of motion must contain 0 deg (got {self.angle_min_deg:g} .. "
                              f"{self.angle_max_deg:g})", column="angle_min_deg")
        if not self.torque_min_nm < 0 < self.torque_max_nm:
            raise ConfigError(f"torque limits must straddle 0 N m (got {self.torque_min_nm:g} .. "
                              f"{self.torque_max_nm:g})", column="torque_min_nm")

    # -- derived -----------------------------------------------------------------------------
    @property
    def angle_min_rad(self) -> float:
        return math.radians(self.angle_min_deg)

    @property
    def angle_max_rad(self) -> float:
        return math.radians(self.angle_max_deg)

    @property
    def velocity_limit_rad_s(self) -> float:
        return math.radians(self.velocity_limit_deg_s)

    @property
    def acceleration_limit_rad_s2(self) -> float:
        return math.radians(self.acceleration_limit_deg_s2)

    def check_against(self, plant: PedalParams, *, where: str | None = None) -> None:
        """Refuse limits outside the pedal's mechanical stops or beyond its motor limit."""
        lo, hi = (math.degrees(a) for a in plant.angle_limits_rad)
        if self.angle_min_deg <= lo:
            raise ConfigError(f"{self.angle_min_deg:g} deg is not inside the mechanical stop at {lo:g} deg",
                              path=where, column="angle_min_deg")
        if self.angle_max_deg >= hi:
            raise ConfigError(f"{self.angle_max_deg:g} deg is not inside the mechanical stop at {hi:g} deg",
                              path=where, column="angle_max_deg")
        for name in ("torque_min_nm", "torque_max_nm"):
            if abs(getattr(self, name)) > plant.torque_limit_nm:
                raise ConfigError(f"{getattr(self, name):g} N m exceeds the motor limit "
                                  f"{plant.torque_limit_nm:g} N m", path=where, column=name)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "SafetyLimits":
        """Build from a ``dammrl.safety/1`` mapping; unknown or bad fields raise naming the field."""
        if not isinstance(data, Mapping):
            raise InputError("a safety limits file must hold one table (a JSON object)", path=where)
        if data.get("schema", SCHEMA) != SCHEMA:
            raise InputError(f"'schema' must be {SCHEMA!r}", path=where, column="schema")
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k != "schema"}
        for key in values:
            if key not in names:
                raise InputError(f"unknown safety limit (expected one of {sorted(names)})", path=where, column=key)
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None

    @classmethod
    def load(cls, path: str | Path) -> "SafetyLimits":
        """Read a ``dammrl.safety/1`` file, TOML (``.toml``) or JSON (``.json``); missing entries take the defaults."""
        return cls.from_dict(read_mapping(path, noun="safety limits file"), where=str(path))


@dataclass(frozen=True)
class Trip:
    """A latched protective stop.

    Attributes
    ----------
    check : str
        Name of the failed check (``"range_of_motion"``, ``"torque"``, ``"velocity"``,
        ``"link_watchdog"``, ``"link_lost"``, ``"stale"``, ``"frozen"``, ``"non_finite"``,
        ``"deadman"``, ``"robot_stop"``, ``"rejected_frames"``, ``"desync"``, ``"backlog"``,
        ``"command"``, ``"echo"``, ``"operator"``, ``"log"``, ``"controller_fault"``).
    cause : str
        Human-readable cause.
    wall_time_s : float
        Controller monotonic clock at the trip [s].
    robot_time_s : float or None
        Robot time of the last accepted sample [s].
    sample_seq : int or None
        Sequence number of the sample that tripped, if a sample did.
    """

    check: str
    cause: str
    wall_time_s: float
    robot_time_s: float | None = None
    sample_seq: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class CommandProposal:
    """What the agents (or the runtime) would like the robot to do; only the safety layer makes it a command.

    Attributes
    ----------
    sensor_seq_ack : int
        Newest processed sensor sample.
    indicator : int
        Indicator to display, -2..2.
    machine_index : int
        Machine PID index.
    human_index : int
        Human PD index, -1 for rest.
    ref_time_s, ref_angle_rad, ref_velocity_rad_s, ref_acceleration_rad_s2 : float
        Reference trajectory sample (see :class:`workbench.robot.protocol.CommandFrame`).
    torque_nm : float or None
        A raw torque [N m] (torque mode) instead of the sub-controller selection.
    """

    sensor_seq_ack: int
    indicator: int = 0
    machine_index: int = 0
    human_index: int = -1
    ref_time_s: float = 0.0
    ref_angle_rad: float = 0.0
    ref_velocity_rad_s: float = 0.0
    ref_acceleration_rad_s2: float = 0.0
    torque_nm: float | None = None


class SafetyLayer:
    """Checks every sample and link event; authorises every command.

    Parameters
    ----------
    limits : SafetyLimits
    sensor_period_s : float
        Nominal robot-time period of the sensor stream [s].
    machine_gains, human_gains : sequence of PIDGains
        The configured banks; a command's gains are taken from here, never from the proposal.
    clock : callable, default :func:`workbench.robot.protocol.now_s`
        Monotonic wall clock [s].
    """

    def __init__(self, limits: SafetyLimits, *, sensor_period_s: float, machine_gains: Sequence[PIDGains],
                 human_gains: Sequence[PIDGains], clock: Callable[[], float] = proto.now_s):
        self.limits = limits
        self.sensor_period_s = float(sensor_period_s)
        self.machine_gains = tuple(machine_gains)
        self.human_gains = tuple(human_gains)
        self.clock = clock
        self.trip_: Trip | None = None
        self.later_trips: list[Trip] = []
        self.last_sample_wall_s: float | None = None
        self.last_time_s: float | None = None
        self.last_seq: int | None = None
        self._last_front = self._last_back = None
        self._same_front = self._same_back = 0
        self._rejections: list[float] = []
        self._echo_seq: int | None = None
        self.deadman_pressed = False
        self.samples_checked = 0
        self.commands_authorised = 0
        self.commands_clamped = 0

    # -- state -------------------------------------------------------------------------------
    @property
    def tripped(self) -> Trip | None:
        """The latched trip, or None while every check has passed."""
        return self.trip_

    def trip(self, check: str, cause: str, *, sample_seq: int | None = None) -> Trip:
        """Latch a protective stop (the first cause is kept; later ones are recorded)."""
        t = Trip(check, cause, self.clock(), self.last_time_s, sample_seq)
        if self.trip_ is None:
            self.trip_ = t
        else:
            self.later_trips.append(t)
        return self.trip_

    # -- checks ------------------------------------------------------------------------------
    def check_sample(self, frame: proto.SensorFrame, velocity_rad_s: float = 0.0) -> Trip | None:
        """Check one sensor sample (and the estimated velocity from it); returns the trip if one fired."""
        lim = self.limits
        seq = frame.seq
        now = self.clock()
        self.samples_checked += 1
        for name, value in frame.values.items():
            if not math.isfinite(value):
                return self.trip("non_finite", f"non-finite sensor value {name} = {value!r} in sample seq {seq}",
                                 sample_seq=seq)
        if not math.isfinite(velocity_rad_s):
            return self.trip("non_finite", f"estimated velocity is {velocity_rad_s!r} at sample seq {seq}",
                             sample_seq=seq)
        if self.last_time_s is not None:
            step = frame.time_s - self.last_time_s
            if step < 0.5 * self.sensor_period_s:  # not a new sample (a float-rounding advance counts as none)
                return self.trip("stale", f"stale sample: sensor time {frame.time_s:.4f} s did not advance "
                                          f"past {self.last_time_s:.4f} s (seq {seq})", sample_seq=seq)
            if step > (lim.max_sample_gap + 0.5) * self.sensor_period_s:
                return self.trip("stale", f"sensor time jumped {step:.3f} s (more than {lim.max_sample_gap} "
                                          f"periods of {self.sensor_period_s:g} s) at seq {seq}", sample_seq=seq)
        self.last_time_s = frame.time_s
        self.last_seq = seq
        self.last_sample_wall_s = now
        status = proto.Status(frame.status)
        self.deadman_pressed = bool(status & proto.Status.DEADMAN_PRESSED)
        if status & proto.Status.PROTECTIVE_STOP:
            return self.trip("robot_stop", f"the robot reports a protective stop (status 0x{frame.status:02x}) "
                                           f"at t = {frame.time_s:.2f} s", sample_seq=seq)
        if status & proto.Status.SENSOR_FAULT:
            return self.trip("robot_stop", f"the robot reports a sensor fault at t = {frame.time_s:.2f} s",
                             sample_seq=seq)
        if not self.deadman_pressed:
            return self.trip("deadman", f"enable (dead-man) switch released at t = {frame.time_s:.2f} s",
                             sample_seq=seq)
        angle_deg = math.degrees(frame.angle_rad)
        if not lim.angle_min_deg <= angle_deg <= lim.angle_max_deg:
            return self.trip("range_of_motion", f"pedal angle {angle_deg:.2f} deg outside the patient's range "
                                                f"{lim.angle_min_deg:g} .. {lim.angle_max_deg:g} deg at "
                                                f"t = {frame.time_s:.2f} s", sample_seq=seq)
        vel_deg = math.degrees(velocity_rad_s)
        if abs(vel_deg) > lim.velocity_limit_deg_s:
            return self.trip("velocity", f"angular velocity {vel_deg:.1f} deg/s beyond the limit "
                                         f"{lim.velocity_limit_deg_s:g} deg/s at t = {frame.time_s:.2f} s",
                             sample_seq=seq)
        tol = lim.torque_tolerance_nm
        tq = frame.motor_torque_nm
        if not lim.torque_min_nm - tol <= tq <= lim.torque_max_nm + tol:
            return self.trip("torque", f"motor torque {tq:.2f} N m outside the patient's limits "
                                       f"{lim.torque_min_nm:g} .. {lim.torque_max_nm:g} N m at "
                                       f"t = {frame.time_s:.2f} s", sample_seq=seq)
        if not status & proto.Status.DRIVE_ENABLED and abs(tq) > tol:
            return self.trip("torque", f"drive reported disabled but applying {tq:.2f} N m at "
                                       f"t = {frame.time_s:.2f} s", sample_seq=seq)
        self._same_front = self._same_front + 1 if frame.front_pressure_n == self._last_front else 0
        self._same_back = self._same_back + 1 if frame.back_pressure_n == self._last_back else 0
        self._last_front, self._last_back = frame.front_pressure_n, frame.back_pressure_n
        for name, count, value in (("front_pressure_n", self._same_front, frame.front_pressure_n),
                                   ("back_pressure_n", self._same_back, frame.back_pressure_n)):
            if count + 1 >= lim.frozen_samples:
                return self.trip("frozen", f"frozen sensor: {name} read exactly {value:g} N for {count + 1} "
                                           f"samples ({(count + 1) * self.sensor_period_s:.2f} s) up to "
                                           f"t = {frame.time_s:.2f} s", sample_seq=seq)
        return None

    def check_link(self, now_s: float | None = None) -> Trip | None:
        """Link watchdog: trips when no sample arrived for ``link_timeout_s`` (wall clock)."""
        now = self.clock() if now_s is None else now_s
        if self.last_sample_wall_s is None:
            return None
        gap = now - self.last_sample_wall_s
        if gap > self.limits.link_timeout_s:
            return self.trip("link_watchdog", f"link watchdog: no sensor sample for {gap:.3f} s (limit "
                                              f"{self.limits.link_timeout_s:g} s) after t = "
                                              f"{self.last_time_s if self.last_time_s is not None else 0:.2f} s")
        return None

    def deadline_s(self) -> float | None:
        """Wall-clock time at which :meth:`check_link` will trip if nothing arrives."""
        if self.last_sample_wall_s is None:
            return None
        return self.last_sample_wall_s + self.limits.link_timeout_s

    def note_rejected(self, rejected: proto.Rejected) -> Trip | None:
        """Count a rejected frame; a fatal one (desync, oversized, version) trips at once."""
        now = self.clock()
        if rejected.fatal:
            return self.trip("desync", f"unrecoverable frame error: {rejected.reason}", sample_seq=rejected.seq)
        window = self.limits.rejected_window_s
        self._rejections = [t for t in self._rejections if now - t <= window] + [now]
        if len(self._rejections) >= self.limits.max_rejected_frames:
            return self.trip("rejected_frames", f"{len(self._rejections)} frames rejected within {window:g} s, "
                                                f"last: {rejected.reason}", sample_seq=rejected.seq)
        return None

    def check_backlog(self, unread_samples: float) -> Trip | None:
        """Trip when more than ``max_backlog_s`` of sensor data waits unread (controller too slow)."""
        backlog_s = unread_samples * self.sensor_period_s
        if backlog_s > self.limits.max_backlog_s:
            return self.trip("backlog", f"controller cannot keep up: {unread_samples:.0f} sensor samples "
                                        f"({backlog_s:.2f} s of robot time) wait unread (limit "
                                        f"{self.limits.max_backlog_s:g} s)")
        return None

    def check_echo(self, frame: proto.SensorFrame, sent: Mapping[int, int]) -> Trip | None:
        """Check the robot's echo: ``command_seq`` a command this controller sent (``sent``: sequence number ->
        indicator it asked the robot to display), never going back, and the indicator displayed the one asked for.
        """
        seq, shown = frame.command_seq, frame.indicator
        if seq == NO_COMMAND:
            if self._echo_seq is not None:
                return self.trip("echo", f"the robot reports no command applied after command seq {self._echo_seq} "
                                         f"(sample seq {frame.seq})", sample_seq=frame.seq)
            if shown != 0:
                return self.trip("echo", f"the robot displays indicator {shown} before any command (sample seq "
                                         f"{frame.seq})", sample_seq=frame.seq)
            return None
        asked = sent.get(seq)
        if asked is None:
            return self.trip("echo", f"the robot reports applying command seq {seq}, which this controller did not "
                                     f"send (or sent more than {ECHO_WINDOW} commands ago), in sample seq {frame.seq}",
                             sample_seq=frame.seq)
        if self._echo_seq is not None and seq < self._echo_seq:
            return self.trip("echo", f"the robot's applied command went back from seq {self._echo_seq} to {seq} "
                                     f"(sample seq {frame.seq})", sample_seq=frame.seq)
        if shown != asked:
            return self.trip("echo", f"the robot displays indicator {shown}, command seq {seq} asked for {asked} "
                                     f"(sample seq {frame.seq})", sample_seq=frame.seq)
        self._echo_seq = seq
        return None

    # -- commands ----------------------------------------------------------------------------
    def disabled_command(self, sensor_seq_ack: int, ref_time_s: float = 0.0) -> proto.CommandFrame:
        """The command that disables the drive (what every command becomes after a trip)."""
        return proto.CommandFrame(sensor_seq_ack=sensor_seq_ack & 0xFFFFFFFF, enable=False, ref_time_s=ref_time_s)

    def _ref_time_ok(self, ref_time_s: float) -> bool:
        last = self.last_time_s
        if last is None:
            return ref_time_s == 0.0
        return last - REFERENCE_MAX_AGE_S <= ref_time_s <= last + self.sensor_period_s   # NaN fails

    def _check_proposal(self, p: CommandProposal) -> None:
        """Trip on a proposal field the layer cannot bound: non-finite values, indices, reference time, ack."""
        for name in ("ref_time_s", "ref_angle_rad", "ref_velocity_rad_s", "ref_acceleration_rad_s2"):
            if not math.isfinite(getattr(p, name)):
                self.trip("command", f"command field {name} is not finite ({getattr(p, name)!r})")
        if p.torque_nm is not None and not math.isfinite(p.torque_nm):
            self.trip("command", f"commanded torque is not finite ({p.torque_nm!r})")
        if not proto.INDICATOR_RANGE[0] <= p.indicator <= proto.INDICATOR_RANGE[1]:
            self.trip("command", f"indicator {p.indicator} outside -2..2")
        if not 0 <= p.machine_index < len(self.machine_gains):
            self.trip("command", f"machine PID index {p.machine_index} outside 0..{len(self.machine_gains) - 1}")
        if not -1 <= p.human_index < len(self.human_gains):
            self.trip("command", f"human PD index {p.human_index} outside -1..{len(self.human_gains) - 1}")
        if self.trip_ is None and not self._ref_time_ok(p.ref_time_s):
            self.trip("command", f"command field ref_time_s {p.ref_time_s!r} outside the window of the newest "
                                 f"sample's time {self.last_time_s!r} s (-{REFERENCE_MAX_AGE_S:g} .. "
                                 f"+{self.sensor_period_s:g} s)")
        if not 0 <= p.sensor_seq_ack <= (self.last_seq if self.last_seq is not None else 0):
            self.trip("command", f"command acknowledges sample seq {p.sensor_seq_ack}, the newest checked is "
                                 f"{self.last_seq!r}")

    def authorise(self, p: CommandProposal) -> proto.CommandFrame:
        """Turn a proposal into the command actually sent.

        After a trip, or while the dead-man switch is not held, the result disables the drive.
        A bad index, a non-finite value, a reference time outside the window of the newest
        sample (-0.5 s .. +1 sensor period) or an acknowledgement of a sample not checked trips
        the layer (the result then disables the drive); the reference is clamped into the range
        of motion, its rate to the velocity limit and its acceleration to the acceleration
        limit, a raw torque into the torque limits.
        """
        self.commands_authorised += 1
        ack = p.sensor_seq_ack & 0xFFFFFFFF
        lim = self.limits
        if self.trip_ is None:
            self._check_proposal(p)
        if self.trip_ is not None or not self.deadman_pressed:
            ref_time = p.ref_time_s if self._ref_time_ok(p.ref_time_s) else (self.last_time_s or 0.0)
            return self.disabled_command(ack, ref_time)
        ref = min(max(p.ref_angle_rad, lim.angle_min_rad), lim.angle_max_rad)
        vel = min(max(p.ref_velocity_rad_s, -lim.velocity_limit_rad_s), lim.velocity_limit_rad_s)
        acc = min(max(p.ref_acceleration_rad_s2, -lim.acceleration_limit_rad_s2), lim.acceleration_limit_rad_s2)
        if ref != p.ref_angle_rad or vel != p.ref_velocity_rad_s or acc != p.ref_acceleration_rad_s2:
            self.commands_clamped += 1
        mg = self.machine_gains[p.machine_index]
        hg = self.human_gains[p.human_index] if p.human_index >= 0 else PIDGains(0.0, 0.0, 0.0)
        if p.torque_nm is not None:
            tq = min(max(p.torque_nm, lim.torque_min_nm), lim.torque_max_nm)
            if tq != p.torque_nm:
                self.commands_clamped += 1
            return proto.CommandFrame(ack, True, proto.MODE_TORQUE, p.indicator, p.machine_index, p.human_index,
                                      mg.kp, mg.ki, mg.kd, hg.kp, hg.kd, p.ref_time_s, ref, vel, acc, tq)
        return proto.CommandFrame(ack, True, proto.MODE_SELECTION, p.indicator, p.machine_index, p.human_index,
                                  mg.kp, mg.ki, mg.kd, hg.kp, hg.kd, p.ref_time_s, ref, vel, acc, 0.0)


class SafeCommandChannel:
    """The runtime's only way to command the robot: every command passes :meth:`SafetyLayer.authorise`.

    Parameters
    ----------
    link : workbench.robot.protocol.Link
    safety : SafetyLayer
    """

    def __init__(self, link: proto.Link, safety: SafetyLayer):
        self._link = link
        self._safety = safety
        self.last_sent: proto.CommandFrame | None = None
        self.last_seq: int | None = None
        #: The last :data:`ECHO_WINDOW` commands sent: sequence number -> indicator the robot should display.
        self.sent: dict[int, int] = {}

    def send(self, proposal: CommandProposal) -> proto.CommandFrame:
        """Authorise and send; returns the frame that went out (raises LinkClosed if the link is gone)."""
        frame = self._safety.authorise(proposal)
        seq = self._link.send(frame)
        self.last_seq = seq
        self.last_sent = frame
        sent = self.sent
        sent[seq] = frame.indicator if frame.enable else 0
        if len(sent) > ECHO_WINDOW:
            del sent[next(iter(sent))]
        return frame

    def stop(self, cause: str, sensor_seq_ack: int, robot_time_s: float | None) -> bool:
        """Best effort after a trip: send a disabling command and a STOP frame; True if both went out."""
        try:
            self._link.send(self._safety.disabled_command(sensor_seq_ack))
            t = robot_time_s if robot_time_s is not None and math.isfinite(robot_time_s) else None
            self._link.send(proto.Stop(cause=cause[:400], source="controller", time_s=t).frame())
            return True
        except proto.LinkClosed:
            return False


__all__ = ["SCHEMA", "NO_COMMAND", "REFERENCE_MAX_AGE_S", "ECHO_WINDOW", "SafetyLimits", "Trip", "CommandProposal", "SafetyLayer", "SafeCommandChannel"]
