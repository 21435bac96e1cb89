"""Linear-Gaussian models the Kalman filters run on: the pedal disturbance observer and its configuration."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from submodels.errors import ConfigError
from submodels.estimation.discretize import discretize_process_noise
from submodels.lti import zoh_discretize
from submodels.plant import PedalParams, apply_stops
from submodels.subject import SubjectModel

PEDAL_STATE_NAMES = ("angle_rad", "velocity_rad_s", "human_torque_nm")
BIAS_STATE_NAMES = ("pressure_bias_nm", "pressure_bias_rate_nm_s")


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
        from filterpy.kalman import KalmanFilter      # filterpy imports scipy.stats (half a second)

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
