"""Small linear-time-invariant helpers shared by the sub-models."""

from __future__ import annotations

import numpy as np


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
    import scipy.linalg         # a tenth of a second's import, paid by the first discretisation

    e = scipy.linalg.expm(aug)
    return e[:n, :n], e[:n, n:]


def zoh_step_2(x0, x1, u, a00, a01, a10, a11, b0, b1):
    """One step ``x <- Ad x + Bd u`` of a two-state, one-input discrete model, elementwise.

    Written out (numpy ufuncs and arithmetic only) so that it runs on arrays of episodes in
    the numpy simulator and on scalars in the compiled one (:mod:`rl.kernel`).

    Parameters
    ----------
    x0, x1 : float or ndarray
        The two states.
    u : float or ndarray
        Input held over the step.
    a00, a01, a10, a11, b0, b1 : float or ndarray
        Entries of ``Ad`` (2x2) and ``Bd`` (2x1), e.g. from :func:`zoh_discretize`.

    Returns
    -------
    x0, x1
        The states one step later.
    """
    return a00 * x0 + a01 * x1 + b0 * u, a10 * x0 + a11 * x1 + b1 * u


def casadi_dm_to_numpy(value) -> np.ndarray:
    """Convert a CasADi ``DM`` to a float ndarray (keeps 2-D shape)."""
    return np.asarray(value.full() if hasattr(value, "full") else value, dtype=float)
