"""Small linear-time-invariant helpers shared by the sub-models."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def zoh_discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u``.

    Uses the matrix exponential of the augmented matrix ``[[A, B], [0, 0]] * dt``
    (Van Loan), so ``x[k+1] = Ad x[k] + Bd u[k]`` is exact for piecewise-constant ``u``.

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Continuous-time state matrix.
    b : ndarray, shape (n, m)
        Continuous-time input matrix.
    dt_s : float
        Sample time [s].

    Returns
    -------
    ad : ndarray, shape (n, n)
    bd : ndarray, shape (n, m)
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a * dt_s
    aug[:n, n:] = b * dt_s
    e = scipy.linalg.expm(aug)
    return e[:n, :n], e[:n, n:]


def casadi_dm_to_numpy(value) -> np.ndarray:
    """Convert a CasADi ``DM`` to a float ndarray (keeps 2-D shape)."""
    return np.asarray(value.full() if hasattr(value, "full") else value, dtype=float)
