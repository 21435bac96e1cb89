"""The pedal plant, declared once.

Equation of motion (angle positive in plantarflexion, toes down)::

    J theta'' + b theta' + k theta + Fc tanh(theta' / w_c) + G cos(theta) = tau

``tau`` is the total torque on the pedal axis: motor torque (machine PID plus the
human PD drive) plus the subject's own torque ``r * dp`` through the pedal lever arm.
Mechanical stops bound ``theta`` to ``[-rom_dorsi_rad, +rom_plantar_rad]``; the motor
saturates at ``+-torque_limit_nm``.

Consumers
---------
* identification: :data:`PEDAL_ODE` (continuous time, CasADi) and :data:`PEDAL_SS`;
* simulation and RL: :meth:`PedalParams.discrete` (exact ZOH of the linear part) and
  :func:`apply_stops`;
* Kalman filter: :meth:`PedalParams.state_space`.

Default parameters (sources)
----------------------------
``inertia_kg_m2 = 0.05``
    Foot about the ankle 5-6e-3 kg m^2 (MyoSuite MyoLeg ``calcn_r``, 1.14 kg) plus the Fourier
    M1 pedal link (0.5 kg at 0.08 m: 3.2e-3 kg m^2, CANOpenRobotController ``m1_params.yaml``)
    plus the motor rotor reflected through the gearbox, which dominates on geared pedals.
    With this value every PID of the paper's Table 2 is stable at the 1 kHz servo rate
    (SPEC section 1; tested in ``tests/test_stability.py``).
``damping_nm_s_per_rad = 2.0``
    M1 viscous friction 1.4-2.6 N m s/rad (``RobotM1.cpp``).
``stiffness_nm_per_rad = 10.0``
    Passive stiffness of a relaxed ankle, lower end of the tens of N m/rad (rises >10x with
    contraction; the identified subject model replaces it).
``coulomb_friction_nm = 0``, ``gravity_torque_nm = 0``
    The M1 drive compensates Coulomb friction (1.7-2.0 N m) and gravity (about 1 N m) in its
    low-level loop; both terms stay available for identification of uncompensated pedals.
``rom_plantar_rad = 40 deg``, ``rom_dorsi_rad = 30 deg``
    Ankle range of motion, about 40 deg plantarflexion / 30 deg dorsiflexion.
``torque_limit_nm = 43.7``
    M1 motor limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from submodels.errors import ConfigError
from submodels.lti import casadi_dm_to_numpy, zoh_discretize

# ---------------------------------------------------------------------------------------
# The model, declared once in CasADi.
# ---------------------------------------------------------------------------------------
_x = ca.SX.sym("x", 2)            # [theta_rad, omega_rad_s]
_u = ca.SX.sym("u")               # tau_nm
_p = ca.SX.sym("p", 6)            # [J, b, k, Fc, G, w_c]
_J, _b, _k, _Fc, _G, _wc = (_p[i] for i in range(6))
_A = ca.vertcat(ca.horzcat(0, 1), ca.horzcat(-_k / _J, -_b / _J))
_B = ca.vertcat(0, 1 / _J)
#: Linear part ``x' = A(p) x + B(p) u`` of the pedal; inputs ``p`` (6), outputs ``A`` (2x2), ``B`` (2x1).
PEDAL_SS = ca.Function("pedal_ss", [_p], [_A, _B], ["p"], ["A", "B"])
_nonlinear_torque = _Fc * ca.tanh(_x[1] / _wc) + _G * ca.cos(_x[0])
#: Continuous-time pedal ODE ``xdot = f(x, u, p)``; x = [theta_rad, omega_rad_s], u = tau_nm.
PEDAL_ODE = ca.Function(
    "pedal_ode", [_x, _u, _p], [_A @ _x + _B * (_u - _nonlinear_torque)], ["x", "u", "p"], ["xdot"]
)
#: Friction and gravity torque ``Fc tanh(omega / w_c) + G cos(theta)`` [N m].
PEDAL_NONLINEAR_TORQUE = ca.Function("pedal_nl_torque", [_x, _p], [_nonlinear_torque], ["x", "p"], ["tau_nm"])


def friction_gravity_torque_nm(angle_rad, velocity_rad_s, coulomb_friction_nm, gravity_torque_nm,
                               coulomb_smoothing_rad_s):
    """Friction plus gravity torque ``Fc tanh(omega / w_c) + G cos(theta)`` [N m], numerically.

    The numpy / scalar form of :data:`PEDAL_NONLINEAR_TORQUE` (same expression, same order of
    operations), for the simulators and the fit's replay.

    Parameters
    ----------
    angle_rad, velocity_rad_s : float or ndarray
        Pedal angle [rad] and velocity [rad/s].
    coulomb_friction_nm, gravity_torque_nm, coulomb_smoothing_rad_s : float or ndarray
        ``Fc`` [N m], ``G`` [N m] and ``w_c`` [rad/s] (arrays broadcast, e.g. one per environment).

    Returns
    -------
    float or ndarray
        A Python float when the angle and ``omega / w_c`` are floats (``math``, fast in the
        1 kHz scalar loops), else an array (``numpy``).
    """
    ratio = velocity_rad_s / coulomb_smoothing_rad_s
    if isinstance(ratio, float) and isinstance(angle_rad, float):
        return coulomb_friction_nm * math.tanh(ratio) + gravity_torque_nm * math.cos(angle_rad)
    return coulomb_friction_nm * np.tanh(ratio) + gravity_torque_nm * np.cos(angle_rad)


@dataclass(frozen=True)
class PedalParams:
    """Physical parameters of the pedal and its limits (SI units).

    Attributes
    ----------
    inertia_kg_m2 : float
        Total inertia about the ankle axis J [kg m^2] (foot, pedal, reflected motor).
    damping_nm_s_per_rad : float
        Viscous damping b [N m s/rad].
    stiffness_nm_per_rad : float
        Stiffness k [N m/rad] (ankle passive stiffness, pedal spring).
    coulomb_friction_nm : float
        Coulomb friction Fc [N m], smoothed by ``tanh(omega / coulomb_smoothing_rad_s)``.
    gravity_torque_nm : float
        Gravity torque amplitude G [N m] in ``G cos(theta)``.
    coulomb_smoothing_rad_s : float
        Velocity scale of the Coulomb smoothing [rad/s]; at 1 kHz keep ``Fc / w_c * dt / J < 2``.
    rom_plantar_rad : float
        Mechanical stop in plantarflexion (positive angle) [rad].
    rom_dorsi_rad : float
        Mechanical stop in dorsiflexion, as a positive number (the stop is at ``-rom_dorsi_rad``) [rad].
    torque_limit_nm : float
        Motor torque saturation [N m].
    """

    inertia_kg_m2: float = 0.05
    damping_nm_s_per_rad: float = 2.0
    stiffness_nm_per_rad: float = 10.0
    coulomb_friction_nm: float = 0.0
    gravity_torque_nm: float = 0.0
    coulomb_smoothing_rad_s: float = 0.05
    rom_plantar_rad: float = math.radians(40.0)
    rom_dorsi_rad: float = math.radians(30.0)
    torque_limit_nm: float = 43.7

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"must be a finite number, got {v!r}", column=f.name)
        for name in ("inertia_kg_m2", "coulomb_smoothing_rad_s", "rom_plantar_rad", "rom_dorsi_rad",
                     "torque_limit_nm"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"must be > 0, got {getattr(self, name)!r}", column=name)
        for name in ("damping_nm_s_per_rad", "stiffness_nm_per_rad", "coulomb_friction_nm"):
            if getattr(self, name) < 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)!r}", column=name)

    # -- derived ------------------------------------------------------------------------
    @property
    def casadi_params(self) -> np.ndarray:
        """Parameter vector ``p`` of :data:`PEDAL_ODE`: [J, b, k, Fc, G, w_c]."""
        return np.array([self.inertia_kg_m2, self.damping_nm_s_per_rad, self.stiffness_nm_per_rad,
                         self.coulomb_friction_nm, self.gravity_torque_nm, self.coulomb_smoothing_rad_s])

    @property
    def is_linear(self) -> bool:
        """True when neither Coulomb friction nor gravity is present."""
        return self.coulomb_friction_nm == 0.0 and self.gravity_torque_nm == 0.0

    @property
    def angle_limits_rad(self) -> tuple[float, float]:
        """``(lower, upper)`` mechanical stops [rad]."""
        return (-self.rom_dorsi_rad, self.rom_plantar_rad)

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(A, B)`` of the linear part, evaluated from :data:`PEDAL_SS`."""
        a, b = PEDAL_SS(self.casadi_params)
        return casadi_dm_to_numpy(a), casadi_dm_to_numpy(b)

    def discrete(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH discretisation ``(Ad (2x2), Bd (2x1))`` of the linear part at ``dt_s``."""
        a, b = self.state_space()
        return zoh_discretize(a, b, dt_s)

    def nonlinear_torque_nm(self, angle_rad: float | np.ndarray, velocity_rad_s: float | np.ndarray
                            ) -> float | np.ndarray:
        """Friction plus gravity torque [N m] of these parameters (:func:`friction_gravity_torque_nm`)."""
        return friction_gravity_torque_nm(angle_rad, velocity_rad_s, self.coulomb_friction_nm,
                                          self.gravity_torque_nm, self.coulomb_smoothing_rad_s)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PedalParams":
        """Build from a mapping; unknown keys raise :class:`ConfigError` naming the key."""
        names = {f.name for f in dataclasses.fields(cls)}
        for key in data:
            if key not in names:
                raise ConfigError(f"unknown pedal parameter (expected one of {sorted(names)})", column=key)
        return cls(**{k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                      for k, v in data.items()})

    def simulate(self, torque_nm: np.ndarray, dt_s: float, x0: tuple[float, float] = (0.0, 0.0),
                 saturate: bool = True) -> np.ndarray:
        """Simulate one trajectory with ZOH torque input, saturation and stops.

        Parameters
        ----------
        torque_nm : ndarray, shape (T,)
            Torque applied over each sample interval [N m] (held constant, ZOH).
        dt_s : float
            Sample time [s].
        x0 : (float, float)
            Initial ``(angle_rad, velocity_rad_s)``.
        saturate : bool
            Apply the motor torque limit to ``torque_nm``.

        Returns
        -------
        ndarray, shape (T + 1, 2)
            ``[angle_rad, velocity_rad_s]`` at each sample, starting with ``x0``.
        """
        ad, bd = self.discrete(dt_s)
        tau = np.asarray(torque_nm, dtype=float)
        if saturate:
            tau = np.clip(tau, -self.torque_limit_nm, self.torque_limit_nm)
        lo, hi = self.angle_limits_rad
        x = np.empty((tau.size + 1, 2))
        x[0] = x0
        th, om = float(x0[0]), float(x0[1])
        for i, u in enumerate(tau):
            if not self.is_linear:
                u = u - float(self.nonlinear_torque_nm(th, om))
            th, om = (ad[0, 0] * th + ad[0, 1] * om + bd[0, 0] * u,
                      ad[1, 0] * th + ad[1, 1] * om + bd[1, 0] * u)
            th_arr, om_arr, _ = apply_stops(np.array([th]), np.array([om]), lo, hi)
            th, om = float(th_arr[0]), float(om_arr[0])
            x[i + 1] = (th, om)
        return x


def pedal_stops(angle_rad, velocity_rad_s, lower_rad, upper_rad):
    """Inelastic mechanical stops, elementwise: clamp the angle and stop any motion into the stop.

    The one declaration of the stops: :func:`apply_stops`, the numpy simulator, the compiled one
    (:mod:`rl.kernel`) and the simulated robot call it (numpy ufuncs on arrays, comparisons on floats).

    Parameters
    ----------
    angle_rad, velocity_rad_s : float or ndarray
        State after an integration step.
    lower_rad, upper_rad : float or ndarray
        Stop positions [rad].

    Returns
    -------
    angle_rad, velocity_rad_s
        The constrained state (new values; the inputs are not modified).
    hit : bool or ndarray of bool
        Where a stop was reached.
    """
    below = angle_rad <= lower_rad
    above = angle_rad >= upper_rad
    if isinstance(angle_rad, float):           # a Python float or a compiled scalar: no ufuncs (the 1 kHz loops)
        if below:
            return lower_rad, (0.0 if velocity_rad_s < 0.0 else velocity_rad_s), True
        if above:
            return upper_rad, (0.0 if velocity_rad_s > 0.0 else velocity_rad_s), True
        return angle_rad, velocity_rad_s, False
    # velocity -> 0 where it points into the stop reached (exactly 0.0, else unchanged)
    velocity_rad_s = (velocity_rad_s - below * np.minimum(velocity_rad_s, 0.0)
                      - above * np.maximum(velocity_rad_s, 0.0))
    return np.minimum(np.maximum(angle_rad, lower_rad), upper_rad), velocity_rad_s, below | above


def encoder_reading_rad(angle_rad, noise_std_rad, quantum_rad, noise):
    """Encoder reading ``round((theta + sigma n) / q) q`` [rad] with standard-normal ``noise``, elementwise.

    Parameters
    ----------
    angle_rad : float or ndarray
        True pedal angle [rad].
    noise_std_rad, quantum_rad : float or ndarray
        Encoder noise standard deviation and quantum (:class:`submodels.subject.SensorNoise`) [rad].
    noise : float or ndarray
        Standard-normal draws.
    """
    return np.rint((angle_rad + noise_std_rad * noise) / quantum_rad) * quantum_rad


def apply_stops(angle_rad: np.ndarray, velocity_rad_s: np.ndarray, lower_rad, upper_rad
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inelastic mechanical stops (:func:`pedal_stops`) applied to arrays in place.

    Parameters
    ----------
    angle_rad, velocity_rad_s : ndarray
        State after an integration step (modified in place and returned).
    lower_rad, upper_rad : float or ndarray
        Stop positions [rad].

    Returns
    -------
    angle_rad, velocity_rad_s : ndarray
        The constrained state.
    hit : ndarray of bool
        Where a stop was reached.
    """
    angle, velocity, hit = pedal_stops(angle_rad, velocity_rad_s, lower_rad, upper_rad)
    if hit.any():
        angle_rad[...] = angle
        velocity_rad_s[...] = velocity
    return angle_rad, velocity_rad_s, hit
