"""Exact discretisation helpers of the estimators: Van Loan process noise, ZOH with an input delay."""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from submodels.errors import ConfigError
from submodels.lti import zoh_discretize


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
