"""Reward terms of the paper, eqs. (1)-(5), as small pure functions.

All functions take windows over the last ``k`` state observations at the agents' decision
rate, newest last, as arrays of shape ``(..., k)`` (batched over leading axes). Positions
are in degrees (the paper's tables are in degrees), indicator actions in indicator units.

Signs (SPEC section 2): ``r_m`` and ``r_c`` are penalties, ``r_e`` rewards varied active
effort. The paper writes every weight positive; :func:`combined_reward` applies ``-mu``,
``-kappa`` and ``+rho``.
"""

from __future__ import annotations

import numpy as np


def tracking_penalty(position_deg: np.ndarray, reference_deg: np.ndarray) -> np.ndarray:
    """Eq. (2): ``r_m = sum_{i=z-k+1..z} (P_i - Phat_i)^2`` [deg^2] over the window."""
    return np.sum((np.asarray(position_deg) - np.asarray(reference_deg)) ** 2, axis=-1)


def comfort_penalty(position_deg: np.ndarray) -> np.ndarray:
    """Eq. (3): ``r_c = sum_{i=z-k+3..z} |P_i + P_{i-2} - 2 P_{i-1}|`` [deg] (k - 2 second differences)."""
    p = np.asarray(position_deg)
    return np.sum(np.abs(p[..., 2:] + p[..., :-2] - 2.0 * p[..., 1:-1]), axis=-1)


def effort_reward(actions: np.ndarray) -> np.ndarray:
    """Eq. (4): ``r_e = E/(k-2) sum_{i=z-k+1..z-1} (A_i - mean_{z-k+1..z}(A))^2``.

    ``E = 1`` when the last action differs from the one before it (the agent changed its
    indicator), else 0. The sum runs over the ``k - 1`` actions before the current one, the
    mean over all ``k``.
    """
    a = np.asarray(actions) * 1.0                       # (numpy calls only, so that rl.kernel compiles it too)
    k = a.shape[-1]
    if k < 3:
        raise ValueError("the effort reward needs a window of at least 3 actions")
    changed = (a[..., -1] != a[..., -2]) * 1.0                             # E
    mean = np.expand_dims(np.sum(a, axis=-1) / k, -1)
    return changed / (k - 2) * np.sum((a[..., :-1] - mean) ** 2, axis=-1)


def machine_reward(position_deg: np.ndarray, reference_deg: np.ndarray, velocity_deg_s: np.ndarray,
                   sigma: float, beta: float) -> np.ndarray:
    """Eq. (1): ``r_machine = sigma sum_{i=z-k..z} (P_i - Phat_i)^2 + beta omega_z``, literally.

    The window holds ``k + 1`` samples here (the paper's lower index is ``z - k``). The
    environment uses the speed term as a penalty on ``|omega_z|`` (see :func:`combined_reward`).
    """
    return sigma * tracking_penalty(position_deg, reference_deg) + beta * np.asarray(velocity_deg_s)


def combined_reward(r_m: np.ndarray, r_c: np.ndarray, r_e: np.ndarray, mu: float, kappa: float, rho: float,
                    speed_deg_s: np.ndarray | float = 0.0, beta: float = 0.0) -> np.ndarray:
    """Eq. (5) with the SPEC's signs: ``r = -mu r_m - kappa r_c + rho r_e`` (``- beta |omega|`` if beta > 0).

    The optional speed term is eq. (1)'s ``beta omega_z`` used as a penalty on the speed
    magnitude: a signed velocity cannot be the intended penalty.
    """
    r = -mu * np.asarray(r_m) - kappa * np.asarray(r_c) + rho * np.asarray(r_e)
    if beta:
        r = r - beta * np.abs(speed_deg_s)
    return r
