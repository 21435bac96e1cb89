"""Offline estimation over a whole log: filtering, RTS smoothing and the human-torque intensity fit."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from submodels.errors import InputError
from submodels.estimation.kalman import BatchedKalmanFilter
from submodels.estimation.model import (
    FilterConfig,
    LinearGaussianModel,
    PedalFilterModel,
)
from submodels.subject import SubjectModel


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
    from scipy.optimize import minimize_scalar     # scipy.optimize: a sixth of a second's import

    cfg = config or FilterConfig()

    def nll(log_q: float) -> float:
        c = dataclasses.replace(cfg, human_torque_intensity_nm2_per_s=float(math.exp(log_q)))
        tr = filter_log(PedalFilterModel.from_subject(subject, dt_s, c), angle_meas_rad, motor_torque_nm,
                        pressure_difference_n)
        return -float(np.sum(tr.log_likelihood[1:]))

    lo, hi = (math.log(b) for b in bounds_nm2_per_s)
    res = minimize_scalar(nll, bounds=(lo, hi), method="bounded", options={"xatol": 0.02})
    return float(math.exp(res.x))
