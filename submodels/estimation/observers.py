"""Pedal-state estimators the environment (and the deployment runtime) observe through.

Every estimator runs batched over ``n`` episodes at the sensor rate and implements::

    reset(n)                      allocate state for n episodes
    reset_envs(mask, angle_meas_rad)
                                  restart the episodes where mask is true, at rest at the
                                  measured angle (zero velocity, zero human torque); the
                                  other episodes are left untouched
    update(angle_meas_rad, motor_torque_nm, pressure_difference_n)
        -> (angle_rad, velocity_rad_s, human_torque_nm)     each of shape (n,)

``motor_torque_nm`` is the mean torque the motor applied over the last sensor interval
(machine PID plus human PD drive, known to the controller); ``pressure_difference_n`` the
measured ``front - back``. ``human_torque_nm`` is the subject's direct torque on the pedal
(``r * dp`` plus anything the model does not explain).

:func:`make_estimator` builds one by name; ``"finite_difference"`` is the raw baseline.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from submodels.errors import ConfigError
from submodels.estimation.kalman import KalmanEstimator
from submodels.subject import SubjectModel


def finite_difference_update(angle_meas_rad, prev_angle_rad, pressure_difference_n, dt_s, lever_arm_m):
    """The finite-difference estimate, elementwise: ``(velocity_rad_s, human_torque_nm)``.

    Backward-difference velocity of the encoder angle and ``r dp`` as the human torque; the
    angle estimate is the reading itself. Arithmetic only (arrays in :class:`FiniteDifferenceEstimator`,
    scalars in the compiled simulator, :mod:`rl.kernel`).
    """
    return (angle_meas_rad - prev_angle_rad) / dt_s, lever_arm_m * pressure_difference_n


class PedalStateEstimator(Protocol):
    def reset(self, n: int) -> None: ...

    def reset_envs(self, mask: np.ndarray, angle_meas_rad: np.ndarray) -> None: ...

    def update(self, angle_meas_rad: np.ndarray, motor_torque_nm: np.ndarray,
               pressure_difference_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class FiniteDifferenceEstimator:
    """Baseline: encoder angle as is, backward-difference velocity, ``r * dp`` as human torque.

    Parameters
    ----------
    dt_s : float
        Sensor sample time [s].
    lever_arm_m : float
        Lever arm ``r`` from pressure difference to torque [m].
    """

    def __init__(self, dt_s: float, lever_arm_m: float):
        self.dt_s = float(dt_s)
        self.lever_arm_m = float(lever_arm_m)
        self.reset(1)

    def reset(self, n: int) -> None:
        self.prev = np.zeros(n)

    def reset_envs(self, mask: np.ndarray, angle_meas_rad: np.ndarray) -> None:
        self.prev[mask] = np.asarray(angle_meas_rad, dtype=float)[mask]

    def update(self, angle_meas_rad, motor_torque_nm, pressure_difference_n):
        angle = np.array(angle_meas_rad, dtype=float)
        velocity, human = finite_difference_update(angle, self.prev, np.asarray(pressure_difference_n, dtype=float),
                                                   self.dt_s, self.lever_arm_m)
        self.prev = angle
        return angle.copy(), velocity, human


#: name -> factory(subject, dt_sensor_s, n) -> estimator
ESTIMATORS: dict[str, Callable[[SubjectModel, float, int], PedalStateEstimator]] = {
    "finite_difference": lambda subject, dt_s, n: FiniteDifferenceEstimator(dt_s, subject.lever_arm_m),
    "kalman": lambda subject, dt_s, n: KalmanEstimator(subject, dt_s),
}
DEFAULT_ESTIMATOR = "kalman"


def make_estimator(name: str, subject: SubjectModel, dt_s: float, n: int) -> PedalStateEstimator:
    """Build the estimator ``name`` for ``n`` episodes of ``subject`` at sensor period ``dt_s``."""
    if name not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {name!r} (available: {sorted(ESTIMATORS)})", column="estimator")
    est = ESTIMATORS[name](subject, dt_s, n)
    est.reset(n)
    return est
