"""The simulated exercise's configuration (:class:`EnvConfig`), its reference trajectory and the observations' names.

Shared by the simulator (:mod:`rl.simulator`), the decision-rate bookkeeping (:mod:`rl.decisions`),
the deployment runtime and everything that stores a run's configuration.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from submodels.biofeedback import BiofeedbackModel, biofeedback_from_dict
from submodels.errors import ConfigError
from submodels.servo import reference_sine
from submodels.settings import INDICATOR_LEVELS, N_INDICATOR_LEVELS
from submodels.subject import SubjectModel

HUMAN_OBS_NAMES = ("p_deg", "e_deg", "sm_deg", "v_prev", "tau_m_nm")
MACHINE_OBS_NAMES = ("r_p_deg", "p_m_deg", "e_deg", "omega_deg_s", "a_prev", "tau_h_nm")
HUMAN_OBS_SCALE = np.array([15.0, 5.0, 1.0, 2.0, 10.0])
MACHINE_OBS_SCALE = np.array([15.0, 15.0, 5.0, 100.0, 1.0, 10.0])
_INDICATOR_OF_ACTION = np.array(INDICATOR_LEVELS, dtype=float)  # human action i shows INDICATOR_LEVELS[i]
REST_ACTION = INDICATOR_LEVELS.index(0)  # the human action that shows the rest indicator
#: Units the rewards may measure pedal positions in (``EnvConfig.reward_position_unit``).
REWARD_POSITION_UNITS = frozenset({"deg", "rad", "amplitude"})


@dataclass(frozen=True)
class EnvConfig:
    """Configuration of the simulated exercise (SI units unless the name says otherwise).

    Attributes
    ----------
    dt_plant_s : float
        Plant and sub-controller (servo) sample time [s].
    dt_sensor_s : float
        Sensor logging and estimator period [s]; a multiple of ``dt_plant_s``.
    dt_agent_s : float
        Agents' decision period [s]; a multiple of ``dt_sensor_s``.
    episode_s : float
        Episode length [s]; reaching it is a truncation, not a terminal state.
    amplitude_deg, frequency_hz : float
        Reference trajectory ``A sin(2 pi f t)``.
    reward_window : int
        ``k``, the number of decision-rate samples the rewards (eqs. 2-4) look back over.
    indicator_pd_index : tuple of int
        Human PD used for each indicator value -2..2; -1 means rest (no drive). Default:
        ``|v| = 2`` -> PD 1 (index 0), ``|v| = 1`` -> PD 2 (index 1), ``v = 0`` rest.
    derivative_time_constant_s : float
        First-order filter on every sub-controller's derivative term [s].
    bumpless_time_constant_s : float
        Decay of the bumpless-transfer offset after a sub-controller switch [s].
    human_torque_limit_nm : float
        Saturation of the human PD drive (per-user strength cap) [N m].
    pressure_baseline_n : float
        Resting load on each pressure sensor (only affects logged front/back values) [N].
    initial_angle_std_deg : float
        Standard deviation of a random initial pedal angle [deg] (0: start at rest on the reference).
    estimator : str
        Pedal-state estimator name (see :mod:`submodels.estimation.observers`); empty for the project default.
    human_min_hold_s : float or None
        Minimum time the virtual human keeps an indicator level before it may show another [s];
        rounded up to whole decision periods. A person follows an indicator only after a visual
        reaction (0.12-0.3 s) and the rise of their force; the subject model gives that time as
        ``SubjectModel.biofeedback.response_time_s()`` (dead time plus 10-90 % rise time; 0.39 s,
        i.e. 4 decisions, for the default subject). ``None`` (default) takes it from the simulated
        (nominal) subject: :meth:`resolved` fills it in, and a training run stores the resolved
        number, so the runtime holds each level exactly as long at deployment
        (:class:`DecisionTracker` is shared with the runtime). 0 lets the indicator change at
        every decision, as the paper's 0.1 s decision period implies.
    reward_position_unit : str
        Unit of the pedal positions in the rewards (eqs. 2-3): ``"deg"`` (default: the paper's
        Table 3 reports tracking MSEs of 1.46-308.8, which are plausible in deg^2 only), ``"rad"``,
        or ``"amplitude"`` (divided by ``amplitude_deg``). ``r_m`` scales with the unit squared,
        ``r_c`` with the unit; the paper does not state it, and it sets the trade-off between the
        three terms (docs/rl.md, the study of the open decisions).
    observed_models : tuple of mapping
        Biofeedback sub-models (``BiofeedbackModel.to_dict()``) whose multiple-model posterior
        (:class:`submodels.estimation.mmae.BatchedMMAE`) the agents observe, appended to both
        observation vectors; empty (default): none. Training over a model bank sets it to the
        bank's members; being part of the configuration, it travels with a run into evaluation,
        the actors file and the deployment runtime, which computes the same posterior online.
    trip_penalty : str
        What a range-of-motion trip costs. ``"remaining"`` (default): the trip step's reward, if
        negative, is charged once more for every decision left in the episode, as if the failed
        exercise went on at the failure's cost; without it, rewards that are penalties make an
        early trip look better than finishing. ``"none"``: eq. (5) only.
    """

    dt_plant_s: float = 1e-3
    dt_sensor_s: float = 0.01
    dt_agent_s: float = 0.1
    episode_s: float = 30.0
    amplitude_deg: float = 15.0
    frequency_hz: float = 0.2
    reward_window: int = 10
    indicator_pd_index: tuple[int, ...] = (0, 1, -1, 1, 0)
    derivative_time_constant_s: float = 0.01
    bumpless_time_constant_s: float = 0.05
    human_torque_limit_nm: float = 30.0
    pressure_baseline_n: float = 20.0
    initial_angle_std_deg: float = 0.0
    estimator: str = ""
    trip_penalty: str = "remaining"
    human_min_hold_s: float | None = None
    reward_position_unit: str = "deg"
    observed_models: tuple[Mapping[str, Any], ...] = ()

    def __post_init__(self) -> None:
        for name in ("dt_plant_s", "dt_sensor_s", "dt_agent_s", "episode_s", "frequency_hz",
                     "human_torque_limit_nm"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"must be a finite number > 0, got {v!r}", column=name)
        for name in ("amplitude_deg", "derivative_time_constant_s", "bumpless_time_constant_s",
                     "pressure_baseline_n", "initial_angle_std_deg", "human_min_hold_s"):
            v = getattr(self, name)
            if v is None and name == "human_min_hold_s":
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", column=name)
        for ratio_name, num, den in (("dt_sensor_s", self.dt_sensor_s, self.dt_plant_s),
                                     ("dt_agent_s", self.dt_agent_s, self.dt_sensor_s),
                                     ("episode_s", self.episode_s, self.dt_agent_s)):
            r = num / den
            if abs(r - round(r)) > 1e-9 or round(r) < 1:
                raise ConfigError(f"must be a whole multiple of the faster period (ratio {r:g})", column=ratio_name)
        if not isinstance(self.reward_window, int) or self.reward_window < 3:
            raise ConfigError("must be an integer >= 3 (eq. 3 and eq. 4 need k >= 3)", column="reward_window")
        if self.trip_penalty not in ("remaining", "none"):
            raise ConfigError(f"must be 'remaining' or 'none', got {self.trip_penalty!r}", column="trip_penalty")
        if self.reward_position_unit not in REWARD_POSITION_UNITS:
            raise ConfigError(f"must be one of {sorted(REWARD_POSITION_UNITS)}, got {self.reward_position_unit!r}",
                              column="reward_position_unit")
        if len(self.indicator_pd_index) != N_INDICATOR_LEVELS:
            raise ConfigError("needs one entry per indicator value -2..2", column="indicator_pd_index")

    @property
    def sensor_decimation(self) -> int:
        """Servo samples per sensor sample."""
        return int(round(self.dt_sensor_s / self.dt_plant_s))

    @property
    def agent_decimation(self) -> int:
        """Servo samples per agent decision."""
        return int(round(self.dt_agent_s / self.dt_plant_s))

    @property
    def human_hold_decisions(self) -> int:
        """Decisions an indicator level is held at least (1: free to change at every decision)."""
        if self.human_min_hold_s is None:
            raise ConfigError("the hold is the subject's response time: call resolved(subject) first",
                              column="human_min_hold_s")
        return max(1, math.ceil(self.human_min_hold_s / self.dt_agent_s - 1e-9))

    def with_response_hold(self, subject: SubjectModel) -> "EnvConfig":
        """This configuration with the hold set to ``subject``'s response time (see ``human_min_hold_s``)."""
        return dataclasses.replace(self, human_min_hold_s=subject.biofeedback.response_time_s())

    def resolved(self, subject: SubjectModel) -> "EnvConfig":
        """This configuration with every subject-derived default filled in from ``subject``."""
        return self.with_response_hold(subject) if self.human_min_hold_s is None else self

    @property
    def reward_position_scale(self) -> float:
        """Factor from degrees to ``reward_position_unit``."""
        return {"deg": 1.0, "rad": math.pi / 180.0, "amplitude": 1.0 / max(self.amplitude_deg, 1e-12)}[
            self.reward_position_unit]

    @property
    def max_agent_steps(self) -> int:
        """Decisions per episode (the truncation limit)."""
        return int(round(self.episode_s / self.dt_agent_s))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["indicator_pd_index"] = list(self.indicator_pd_index)
        d["observed_models"] = [dict(m) for m in self.observed_models]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EnvConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown environment option(s) {sorted(unknown)}", column="env_config")
        data = dict(data)
        if "indicator_pd_index" in data:
            data["indicator_pd_index"] = tuple(int(i) for i in data["indicator_pd_index"])
        if "observed_models" in data:
            data["observed_models"] = tuple(dict(m) for m in data["observed_models"] or ())
        return cls(**data)

    def observed_biofeedback(self) -> tuple[BiofeedbackModel, ...]:
        """The :attr:`observed_models` as biofeedback sub-models (checked)."""
        return tuple(biofeedback_from_dict(m, where=f"observed_models[{i}]")
                     for i, m in enumerate(self.observed_models))


def reference_angle_deg(time_s: np.ndarray | float, config: EnvConfig) -> np.ndarray:
    """The exercise trajectory ``A sin(2 pi f t)`` [deg] (:func:`submodels.servo.reference_sine`)."""
    return reference_sine(np.asarray(time_s), config.amplitude_deg, config.frequency_hz)


def reference_angle_rad(time_s: np.ndarray | float, config: EnvConfig) -> np.ndarray:
    """The exercise trajectory [rad]: the amplitude in rad, as the servo loops follow it."""
    return reference_sine(np.asarray(time_s), np.deg2rad(config.amplitude_deg), config.frequency_hz)


__all__ = ["EnvConfig", "reference_angle_deg", "reference_angle_rad", "HUMAN_OBS_NAMES", "MACHINE_OBS_NAMES",
           "HUMAN_OBS_SCALE", "MACHINE_OBS_SCALE", "REST_ACTION", "REWARD_POSITION_UNITS"]
