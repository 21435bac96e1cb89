"""The batched pedal-state Kalman filter: a gain schedule computed once per filter age, applied to many episodes."""

from __future__ import annotations

import numpy as np

from submodels.estimation.model import (
    FilterConfig,
    LinearGaussianModel,
    PedalFilterModel,
)
from submodels.subject import SubjectModel


def kalman_predict(x, bu, f, x_prior) -> None:
    """Kalman prediction ``x_prior = F x + B u``, written into ``x_prior``.

    The state is indexed on its first axis: ``x[j]`` is state ``j``, an array of episodes in the
    numpy filter (:meth:`BatchedKalmanFilter.step` passes ``x.T``) or a scalar in the compiled
    simulator (:mod:`rl.kernel`, one episode at a time). Arithmetic only; zero entries of ``F``
    are skipped (adding ``0 x`` changes nothing).

    Parameters
    ----------
    x : ndarray (nx, ...)
        Posterior state.
    bu : ndarray (nx, ...)
        Input term ``B u``.
    f : ndarray (nx, nx)
        State transition ``F``.
    x_prior : ndarray (nx, ...)
        Output: the predicted state.
    """
    for i in range(f.shape[0]):
        acc = f[i, 0] * x[0]
        for j in range(1, f.shape[1]):
            if f[i, j] != 0.0:
                acc = acc + f[i, j] * x[j]
        x_prior[i] = acc + bu[i]


def kalman_correct(x_prior, z, h, k, x_post, innovation) -> None:
    """Kalman update ``y = z - H x_prior``, ``x_post = x_prior + K y``, written into ``x_post`` and ``innovation``.

    Indexing as :func:`kalman_predict` (first axis: state or measurement component).

    Parameters
    ----------
    x_prior : ndarray (nx, ...)
    z : ndarray (nz, ...)
        Measurement.
    h : ndarray (nz, nx)
        Measurement matrix (zero entries skipped).
    k : ndarray (nx, nz) or (nx, nz, n)
        Gain, one for all or one per episode (last axis).
    x_post : ndarray (nx, ...)
        Output: the posterior state.
    innovation : ndarray (nz, ...)
        Output: ``y``.
    """
    for m in range(h.shape[0]):
        acc = h[m, 0] * x_prior[0]
        for j in range(1, h.shape[1]):
            if h[m, j] != 0.0:
                acc = acc + h[m, j] * x_prior[j]
        innovation[m] = z[m] - acc
    for i in range(h.shape[1]):
        acc = k[i, 0] * innovation[0]
        for m in range(1, h.shape[0]):
            acc = acc + k[i, m] * innovation[m]
        x_post[i] = x_prior[i] + acc


#: :meth:`GainSchedule.shared`'s schedules, by model and tolerance (at most ``_SHARED_SCHEDULES_MAX``)
_SHARED_SCHEDULES: dict[tuple, "GainSchedule"] = {}
_SHARED_SCHEDULES_MAX = 64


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
        self.P_prior = self.P_post = self.S = self.K = self.S_inv = self.log_det_2pi_S = None
        self._freeze()

    @classmethod
    def shared(cls, model: LinearGaussianModel, tolerance: float = 1e-13) -> "GainSchedule":
        """The process's one schedule of ``model`` (its matrices, by value) and ``tolerance``.

        The recursion depends on the model alone, so every filter of the same model (each new
        simulator, evaluation or session of a study) extends and reads one table instead of
        growing its own from age 0. Filters only read the table and extend it; rows never change.
        """
        arrays = (np.asarray(a, dtype=float) for a in (model.F, model.H, model.Q, model.R, model.P0))
        key = (float(tolerance), *((a.shape, a.tobytes()) for a in arrays))
        sched = _SHARED_SCHEDULES.get(key)
        if sched is None:
            if len(_SHARED_SCHEDULES) >= _SHARED_SCHEDULES_MAX:     # a long session of many models: start over
                _SHARED_SCHEDULES.clear()
            sched = _SHARED_SCHEDULES[key] = cls(model, tolerance)
        return sched

    def _freeze(self) -> None:
        """The tables as arrays: the rows added since the last call appended (the recursion's lists keep them all)."""
        done = 0 if self.K is None else len(self.K)
        if done == len(self._K):
            return
        new_s = np.array(self._S[done:])
        finite = np.all(np.isfinite(new_s), axis=(1, 2))
        s_inv = np.full_like(new_s, np.nan)
        log_det = np.full(len(new_s), np.nan)
        if finite.any():
            s_inv[finite] = np.linalg.inv(new_s[finite])
            log_det[finite] = np.linalg.slogdet(2 * np.pi * new_s[finite])[1]
        parts = ((np.array(self._P_prior[done:]), "P_prior"), (np.array(self._P_post[done:]), "P_post"),
                 (new_s, "S"), (np.array(self._K[done:]), "K"), (s_inv, "S_inv"), (log_det, "log_det_2pi_S"))
        for rows, name in parts:
            old = getattr(self, name)
            setattr(self, name, rows if old is None else np.concatenate([old, rows]))

    def extend(self, age: int) -> None:
        """Make rows up to ``age`` available (or up to convergence, or to ``max_age``)."""
        if self.steady_age is not None or age < len(self._K) or len(self._K) > self.max_age:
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
        self.schedule = GainSchedule.shared(model, tolerance)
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
        self._Bt = np.ascontiguousarray(self.model.B.T)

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
        n, nx = self.x.shape
        self.x_prior = np.empty((n, nx))
        kalman_predict(self.x.T, (u @ self._Bt).T, self.model.F, self.x_prior.T)      # x = F x + B u
        if self.constrain_prior is not None:
            self.constrain_prior(self.x_prior)
        self.age += 1
        self._age_lo += 1
        self._age_hi += 1
        if sched.steady_age is None and self._age_hi >= len(sched.K):
            sched.extend(self._age_hi)
        last = len(sched.K) - 1
        if min(self._age_lo, last) == min(self._age_hi, last):         # one gain for every episode
            self._rows = min(self._age_lo, last)
            gain = sched.K[self._rows]
        else:
            self._rows = np.minimum(self.age, last)
            gain = np.moveaxis(sched.K[self._rows], 0, -1)             # (nx, nz, n)
        self.x = np.empty((n, nx))
        self.innovation = np.empty((n, self.model.dim_z))
        kalman_correct(self.x_prior.T, np.asarray(z, dtype=float).T, self.model.H, gain, self.x.T,
                       self.innovation.T)                              # y = z - H x, x = x + K y
        return self.x

    def gains_for(self, n_updates: int) -> np.ndarray:
        """The gain schedule's rows ``K`` (L, nx, nz), covering the next ``n_updates`` cycles of every episode (row
        ``age`` for a filter of that age, the last row from there on): what code that advances the filter itself (the
        compiled simulator, :mod:`rl.kernel`) reads; then :meth:`advanced`."""
        sched = self.schedule
        if sched.steady_age is None and self._age_hi + n_updates >= len(sched.K):
            sched.extend(self._age_hi + n_updates)
        if not self.x_prior.flags.c_contiguous:
            self.x_prior = np.ascontiguousarray(self.x_prior)
        return sched.K

    def advanced(self, n_updates: int) -> None:
        """Account for ``n_updates`` predict/update cycles made on :attr:`x`, :attr:`x_prior`, :attr:`innovation`
        and :attr:`age` by other code (the ages' bounds and the rows :attr:`log_likelihood` reads)."""
        self._age_lo += n_updates
        self._age_hi += n_updates
        last = len(self.schedule.K) - 1
        lo, hi = min(self._age_lo, last), min(self._age_hi, last)
        self._rows = lo if lo == hi else np.minimum(self.age, last)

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
    """The pedal-state Kalman filter behind :mod:`submodels.estimation.observers`' interface (name ``"kalman"``).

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
