"""Biofeedback sub-models: visual indicator ``v`` -> pressure difference ``dp = front - back`` [N].

Two structures, each declared once as CasADi functions and consumed by identification
(continuous time), simulation and the RL environment (exact ZOH discretisation):

* FOPDT ``G(s) = K e^{-L s} / (tau s + 1)``;
* SOPDT ``G(s) = K wn^2 e^{-L s} / (s^2 + 2 zeta wn s + wn^2)``.

Both are written as a two-state model ``x' = A x + B v(t - L)``, ``dp = C x`` (the FOPDT
uses the first state only), so every consumer handles them with one code path.

Published ranges that bound the parameters (SPEC section 1): reaction delay 0.12-0.3 s
(visual tracking delay 124-220 ms, Loram et al. 2009), force-control bandwidth about
1.8 Hz (Kudzia et al. 2022; time constant about 0.09 s).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, Union

import casadi as ca
import numpy as np

from submodels.errors import ConfigError
from submodels.io import is_finite_number
from submodels.lti import casadi_dm_to_numpy, zoh_discretize

# ---------------------------------------------------------------------------------------
# The models, declared once.
# ---------------------------------------------------------------------------------------
_pf = ca.SX.sym("p", 2)  # [K_n, tau_s]
_A_fopdt = ca.vertcat(ca.horzcat(-1 / _pf[1], 0), ca.horzcat(0, 0))
_B_fopdt = ca.vertcat(_pf[0] / _pf[1], 0)
_C = ca.DM([[1.0, 0.0]])
#: FOPDT state space: inputs ``p = [gain_n, time_constant_s]``; outputs A (2x2), B (2x1), C (1x2).
FOPDT_SS = ca.Function("fopdt_ss", [_pf], [_A_fopdt, _B_fopdt, _C], ["p"], ["A", "B", "C"])

_ps = ca.SX.sym("p", 3)  # [K_n, wn_rad_s, zeta]
_A_sopdt = ca.vertcat(ca.horzcat(0, 1), ca.horzcat(-_ps[1] ** 2, -2 * _ps[2] * _ps[1]))
_B_sopdt = ca.vertcat(0, _ps[0] * _ps[1] ** 2)
#: SOPDT state space: inputs ``p = [gain_n, natural_frequency_rad_s, damping_ratio]``.
SOPDT_SS = ca.Function("sopdt_ss", [_ps], [_A_sopdt, _B_sopdt, _C], ["p"], ["A", "B", "C"])

_xb = ca.SX.sym("x", 2)
_ub = ca.SX.sym("u")  # delayed indicator v(t - L)
#: FOPDT ODE ``xdot = A x + B u`` with ``u`` the already-delayed indicator.
FOPDT_ODE = ca.Function("fopdt_ode", [_xb, _ub, _pf], [_A_fopdt @ _xb + _B_fopdt * _ub],
                        ["x", "u", "p"], ["xdot"])
#: SOPDT ODE ``xdot = A x + B u`` with ``u`` the already-delayed indicator.
SOPDT_ODE = ca.Function("sopdt_ode", [_xb, _ub, _ps], [_A_sopdt @ _xb + _B_sopdt * _ub],
                        ["x", "u", "p"], ["xdot"])


# Per-sample elementwise forms (numpy ufuncs and arithmetic only: arrays of episodes in the numpy
# simulator, scalars in the compiled one, rl.kernel); the ZOH state step is submodels.lti.zoh_step_2.
def delayed_indicator(v_before, v_jump, sample, delay_remainder):
    """Indicator in force at ``sample`` of a decision period, after the subject's reaction delay.

    Parameters
    ----------
    v_before : float or ndarray
        Indicator in force at the start of the period (shown one delay earlier).
    v_jump : float or ndarray
        Change that reaches the subject within this period.
    sample : int
        Servo sample within the period.
    delay_remainder : int or ndarray
        Sample of the period at which the change arrives (delay modulo the period).
    """
    return v_before + v_jump * (sample >= delay_remainder)


def human_force_noise_step(noise_n, pole, gain, innovation):
    """One step ``h <- a h + b w`` of the subject's coloured force variability [N] (``w`` standard normal)."""
    return pole * noise_n + gain * innovation


def pressure_reading_n(pressure_difference_n, noise_std_n, noise, drift_n_per_s, time_s):
    """Measured ``front - back`` [N]: the true difference plus white noise and a linear drift.

    Parameters
    ----------
    pressure_difference_n : float or ndarray
        True pressure difference ``dp`` [N].
    noise_std_n : float or ndarray
        Standard deviation of the difference's white noise (two sensors: ``sqrt(2)`` times one) [N].
    noise : float or ndarray
        Standard-normal draws.
    drift_n_per_s : float or ndarray
        Drift rate of the difference [N/s].
    time_s : float or ndarray
        Time since the sensors were tared [s].
    """
    return pressure_difference_n + noise_std_n * noise + drift_n_per_s * time_s


def _check_fields(obj: Any, positive: tuple[str, ...], nonneg: tuple[str, ...] = ()) -> None:
    for f in dataclasses.fields(obj):
        if f.name.startswith("_"):
            continue
        v = getattr(obj, f.name)
        if not is_finite_number(v):
            raise ConfigError(f"must be a finite number, got {v!r}", column=f.name)
    for name in positive:
        if getattr(obj, name) <= 0:
            raise ConfigError(f"must be > 0, got {getattr(obj, name)!r}", column=name)
    for name in nonneg:
        if getattr(obj, name) < 0:
            raise ConfigError(f"must be >= 0, got {getattr(obj, name)!r}", column=name)


class _LinearDelayModel:
    """Shared behaviour of the two structures (evaluation through the CasADi declaration)."""

    structure: ClassVar[str]
    _ss: ClassVar[ca.Function]
    _ode: ClassVar[ca.Function]
    delay_s: float

    @property
    def casadi_params(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    @property
    def ode(self) -> ca.Function:
        """The CasADi ODE ``xdot = f(x, u, p)`` of this structure (``u`` already delayed)."""
        return self._ode

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous ``(A, B, C)``, 2 states, from the CasADi declaration."""
        a, b, c = self._ss(self.casadi_params)
        return casadi_dm_to_numpy(a), casadi_dm_to_numpy(b), casadi_dm_to_numpy(c)

    def discrete(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact ZOH ``(Ad, Bd, C)`` at ``dt_s`` (the delay is handled separately)."""
        a, b, c = self.state_space()
        ad, bd = zoh_discretize(a, b, dt_s)
        return ad, bd, c

    def delay_samples(self, dt_s: float) -> int:
        """Delay rounded to whole samples of ``dt_s`` (1 ms resolution at the 1 kHz servo rate)."""
        return int(round(self.delay_s / dt_s))

    def simulate(self, indicator: np.ndarray, dt_s: float) -> np.ndarray:
        """Noise-free response ``dp`` [N] to an indicator sequence held over each sample (ZOH).

        Parameters
        ----------
        indicator : ndarray, shape (T,)
            Indicator value over each interval (``v[i]`` applied on ``[i dt, (i+1) dt)``).
        dt_s : float
            Sample time [s].

        Returns
        -------
        ndarray, shape (T,)
            Pressure difference at the start of each interval, from rest; the input is delayed
            by :meth:`delay_samples` samples.
        """
        v = np.asarray(indicator, dtype=float)
        d = self.delay_samples(dt_s)
        u = np.concatenate([np.zeros(d), v])[: v.size]
        ad, bd, c = self.discrete(dt_s)
        x = np.zeros(2)
        out = np.empty(v.size)
        for i in range(v.size):
            out[i] = c[0] @ x
            x = ad @ x + bd[:, 0] * u[i]
        return out

    def rise_time_s(self, dt_s: float = 1e-3, horizon_s: float = 10.0) -> float:
        """10-90 % rise time of the step response [s] (after the dead time), from :meth:`simulate`.

        FOPDT: ``tau ln 9``; SOPDT: that of its second-order response. The time a subject needs to
        build up most of a commanded pressure once the cue has been seen.
        """
        n = int(round(horizon_s / dt_s))
        y = self.simulate(np.ones(n), dt_s)[self.delay_samples(dt_s):]
        final = y[-1]
        if not np.isfinite(final) or final == 0.0:
            raise ConfigError("the biofeedback model has no finite, non-zero step response", column="biofeedback")
        y = y / final
        return float((np.argmax(y >= 0.9) - np.argmax(y >= 0.1)) * dt_s)

    def response_time_s(self) -> float:
        """Dead time plus 10-90 % rise time [s]: how long an indicator must stay up before the
        subject's pressure difference has mostly followed it (visual reaction, then force rise)."""
        return float(self.delay_s + self.rise_time_s())

    def perturbed(self, gain_factor: float, delay_shift_s: float, time_factor: float) -> "BiofeedbackModel":
        """This model with its gain times ``gain_factor``, its dead time shifted by ``delay_shift_s`` (at
        least 0) and its lag's time scale times ``time_factor`` (every rise time scales by exactly that).

        The three axes of :func:`identification.bank.features` (``ln gain``, delay, ``ln t63``), so a
        bank member's spread on them perturbs it within its cluster (:mod:`submodels.model_bank`).
        """
        if not (gain_factor > 0.0 and time_factor > 0.0 and math.isfinite(delay_shift_s)):
            raise ConfigError(f"a perturbation needs factors > 0 and a finite delay shift, got {gain_factor!r}, "
                              f"{delay_shift_s!r}, {time_factor!r}", column="biofeedback")
        return dataclasses.replace(self, gain_n=self.gain_n * gain_factor,
                                   delay_s=max(self.delay_s + delay_shift_s, 0.0), **self._time_scaled(time_factor))

    def _time_scaled(self, factor: float) -> dict[str, float]:  # pragma: no cover - overridden
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        return {"structure": self.structure,
                "params": {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}


@dataclass(frozen=True)
class FOPDT(_LinearDelayModel):
    """First-order-plus-dead-time biofeedback model ``K e^{-L s} / (tau s + 1)``.

    Attributes
    ----------
    gain_n : float
        Static gain: pressure difference per indicator unit [N].
    time_constant_s : float
        Time constant tau [s].
    delay_s : float
        Dead time L [s].
    """

    gain_n: float = 20.0
    time_constant_s: float = 0.09
    delay_s: float = 0.19

    structure: ClassVar[str] = "fopdt"
    _ss: ClassVar[ca.Function] = FOPDT_SS
    _ode: ClassVar[ca.Function] = FOPDT_ODE

    def __post_init__(self) -> None:
        _check_fields(self, positive=("time_constant_s",), nonneg=("delay_s",))

    @property
    def casadi_params(self) -> np.ndarray:
        return np.array([self.gain_n, self.time_constant_s])

    def _time_scaled(self, factor: float) -> dict[str, float]:
        return {"time_constant_s": self.time_constant_s * factor}


@dataclass(frozen=True)
class SOPDT(_LinearDelayModel):
    """Second-order-plus-dead-time biofeedback model ``K wn^2 e^{-L s} / (s^2 + 2 zeta wn s + wn^2)``.

    Attributes
    ----------
    gain_n : float
        Static gain [N per indicator unit].
    natural_frequency_rad_s : float
        Natural frequency wn [rad/s].
    damping_ratio : float
        Damping ratio zeta [-].
    delay_s : float
        Dead time L [s].
    """

    gain_n: float = 20.0
    natural_frequency_rad_s: float = 11.0
    damping_ratio: float = 0.7
    delay_s: float = 0.19

    structure: ClassVar[str] = "sopdt"
    _ss: ClassVar[ca.Function] = SOPDT_SS
    _ode: ClassVar[ca.Function] = SOPDT_ODE

    def __post_init__(self) -> None:
        _check_fields(self, positive=("natural_frequency_rad_s", "damping_ratio"), nonneg=("delay_s",))

    @property
    def casadi_params(self) -> np.ndarray:
        return np.array([self.gain_n, self.natural_frequency_rad_s, self.damping_ratio])

    def _time_scaled(self, factor: float) -> dict[str, float]:
        return {"natural_frequency_rad_s": self.natural_frequency_rad_s / factor}


BiofeedbackModel = Union[FOPDT, SOPDT]
STRUCTURES: dict[str, type] = {"fopdt": FOPDT, "sopdt": SOPDT}


def biofeedback_from_dict(data: Mapping[str, Any], *, where: str | None = None) -> BiofeedbackModel:
    """Build a biofeedback model from ``{"structure": ..., "params": {...}}``.

    Raises
    ------
    ConfigError
        Naming the field (and ``where``, e.g. the file) for an unknown structure or parameter.
    """
    structure = data.get("structure")
    if structure not in STRUCTURES:
        raise ConfigError(f"unknown biofeedback structure {structure!r} (expected one of "
                          f"{sorted(STRUCTURES)})", path=where, column="biofeedback.structure")
    cls = STRUCTURES[structure]
    params = data.get("params")
    if not isinstance(params, Mapping):
        raise ConfigError("missing 'params' object", path=where, column="biofeedback.params")
    names = [f.name for f in dataclasses.fields(cls)]
    for key in params:
        if key not in names:
            raise ConfigError(f"unknown {structure} parameter (expected {names})", path=where,
                              column=f"biofeedback.params.{key}")
    missing = [n for n in names if n not in params]
    if missing:
        raise ConfigError(f"missing {structure} parameter(s) {missing}", path=where,
                          column="biofeedback.params")
    try:
        return cls(**{k: params[k] for k in names})
    except ConfigError as exc:
        raise ConfigError(exc.reason, path=where, column=f"biofeedback.params.{exc.column}") from None
