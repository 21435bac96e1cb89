"""Pedal-state Kalman filter, RTS smoother and multiple-model (MMAE) biofeedback estimation.

SPEC section 4. Everything here is built from the sub-models declared once in
:mod:`submodels.plant` and :mod:`submodels.biofeedback`; no matrix is typed by hand.

Pedal-state filter (a disturbance observer)
-------------------------------------------
State ``x = [theta_rad, omega_rad_s, tau_h_nm]`` where ``tau_h`` is the subject's direct torque
on the pedal (``r dp`` plus whatever the linear pedal model does not explain), modelled as a
random walk. In continuous time, with ``(A, B)`` from :meth:`PedalParams.state_space`::

    x' = [[A, B], [0, 0]] x + [B; 0] tau_motor + [0, 0, 1]' w,    E[w w'] = q_tau delta(t)

discretised exactly (ZOH, Van Loan for ``Q``) at the sensor period. Measurements::

    z = [theta_meas_rad, r dp_meas_nm]
    H = [[1, 0, 0], [0, 0, 1]]
    R = diag(sigma_enc^2 + quantum^2 / 12,  r^2 2 sigma_p^2)

(the second row only with :attr:`FilterConfig.use_pressure`; ``dp = front - back`` of two
independent sensors, hence ``2 sigma_p^2``). With :attr:`FilterConfig.pressure_bias` two more
states ``[b_nm, b_rate_nm_s]`` model the pressure sensors' linear drift (``z_2 = tau_h + b``).

Approximations (stated, not hidden): the motor torque enters as its mean over the sensor
interval held constant (ZOH); the human torque is a random walk, not the biofeedback model (the
environment's estimator does not see the indicator); predictions are projected onto the range
of motion like the plant's inelastic stops (:attr:`FilterConfig.apply_stops`), but the
covariances stay those of the linear filter; Coulomb friction and gravity, when the plant has
them, are subtracted from the input at the previous estimate.

The covariance recursion of a linear time-invariant filter does not depend on the data, so
:class:`GainSchedule` computes ``P``, ``S`` and ``K`` once per filter age (updates since the last
reset) until they converge, and :class:`BatchedKalmanFilter` applies them to any number of
episodes at once. The result equals filterpy's ``KalmanFilter`` run on the same data (test:
``tests/test_estimation.py``, 1e-9).

Multiple-model estimation
-------------------------
:class:`BatchedMMAE` runs one Kalman filter per biofeedback sub-model on the measured pressure
difference, driven by the known indicator (with each model's own dead time, fractional part
included), and weights the models by likelihood (filterpy's ``MMAEFilterBank`` recursion,
``p_i <- p_i L_i / sum_j p_j L_j``) with a probability floor so that a model can recover after a
long stretch of low likelihood. :func:`model_probabilities` returns the posterior over a session.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import scipy.linalg

from submodels.biofeedback import BiofeedbackModel
from submodels.lti import zoh_discretize
from submodels.plant import PedalParams, apply_stops
from submodels.subject import SensorNoise, SubjectModel
from workbench.errors import ConfigError, InputError

PEDAL_STATE_NAMES = ("angle_rad", "velocity_rad_s", "human_torque_nm")
BIAS_STATE_NAMES = ("pressure_bias_nm", "pressure_bias_rate_nm_s")


# ---------------------------------------------------------------------------------------
# Discretisation helpers
# ---------------------------------------------------------------------------------------
def discretize_process_noise(a: np.ndarray, qc: np.ndarray, dt_s: float) -> np.ndarray:
    """Exact discrete process-noise covariance ``Qd = int_0^dt e^{A s} Qc e^{A' s} ds`` (Van Loan).

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Continuous state matrix.
    qc : ndarray, shape (n, n)
        Continuous white-noise intensity ``G Qc G'`` [state unit^2 / s].
    dt_s : float
        Sample time [s].

    Returns
    -------
    ndarray, shape (n, n)
        Symmetric ``Qd``.
    """
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a * dt_s
    m[:n, n:] = qc * dt_s
    m[n:, n:] = a.T * dt_s
    e = scipy.linalg.expm(m)
    phi = e[n:, n:].T                      # e^{A dt}
    qd = phi @ e[:n, n:]                   # Qd = Phi * (upper-right block)
    return 0.5 * (qd + qd.T)


def delayed_zoh(a: np.ndarray, b: np.ndarray, dt_s: float, delay_s: float
                ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """ZOH discretisation of ``x' = A x + B u(t - L)`` with a fractional dead time.

    With ``L = d dt + eps`` (``0 <= eps < dt``) and ``u`` constant on each sample interval::

        x[k+1] = Ad x[k] + G0 u[k - d] + G1 u[k - d - 1]
        G0 = int_0^{dt-eps} e^{A s} ds B,   G1 = e^{A (dt-eps)} int_0^{eps} e^{A s} ds B

    (Astrom and Wittenmark, *Computer-Controlled Systems*, sec. 2.3), exact for
    piecewise-constant input.

    Returns
    -------
    ad : ndarray (n, n)
    d : int
        Whole samples of delay.
    g0, g1 : ndarray (n, m)
    """
    if delay_s < 0:
        raise ConfigError(f"delay must be >= 0, got {delay_s!r}", column="delay_s")
    d = int(math.floor(delay_s / dt_s + 1e-9))
    eps = max(0.0, delay_s - d * dt_s)
    if eps < 1e-12 * dt_s:
        eps = 0.0
    ad, _ = zoh_discretize(a, b, dt_s)
    a_rest, g0 = zoh_discretize(a, b, dt_s - eps)
    if eps > 0:
        _, g_eps = zoh_discretize(a, b, eps)
        g1 = a_rest @ g_eps
    else:
        g1 = np.zeros_like(g0)
    return ad, d, g0, g1


# ---------------------------------------------------------------------------------------
# Configuration and model
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FilterConfig:
    """Tuning of the pedal-state filter (everything else comes from the subject model).

    Attributes
    ----------
    human_torque_intensity_nm2_per_s : float
        Random-walk intensity ``q_tau`` of the human torque state [N^2 m^2 / s]: the variance of
        ``tau_h`` grows by ``q_tau dt`` per interval. Default 10: on simulated sessions with the
        default subject (indicator changed at random every 0.1 s) the human-torque RMSE is flat
        within 5 % for ``q_tau`` in 3..30 and lowest near 10 (``docs/estimation.md``);
        :func:`fit_human_torque_intensity` estimates it from a recording by maximum likelihood.
    use_pressure : bool
        Fuse the measured pressure difference as a measurement of ``tau_h`` (default True);
        False gives the encoder-only disturbance observer.
    pressure_bias : bool
        Add the pressure-drift states ``[b, b_rate]`` (default False: the SPEC's three states).
    initial_velocity_std_rad_s : float
        Standard deviation of the velocity at a reset "at rest" [rad/s].
    initial_human_torque_std_nm : float or None
        Standard deviation of ``tau_h`` at a reset [N m]; None: ``r * human_noise_n``, the
        stationary spread of the subject's force at rest.
    apply_stops : bool
        Project each prediction onto the pedal's range of motion the way the plant's inelastic
        stops act (angle clamped, motion into the stop removed; default True). Without it the
        linear model drives the estimate through a stop and the stop's reaction torque lands in
        ``tau_h``. Away from the stops the filter is the plain linear one (filterpy agreement).
    pressure_offset_std_n : float
        With ``pressure_bias``: prior standard deviation of the pressure difference's offset at a
        reset [N]. The default (1e-3) assumes sensors tared at the reset, as in the simulator;
        for untared sensors (the bundled recordings have offsets of up to 2 N per sensor) give
        their spread, and the encoder identifies the offset through the pedal dynamics while
        the pedal moves freely (not while it rests on a stop, where a large prior lets the stop's
        reaction torque leak into the offset).
    schedule_tolerance : float
        Relative change of the gain below which the covariance recursion counts as converged.
    """

    human_torque_intensity_nm2_per_s: float = 10.0
    use_pressure: bool = True
    pressure_bias: bool = False
    initial_velocity_std_rad_s: float = 0.05
    initial_human_torque_std_nm: float | None = None
    apply_stops: bool = True
    pressure_offset_std_n: float = 1e-3
    schedule_tolerance: float = 1e-13

    def __post_init__(self) -> None:
        for name in ("human_torque_intensity_nm2_per_s", "initial_velocity_std_rad_s", "schedule_tolerance",
                     "pressure_offset_std_n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"must be a finite number > 0, got {v!r}", column=f"filter.{name}")
        v = self.initial_human_torque_std_nm
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                              or v <= 0):
            raise ConfigError(f"must be a finite number > 0 or null, got {v!r}",
                              column="filter.initial_human_torque_std_nm")
        for name in ("use_pressure", "pressure_bias", "apply_stops"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"must be true or false, got {getattr(self, name)!r}", column=f"filter.{name}")
        if self.pressure_bias and not self.use_pressure:
            raise ConfigError("pressure_bias needs use_pressure", column="filter.pressure_bias")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "FilterConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown filter option(s) {sorted(unknown)} (expected {sorted(names)})",
                              column="filter")
        return cls(**data)


@dataclass(frozen=True)
class LinearGaussianModel:
    """A discrete linear-Gaussian state-space model ``x+ = F x + B u + w``, ``z = H x + v``.

    Attributes
    ----------
    F : ndarray (nx, nx)
    B : ndarray (nx, nu)
    H : ndarray (nz, nx)
    Q : ndarray (nx, nx)
        Covariance of ``w``.
    R : ndarray (nz, nz)
        Covariance of ``v``.
    P0 : ndarray (nx, nx)
        Covariance of the initial state.
    dt_s : float
        Sample time [s].
    state_names, measurement_names : tuple of str
    """

    F: np.ndarray
    B: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray
    dt_s: float
    state_names: tuple[str, ...]
    measurement_names: tuple[str, ...]

    @property
    def dim_x(self) -> int:
        return self.F.shape[0]

    @property
    def dim_z(self) -> int:
        return self.H.shape[0]

    @property
    def dim_u(self) -> int:
        return self.B.shape[1]

    def filterpy(self, x0: np.ndarray):
        """A :class:`filterpy.kalman.KalmanFilter` with this model, at ``x0`` with covariance ``P0``."""
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=self.dim_x, dim_z=self.dim_z, dim_u=self.dim_u)
        kf.F, kf.B, kf.H = self.F.copy(), self.B.copy(), self.H.copy()
        kf.Q, kf.R, kf.P = self.Q.copy(), self.R.copy(), self.P0.copy()
        kf.x = np.asarray(x0, dtype=float).reshape(self.dim_x, 1).copy()
        return kf


@dataclass(frozen=True)
class PedalFilterModel(LinearGaussianModel):
    """The pedal-state filter model of one subject at one sensor period (see module doc).

    Extra attributes
    ----------------
    lever_arm_m : float
        ``r``, to turn the measured pressure difference into a torque [m].
    plant : PedalParams
    config : FilterConfig
    """

    lever_arm_m: float = 0.1
    plant: PedalParams = field(default_factory=PedalParams)
    config: FilterConfig = field(default_factory=FilterConfig)

    @classmethod
    def from_subject(cls, subject: SubjectModel, dt_s: float,
                     config: FilterConfig | None = None) -> "PedalFilterModel":
        """Build F, B, H, Q, R, P0 from the identified plant and noise levels of ``subject``."""
        cfg = config or FilterConfig()
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"sensor period must be > 0, got {dt_s!r}", column="dt_sensor_s")
        a_p, b_p = subject.plant.state_space()          # 2x2, 2x1 from PEDAL_SS
        nb = 2 if cfg.pressure_bias else 0
        nx = 3 + nb
        a = np.zeros((nx, nx))
        a[:2, :2] = a_p                                 # pedal dynamics
        a[:2, 2:3] = b_p                                # tau_h enters like the motor torque
        if nb:
            a[3, 4] = 1.0                               # b' = b_rate (linear drift)
        b = np.zeros((nx, 1))
        b[:2] = b_p
        f, bd = zoh_discretize(a, b, dt_s)
        qc = np.zeros((nx, nx))
        qc[2, 2] = cfg.human_torque_intensity_nm2_per_s
        q = discretize_process_noise(a, qc, dt_s)
        nz = subject.noise
        r_arm = subject.lever_arm_m
        var_enc = nz.encoder_noise_rad ** 2 + nz.encoder_quantum_rad ** 2 / 12.0   # noise + quantisation
        if cfg.use_pressure:
            h = np.zeros((2, nx))
            h[0, 0] = 1.0
            h[1, 2] = 1.0
            if nb:
                h[1, 3] = 1.0
            var_p = r_arm ** 2 * 2.0 * nz.pressure_noise_n ** 2                      # front - back
            r = np.diag([var_enc, max(var_p, 1e-12)])
            znames = ("angle_rad", "pressure_torque_nm")
        else:
            h = np.zeros((1, nx))
            h[0, 0] = 1.0
            r = np.array([[var_enc]])
            znames = ("angle_rad",)
        sd_tau = cfg.initial_human_torque_std_nm
        if sd_tau is None:
            sd_tau = max(r_arm * nz.human_noise_n, 1e-3)
        p0 = np.zeros((nx, nx))
        p0[0, 0] = var_enc
        p0[1, 1] = cfg.initial_velocity_std_rad_s ** 2
        p0[2, 2] = sd_tau ** 2
        if nb:
            p0[3, 3] = (r_arm * cfg.pressure_offset_std_n) ** 2                      # sensor offset
            p0[4, 4] = max(r_arm ** 2 * 2.0 * nz.pressure_drift_n_per_s ** 2, 1e-12)
        names = PEDAL_STATE_NAMES + (BIAS_STATE_NAMES if nb else ())
        return cls(F=f, B=bd, H=h, Q=q, R=r, P0=p0, dt_s=float(dt_s), state_names=names,
                   measurement_names=znames, lever_arm_m=float(r_arm), plant=subject.plant, config=cfg)

    def initial_state(self, angle_meas_rad: np.ndarray) -> np.ndarray:
        """State at rest at the measured angle: ``[theta_meas, 0, 0, ...]``, shape (n, nx)."""
        angle = np.atleast_1d(np.asarray(angle_meas_rad, dtype=float))
        x0 = np.zeros((angle.size, self.dim_x))
        x0[:, 0] = angle
        return x0

    def measurement(self, angle_meas_rad: np.ndarray, pressure_difference_n: np.ndarray) -> np.ndarray:
        """Measurement vectors ``z`` (n, nz) from the encoder angle and the pressure difference."""
        angle = np.atleast_1d(np.asarray(angle_meas_rad, dtype=float))
        if self.dim_z == 1:
            return angle[:, None]
        dp = np.broadcast_to(np.asarray(pressure_difference_n, dtype=float), angle.shape)
        return np.stack([angle, self.lever_arm_m * dp], axis=1)

    def constrain_prior(self, x_prior: np.ndarray) -> None:
        """Apply the plant's stops to predicted states in place (when :attr:`FilterConfig.apply_stops`)."""
        if self.config.apply_stops:
            lo, hi = self.plant.angle_limits_rad
            if np.any(x_prior[:, 0] <= lo) or np.any(x_prior[:, 0] >= hi):
                th, om = x_prior[:, 0].copy(), x_prior[:, 1].copy()
                apply_stops(th, om, lo, hi)
                x_prior[:, 0], x_prior[:, 1] = th, om

    def effective_input(self, motor_torque_nm: np.ndarray, x_post: np.ndarray) -> np.ndarray:
        """Input ``u`` (n, 1): motor torque minus the plant's friction and gravity at the estimate."""
        u = np.atleast_1d(np.asarray(motor_torque_nm, dtype=float)).astype(float)
        if not self.plant.is_linear:
            u = u - self.plant.nonlinear_torque_nm(x_post[:, 0], x_post[:, 1])
        return u[:, None]


# ---------------------------------------------------------------------------------------
# Covariance recursion, computed once per filter age
# ---------------------------------------------------------------------------------------
class GainSchedule:
    """Data-independent covariance recursion of an LTI Kalman filter, indexed by filter age.

    Age 0 is the initial state (``P_post[0] = P0``); age ``k >= 1`` follows ``k`` predict/update
    cycles (filterpy's equations)::

        P_prior[k] = F P_post[k-1] F' + Q          # P = F P F' + Q
        S[k]       = H P_prior[k] H' + R           # S = H P H' + R
        K[k]       = P_prior[k] H' S^-1            # K = P H' S^-1
        P_post[k]  = (I - K H) P_prior[k] (I - K H)' + K R K'   # Joseph form

    The table grows on demand and stops at the age ``k_ss`` where the gain has converged to
    :attr:`FilterConfig.schedule_tolerance`; older filters use row ``k_ss``.
    """

    def __init__(self, model: LinearGaussianModel, tolerance: float = 1e-13, max_age: int = 200_000):
        self.model = model
        self.tolerance = float(tolerance)
        self.max_age = int(max_age)
        nx, nz = model.dim_x, model.dim_z
        self._P_prior = [model.P0.copy()]
        self._P_post = [model.P0.copy()]
        self._S = [np.full((nz, nz), np.nan)]
        self._K = [np.zeros((nx, nz))]
        self.steady_age: int | None = None
        self._freeze()

    def _freeze(self) -> None:
        self.P_prior = np.array(self._P_prior)
        self.P_post = np.array(self._P_post)
        self.S = np.array(self._S)
        self.K = np.array(self._K)
        self.S_inv = np.array([np.linalg.inv(s) if np.all(np.isfinite(s)) else np.full_like(s, np.nan)
                               for s in self._S])
        self.log_det_2pi_S = np.array([np.linalg.slogdet(2 * np.pi * s)[1] if np.all(np.isfinite(s)) else np.nan
                                       for s in self._S])

    def extend(self, age: int) -> None:
        """Make rows up to ``age`` available (or up to convergence)."""
        if self.steady_age is not None or age < len(self._K):
            return
        m = self.model
        F, H, Q, R = m.F, m.H, m.Q, m.R
        eye = np.eye(m.dim_x)
        target = min(max(age, 2 * len(self._K)), self.max_age)
        while len(self._K) <= target:
            p = self._P_post[-1]
            p_prior = F @ p @ F.T + Q                  # P = F P F' + Q
            s = H @ p_prior @ H.T + R                  # S = H P H' + R
            k = p_prior @ H.T @ np.linalg.inv(s)       # K = P H' S^-1
            i_kh = eye - k @ H
            p_post = i_kh @ p_prior @ i_kh.T + k @ R @ k.T   # P = (I-KH) P (I-KH)' + K R K'
            k_prev = self._K[-1]
            self._P_prior.append(p_prior)
            self._S.append(s)
            self._K.append(k)
            self._P_post.append(p_post)
            n = len(self._K) - 1
            if n > 2 and np.max(np.abs(k - k_prev)) <= self.tolerance * max(np.max(np.abs(k)), 1e-300):
                self.steady_age = n
                break
        self._freeze()

    def rows(self, age: np.ndarray) -> np.ndarray:
        """Row indices for filter ages ``age`` (extending the table if needed)."""
        age = np.asarray(age, dtype=np.int64)
        if age.size:
            self.extend(int(age.max()))
        last = len(self.K) - 1
        return np.minimum(age, last)


# ---------------------------------------------------------------------------------------
# Batched filter
# ---------------------------------------------------------------------------------------
class BatchedKalmanFilter:
    """A linear Kalman filter run for ``n`` independent episodes at once.

    Parameters
    ----------
    model : LinearGaussianModel
    tolerance : float
        Convergence tolerance of the :class:`GainSchedule`.
    constrain_prior : callable, optional
        ``f(x_prior)`` modifying the predicted states in place before the update (the
        covariances are left as they are); None gives the plain linear filter.

    Attributes
    ----------
    x : ndarray (n, nx)
        Posterior state of each episode.
    age : ndarray of int (n,)
        Predict/update cycles since each episode's last reset.
    log_likelihood : ndarray (n,)
        Log-likelihood of each episode's last measurement (computed on access).
    """

    def __init__(self, model: LinearGaussianModel, tolerance: float = 1e-13, constrain_prior=None):
        self.model = model
        self.schedule = GainSchedule(model, tolerance)
        #: optional in-place projection of the predicted states (e.g. mechanical stops); None: linear filter
        self.constrain_prior = constrain_prior
        self.reset(1)

    def reset(self, n: int, x0: np.ndarray | None = None) -> None:
        """Allocate ``n`` episodes at ``x0`` (n, nx) (default zeros), covariance ``P0``."""
        self.n = int(n)
        self.x = np.zeros((self.n, self.model.dim_x)) if x0 is None else np.array(x0, dtype=float).reshape(
            self.n, self.model.dim_x)
        self.x_prior = self.x.copy()
        self.age = np.zeros(self.n, dtype=np.int64)
        self._age_lo = self._age_hi = 0                  # bounds of ``age`` (fast path: one gain for all)
        self.innovation = np.zeros((self.n, self.model.dim_z))
        self._rows: np.ndarray | int = 0
        self._Ft = np.ascontiguousarray(self.model.F.T)
        self._Bt = np.ascontiguousarray(self.model.B.T)
        self._Ht = np.ascontiguousarray(self.model.H.T)

    def reset_envs(self, mask: np.ndarray, x0: np.ndarray) -> None:
        """Restart the episodes where ``mask`` is true at the rows of ``x0`` (n, nx); others untouched."""
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            return
        self.x[mask] = np.asarray(x0, dtype=float)[mask]
        self.age[mask] = 0
        self._age_lo = 0
        self._age_hi = int(self.age.max())

    def step(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """One predict/update cycle for every episode; returns the posterior ``x`` (n, nx).

        Parameters
        ----------
        u : ndarray (n, nu)
            Input held over the interval that ends at this measurement.
        z : ndarray (n, nz)
            Measurement at the end of the interval.
        """
        sched = self.schedule
        self.x_prior = self.x @ self._Ft + u @ self._Bt                 # x = F x + B u
        if self.constrain_prior is not None:
            self.constrain_prior(self.x_prior)
        self.age += 1
        self._age_lo += 1
        self._age_hi += 1
        if sched.steady_age is None and self._age_hi >= len(sched.K):
            sched.extend(self._age_hi)
        last = len(sched.K) - 1
        y = z - self.x_prior @ self._Ht                                 # y = z - H x
        if min(self._age_lo, last) == min(self._age_hi, last):         # one gain for every episode
            r = min(self._age_lo, last)
            self.x = self.x_prior + y @ sched.K[r].T                    # x = x + K y
            self._rows = r
        else:
            rows = np.minimum(self.age, last)
            self.x = self.x_prior + np.einsum("nij,nj->ni", sched.K[rows], y)   # x = x + K y
            self._rows = rows
        self.innovation = y
        return self.x

    @property
    def log_likelihood(self) -> np.ndarray:
        """Log-likelihood ``log N(y; 0, S)`` of each episode's last measurement, shape (n,)."""
        sched, y, rows = self.schedule, self.innovation, self._rows
        if isinstance(rows, (int, np.integer)):
            maha = np.einsum("ni,ij,nj->n", y, sched.S_inv[rows], y)
        else:
            maha = np.einsum("ni,nij,nj->n", y, sched.S_inv[rows], y)
        return -0.5 * (maha + sched.log_det_2pi_S[rows])

    def covariance(self) -> np.ndarray:
        """Posterior covariance of each episode, shape (n, nx, nx)."""
        return self.schedule.P_post[self.schedule.rows(self.age)]

    def std(self) -> np.ndarray:
        """Posterior standard deviation of each state, shape (n, nx)."""
        p = self.schedule.P_post[self.schedule.rows(self.age)]
        return np.sqrt(np.maximum(np.diagonal(p, axis1=1, axis2=2), 0.0))


class KalmanEstimator:
    """The pedal-state Kalman filter behind :mod:`rl.estimators`' interface (name ``"kalman"``).

    Parameters
    ----------
    subject : SubjectModel
        Supplies the plant, the lever arm and the noise levels.
    dt_s : float
        Sensor period [s].
    config : FilterConfig, optional

    Notes
    -----
    ``update`` is called once per sensor sample with the encoder angle, the mean motor torque
    over the interval that just ended and the measured pressure difference; it runs one
    predict/update cycle and returns ``(angle_rad, velocity_rad_s, human_torque_nm)``.
    """

    def __init__(self, subject: SubjectModel, dt_s: float, config: FilterConfig | None = None):
        self.model = PedalFilterModel.from_subject(subject, dt_s, config)
        self.filter = BatchedKalmanFilter(self.model, self.model.config.schedule_tolerance,
                                          constrain_prior=self.model.constrain_prior)
        self.reset(1)

    def reset(self, n: int) -> None:
        self.filter.reset(n)
        self._z = np.zeros((n, self.model.dim_z))
        self._u = np.zeros((n, 1))

    def reset_envs(self, mask: np.ndarray, angle_meas_rad: np.ndarray) -> None:
        angle = np.broadcast_to(np.asarray(angle_meas_rad, dtype=float), (self.filter.n,))
        self.filter.reset_envs(mask, self.model.initial_state(angle))

    def update(self, angle_meas_rad, motor_torque_nm, pressure_difference_n):
        f, m = self.filter, self.model
        n = f.n
        z = self._z
        z[:, 0] = angle_meas_rad
        if m.dim_z > 1:
            np.multiply(pressure_difference_n, m.lever_arm_m, out=z[:, 1])
        u = self._u
        u[:, 0] = motor_torque_nm
        if not m.plant.is_linear:
            u[:, 0] -= m.plant.nonlinear_torque_nm(f.x[:, 0], f.x[:, 1])
        x = f.step(u, z)
        return x[:, 0].copy(), x[:, 1].copy(), x[:, 2].copy()

    def std(self) -> np.ndarray:
        """Posterior standard deviations ``(n, nx)`` of the last update."""
        return self.filter.std()


# ---------------------------------------------------------------------------------------
# Offline: filter a whole log, then smooth it
# ---------------------------------------------------------------------------------------
@dataclass
class FilterTrace:
    """A filtered log: priors, posteriors and innovations at every sensor sample.

    Row 0 is the initialisation (at rest at the first measured angle), rows ``k >= 1`` follow
    one predict/update cycle each. Shapes: ``x_*`` (T, nx), ``P_*`` (T, nx, nx).
    """

    model: LinearGaussianModel
    time_s: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    x_post: np.ndarray
    P_post: np.ndarray
    log_likelihood: np.ndarray

    def std(self) -> np.ndarray:
        """Posterior standard deviations (T, nx)."""
        return np.sqrt(np.maximum(np.diagonal(self.P_post, axis1=1, axis2=2), 0.0))

    def smooth(self) -> "SmootherTrace":
        """Rauch-Tung-Striebel smoothing of this trace (:func:`rts_smooth`)."""
        x, p = rts_smooth(self.model.F, self.x_prior, self.P_prior, self.x_post, self.P_post)
        return SmootherTrace(self.model, self.time_s, x, p)


@dataclass
class SmootherTrace:
    """Smoothed states ``x`` (T, nx) and covariances ``P`` (T, nx, nx)."""

    model: LinearGaussianModel
    time_s: np.ndarray
    x: np.ndarray
    P: np.ndarray

    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diagonal(self.P, axis1=1, axis2=2), 0.0))


def filter_log(model: PedalFilterModel, angle_meas_rad: np.ndarray, motor_torque_nm: np.ndarray,
               pressure_difference_n: np.ndarray, time_s: np.ndarray | None = None) -> FilterTrace:
    """Run the pedal filter over one logged session.

    Parameters
    ----------
    model : PedalFilterModel
    angle_meas_rad : ndarray (T,)
        Encoder angle at each sensor sample [rad].
    motor_torque_nm : ndarray (T,)
        Motor torque applied over the interval *ending* at each sample [N m] (entry 0 unused).
        A log that holds the command issued *at* each sample is shifted by one by the caller.
    pressure_difference_n : ndarray (T,)
        Measured ``front - back`` at each sample [N].
    time_s : ndarray (T,), optional

    Returns
    -------
    FilterTrace
    """
    angle = np.asarray(angle_meas_rad, dtype=float)
    tau = np.asarray(motor_torque_nm, dtype=float)
    dp = np.asarray(pressure_difference_n, dtype=float)
    if angle.ndim != 1 or tau.shape != angle.shape or dp.shape != angle.shape or angle.size < 2:
        raise InputError(f"need equal-length 1-D series of at least 2 samples, got shapes "
                         f"{angle.shape}, {tau.shape}, {dp.shape}")
    n_t = angle.size
    kf = BatchedKalmanFilter(model, model.config.schedule_tolerance, constrain_prior=model.constrain_prior)
    kf.reset(1, model.initial_state(angle[:1]))
    nx = model.dim_x
    x_prior = np.empty((n_t, nx))
    x_post = np.empty((n_t, nx))
    ll = np.zeros(n_t)
    x_prior[0] = x_post[0] = kf.x[0]
    z_all = model.measurement(angle, dp)
    for k in range(1, n_t):
        u = model.effective_input(tau[k:k + 1], kf.x)
        kf.step(u, z_all[k:k + 1])
        x_prior[k] = kf.x_prior[0]
        x_post[k] = kf.x[0]
        ll[k] = kf.log_likelihood[0]
    rows = kf.schedule.rows(np.arange(n_t))
    t = np.arange(n_t) * model.dt_s if time_s is None else np.asarray(time_s, dtype=float)
    return FilterTrace(model, t, x_prior, kf.schedule.P_prior[rows], x_post, kf.schedule.P_post[rows], ll)


def rts_smooth(F: np.ndarray, x_prior: np.ndarray, P_prior: np.ndarray, x_post: np.ndarray,
               P_post: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel fixed-interval smoother over a filtered trace.

    Backwards from the last sample, with the filter's own priors (so known inputs are handled)::

        C_k   = P_post[k] F' P_prior[k+1]^-1
        xs[k] = x_post[k] + C_k (xs[k+1] - x_prior[k+1])
        Ps[k] = P_post[k] + C_k (Ps[k+1] - P_prior[k+1]) C_k'

    Parameters
    ----------
    F : ndarray (nx, nx)
    x_prior, x_post : ndarray (T, nx)
    P_prior, P_post : ndarray (T, nx, nx)

    Returns
    -------
    xs : ndarray (T, nx)
    Ps : ndarray (T, nx, nx)
    """
    xs = np.array(x_post, dtype=float, copy=True)
    ps = np.array(P_post, dtype=float, copy=True)
    for k in range(xs.shape[0] - 2, -1, -1):
        c = P_post[k] @ F.T @ np.linalg.inv(P_prior[k + 1])           # C = P F' Pp^-1
        xs[k] = x_post[k] + c @ (xs[k + 1] - x_prior[k + 1])          # x = x + C (xs - x_prior)
        ps[k] = P_post[k] + c @ (ps[k + 1] - P_prior[k + 1]) @ c.T    # P = P + C (Ps - Pp) C'
    return xs, ps


def fit_human_torque_intensity(subject: SubjectModel, dt_s: float, angle_meas_rad: np.ndarray,
                               motor_torque_nm: np.ndarray, pressure_difference_n: np.ndarray,
                               config: FilterConfig | None = None,
                               bounds_nm2_per_s: tuple[float, float] = (1e-2, 1e4)) -> float:
    """Maximum-likelihood random-walk intensity ``q_tau`` [N^2 m^2/s] of the human torque on a log.

    Maximises the filter's innovation log-likelihood ``sum_k log N(y_k; 0, S_k)`` over
    ``log q_tau`` (bounded scalar search). Uses the same series conventions as :func:`filter_log`.
    """
    from scipy.optimize import minimize_scalar

    cfg = config or FilterConfig()

    def nll(log_q: float) -> float:
        c = dataclasses.replace(cfg, human_torque_intensity_nm2_per_s=float(math.exp(log_q)))
        tr = filter_log(PedalFilterModel.from_subject(subject, dt_s, c), angle_meas_rad, motor_torque_nm,
                        pressure_difference_n)
        return -float(np.sum(tr.log_likelihood[1:]))

    lo, hi = (math.log(b) for b in bounds_nm2_per_s)
    res = minimize_scalar(nll, bounds=(lo, hi), method="bounded", options={"xatol": 0.02})
    return float(math.exp(res.x))


# ---------------------------------------------------------------------------------------
# Multiple-model estimation over a bank of biofeedback sub-models
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BiofeedbackFilterModel(LinearGaussianModel):
    """Kalman model of one biofeedback sub-model observed through the pressure sensors.

    State ``[xb0, xb1, h_n, b_n, b_rate_n_s]``: the sub-model's two states (``dp = xb0``), the
    subject's coloured force variability ``h`` (first order, exact at the sensor period), and the
    pressure sensors' linear drift. Input: the indicator window ``[v_{k-1}, v_{k-2}, ...]`` (the
    newest entry is the indicator shown over the interval that just ended); ``B`` places the
    sub-model's delayed ZOH columns at its dead time. Measurement ``dp_meas = xb0 + h + b``.
    """

    delay_samples: int = 0


def biofeedback_filter_model(model: BiofeedbackModel, noise: SensorNoise, dt_s: float, window: int,
                             pressure_bias: bool = True) -> BiofeedbackFilterModel:
    """Build the :class:`BiofeedbackFilterModel` of ``model`` with an indicator window of ``window`` samples."""
    a, b, c = model.state_space()
    if not np.allclose(c, [[1.0, 0.0]]):
        raise ConfigError("biofeedback models must output their first state", column="biofeedback")
    ad, d, g0, g1 = delayed_zoh(a, b, dt_s, model.delay_s)
    if d + 2 > window:
        raise ConfigError(f"indicator window {window} too short for a delay of {d} samples", column="window")
    nb = 2 if pressure_bias else 0
    nx = 3 + nb
    f = np.zeros((nx, nx))
    f[:2, :2] = ad
    a_h = math.exp(-dt_s / noise.human_noise_time_constant_s)
    f[2, 2] = a_h                                                   # h+ = a h + w
    if nb:
        f[3, 3] = f[4, 4] = 1.0
        f[3, 4] = dt_s                                              # b+ = b + dt b_rate
    bw = np.zeros((nx, window))
    bw[:2, d] = g0[:, 0]
    bw[:2, d + 1] = g1[:, 0]
    q = np.zeros((nx, nx))
    q[2, 2] = max(noise.human_noise_n ** 2 * (1.0 - a_h * a_h), 1e-12)
    h = np.zeros((1, nx))
    h[0, 0] = 1.0
    h[0, 2] = 1.0
    if nb:
        h[0, 3] = 1.0
    r = np.array([[max(2.0 * noise.pressure_noise_n ** 2, 1e-12)]])
    p0 = np.zeros((nx, nx))
    p0[0, 0] = p0[1, 1] = 1e-6                                      # at rest
    p0[2, 2] = max(noise.human_noise_n ** 2, 1e-12)
    if nb:
        p0[3, 3] = 1e-6
        p0[4, 4] = max(2.0 * noise.pressure_drift_n_per_s ** 2, 1e-12)
    names = ("xb0_n", "xb1", "human_noise_n") + (("pressure_bias_n", "pressure_bias_rate_n_s") if nb else ())
    return BiofeedbackFilterModel(F=f, B=bw, H=h, Q=q, R=r, P0=p0, dt_s=float(dt_s), state_names=names,
                                  measurement_names=("pressure_difference_n",), delay_samples=d)


class BatchedMMAE:
    """Posterior probabilities of a bank of biofeedback sub-models, batched over episodes.

    Parameters
    ----------
    models : sequence of FOPDT or SOPDT
        The bank (e.g. sub-models for levels of incapacity).
    noise : SensorNoise
        Pressure-sensor and human-variability levels.
    dt_s : float
        Sensor period [s].
    floor : float, default 1e-3
        Lower bound on every probability: after each update ``p <- floor + (1 - M floor) p``
        (a mixture with the uniform distribution, which keeps the sum 1), so a model can regain
        weight after a long stretch of low likelihood. 0 gives filterpy's plain recursion.
    prior : sequence of float, optional
        Initial probabilities (default uniform).
    pressure_bias : bool, default True
        Model the pressure sensors' drift.

    Notes
    -----
    Online use (the environment's optional observation): ``reset(n)``, ``reset_envs(mask)``, then
    once per sensor sample ``update(indicator, pressure_difference_n)`` with the indicator shown
    over the interval that just ended; it returns the probabilities, shape (n, M).
    """

    def __init__(self, models: Sequence[BiofeedbackModel], noise: SensorNoise, dt_s: float, *,
                 floor: float = 1e-3, prior: Sequence[float] | None = None, pressure_bias: bool = True):
        if len(models) < 1:
            raise ConfigError("the model bank is empty", column="models")
        m = len(models)
        if not (0.0 <= floor < 1.0 / m):
            raise ConfigError(f"probability floor must be in [0, 1/{m}), got {floor!r}", column="floor")
        p = np.full(m, 1.0 / m) if prior is None else np.asarray(prior, dtype=float)
        if p.shape != (m,) or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
            raise ConfigError("prior must be M non-negative numbers summing to 1", column="prior")
        self.floor = float(floor)
        self.prior = p
        max_d = max(int(math.floor(md.delay_s / dt_s + 1e-9)) for md in models)
        self.window = max_d + 2
        self.models = tuple(biofeedback_filter_model(md, noise, dt_s, self.window, pressure_bias) for md in models)
        self.filters = [BatchedKalmanFilter(fm) for fm in self.models]
        self.reset(1)

    def reset(self, n: int) -> None:
        self.n = int(n)
        for f in self.filters:
            f.reset(self.n)
        self.v_window = np.zeros((self.n, self.window))
        self.probabilities = np.tile(self.prior, (self.n, 1))

    def reset_envs(self, mask: np.ndarray) -> None:
        """Restart the masked episodes at rest with the prior probabilities."""
        mask = np.asarray(mask, dtype=bool)
        for f in self.filters:
            f.reset_envs(mask, np.zeros((self.n, f.model.dim_x)))
        self.v_window[mask] = 0.0
        self.probabilities[mask] = self.prior

    def update(self, indicator: np.ndarray, pressure_difference_n: np.ndarray) -> np.ndarray:
        """One sensor sample; returns the posterior probabilities (n, M)."""
        v = np.broadcast_to(np.asarray(indicator, dtype=float), (self.n,))
        self.v_window[:, 1:] = self.v_window[:, :-1]
        self.v_window[:, 0] = v
        z = np.broadcast_to(np.asarray(pressure_difference_n, dtype=float), (self.n,))[:, None]
        ll = np.empty((self.n, len(self.filters)))
        for i, f in enumerate(self.filters):
            f.step(self.v_window, z)
            ll[:, i] = f.log_likelihood
        # p_i <- p_i L_i / sum_j p_j L_j   (in logs, shifted for range)
        logp = np.log(np.maximum(self.probabilities, 1e-300)) + ll
        logp -= logp.max(axis=1, keepdims=True)
        p = np.exp(logp)
        p /= p.sum(axis=1, keepdims=True)
        if self.floor > 0:
            p = self.floor + (1.0 - p.shape[1] * self.floor) * p   # p_i >= floor, sum p = 1
        self.probabilities = p
        return p.copy()

    def states(self) -> np.ndarray:
        """Posterior state of every sub-model filter, shape (n, M, nx)."""
        return np.stack([f.x for f in self.filters], axis=1)


@dataclass
class ModelProbabilities:
    """Posterior probability of each biofeedback sub-model over a session.

    Attributes
    ----------
    time_s : ndarray (T,)
    probabilities : ndarray (T, M)
        Row 0 is the prior.
    names : tuple of str
    floor : float
    """

    time_s: np.ndarray
    probabilities: np.ndarray
    names: tuple[str, ...]
    floor: float

    @property
    def most_probable(self) -> np.ndarray:
        """Index of the most probable sub-model at each sample."""
        return np.argmax(self.probabilities, axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(self.names), "floor": self.floor, "time_s": self.time_s.tolist(),
                "probabilities": self.probabilities.tolist()}

    def plot(self, ax=None):
        """Stacked probability traces (matplotlib); returns the axes."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(8, 3))
        ax.stackplot(self.time_s, self.probabilities.T, labels=self.names)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("posterior probability")
        ax.set_ylim(0, 1)
        ax.legend(loc="upper right", fontsize="small")
        return ax


def model_probabilities(models: Sequence[BiofeedbackModel], indicator: np.ndarray,
                        pressure_difference_n: np.ndarray, dt_s: float, noise: SensorNoise, *,
                        floor: float = 1e-3, names: Sequence[str] | None = None,
                        prior: Sequence[float] | None = None, pressure_bias: bool = True) -> ModelProbabilities:
    """Posterior probability of each sub-model over a session (for reports).

    Parameters
    ----------
    models : sequence of FOPDT or SOPDT
    indicator : ndarray (T,)
        Indicator shown from each sample on (a recording's ``vr_indicator`` column).
    pressure_difference_n : ndarray (T,)
        Measured ``front - back`` [N].
    dt_s : float
        Sample period [s].
    noise : SensorNoise
    floor, prior, pressure_bias
        As :class:`BatchedMMAE`.
    names : sequence of str, optional
        Labels for the models (default ``model 0``, ...).

    Returns
    -------
    ModelProbabilities
        The session is assumed to start at rest; sample ``k >= 1`` is processed with the indicator
        of sample ``k - 1`` (shown over the interval that ends at ``k``).
    """
    v = np.asarray(indicator, dtype=float)
    dp = np.asarray(pressure_difference_n, dtype=float)
    if v.ndim != 1 or v.shape != dp.shape or v.size < 2:
        raise InputError(f"indicator and pressure difference must be equal-length 1-D series, got {v.shape}, "
                         f"{dp.shape}")
    bank = BatchedMMAE(models, noise, dt_s, floor=floor, prior=prior, pressure_bias=pressure_bias)
    bank.reset(1)
    out = np.empty((v.size, len(models)))
    out[0] = bank.probabilities[0]
    for k in range(1, v.size):
        out[k] = bank.update(v[k - 1:k], dp[k:k + 1])[0]
    labels = tuple(names) if names is not None else tuple(f"model {i}" for i in range(len(models)))
    if len(labels) != len(models):
        raise ConfigError("one name per model", column="names")
    return ModelProbabilities(np.arange(v.size) * dt_s, out, labels, float(floor))
