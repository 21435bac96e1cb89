"""Discrete PD/PID sub-controller banks with filtered derivative, anti-windup and bumpless switching.

One :class:`ControllerBank` holds N sub-controllers (the paper's "multiple models" on the
controller side) and runs many independent loops at once (vectorised over episodes).
The difference equations, per loop, at sample time ``dt``::

    d[k] = a d[k-1] + c (e[k] - e[k-1])          a = Tf / (Tf + dt), c = 1 / (Tf + dt)
    v[k] = Kp_i e[k] + Ki_i z[k] + Kd_i d[k] + o[k]
    u[k] = sat(v[k])
    z[k+1] = z[k] + dt (e[k] + (u[k] - v[k]) / (Ki_i Tt))      back-calculation anti-windup
    o[k+1] = o[k] exp(-dt / Tb)                                 bumpless-transfer offset

``d`` is the first-order filtered derivative of the error (backward Euler of
``s / (Tf s + 1)``), ``z`` the integral of the error; both are shared by every controller of
the bank, so switching never restarts them. At a switch from controller ``i`` to ``j`` the
offset ``o`` takes the jump ``(Kp_i - Kp_j) e + (Ki_i - Ki_j) z + (Kd_i - Kd_j) d`` so the
output is continuous, then decays with time constant ``Tb`` (bumpless transfer).

Without saturation and switching, controller ``i`` is the LTI filter
``C_i(z) = Kp + Ki dt / (z - 1) + Kd c (z - 1) / (z - a)`` (:meth:`ControllerBank.transfer_function`).

Units follow the loop the bank sits in: the machine PID maps angle error [rad] to torque
[N m] (Kp in N m/rad, Ki in N m/(rad s), Kd in N m s/rad); the human PD maps the normalised
pressure difference ``dp / dp_max`` [-] to torque [N m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from submodels.errors import ConfigError
from submodels.io import is_finite_number


class LoopGains(NamedTuple):
    """Gains of one loop's active sub-controller: ``kp, ki, kd`` and the anti-windup gain ``aw = 1 / (Ki Tt)``
    (0 without ``Ki``); floats, or arrays of loops (one field an array over the loops or the bank's sub-controllers)."""

    kp: Any
    ki: Any
    kd: Any
    aw: Any


class LoopConstants(NamedTuple):
    """Constants of a bank's difference equations (module doc), shared by all its loops.

    Attributes
    ----------
    filter_pole, filter_gain : float
        ``a`` and ``c`` of the derivative filter.
    dt_s : float
        Sample time [s].
    limit : float
        Output saturation (``inf`` for none).
    offset_decay : float
        ``exp(-dt / Tb)`` (0 without bumpless switching).
    """

    filter_pole: float
    filter_gain: float
    dt_s: float
    limit: float
    offset_decay: float


def saturate(value, limit):
    """Symmetric saturation ``min(max(value, -limit), limit)``, elementwise (``limit = inf``: none; NaN stays NaN).

    On a float (a Python float, or a scalar in compiled code) comparisons, else numpy ufuncs: one
    declaration for arrays of loops and the 1 kHz scalar loops.
    """
    if isinstance(value, float):
        return -limit if value < -limit else (limit if value > limit else value)
    return np.minimum(np.maximum(value, -limit), limit)


def pid_step(error, e_prev, deriv, integ, offset, gains, const):
    """One sample of the bank's difference equations (module doc), elementwise.

    The one declaration of the sub-controller: :meth:`ControllerBank.step` calls it on arrays of
    loops, the compiled simulator (:mod:`rl.kernel`) and the simulated robot's servo
    (:class:`workbench.robot.sim.ScalarPidBank`) on scalars. numpy ufuncs and arithmetic only.

    Parameters
    ----------
    error, e_prev : float or ndarray
        This sample's input ``e[k]`` and the previous one ``e[k-1]``.
    deriv, integ, offset : float or ndarray
        State ``d[k-1]``, ``z[k]``, ``o[k]``.
    gains : LoopGains
        Gains of the active sub-controller (floats or arrays of loops).
    const : LoopConstants

    Returns
    -------
    u, deriv, integ, offset
        Saturated output ``u[k]`` and the state ``d[k]``, ``z[k+1]``, ``o[k+1]``.
    """
    deriv = deriv * const.filter_pole + const.filter_gain * (error - e_prev)     # d = a d + c (e - e_prev)
    v = gains.kp * error + gains.ki * integ + gains.kd * deriv + offset
    u = saturate(v, const.limit)
    integ = integ + const.dt_s * (error + gains.aw * (u - v))                  # back-calculation (u = v: plain)
    return u, deriv, integ, offset * const.offset_decay


def bumpless_offset(offset, e_prev, integ, deriv, gains, new_gains):
    """Offset after switching a loop's gains ``gains`` to ``new_gains`` (:class:`LoopGains`), elementwise.

    It absorbs the jump the switch would cause in the output at the loop's state (bumpless
    transfer; it then decays with ``offset_decay``). One declaration for
    :meth:`ControllerBank.select` (arrays), the compiled simulator (:mod:`rl.kernel`, scalars) and the
    simulated robot's servo.
    """
    return offset + ((gains.kp - new_gains.kp) * e_prev + (gains.ki - new_gains.ki) * integ
                     + (gains.kd - new_gains.kd) * deriv)


def anti_windup_gain(ki: float, tracking_time_constant_s: float) -> float:
    """``1 / (Ki Tt)`` of the back-calculation anti-windup (0 without ``Ki``)."""
    return 1.0 / (ki * tracking_time_constant_s) if ki > 0 else 0.0


def loop_constants(dt_s: float, derivative_time_constant_s: float, output_limit: float | None,
                   bumpless_time_constant_s: float) -> LoopConstants:
    """The :class:`LoopConstants` of a bank with these time constants [s] (``output_limit`` None: no saturation)."""
    tf = float(derivative_time_constant_s)
    return LoopConstants(tf / (tf + dt_s), 1.0 / (tf + dt_s), float(dt_s),
                         math.inf if output_limit is None else float(output_limit),
                         math.exp(-dt_s / bumpless_time_constant_s) if bumpless_time_constant_s > 0 else 0.0)


@dataclass(frozen=True)
class PIDGains:
    """Gains of one sub-controller. A PD controller has ``ki = 0``.

    Attributes
    ----------
    kp : float
        Proportional gain [output unit / input unit].
    ki : float
        Integral gain [output unit / (input unit s)].
    kd : float
        Derivative gain [output unit s / input unit].
    """

    kp: float
    ki: float = 0.0
    kd: float = 0.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if not is_finite_number(v) or v < 0:
                raise ConfigError(f"gain must be a finite number >= 0, got {v!r}", column=name)

    @classmethod
    def from_any(cls, value: Any, *, field: str = "gains") -> "PIDGains":
        """Parse ``[kp, kd]`` (PD), ``[kp, ki, kd]`` (PID) or ``{"kp":.., "ki":.., "kd":..}``."""
        try:
            if isinstance(value, dict):
                unknown = set(value) - {"kp", "ki", "kd"}
                if unknown:
                    raise ConfigError(f"unknown gain key(s) {sorted(unknown)}", column=field)
                return cls(**value)
            vals = list(value)
        except TypeError:
            raise ConfigError(f"expected a gain list or object, got {value!r}", column=field) from None
        except ConfigError as exc:
            raise ConfigError(exc.reason, column=f"{field}.{exc.column}") from None
        try:
            if len(vals) == 2:
                return cls(kp=vals[0], kd=vals[1])
            if len(vals) == 3:
                return cls(kp=vals[0], ki=vals[1], kd=vals[2])
        except ConfigError as exc:
            raise ConfigError(exc.reason, column=f"{field}.{exc.column}") from None
        raise ConfigError(f"expected [kp, kd] or [kp, ki, kd], got {vals!r}", column=field)

    def to_dict(self) -> dict[str, float]:
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}


#: Back-calculation anti-windup tracking time constant Tt of every bank the simulator builds [s]
#: (what ``workbench deploy`` sends the robot in CONFIGURE as ``tracking_time_constant_s``).
TRACKING_TIME_CONSTANT_S = 0.1


class ControllerBank:
    """A bank of N discrete PID sub-controllers run for ``n`` independent loops at once.

    Parameters
    ----------
    gains : sequence of PIDGains
        The sub-controllers; the action of an agent is an index into this sequence.
    dt_s : float
        Sample time [s] (1e-3 for the 1 kHz servo loop).
    derivative_time_constant_s : float, default 0.01
        Time constant Tf of the derivative filter [s].
    output_limit : float or None, default None
        Symmetric saturation of the output (e.g. motor limit in N m); None for none.
    bumpless_time_constant_s : float, default 0.05
        Decay time constant Tb of the bumpless-transfer offset [s]; 0 disables bumpless switching.
    tracking_time_constant_s : float, default 0.1
        Back-calculation time constant Tt of the anti-windup [s].

    See Also
    --------
    ControllerBank.transfer_function : the LTI equivalent of one sub-controller.
    """

    def __init__(self, gains: Sequence[PIDGains], dt_s: float, *, derivative_time_constant_s: float = 0.01,
                 output_limit: float | None = None, bumpless_time_constant_s: float = 0.05,
                 tracking_time_constant_s: float = TRACKING_TIME_CONSTANT_S):
        if len(gains) == 0:
            raise ConfigError("a controller bank needs at least one sub-controller", column="gains")
        if dt_s <= 0 or derivative_time_constant_s < 0 or bumpless_time_constant_s < 0 \
                or tracking_time_constant_s <= 0:
            raise ConfigError("time constants must be >= 0 and dt_s, tracking_time_constant_s > 0")
        self.gains = tuple(gains)
        self.dt_s = float(dt_s)
        self.derivative_time_constant_s = float(derivative_time_constant_s)
        self.output_limit = None if output_limit is None else float(output_limit)
        self.bumpless_time_constant_s = float(bumpless_time_constant_s)
        self.tracking_time_constant_s = float(tracking_time_constant_s)
        ki = np.array([g.ki for g in self.gains])
        self._table = LoopGains(np.array([g.kp for g in self.gains]), ki, np.array([g.kd for g in self.gains]),
                                np.array([anti_windup_gain(k, tracking_time_constant_s) for k in ki]))
        self._constants = loop_constants(dt_s, derivative_time_constant_s, output_limit, bumpless_time_constant_s)
        self.filter_pole, self.filter_gain = self._constants.filter_pole, self._constants.filter_gain
        self.offset_decay = self._constants.offset_decay
        self.reset(1)

    def __len__(self) -> int:
        return len(self.gains)

    @property
    def constants(self) -> LoopConstants:
        """The constants of the difference equations (``limit = inf`` without saturation)."""
        return self._constants

    @property
    def gain_table(self) -> LoopGains:
        """The gains of every sub-controller, each field an array of length ``len(self)`` (read-only views)."""
        views = [a.view() for a in self._table]
        for v in views:
            v.flags.writeable = False
        return LoopGains(*views)

    @property
    def active_gains(self) -> LoopGains:
        """The gains of each loop's active sub-controller, each field an array of shape (n,)."""
        return LoopGains(self.kp, self.ki, self.kd, self.aw)

    # -- state --------------------------------------------------------------------------
    def reset(self, n: int, index: np.ndarray | int = 0) -> None:
        """Allocate and zero the state of ``n`` loops, all on sub-controller ``index``."""
        self.n = int(n)
        self.e_prev = np.zeros(n)
        self.deriv = np.zeros(n)
        self.integ = np.zeros(n)
        self.offset = np.zeros(n)
        self.output = np.zeros(n)
        self.active = np.broadcast_to(np.asarray(index, dtype=np.int64), (n,)).copy()
        self._check_index(self.active)
        self._load_gains()

    def reset_loops(self, mask: np.ndarray, index: np.ndarray | int = 0) -> None:
        """Zero the state of the loops where ``mask`` is true and put them on ``index``."""
        for arr in (self.e_prev, self.deriv, self.integ, self.offset, self.output):
            arr[mask] = 0.0
        idx = np.broadcast_to(np.asarray(index, dtype=np.int64), (self.n,))
        self._check_index(idx[mask])
        self.active[mask] = idx[mask]
        self._load_gains()

    def _check_index(self, index: np.ndarray) -> None:
        if index.size and (index.min() < 0 or index.max() >= len(self.gains)):
            raise ConfigError(f"sub-controller index out of range 0..{len(self.gains) - 1}: "
                              f"{index[(index < 0) | (index >= len(self.gains))][:5].tolist()}")

    def _load_gains(self) -> None:
        self.kp, self.ki, self.kd, self.aw = (a[self.active] for a in self._table)

    def select(self, index: np.ndarray | int) -> None:
        """Switch every loop to sub-controller ``index`` (array of shape (n,) or scalar), bumplessly."""
        index = np.asarray(index, dtype=np.int64)
        if index.shape != (self.n,):
            index = np.broadcast_to(index, (self.n,))
        self._check_index(index)
        if (index == self.active).all():
            return
        new = LoopGains(*(a[index] for a in self._table))
        if self.offset_decay > 0.0:
            # output jump the switch would cause at the current state, absorbed by the offset
            self.offset[...] = bumpless_offset(self.offset, self.e_prev, self.integ, self.deriv, self.active_gains, new)
        self.active = index.copy()
        self.kp, self.ki, self.kd, self.aw = new

    # -- one sample ---------------------------------------------------------------------
    def step(self, error: np.ndarray) -> np.ndarray:
        """Advance one sample with input ``error`` (shape (n,)); returns the (saturated) output (:func:`pid_step`)."""
        u, self.deriv, self.integ, self.offset = pid_step(error, self.e_prev, self.deriv, self.integ, self.offset,
                                                          self.active_gains, self._constants)
        self.e_prev = error.copy() if isinstance(error, np.ndarray) else np.full(self.n, error)
        self.output = u
        return u

    # -- analysis -----------------------------------------------------------------------
    def transfer_function(self, i: int):
        """Discrete transfer function ``C_i(z)`` of sub-controller ``i`` (``control.TransferFunction``).

        ``C(z) = Kp + Ki dt / (z - 1) + Kd c (z - 1) / (z - a)``, equal to :meth:`step` without
        saturation and switching.
        """
        import control as ct        # python-control costs a second's import: only the analysis needs it

        g = self.gains[i]
        dt, a, c = self.dt_s, self.filter_pole, self.filter_gain
        tf = ct.tf([g.kp], [1.0], dt) + ct.tf([g.kd * c, -g.kd * c], [1.0, -a], dt)
        if g.ki > 0:
            tf = tf + ct.tf([g.ki * dt], [1.0, -1.0], dt)
        return tf
