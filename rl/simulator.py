"""Batched simulator of the whole DAMMRL signal chain (SPEC section 1), many episodes at once.

Per 1 kHz servo sample, for every episode (all numpy, vectorised over episodes)::

    theta_ref  = A sin(2 pi f t)
    u_bf       = v(t - L)                                   indicator, delayed (1 ms resolution)
    dp         = G_h(u_bf) + h,  h coloured force noise     biofeedback sub-model [N]
    dp_meas    = dp + pressure noise + drift                 front - back sensors [N]
    tau_hpd    = PD_j(dp_meas / dp_max)                     human PD bank, j from |v| [N m]
    theta_meas = quantise(theta + encoder noise)
    tau_m      = PID_i(theta_ref - theta_meas)              machine PID bank [N m]
    tau_motor  = sat(tau_m + tau_hpd)                        motor limit
    J theta'' + b theta' + k theta = tau_motor + r dp        exact ZOH step, then mechanical stops

Every 10 samples (100 Hz) the pedal-state estimator (:mod:`submodels.estimation.observers`) is updated from the
encoder, the mean motor torque and the measured pressure difference; every 100 samples (0.1 s)
the two agents observe and act. All rates are :class:`EnvConfig` fields.

The sub-models come from :mod:`submodels` (plant ZOH matrices, biofeedback ZOH matrices and
delay, controller banks); nothing here retypes their equations beyond the per-sample
state update ``x <- Ad x + Bd u`` written out element-wise for speed.

Observations (physical units; :data:`HUMAN_OBS_SCALE` / :data:`MACHINE_OBS_SCALE` are typical
magnitudes for normalisation)::

    human   [p_deg, e_deg, sm_deg, v_prev, tau_m_nm]
    machine [r_p_deg, p_m_deg, e_deg, omega_deg_s, a_prev, tau_h_nm]

``p`` and ``p_m`` are the estimated pedal angle, ``e = r_p - p``, ``sm`` the comfort term
(eq. 3) of the recent window, ``v_prev`` the previous indicator, ``tau_m`` the mean machine
PID torque over the last decision period, ``omega`` the estimated velocity, ``a_prev`` the
previous machine action, ``tau_h`` the human torque (human PD drive plus the estimated direct
torque ``r dp``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from rl import kernel as _kernel
from rl import rewards
from submodels.biofeedback import (BiofeedbackModel, biofeedback_from_dict, delayed_indicator, human_force_noise_step,
                                   pressure_reading_n)
from submodels.controllers import ControllerBank, PIDGains, saturate
from submodels.errors import ConfigError
from submodels.estimation import BatchedMMAE
from submodels.estimation.observers import DEFAULT_ESTIMATOR, make_estimator
from submodels.lti import zoh_step_2
from submodels.plant import encoder_reading_rad, friction_gravity_torque_nm, pedal_stops
from submodels.settings import INDICATOR_LEVELS, N_INDICATOR_LEVELS, Setting, load_setting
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
    """The exercise trajectory ``A sin(2 pi f t)`` [deg]."""
    return config.amplitude_deg * np.sin(2.0 * np.pi * config.frequency_hz * np.asarray(time_s))


class DecisionTracker:
    """Decision-rate windows, observations and the shared reward, batched over episodes.

    Shared by the simulator and the deployment runtime, so that both compute the same
    observation vectors and reward from the same signals.

    Parameters
    ----------
    n : int
        Number of episodes.
    config : EnvConfig
    setting : Setting
        Supplies the reward weights.
    window_terms : callable, optional
        ``(r_m, r_c, r_e)`` of eqs. (2)-(4) on the windows: :func:`rl.kernel.window_reward_terms`
        (default, numpy) or its compiled version :func:`rl.kernel.reward_terms` (the compiled simulator).
    """

    def __init__(self, n: int, config: EnvConfig, setting: Setting, window_terms: Any = None):
        self.config = config
        self.window_terms = window_terms or _kernel.window_reward_terms
        self.weights = setting.reward
        k = config.reward_window
        # the three windows are rows of one block, so that a push shifts them in one copy
        self._windows = np.zeros((3, n, k))
        self.position_deg, self.reference_deg, self.indicator = self._windows
        self.n = n
        self.hold_decisions = config.human_hold_decisions
        self.position_scale = config.reward_position_scale
        self.shown_action = np.full(n, REST_ACTION, dtype=np.int64)
        self.decisions_shown = np.full(n, self.hold_decisions, dtype=np.int64)
        self._terms: tuple[np.ndarray, ...] | None = None   # eqs. (2)-(4) of the current windows, once per push

    def reset_envs(self, mask: np.ndarray, position_deg: np.ndarray, reference_deg: np.ndarray) -> None:
        """Fill the windows of the masked episodes with their initial sample (no motion, rest)."""
        self.position_deg[mask] = position_deg[mask, None]
        self.reference_deg[mask] = reference_deg[mask, None]
        self.indicator[mask] = 0.0
        self.shown_action[mask] = REST_ACTION
        self.decisions_shown[mask] = self.hold_decisions
        self._terms = None

    def shown_human_action(self, requested: np.ndarray) -> np.ndarray:
        """The human action (indicator level index) that takes effect at this decision.

        The requested level, unless the level on show changed fewer than
        ``config.human_hold_decisions`` decisions ago: then it stays (the minimum hold of
        ``EnvConfig.human_min_hold_s``). Call once per decision.
        """
        requested = np.asarray(requested, dtype=np.int64)
        free = self.decisions_shown >= self.hold_decisions
        shown = np.where(free, requested, self.shown_action)
        changed = shown != self.shown_action
        self.decisions_shown = np.where(changed, 1, self.decisions_shown + 1)
        self.shown_action = shown
        return shown

    def push(self, position_deg: np.ndarray, reference_deg: np.ndarray, indicator: np.ndarray) -> None:
        """Append one decision-rate sample (newest last) to every window."""
        self._windows[:, :, :-1] = self._windows[:, :, 1:]
        self.position_deg[:, -1] = position_deg
        self.reference_deg[:, -1] = reference_deg
        self.indicator[:, -1] = indicator
        self._terms = None

    def comfort(self) -> np.ndarray:
        """``r_c`` (eq. 3) of the current position window."""
        return self._window_terms()[1]

    def _window_terms(self) -> tuple[np.ndarray, ...]:
        """Eqs. (2)-(4) of the current windows in degrees (computed once per push)."""
        if self._terms is None:
            self._terms = self.window_terms(self.position_deg, self.reference_deg, self.indicator)
        return self._terms

    def reward_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(r_m, r_c, r_e)`` of eqs. (2)-(4) on the current windows, positions in ``reward_position_unit``."""
        u = self.position_scale
        r_m, r_c, r_e = self._window_terms()
        if u != 1.0:   # r_m is a sum of squared positions, r_c a sum of absolute ones
            r_m, r_c = r_m * (u * u), r_c * u
        return r_m, r_c, r_e

    def reward(self, speed_deg_s: np.ndarray | float = 0.0) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Eq. (5) (with the SPEC's signs) and its terms."""
        r_m, r_c, r_e = self.reward_terms()
        w = self.weights
        return rewards.combined_reward(r_m, r_c, r_e, w.tracking, w.comfort, w.effort, speed_deg_s, w.speed), \
            (r_m, r_c, r_e)

    def observations(self, *, reference_deg: np.ndarray, angle_deg: np.ndarray, velocity_deg_s: np.ndarray,
                     human_torque_nm: np.ndarray, machine_torque_nm: np.ndarray, prev_indicator: np.ndarray,
                     prev_machine_action: np.ndarray, probabilities: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Build ``(obs_human (n, 5 + m), obs_machine (n, 6 + m))`` from estimated signals (see module doc).

        ``probabilities`` (n, m), the multiple-model posterior, ends both vectors where given (m = 0 without).
        """
        error = reference_deg - angle_deg
        # both vectors' entries as the rows of one array (one call), then each vector as a new C-ordered array
        entries = np.array([angle_deg, error, self.comfort(), prev_indicator, machine_torque_nm,
                            reference_deg, angle_deg, error, velocity_deg_s, prev_machine_action, human_torque_nm])
        obs_h, obs_m = entries[:len(HUMAN_OBS_NAMES)].T, entries[len(HUMAN_OBS_NAMES):].T
        if probabilities is None:
            return obs_h.copy(), obs_m.copy()
        return np.concatenate((obs_h, probabilities), axis=1), np.concatenate((obs_m, probabilities), axis=1)


def _check_actions(actions: np.ndarray, n_actions: int, name: str) -> None:
    """Raise :class:`ConfigError` (column ``name``) unless every entry of the int array ``actions`` is in
    ``0..n_actions - 1``.

    On a list of Python ints: for a batch of tens of episodes, several times cheaper than numpy's
    reductions between the simulator's other calls, and a small cost per episode next to the kernel's.
    """
    values = actions.tolist()
    if min(values) < 0 or max(values) >= n_actions:
        raise ConfigError(f"{name.replace('_', ' ')} must be in 0..{n_actions - 1}", column=name)


class _SubjectTable:
    """Per-subject constants (ZOH matrices, delays, noise) gathered into per-episode arrays."""

    def __init__(self, subjects: Sequence[SubjectModel], config: EnvConfig):
        dt = config.dt_plant_s
        rows = []
        for s in subjects:
            ad, bd = s.plant.discrete(dt)
            bad, bbd, c = s.biofeedback.discrete(dt)
            if not np.allclose(c, [[1.0, 0.0]]):
                raise ConfigError("biofeedback models must output their first state", column="biofeedback")
            nz = s.noise
            a_h = math.exp(-dt / nz.human_noise_time_constant_s)
            rows.append(dict(
                p_a00=ad[0, 0], p_a01=ad[0, 1], p_a10=ad[1, 0], p_a11=ad[1, 1], p_b0=bd[0, 0], p_b1=bd[1, 0],
                h_a00=bad[0, 0], h_a01=bad[0, 1], h_a10=bad[1, 0], h_a11=bad[1, 1], h_b0=bbd[0, 0], h_b1=bbd[1, 0],
                delay=s.biofeedback.delay_samples(dt), lever=s.lever_arm_m, dp_max=s.max_pressure_difference_n,
                lo=s.plant.angle_limits_rad[0], hi=s.plant.angle_limits_rad[1], tau_max=s.plant.torque_limit_nm,
                enc_sd=nz.encoder_noise_rad, enc_q=nz.encoder_quantum_rad,
                # front - back white noise: two independent sensors
                dp_sd=math.sqrt(2.0) * nz.pressure_noise_n, drift_sd=nz.pressure_drift_n_per_s,
                hn_a=a_h, hn_b=nz.human_noise_n * math.sqrt(1.0 - a_h * a_h),
                hn_sd=nz.human_noise_n,
                coulomb=s.plant.coulomb_friction_nm, w_c=s.plant.coulomb_smoothing_rad_s,
                gravity=s.plant.gravity_torque_nm,
            ))
        self.arrays = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        self.nonlinear = any(not s.plant.is_linear for s in subjects)

    def gather(self, index: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[index] for k, v in self.arrays.items()}


class BatchedRehabSim:
    """The whole chain for ``n_envs`` episodes at once, stepped at the agents' decision rate.

    Parameters
    ----------
    setting : Setting or int
        Reward weights and sub-controller banks (an int loads the paper's setting).
    n_envs : int
        Number of parallel episodes.
    seed : int
        Seed of the one random generator that drives noise, subject draws and initial states.
    config : EnvConfig, optional
    subjects : SubjectModel or sequence of SubjectModel, optional
        The simulated subject, or a bank to draw one from per episode (default: ``SubjectModel()``).
    subject_weights : sequence of float, optional
        Draw probabilities for ``subjects`` (default uniform).
    observed_model_bank : sequence of FOPDT or SOPDT, optional
        When given, a multiple-model estimator (:class:`submodels.estimation.BatchedMMAE`) runs
        over this bank of biofeedback sub-models at the sensor rate, and both agents'
        observations end with its posterior probabilities (one per sub-model).
    kernel : {"auto", "compiled", "numpy"}, optional
        Inner loop: the compiled one (:mod:`rl.kernel`, numba) or the numpy reference; default
        the environment variable ``DAMMRL_SIM_KERNEL``, else ``"auto"`` (compiled when numba
        imports). Both give the same results to rounding. With an estimator the kernel does not
        know the numpy loop runs.

    Notes
    -----
    Episodes reset automatically when they end: :meth:`step` then returns the first
    observation of the new episode and puts the last observation of the old one in
    ``info["final_obs_human"]`` / ``info["final_obs_machine"]`` (rows of ended episodes),
    so a learner can bootstrap truncated episodes from the critic.
    """

    def __init__(self, setting: Setting | int = 1, n_envs: int = 1, seed: int = 0,
                 config: EnvConfig | None = None,
                 subjects: SubjectModel | Sequence[SubjectModel] | None = None,
                 subject_weights: Sequence[float] | None = None,
                 observed_model_bank: Sequence[BiofeedbackModel] | None = None, kernel: str | None = None):
        self.setting = load_setting(setting) if isinstance(setting, int) else setting
        if isinstance(subjects, SubjectModel):
            subjects = [subjects]
        self.subjects = tuple(subjects) if subjects else (SubjectModel(),)
        self.config = (config or EnvConfig()).resolved(self.subjects[0])
        if subject_weights is None:
            w = np.full(len(self.subjects), 1.0 / len(self.subjects))
        else:
            w = np.asarray(subject_weights, dtype=float)
            if w.shape != (len(self.subjects),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
                raise ConfigError("subject_weights must be one non-negative weight per subject",
                                  column="subject_weights")
            w = w / w.sum()
        self.subject_weights = w
        if int(n_envs) < 1:
            raise ConfigError("n_envs must be >= 1", column="n_envs")
        self.n = int(n_envs)
        self.seed = int(seed)
        cfg = self.config
        self.n_human_actions = N_INDICATOR_LEVELS
        self.n_machine_actions = len(self.setting.machine_pid)
        self.n_human_pd = len(self.setting.human_pd)
        bad = [i for i in cfg.indicator_pd_index if i < -1 or i >= self.n_human_pd]
        if bad:
            raise ConfigError(f"indicator_pd_index refers to human PD(s) {bad}, bank has {self.n_human_pd}",
                              column="indicator_pd_index")
        # rest (-1) maps to an extra zero-gain controller so that entering rest is bumpless too
        self._pd_for_action = np.array([i if i >= 0 else self.n_human_pd for i in cfg.indicator_pd_index])
        self._table = _SubjectTable(self.subjects, cfg)
        nominal = self.subjects[0]
        self.machine_bank = ControllerBank(self.setting.machine_pid, cfg.dt_plant_s,
                                           derivative_time_constant_s=cfg.derivative_time_constant_s,
                                           output_limit=nominal.plant.torque_limit_nm,
                                           bumpless_time_constant_s=cfg.bumpless_time_constant_s)
        self.human_bank = ControllerBank(tuple(self.setting.human_pd) + (PIDGains(0.0, 0.0, 0.0),), cfg.dt_plant_s,
                                         derivative_time_constant_s=cfg.derivative_time_constant_s,
                                         output_limit=cfg.human_torque_limit_nm,
                                         bumpless_time_constant_s=cfg.bumpless_time_constant_s)
        self.estimator_name = cfg.estimator or DEFAULT_ESTIMATOR
        # the estimator uses the nominal (first) subject's pedal model for every episode
        self.estimator = make_estimator(self.estimator_name, nominal, cfg.dt_sensor_s, self.n)
        self.tracker = DecisionTracker(self.n, cfg, self.setting)
        if observed_model_bank is None and cfg.observed_models:
            observed_model_bank = cfg.observed_biofeedback()
        self.mmae = None
        if observed_model_bank:

            self.mmae = BatchedMMAE(tuple(observed_model_bank), nominal.noise, cfg.dt_sensor_s)
            self.mmae.reset(self.n)
        self.model_probabilities = np.zeros((self.n, len(observed_model_bank or ())))
        #: True when the decision period runs compiled (:mod:`rl.kernel`), False for the numpy loop
        self.compiled = _kernel.use_compiled(kernel) and _kernel.supports(self.estimator)
        if self.compiled:
            self.tracker.window_terms = _kernel.reward_terms
            self._kernel_state = _kernel.ArrayBlock([(self, k) for k in _kernel.STATE_FIELDS], self.n)
            self._kernel_banks = tuple((_kernel.ArrayBlock([(bank, k) for k in _kernel.BANK_FIELDS], self.n),
                                        _kernel.bank_constants(bank), _kernel.bank_gains(bank))
                                       for bank in (self.machine_bank, self.human_bank))
            self._kernel_estimator = _kernel.EstimatorBinding(self.estimator, self.n)
            self._kernel_mmae = _kernel.MMAEBinding(self.mmae, self.n)
        self._servo_steps = (cfg.agent_decimation, cfg.sensor_decimation)   # per decision, per sensor sample
        self._truncation_step = cfg.max_agent_steps * cfg.agent_decimation   # step_count at the time limit
        # the reference A sin(w t) as the kernel takes it: w [rad/s], A [rad]
        self._reference_rad = (2.0 * np.pi * cfg.frequency_hz, np.deg2rad(cfg.amplitude_deg))
        max_delay = int(self._table.arrays["delay"].max())
        self._hist_len = max_delay // cfg.agent_decimation + 2
        self.rng = np.random.default_rng(self.seed)
        self._allocate()
        self.reset()

    # ------------------------------------------------------------------------------------
    @property
    def n_observed_models(self) -> int:
        """Number of sub-model probabilities appended to each observation (0 without a bank)."""
        return self.model_probabilities.shape[1]

    @property
    def obs_dim_human(self) -> int:
        return len(HUMAN_OBS_NAMES) + self.n_observed_models

    @property
    def obs_dim_machine(self) -> int:
        return len(MACHINE_OBS_NAMES) + self.n_observed_models

    @property
    def obs_scale_human(self) -> np.ndarray:
        """Typical magnitudes of the human observation entries (for normalisation)."""
        return np.r_[HUMAN_OBS_SCALE, np.ones(self.n_observed_models)]

    @property
    def obs_scale_machine(self) -> np.ndarray:
        """Typical magnitudes of the machine observation entries (for normalisation)."""
        return np.r_[MACHINE_OBS_SCALE, np.ones(self.n_observed_models)]

    def _allocate(self) -> None:
        n = self.n
        self.subject_index = np.zeros(n, dtype=np.int64)
        self.p: dict[str, np.ndarray] = {}
        self.theta = np.zeros(n)
        self.omega = np.zeros(n)
        self.xb0 = np.zeros(n)
        self.xb1 = np.zeros(n)
        self.human_noise = np.zeros(n)
        self.drift = np.zeros(n)
        self.step_count = np.zeros(n, dtype=np.int64)
        self._rows = np.arange(n)
        # indicators of the last decisions, a ring buffer per episode: the newest in column ``_v_newest``, each one
        # before it a column further right (cyclically)
        self.v_hist = np.zeros((n, self._hist_len))
        self._v_newest = 0
        self.prev_indicator = np.zeros(n)
        self.prev_machine_action = np.zeros(n)
        self.theta_meas = np.zeros(n)
        self.dp_meas = np.zeros(n)
        self.dp_true = np.zeros(n)
        self.est_angle = np.zeros(n)
        self.est_velocity = np.zeros(n)
        self.est_human = np.zeros(n)
        self.mean_machine_torque = np.zeros(n)
        self.mean_human_pd_torque = np.zeros(n)
        self.episode_return = np.zeros(n)

    def _draw_subjects(self, mask: np.ndarray) -> None:
        m = int(mask.sum())
        if len(self.subjects) > 1:
            self.subject_index[mask] = self.rng.choice(len(self.subjects), size=m, p=self.subject_weights)
        g = self._table.gather(self.subject_index)
        self.p = g
        delay_q = g["delay"].astype(np.int64) // self.config.agent_decimation
        self._delay_r = g["delay"].astype(np.int64) % self.config.agent_decimation
        # flat indices into v_hist of the decisions in force after / before the delay boundary, (2, n) for each
        # position of the newest decision in the ring
        lag, columns = delay_q + np.array([[0], [1]]), self._hist_len
        self._delay_index = self._rows * columns + (np.arange(columns)[:, None, None] + lag) % columns
        if self.compiled:
            self._subject_matrix = _kernel.subject_matrix(g)

    def _measure(self, noise_enc: np.ndarray, noise_dp: np.ndarray) -> None:
        """Sensor readings of the current state (encoder quantised; pressure with noise and drift)."""
        p = self.p
        self.theta_meas = encoder_reading_rad(self.theta, p["enc_sd"], p["enc_q"], noise_enc)
        t = self.step_count * self.config.dt_plant_s
        self.dp_meas = pressure_reading_n(self.dp_true, p["dp_sd"], noise_dp, self.drift, t)

    def _reset_envs(self, mask: np.ndarray) -> None:
        cfg = self.config
        self._draw_subjects(mask)
        m = int(mask.sum())
        p = self.p
        self.step_count[mask] = 0
        self.theta[mask] = np.deg2rad(cfg.initial_angle_std_deg) * self.rng.standard_normal(m) \
            if cfg.initial_angle_std_deg > 0 else 0.0
        self.omega[mask] = 0.0
        self.xb0[mask] = 0.0
        self.xb1[mask] = 0.0
        self.human_noise[mask] = p["hn_sd"][mask] * self.rng.standard_normal(m)
        self.drift[mask] = p["drift_sd"][mask] * math.sqrt(2.0) * self.rng.standard_normal(m)
        self.v_hist[mask] = 0.0
        self.prev_indicator = np.where(mask, 0.0, self.prev_indicator)   # (not in place: info keeps the last one)
        self.prev_machine_action[mask] = 0.0
        self.dp_true[mask] = self.human_noise[mask]
        # (not in place: the step's info reports the ended episodes' last period means from the same arrays)
        self.mean_machine_torque = np.where(mask, 0.0, self.mean_machine_torque)
        self.mean_human_pd_torque = np.where(mask, 0.0, self.mean_human_pd_torque)
        self.episode_return[mask] = 0.0
        self.machine_bank.reset_loops(mask, 0)
        self.human_bank.reset_loops(mask, self.n_human_pd)
        noise = self.rng.standard_normal((2, self.n))
        theta_meas, dp_meas = self.theta_meas.copy(), self.dp_meas.copy()
        self._measure(noise[0], noise[1])
        self.theta_meas = np.where(mask, self.theta_meas, theta_meas)
        self.dp_meas = np.where(mask, self.dp_meas, dp_meas)
        self.estimator.reset_envs(mask, self.theta_meas)
        self.est_angle = np.where(mask, self.theta_meas, self.est_angle)
        self.est_velocity = np.where(mask, 0.0, self.est_velocity)
        self.est_human = np.where(mask, 0.0, self.est_human)
        if self.mmae is not None:
            self.mmae.reset_envs(mask)
            self.model_probabilities[mask] = self.mmae.prior
        ref = reference_angle_deg(0.0, cfg) * np.ones(self.n)
        self.tracker.reset_envs(mask, np.rad2deg(self.theta_meas), ref)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Restart every episode; returns ``(obs_human (n, 5), obs_machine (n, 6))``.

        Passing ``seed`` re-seeds the generator (same seed, same actions: same trajectories).
        """
        if seed is not None:
            self.seed = int(seed)
            self.rng = np.random.default_rng(self.seed)
        self.estimator.reset(self.n)
        if self.mmae is not None:
            self.mmae.reset(self.n)
        self.machine_bank.reset(self.n, 0)
        self.human_bank.reset(self.n, self.n_human_pd)
        self._reset_envs(np.ones(self.n, dtype=bool))
        return self._observe()

    def _observe(self, reference_deg: np.ndarray | None = None, velocity_deg_s: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Both agents' observations of the current state (new arrays).

        Parameters
        ----------
        reference_deg, velocity_deg_s : ndarray, optional
            The reference now and the estimated velocity in deg/s, where the caller has them already.
        """
        if reference_deg is None:
            reference_deg = reference_angle_deg(self.step_count * self.config.dt_plant_s, self.config)
        if velocity_deg_s is None:
            velocity_deg_s = np.rad2deg(self.est_velocity)
        return self.tracker.observations(
            reference_deg=reference_deg, angle_deg=np.rad2deg(self.est_angle), velocity_deg_s=velocity_deg_s,
            human_torque_nm=self.mean_human_pd_torque + self.est_human,
            machine_torque_nm=self.mean_machine_torque, prev_indicator=self.prev_indicator,
            prev_machine_action=self.prev_machine_action,
            probabilities=None if self.mmae is None else self.model_probabilities)

    # ------------------------------------------------------------------------------------
    def step(self, human_action: np.ndarray, machine_action: np.ndarray):
        """Apply one decision of both agents and simulate one decision period.

        Parameters
        ----------
        human_action : ndarray of int, shape (n,)
            Indicator index 0..4 (indicator = index - 2).
        machine_action : ndarray of int, shape (n,)
            Machine PID bank index.

        Returns
        -------
        obs_human : ndarray, (n, obs_dim_human)
        obs_machine : ndarray, (n, obs_dim_machine)
        reward : ndarray, (n,)
            The shared reward, eq. (5), plus the trip penalty where a stop was hit.
        terminated : ndarray of bool, (n,)
            A mechanical stop (range of motion) was hit.
        truncated : ndarray of bool, (n,)
            The episode reached its time limit.
        info : dict of ndarray
            Per-episode signals, each of shape (n,): at the decision instant ``time_s``,
            ``reference_deg``, ``angle_deg`` (measured), ``tracking_error_deg``, ``human_action_n``
            (measured pressure difference), ``indicator`` (shown), ``indicator_requested`` (asked for by the
            human action; differs from ``indicator`` during a minimum hold), ``human_pd_index``, ``machine_pid_index``,
            ``subject_index``; over the period just simulated (1 kHz means) ``motor_torque_nm``,
            ``machine_torque_nm``, ``human_pd_torque_nm``, ``peak_motor_torque_nm``,
            ``tracking_sq_error_deg2``, ``human_action_sq_n2``; the reward terms ``reward_tracking``,
            ``reward_comfort``, ``reward_effort``, ``trip_penalty``; ``done``. Where an episode ended:
            ``final_obs_human``, ``final_obs_machine``, ``episode_return``, ``episode_length``
            (rows of running episodes hold NaN / 0).
        """
        cfg = self.config
        requested, a_m = self._checked_actions(human_action, machine_action)
        a_h = self.tracker.shown_human_action(requested)    # the level on show (minimum hold)
        indicator = _INDICATOR_OF_ACTION[a_h]
        human_pd = self._pd_for_action[a_h]
        if self.compiled:           # the kernel switches the banks (the bumpless switch of ControllerBank.select)
            # copies: resets write into ``active``, and ``a_m`` may be the caller's array
            self.human_bank.active, self.machine_bank.active = human_pd.copy(), a_m.copy()
        else:
            self.human_bank.select(human_pd)
            self.machine_bank.select(a_m)
        self._v_newest = (self._v_newest - 1) % self._hist_len     # the oldest decision's column
        self.v_hist[:, self._v_newest] = indicator
        # the decisions in force after / before the delay boundary
        v_after, v_before = self.v_hist.take(self._delay_index[self._v_newest])
        stats = self._simulate_period(v_before, v_after - v_before, indicator, human_pd, a_m)
        # decision-rate bookkeeping
        t = self.step_count * cfg.dt_plant_s
        ref_deg = reference_angle_deg(t, cfg)
        angle_deg = np.rad2deg(self.theta_meas)
        velocity_deg_s = np.rad2deg(self.est_velocity)
        self.tracker.push(angle_deg, ref_deg, indicator)
        reward, (r_m, r_c, r_e) = self.tracker.reward(velocity_deg_s)
        self.prev_indicator = indicator
        self.prev_machine_action = a_m.astype(float)
        terminated = stats.pop("hit_stop")
        done = terminated | (self.step_count >= self._truncation_step)
        truncated = done ^ terminated              # the time limit, where no stop was hit
        any_done = np.count_nonzero(done) > 0
        trip_penalty = np.zeros(self.n)
        if any_done and cfg.trip_penalty == "remaining" and np.count_nonzero(terminated):
            remaining = cfg.max_agent_steps - self.step_count // cfg.agent_decimation
            trip_penalty = np.where(terminated, np.minimum(reward, 0.0) * remaining, 0.0)
            reward = reward + trip_penalty
        self.episode_return += reward
        obs_h, obs_m = self._observe(ref_deg, velocity_deg_s)
        info = dict(
            stats, time_s=t, reference_deg=ref_deg, angle_deg=angle_deg,
            tracking_error_deg=ref_deg - angle_deg, human_action_n=self.dp_meas.copy(),
            indicator=indicator, indicator_requested=_INDICATOR_OF_ACTION[requested],
            human_pd_index=human_pd, machine_pid_index=a_m,   # (human_pd: the banks keep copies)
            reward_tracking=r_m, reward_comfort=r_c, reward_effort=r_e, trip_penalty=trip_penalty,
            subject_index=self.subject_index.copy(),
        )
        if any_done:
            obs_h, obs_m = self._restart_ended(done, obs_h, obs_m, info)
        info["done"] = done
        return obs_h, obs_m, reward, terminated, truncated, info

    def _checked_actions(self, human_action: np.ndarray, machine_action: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Both agents' actions as int arrays of shape (n,), each checked against its range."""
        a_h = np.asarray(human_action, dtype=np.int64).reshape(self.n)
        a_m = np.asarray(machine_action, dtype=np.int64).reshape(self.n)
        _check_actions(a_h, self.n_human_actions, "human_action")
        _check_actions(a_m, self.n_machine_actions, "machine_action")
        return a_h, a_m

    def _restart_ended(self, done: np.ndarray, obs_h: np.ndarray, obs_m: np.ndarray, info: dict
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Record the ended episodes' last observations and results in ``info``, restart them; new observations."""
        info["final_obs_human"] = obs_h.copy()
        info["final_obs_machine"] = obs_m.copy()
        info["episode_return"] = np.where(done, self.episode_return, np.nan)
        info["episode_length"] = np.where(done, self.step_count // self.config.agent_decimation, 0)
        self._reset_envs(done)
        new_h, new_m = self._observe()
        return np.where(done[:, None], new_h, obs_h), np.where(done[:, None], new_m, obs_m)

    def _simulate_period(self, v_before: np.ndarray, v_jump: np.ndarray, indicator: np.ndarray,
                         human_pd: np.ndarray, machine_pid: np.ndarray) -> dict[str, np.ndarray]:
        """Run one decision period at the servo rate (compiled or numpy, see ``kernel``); returns period statistics.

        The banks' sub-controllers ``human_pd`` / ``machine_pid``: selected by the numpy path before
        this call, switched to by the compiled kernel at the start of the period.
        """
        noise = self.rng.standard_normal((self._servo_steps[0], 3, self.n))
        if self.compiled:
            return self._simulate_period_compiled(v_before, v_jump, indicator, noise, human_pd, machine_pid)
        return self._simulate_period_numpy(v_before, v_jump, indicator, noise)

    def _simulate_period_numpy(self, v_before: np.ndarray, v_jump: np.ndarray, indicator: np.ndarray,
                               noise: np.ndarray) -> dict[str, np.ndarray]:
        """The decision period in numpy, vectorised over episodes: the reference :mod:`rl.kernel` is tested against."""
        cfg = self.config
        p = self.p
        n, steps, dec = self.n, cfg.agent_decimation, cfg.sensor_decimation
        dt = cfg.dt_plant_s
        w = 2.0 * np.pi * cfg.frequency_hz
        amp = np.deg2rad(cfg.amplitude_deg)
        plant_zoh = (p["p_a00"], p["p_a01"], p["p_a10"], p["p_a11"], p["p_b0"], p["p_b1"])
        biofeedback_zoh = (p["h_a00"], p["h_a01"], p["h_a10"], p["h_a11"], p["h_b0"], p["h_b1"])
        inv_dpmax = 1.0 / p["dp_max"]
        theta, omega, xb0, xb1, hn = self.theta, self.omega, self.xb0, self.xb1, self.human_noise
        time0 = self.step_count * dt
        sum_m, sum_h, sum_motor, sum_sensor_motor, sq_track, sq_dp, max_abs_torque = np.zeros((7, n))
        hit_any = np.zeros(n, dtype=bool)
        for j in range(steps):
            t = time0 + j * dt
            ref = amp * np.sin(w * t)
            u_bf = delayed_indicator(v_before, v_jump, j, self._delay_r)
            tau_hpd = self.human_bank.step(self.dp_meas * inv_dpmax)
            tau_m = self.machine_bank.step(ref - self.theta_meas)
            motor = saturate(tau_m + tau_hpd, p["tau_max"])
            torque = motor + p["lever"] * self.dp_true
            if self._table.nonlinear:
                torque = torque - friction_gravity_torque_nm(theta, omega, p["coulomb"], p["gravity"], p["w_c"])
            theta, omega = zoh_step_2(theta, omega, torque, *plant_zoh)
            theta, omega, hit = pedal_stops(theta, omega, p["lo"], p["hi"])
            hit_any |= hit
            xb0, xb1 = zoh_step_2(xb0, xb1, u_bf, *biofeedback_zoh)
            hn = human_force_noise_step(hn, p["hn_a"], p["hn_b"], noise[j, 2])
            self.theta, self.omega = theta, omega
            self.dp_true = xb0 + hn
            self.step_count += 1
            self._measure(noise[j, 0], noise[j, 1])
            sum_m += tau_m
            sum_h += tau_hpd
            sum_motor += motor
            sum_sensor_motor += motor
            np.maximum(max_abs_torque, np.abs(motor), out=max_abs_torque)
            e_deg = np.rad2deg(ref - self.theta_meas)
            sq_track += e_deg * e_deg
            sq_dp += self.dp_meas * self.dp_meas
            if (j + 1) % dec == 0:
                self.est_angle, self.est_velocity, self.est_human = self.estimator.update(
                    self.theta_meas, sum_sensor_motor / dec, self.dp_meas)
                sum_sensor_motor = np.zeros(n)
                if self.mmae is not None:   # indicator shown over the interval that just ended
                    self.model_probabilities = self.mmae.update(indicator, self.dp_meas)
        self.xb0, self.xb1, self.human_noise = xb0, xb1, hn
        return self._period_stats(np.stack([sum_m, sum_h, sum_motor, max_abs_torque, sq_track, sq_dp,
                                            hit_any.astype(float)]))

    def _simulate_period_compiled(self, v_before: np.ndarray, v_jump: np.ndarray, indicator: np.ndarray,
                                  noise: np.ndarray, human_pd: np.ndarray, machine_pid: np.ndarray
                                  ) -> dict[str, np.ndarray]:
        """The decision period as one call of the compiled kernel (:func:`rl.kernel.simulate_period`)."""
        n, (steps, dec) = self.n, self._servo_steps
        updates = steps // dec
        (machine, machine_const, machine_gains), (human, human_const, human_gains) = self._kernel_banks
        est = np.empty((3, n))
        stats = np.zeros((len(_kernel.STAT_FIELDS), n))
        _kernel.simulate_period(steps, dec, self.config.dt_plant_s, *self._reference_rad, self._table.nonlinear,
                                self._subject_matrix, self._delay_r, v_before, v_jump, noise,
                                self._kernel_state.gather(), self.step_count, machine.gather(), machine_const,
                                machine_gains, machine_pid, human.gather(), human_const, human_gains, human_pd,
                                *self._kernel_estimator.args(updates), self._kernel_mmae.args(indicator, updates),
                                est, stats)
        self._kernel_estimator.done(updates)
        if self.mmae is not None:
            self.model_probabilities = self._kernel_mmae.done(updates)
        self.est_angle, self.est_velocity, self.est_human = est[0], est[1], est[2]
        return self._period_stats(stats)

    def _period_stats(self, sums: np.ndarray) -> dict[str, np.ndarray]:
        """Period means from the sums over its servo samples, rows :data:`rl.kernel.STAT_FIELDS` (and the torque
        means kept for the observations)."""
        means = sums / self._servo_steps[0]
        self.mean_machine_torque, self.mean_human_pd_torque = means[0], means[1]
        return dict(hit_stop=sums[6] > 0.0, motor_torque_nm=means[2], machine_torque_nm=means[0],
                    human_pd_torque_nm=means[1], peak_motor_torque_nm=sums[3], tracking_sq_error_deg2=means[4],
                    human_action_sq_n2=means[5])

    # ------------------------------------------------------------------------------------
    def state_summary(self) -> dict[str, np.ndarray]:
        """The true state (for tests and diagnostics; agents never see it)."""
        return {"angle_rad": self.theta.copy(), "velocity_rad_s": self.omega.copy(),
                "pressure_difference_n": self.dp_true.copy(), "biofeedback_state": np.stack([self.xb0, self.xb1], 1),
                "integrator": self.machine_bank.integ.copy()}
