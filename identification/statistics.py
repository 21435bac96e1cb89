"""Fit statistics shared by the biofeedback and plant fits.

* :func:`fit_percent`: NRMSE fit, MATLAB ``compare`` convention ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``;
* :func:`aic`: Akaike's information criterion for Gaussian errors;
* :func:`ljung_box`: residual whiteness test (scipy chi-square tail);
* :func:`jacobian_std`: parameter standard deviations from the residual Jacobian at the optimum;
* :func:`ar1_plus_white`: split a residual into coloured (AR(1)) and white parts (noise levels).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.stats


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """NRMSE fit [%]: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)`` (100 is perfect, can be negative)."""
    y = np.asarray(y, float)
    y_hat = np.asarray(y_hat, float)
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y - y_hat) / den))


def aic(sse: float, n_samples: int, n_params: int) -> float:
    """Akaike's information criterion of a least-squares fit with Gaussian errors.

    ``AIC = N ln(SSE / N) + 2 n_p + N (ln(2 pi) + 1)`` (minus twice the maximised
    log-likelihood plus twice the number of estimated parameters, nuisance ones included;
    MATLAB's ``aic(sys, 'aic')`` for a single output).
    """
    n = int(n_samples)
    return float(n * math.log(max(sse, 1e-300) / n) + 2 * n_params + n * (math.log(2 * math.pi) + 1))


def ljung_box(residual: np.ndarray, lags: int = 20, fitted_params: int = 0, alpha: float = 0.05) -> dict[str, Any]:
    """Ljung-Box portmanteau test of residual whiteness.

    ``Q = N (N + 2) sum_{k=1..m} rho_k^2 / (N - k)``, compared with a chi-square of ``m - fitted_params``
    degrees of freedom (scipy). ``white`` is true when the test does not reject at ``alpha``.
    """
    e = np.asarray(residual, float)
    e = e - e.mean()
    n = e.size
    lags = int(min(lags, n - 2))
    den = float(e @ e)
    rho = np.array([float(e[:-k] @ e[k:]) / den for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))
    dof = max(lags - int(fitted_params), 1)
    p = float(scipy.stats.chi2.sf(q, dof))
    return {"test": "ljung-box", "lags": lags, "statistic": q, "dof": dof, "p_value": p,
            "alpha": alpha, "white": bool(p > alpha), "autocorrelation_lag1": float(rho[0])}


def jacobian_std(jac: np.ndarray, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Standard deviations and covariance from the residual Jacobian at the optimum.

    ``cov = s^2 (J' J)^{-1}`` with ``s^2 = SSE / (N - n_p)`` (the classical least-squares
    estimate, exact for white Gaussian errors; with coloured residuals it is optimistic, which
    the whiteness test reports). A singular ``J' J`` gives ``inf`` for the unidentifiable directions.
    """
    jac = np.asarray(jac, float)
    r = np.asarray(residual, float)
    return std_from_normal_equations(jac.T @ jac, float(r @ r), r.size)


def std_from_normal_equations(jtj: np.ndarray, sse: float, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`jacobian_std` from ``J' J`` and ``SSE`` (what the Gauss-Newton solver already has)."""
    jtj = np.asarray(jtj, float)
    n_p = jtj.shape[0]
    s2 = float(sse) / max(n_samples - n_p, 1)
    try:
        scale = np.sqrt(np.diag(jtj))
        scale[scale == 0] = 1.0
        inv = np.linalg.inv(jtj / np.outer(scale, scale)) / np.outer(scale, scale)
        if not np.all(np.isfinite(inv)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(jtj)
        inv[np.diag_indices(n_p)] = np.where(np.abs(np.diag(inv)) > 0, np.diag(inv), np.inf)
    cov = s2 * inv
    return np.sqrt(np.abs(np.diag(cov))), cov


def ar1_plus_white(residual: np.ndarray, dt_s: float) -> dict[str, float]:
    """Decompose a residual into an AR(1) (coloured) part and white noise from its autocovariance.

    Model ``e = c + w`` with ``c[k] = a c[k-1] + ...`` (stationary std ``sigma_c``) and white ``w``
    (std ``sigma_w``): ``gamma(0) = sigma_c^2 + sigma_w^2``, ``gamma(k) = sigma_c^2 a^k`` (k >= 1),
    so ``a = gamma(2) / gamma(1)``, ``sigma_c^2 = gamma(1) / a``.

    Returns
    -------
    dict
        ``coloured_std``, ``white_std``, ``time_constant_s`` (``-dt / ln a``), ``total_std``.
    """
    e = np.asarray(residual, float)
    e = e - e.mean()
    n = e.size
    g = [float(e[: n - k] @ e[k:]) / n for k in range(3)]
    total = math.sqrt(max(g[0], 0.0))
    if g[1] <= 0 or g[2] <= 0 or g[2] >= g[1]:
        return {"coloured_std": 0.0, "white_std": total, "time_constant_s": float("nan"), "total_std": total}
    a = g[2] / g[1]
    var_c = min(g[1] / a, g[0])
    return {"coloured_std": math.sqrt(var_c), "white_std": math.sqrt(max(g[0] - var_c, 0.0)),
            "time_constant_s": float(-dt_s / math.log(a)), "total_std": total}
