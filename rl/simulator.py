"""Batched simulator of the whole DAMMRL signal chain (SPEC section 1), many episodes at once.

Per decision (0.1 s) the two agents act; the decision period that follows is
:func:`rl.chain.decision_period` (its module doc lists the chain: the 1 kHz servo samples, the
100 Hz estimator updates), run in numpy over every episode at once or compiled
(:mod:`rl.kernel`), one episode at a time. All rates are :class:`EnvConfig` fields. The
observations and the reward come from :class:`rl.decisions.DecisionTracker`.

The configuration (:class:`EnvConfig`, :func:`reference_angle_deg`, the observation names) is
:mod:`rl.env_config`, importable from here as well.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from rl import chain as _chain
from rl import kernel as _kernel
from rl.decisions import DecisionTracker
from rl.env_config import (_INDICATOR_OF_ACTION, HUMAN_OBS_NAMES, HUMAN_OBS_SCALE, MACHINE_OBS_NAMES,
                           MACHINE_OBS_SCALE, REST_ACTION, REWARD_POSITION_UNITS, EnvConfig, reference_angle_deg,
                           reference_angle_rad)
from submodels.biofeedback import BiofeedbackModel, pressure_reading_n
from submodels.controllers import ControllerBank, PIDGains
from submodels.errors import ConfigError
from submodels.estimation import BatchedMMAE
from submodels.estimation.observers import DEFAULT_ESTIMATOR, make_estimator
from submodels.plant import encoder_reading_rad
from submodels.servo import stacked_constants, subject_constants
from submodels.settings import N_INDICATOR_LEVELS, Setting, load_setting
from submodels.subject import SubjectModel

__all__ = ["BatchedRehabSim", "EnvConfig", "DecisionTracker", "reference_angle_deg", "reference_angle_rad",
           "HUMAN_OBS_NAMES", "MACHINE_OBS_NAMES", "HUMAN_OBS_SCALE", "MACHINE_OBS_SCALE", "REST_ACTION",
           "REWARD_POSITION_UNITS"]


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
    """Per-subject constants (:func:`submodels.servo.subject_constants`), gathered into per-episode records."""

    def __init__(self, subjects: Sequence[SubjectModel], config: EnvConfig):
        self.constants = stacked_constants([subject_constants(s, config.dt_plant_s) for s in subjects])
        #: the constants by field name, one entry per subject
        self.arrays = self.constants._asdict()
        self._matrix = np.array(self.constants, dtype=float)     # (fields, subjects); ``delay`` exact as a float
        self.nonlinear = any(not s.plant.is_linear for s in subjects)

    def gather(self, index: np.ndarray):
        """The constants of each episode's subject (``index``: subject of each episode): a record whose fields are
        the rows of one ``(fields, n)`` array (as :func:`rl.kernel.plain_chain` takes it)."""
        block = np.empty((self._matrix.shape[0], len(index)))
        return type(self.constants)(*np.take(self._matrix, index, axis=1, out=block))


class _NumpyEstimators:
    """The simulator's estimators as :func:`rl.chain.update_estimators` calls them on the numpy path."""

    def __init__(self, sim: "BatchedRehabSim", indicator: np.ndarray):
        self.sim, self.indicator = sim, indicator

    def update(self, angle_meas_rad, motor_mean_nm, pressure_difference_n) -> None:
        sim = self.sim
        sim.est_angle, sim.est_velocity, sim.est_human = sim.estimator.update(angle_meas_rad, motor_mean_nm,
                                                                              pressure_difference_n)
        if sim.mmae is not None:   # indicator shown over the interval that just ended
            sim.model_probabilities = sim.mmae.update(self.indicator, pressure_difference_n)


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
        # the records of rl.chain: the simulator's state and the banks' loops as rows of blocks (views)
        self._state_block = _kernel.ArrayBlock([(self, k) for k in _kernel.STATE_FIELDS], self.n)
        self._banks = tuple(_kernel.bank_binding(bank, self.n) for bank in (self.machine_bank, self.human_bank))
        self._records = (_chain.PlantState(*self._state_block.views),
                         *(_chain.PidLoops(*block.views) for block, _, _ in self._banks))
        if self.compiled:
            self.tracker.window_terms = _kernel.reward_terms
            self._kernel_estimator = _kernel.EstimatorBinding(self.estimator, self.n)
            self._kernel_mmae = _kernel.MMAEBinding(self.mmae, self.n)
        self._servo_steps = (cfg.agent_decimation, cfg.sensor_decimation)   # per decision, per sensor sample
        self._truncation_step = cfg.max_agent_steps * cfg.agent_decimation   # step_count at the time limit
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
        steps = self._servo_steps[0]
        # what drives a decision period and its sums, refilled in place by each (the records hold views of them); the
        # compiled period fills a reference of one episode, episode by episode
        self._period_buffers = dict(noise=np.zeros((steps, 3, n)), v=np.zeros((2, n)),
                                    index=np.zeros((2, n), dtype=np.int64),
                                    reference=np.zeros(steps) if self.compiled else np.zeros((steps, n)),
                                    sums=np.zeros((len(_kernel.STAT_FIELDS), n)))
        self._chain: _chain.Chain | None = None

    def _draw_subjects(self, mask: np.ndarray) -> None:
        m = int(mask.sum())
        if len(self.subjects) > 1:
            self.subject_index[mask] = self.rng.choice(len(self.subjects), size=m, p=self.subject_weights)
        g = self._table.gather(self.subject_index)
        self.p = g
        delay = g.delay.astype(np.int64)
        delay_q = delay // self.config.agent_decimation
        self._delay_r = delay % self.config.agent_decimation
        # flat indices into v_hist of the decisions in force after / before the delay boundary, (2, n) for each
        # position of the newest decision in the ring
        lag, columns = delay_q + np.array([[0], [1]]), self._hist_len
        self._delay_index = self._rows * columns + (np.arange(columns)[:, None, None] + lag) % columns

    def _measure(self, noise_enc: np.ndarray, noise_dp: np.ndarray) -> None:
        """Sensor readings of the current state (encoder quantised; pressure with noise and drift)."""
        p = self.p
        self.theta_meas = encoder_reading_rad(self.theta, p.enc_sd, p.enc_q, noise_enc)
        t = self.step_count * self.config.dt_plant_s
        self.dp_meas = pressure_reading_n(self.dp_true, p.dp_sd, noise_dp, self.drift, t)

    def _reset_envs(self, mask: np.ndarray) -> None:
        cfg = self.config
        self._chain = None              # the period records: rebuilt on the rebound arrays (_period_records)
        self._draw_subjects(mask)
        m = int(mask.sum())
        p = self.p
        self.step_count[mask] = 0
        self.theta[mask] = np.deg2rad(cfg.initial_angle_std_deg) * self.rng.standard_normal(m) \
            if cfg.initial_angle_std_deg > 0 else 0.0
        self.omega[mask] = 0.0
        self.xb0[mask] = 0.0
        self.xb1[mask] = 0.0
        self.human_noise[mask] = p.hn_sd[mask] * self.rng.standard_normal(m)
        self.drift[mask] = p.drift_sd[mask] * math.sqrt(2.0) * self.rng.standard_normal(m)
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
        # the period switches the banks' loops (rl.chain.switch_bank, the bumpless switch of ControllerBank.select);
        # copies: resets write into ``active``, and ``a_m`` may be the caller's array
        self.human_bank.active, self.machine_bank.active = human_pd.copy(), a_m.copy()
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

    def _period_records(self) -> _chain.Chain:
        """The records of :mod:`rl.chain` the decision periods take until the next reset.

        Views of the simulator's and the banks' arrays (:class:`rl.kernel.ArrayBlock`, gathered here:
        a reset rebinds some of them) and of the period's input and sum buffers, which each period
        refills in place; the compiled path's plain tuples of them (:func:`rl.kernel.plain_chain`) are
        built with them. A reset (:meth:`_reset_envs`) drops them.
        """
        if self._chain is None:
            for block in (self._state_block, self._banks[0][0], self._banks[1][0]):
                block.gather()
            state, machine_loops, human_loops = self._records
            (_, m_table, m_const), (_, h_table, h_const) = self._banks
            buf = self._period_buffers
            self._chain = _chain.Chain(
                state, self.p, _chain.Bank(machine_loops, m_table, m_const, buf["index"][0]),
                _chain.Bank(human_loops, h_table, h_const, buf["index"][1]),
                _chain.PeriodInputs(buf["reference"], buf["v"][0], buf["v"][1], self._delay_r, buf["noise"],
                                    self.step_count, self.config.dt_plant_s, self._table.nonlinear),
                _chain.PeriodSums(*buf["sums"]))
            self._plain_chain = _kernel.plain_chain(self._chain) if self.compiled else None
        return self._chain

    def _simulate_period(self, v_before: np.ndarray, v_jump: np.ndarray, indicator: np.ndarray,
                         human_pd: np.ndarray, machine_pid: np.ndarray) -> dict[str, np.ndarray]:
        """Run one decision period (:func:`rl.chain.decision_period`, compiled or numpy); returns period statistics.

        The banks' loops switch to sub-controllers ``human_pd`` / ``machine_pid`` at its start.
        """
        cfg = self.config
        (steps, dec), n = self._servo_steps, self.n
        chain = self._period_records()
        inp, buf = chain.inputs, self._period_buffers
        self.rng.standard_normal(out=inp.noise)
        inp.v_before[...], inp.v_jump[...] = v_before, v_jump
        chain.machine.index[...], chain.human.index[...] = machine_pid, human_pd
        buf["sums"].fill(0.0)
        if not self.compiled:
            samples = self.step_count[None, :] * cfg.dt_plant_s + np.arange(steps)[:, None] * cfg.dt_plant_s
            inp.reference[...] = reference_angle_rad(samples, cfg)
            _chain.decision_period(slice(None), chain, dec, _NumpyEstimators(self, indicator))
            return self._period_stats(buf["sums"])
        updates = steps // dec
        est = np.empty((3, n))
        estimators = (self._kernel_estimator.args(updates), self._kernel_mmae.args(indicator, updates), est)
        _kernel.simulate_period(self._plain_chain, dec, estimators, np.deg2rad(cfg.amplitude_deg), cfg.frequency_hz)
        self._kernel_estimator.done(updates)
        if self.mmae is not None:
            self.model_probabilities = self._kernel_mmae.done(updates)
        self.est_angle, self.est_velocity, self.est_human = est[0], est[1], est[2]
        return self._period_stats(buf["sums"])

    def _period_stats(self, sums: np.ndarray) -> dict[str, np.ndarray]:
        """Period means from the sums over its servo samples, rows :data:`rl.kernel.STAT_FIELDS` (and the torque
        means kept for the observations)."""
        means = sums / self._servo_steps[0]
        self.mean_machine_torque, self.mean_human_pd_torque = means[0], means[1]
        return dict(hit_stop=sums[6] > 0.0, motor_torque_nm=means[2], machine_torque_nm=means[0],
                    human_pd_torque_nm=means[1], peak_motor_torque_nm=sums[3].copy(), tracking_sq_error_deg2=means[4],
                    human_action_sq_n2=means[5])

    # ------------------------------------------------------------------------------------
    def state_summary(self) -> dict[str, np.ndarray]:
        """The true state (for tests and diagnostics; agents never see it)."""
        return {"angle_rad": self.theta.copy(), "velocity_rad_s": self.omega.copy(),
                "pressure_difference_n": self.dp_true.copy(), "biofeedback_state": np.stack([self.xb0, self.xb1], 1),
                "integrator": self.machine_bank.integ.copy()}
