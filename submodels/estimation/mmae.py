"""Multiple-model estimation (MMAE) over a bank of biofeedback sub-models."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from submodels.biofeedback import BiofeedbackModel
from submodels.errors import ConfigError, InputError
from submodels.estimation.discretize import delayed_zoh
from submodels.estimation.kalman import BatchedKalmanFilter
from submodels.estimation.model import LinearGaussianModel
from submodels.subject import SensorNoise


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


def mmae_step(probabilities, innovation, s_inv, log_det_2pi_s, floor, out) -> None:
    """One Bayes step of the multiple-model estimator after a scalar measurement, written into ``out``.

    ``p_i <- p_i N(y_i; 0, S_i) / sum_j p_j N(y_j; 0, S_j)`` (in logs, shifted for range), then
    ``p_i <- floor + (1 - M floor) p_i``. Model ``i`` on the first axis of every argument: arrays of
    episodes in :meth:`BatchedMMAE.update`, scalars in the compiled simulator (:mod:`rl.kernel`);
    ``out`` may be ``probabilities``.

    Parameters
    ----------
    probabilities : (M, ...)
        Prior probabilities.
    innovation, s_inv, log_det_2pi_s : (M, ...)
        Each model's innovation ``y``, ``1 / S`` and ``log(2 pi S)``.
    floor : float
    out : (M, ...)
        Output: the posterior probabilities.
    """
    m = len(out)
    for i in range(m):
        out[i] = np.log(np.maximum(probabilities[i], 1e-300)) - 0.5 * (innovation[i] * s_inv[i] * innovation[i]
                                                                         + log_det_2pi_s[i])
    top = out[0] + 0.0
    for i in range(1, m):
        top = np.maximum(top, out[i])
    total = 0.0
    for i in range(m):
        out[i] = np.exp(out[i] - top)
        total = total + out[i]
    for i in range(m):
        out[i] = floor + (1.0 - m * floor) * (out[i] / total)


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
        y, s_inv, log_det = [], [], []
        for f in self.filters:
            f.step(self.v_window, z)
            y.append(f.innovation[:, 0])
            s_inv.append(f.schedule.S_inv[f._rows, 0, 0])
            log_det.append(f.schedule.log_det_2pi_S[f._rows])
        p = np.empty((len(self.filters), self.n))
        mmae_step(self.probabilities.T, y, s_inv, log_det, self.floor, p)
        self.probabilities = np.ascontiguousarray(p.T)
        return self.probabilities.copy()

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
