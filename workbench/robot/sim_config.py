"""Configuration of the simulated robot: its hard limits (the robot's limits file), its options, the faults it injects.

:class:`RobotLimits` is what a client can never loosen (CONFIGURE may only tighten it);
:class:`RobotSimOptions` how the simulator serves (address, pace, rates, sessions);
:class:`Fault` one fault of the ``--fault KIND@T[:ARG]`` schedule (see :mod:`workbench.robot.server`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from submodels.errors import ConfigError, InputError
from submodels.io import read_mapping
from submodels.plant import PedalParams
from workbench.robot.protocol.messages import checked_number

FAULT_KINDS = ("stall", "malformed", "garbage", "oversized", "nan", "out_of_order", "freeze", "deadman",
               "disconnect")
_SENSOR_FIELDS = ("time_s", "angle_rad", "front_pressure_n", "back_pressure_n", "motor_torque_nm",
                  "machine_torque_nm", "human_pd_torque_nm")
ROBOT_LIMITS_SCHEMA = "dammrl.robot_limits/1"


#: Range of each robot limit (a limits file outside it is refused).
_LIMIT_RANGES = {"angle_min_deg": (-180.0, 0.0), "angle_max_deg": (0.0, 180.0), "torque_min_nm": (-1e4, 0.0),
                 "torque_max_nm": (0.0, 1e4), "speed_limit_deg_s": (1e-3, 1e4),
                 "reference_rate_limit_deg_s": (1e-3, 1e4), "reference_acceleration_limit_deg_s2": (1e-3, 1e6),
                 "reference_lead_s": (0.0, 1.0), "reference_age_s": (1e-3, 10.0), "link_timeout_s": (1e-3, 10.0),
                 "max_ack_lag_s": (1e-3, 10.0), "max_gain": (1e-6, 1e6)}


@dataclass(frozen=True)
class RobotLimits:
    """The robot's own hard limits: its configuration file, never the link (a client may only tighten them).

    Attributes
    ----------
    angle_min_deg, angle_max_deg : float
        Range of motion enforced on every servo sample, in every mode [deg]; inside the
        mechanical stops (default: the stops). The patient's range in CONFIGURE must lie inside.
    torque_min_nm, torque_max_nm : float
        Motor torque caps [N m] (default: the motor limit).
    speed_limit_deg_s : float, default 150
        Largest pedal speed [deg/s]; the robot stops when the speed, extrapolated one servo
        sample ahead, exceeds it.
    reference_rate_limit_deg_s : float, default 150
        Slew-rate limit of the reference the servo follows, and the largest ``ref_velocity`` a
        command may carry [deg/s].
    reference_acceleration_limit_deg_s2 : float, default 600
        Largest ``ref_acceleration`` a command may carry [deg/s^2].
    reference_lead_s, reference_age_s : float, default 0.05, 1.0
        A command's ``ref_time_s`` must lie within ``[t - age, t + lead]`` of the robot time ``t``
        of its arrival [s].
    link_timeout_s : float, default 0.25
        Command watchdog [s wall]: longest time without a COMMAND frame.
    max_ack_lag_s : float, default 0.5
        Longest lag of the controller's acknowledgements behind the stream [s robot].
    max_gain : float, default 1000
        Largest sub-controller gain CONFIGURE may carry.
    """

    angle_min_deg: float
    angle_max_deg: float
    torque_min_nm: float
    torque_max_nm: float
    speed_limit_deg_s: float = 150.0
    reference_rate_limit_deg_s: float = 150.0
    reference_acceleration_limit_deg_s2: float = 600.0
    reference_lead_s: float = 0.05
    reference_age_s: float = 1.0
    link_timeout_s: float = 0.25
    max_ack_lag_s: float = 0.5
    max_gain: float = 1000.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            lo, hi = _LIMIT_RANGES[f.name]
            object.__setattr__(self, f.name, checked_number(getattr(self, f.name), f.name, lo, hi))
        if not self.angle_min_deg < 0.0 < self.angle_max_deg:
            raise ConfigError("the range of motion must contain 0 deg", column="angle_min_deg")
        if not self.torque_min_nm < 0.0 < self.torque_max_nm:
            raise ConfigError("the torque caps must straddle 0 N m", column="torque_min_nm")

    @classmethod
    def for_plant(cls, plant: PedalParams, **overrides: Any) -> "RobotLimits":
        """The built-in limits of ``plant``: its mechanical stops and motor limit, the defaults above."""
        # in whole nano-degrees, so that a client asking for exactly the stop (-30 deg) is not refused
        # for the 4e-15 deg a radian round trip loses
        lo, hi = (round(math.degrees(a), 9) for a in plant.angle_limits_rad)
        base = {"angle_min_deg": lo, "angle_max_deg": hi, "torque_min_nm": -plant.torque_limit_nm,
                "torque_max_nm": plant.torque_limit_nm}
        return cls(**{**base, **overrides})

    def check_against(self, plant: PedalParams, *, where: str | None = None) -> None:
        """Refuse limits beyond the pedal's mechanical stops or its motor limit."""
        lo, hi = (math.degrees(a) for a in plant.angle_limits_rad)
        motor = f"beyond the motor limit {plant.torque_limit_nm:g} N m"
        for name, ok, text in (("angle_min_deg", self.angle_min_deg >= lo - 1e-9, f"below the mechanical stop {lo:g} deg"),
                               ("angle_max_deg", self.angle_max_deg <= hi + 1e-9, f"beyond the mechanical stop {hi:g} deg"),
                               ("torque_min_nm", -self.torque_min_nm <= plant.torque_limit_nm, motor),
                               ("torque_max_nm", self.torque_max_nm <= plant.torque_limit_nm, motor)):
            if not ok:
                raise ConfigError(f"{getattr(self, name):g} is {text}", path=where, column=name)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], plant: PedalParams, *, where: str | None = None) -> "RobotLimits":
        """The built-in limits of ``plant`` with the entries of ``data`` (a ``dammrl.robot_limits/1`` table)."""
        if data.get("schema", ROBOT_LIMITS_SCHEMA) != ROBOT_LIMITS_SCHEMA:
            raise InputError(f"'schema' must be {ROBOT_LIMITS_SCHEMA!r}", path=where, column="schema")
        values = {k: v for k, v in data.items() if k != "schema"}
        for key in values:
            if key not in _LIMIT_RANGES:
                raise InputError(f"unknown robot limit (expected one of {sorted(_LIMIT_RANGES)})", path=where,
                                 column=key)
        try:
            limits = cls.for_plant(plant, **values)
            limits.check_against(plant, where=where)
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None
        return limits

    @classmethod
    def load(cls, path: str | Path, plant: PedalParams) -> "RobotLimits":
        """Read the robot's limits file (``dammrl.robot_limits/1``, TOML ``.toml`` or JSON ``.json``).

        Missing entries take the built-in values.
        """
        return cls.from_mapping(read_mapping(path, noun="robot limits file"), plant, where=str(path))

    def to_dict(self) -> dict[str, Any]:
        return {"schema": ROBOT_LIMITS_SCHEMA, **dataclasses.asdict(self)}


@dataclass(frozen=True)
class Fault:
    """A fault to inject at robot time ``at_s``.

    Attributes
    ----------
    kind : str
        One of :data:`FAULT_KINDS`.
    at_s : float
        Robot time [s] from the start of the sensor stream.
    arg : str or None
        Kind-specific argument (duration in wall seconds, a count, a field name).
    """

    kind: str
    at_s: float
    arg: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault {self.kind!r} (expected one of {', '.join(FAULT_KINDS)})",
                              column="fault")
        if not math.isfinite(self.at_s) or self.at_s < 0:
            raise ConfigError(f"fault time must be >= 0 s, got {self.at_s!r}", column="fault")
        if self.kind == "nan" and self.arg is not None and self.arg not in _SENSOR_FIELDS:
            raise ConfigError(f"nan fault field must be one of {', '.join(_SENSOR_FIELDS)}, got {self.arg!r}",
                              column="fault")
        if self.kind in ("stall", "malformed", "out_of_order") and self.arg is not None:
            try:
                v = float(self.arg)
            except ValueError:
                raise ConfigError(f"{self.kind} fault argument must be a number, got {self.arg!r}",
                                  column="fault") from None
            if not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{self.kind} fault argument must be > 0, got {self.arg!r}", column="fault")

    @classmethod
    def parse(cls, spec: str) -> "Fault":
        """Parse ``KIND@TIME[:ARG]``, e.g. ``stall@2.0:1.5`` or ``nan@3:angle_rad``."""
        kind, sep, rest = spec.partition("@")
        if not sep:
            raise ConfigError(f"fault {spec!r} must look like KIND@TIME[:ARG]", column="fault")
        t, _, arg = rest.partition(":")
        try:
            at = float(t)
        except ValueError:
            raise ConfigError(f"fault {spec!r}: time {t!r} is not a number", column="fault") from None
        return cls(kind.strip(), at, arg or None)

    def number(self, default: float) -> float:
        return default if self.arg is None else float(self.arg)


@dataclass(frozen=True)
class RobotSimOptions:
    """How :class:`workbench.robot.server.RobotSimServer` serves: address, pace, rates, sessions, faults.

    Attributes
    ----------
    port : int, default 0
        TCP port; 0 picks a free one (see ``RobotSimServer.port`` after ``bind``).
    host : str, default "127.0.0.1"
        Address to listen on; anything but loopback needs a session key.
    speed : float, default 1.0
        Robot time per wall time; 20 runs a 60 s session in 3 s if the CPU keeps up.
    seed : int, default 0
        Seed of the subject's and sensors' noise (session ``i`` uses ``seed + i``).
    faults : tuple of Fault
        Faults to inject, each at its robot time.
    sessions : int or None, default 1
        Sessions to serve before ``serve`` returns; None serves until ``stop``.
    sensor_period_s : float, default 0.01
        Robot time between sensor frames [s].
    servo_dt_s : float, default 1e-3
        Servo sample time [s]; ``sensor_period_s`` must be a whole multiple of it.
    stop_linger_s : float, default 0.5
        After a protective stop, sensor frames keep flowing this long [s wall] so the controller sees it.
    elastic : bool, default True
        Faster than real time (``speed > 1``) the simulated clock never runs more than
        ``max_lead_s`` ahead of the controller's acknowledgements: it waits for the controller
        (at most the command watchdog) instead of letting a CPU hiccup become, at 20x, a
        fraction of a second of stale commands. Hardware cannot wait, and at ``speed = 1`` the
        server does not either; nor after the first injected fault, so that the controller
        meets every fault with hardware timing.
    max_lead_s : float, default 0.01
        Largest lead of robot time over the newest acknowledged sample in elastic mode [s robot].
    """

    port: int = 0
    host: str = "127.0.0.1"
    speed: float = 1.0
    seed: int = 0
    faults: Sequence[Fault] = field(default=())
    sessions: int | None = 1
    sensor_period_s: float = 0.01
    servo_dt_s: float = 1e-3
    stop_linger_s: float = 0.5
    elastic: bool = True
    max_lead_s: float = 0.01

    def __post_init__(self) -> None:
        speed = self.speed
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and 0 < speed <= 1000):
            raise ConfigError(f"speed must be in (0, 1000], got {speed!r}", column="speed")
        ratio = self.sensor_period_s / self.servo_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError("sensor_period_s must be a whole multiple of servo_dt_s", column="sensor_period_s")
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in 0..65535, got {self.port!r}", column="port")
        if self.sessions is not None and (not isinstance(self.sessions, int) or self.sessions < 1):
            raise ConfigError(f"must be >= 1 or None, got {self.sessions!r}", column="sessions")
        object.__setattr__(self, "faults", tuple(sorted(self.faults, key=lambda f: f.at_s)))

    @property
    def decimation(self) -> int:
        """Servo samples per sensor period."""
        return int(round(self.sensor_period_s / self.servo_dt_s))


__all__ = ["ROBOT_LIMITS_SCHEMA", "FAULT_KINDS", "checked_number", "RobotLimits", "RobotSimOptions", "Fault"]
