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

Modules
-------
* :mod:`submodels.estimation.discretize`: Van Loan process noise, ZOH with an input delay;
* :mod:`submodels.estimation.model`: :class:`FilterConfig`, :class:`PedalFilterModel`;
* :mod:`submodels.estimation.kalman`: :class:`GainSchedule`, :class:`BatchedKalmanFilter`, :class:`KalmanEstimator`;
* :mod:`submodels.estimation.offline`: :func:`filter_log`, :func:`rts_smooth`, :func:`fit_human_torque_intensity`;
* :mod:`submodels.estimation.mmae`: :class:`BatchedMMAE`, :func:`model_probabilities`;
* :mod:`submodels.estimation.observers`: the estimator interface the simulator and the deployment
  runtime observe through, the finite-difference baseline and :func:`make_estimator`.
"""

from __future__ import annotations

from submodels.estimation.discretize import delayed_zoh, discretize_process_noise
from submodels.estimation.kalman import (
    BatchedKalmanFilter,
    GainSchedule,
    KalmanEstimator,
)
from submodels.estimation.mmae import (
    BatchedMMAE,
    BiofeedbackFilterModel,
    ModelProbabilities,
    biofeedback_filter_model,
    model_probabilities,
)
from submodels.estimation.model import (
    BIAS_STATE_NAMES,
    PEDAL_STATE_NAMES,
    FilterConfig,
    LinearGaussianModel,
    PedalFilterModel,
)
from submodels.estimation.observers import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    FiniteDifferenceEstimator,
    PedalStateEstimator,
    make_estimator,
)
from submodels.estimation.offline import (
    FilterTrace,
    SmootherTrace,
    filter_log,
    fit_human_torque_intensity,
    rts_smooth,
)

__all__ = [
    "discretize_process_noise",
    "delayed_zoh",
    "PEDAL_STATE_NAMES",
    "BIAS_STATE_NAMES",
    "FilterConfig",
    "LinearGaussianModel",
    "PedalFilterModel",
    "GainSchedule",
    "BatchedKalmanFilter",
    "KalmanEstimator",
    "FilterTrace",
    "SmootherTrace",
    "filter_log",
    "rts_smooth",
    "fit_human_torque_intensity",
    "BiofeedbackFilterModel",
    "biofeedback_filter_model",
    "BatchedMMAE",
    "ModelProbabilities",
    "model_probabilities",
    "PedalStateEstimator",
    "FiniteDifferenceEstimator",
    "ESTIMATORS",
    "DEFAULT_ESTIMATOR",
    "make_estimator",
]
