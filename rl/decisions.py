"""Decision-rate bookkeeping shared by the simulator and the deployment runtime: windows, observations, reward.

Observations (physical units; :data:`rl.env_config.HUMAN_OBS_SCALE` / :data:`rl.env_config.MACHINE_OBS_SCALE`
are typical magnitudes for normalisation)::

    human   [p_deg, e_deg, sm_deg, v_prev, tau_m_nm]
    machine [r_p_deg, p_m_deg, e_deg, omega_deg_s, a_prev, tau_h_nm]

``p`` and ``p_m`` are the estimated pedal angle, ``e = r_p - p``, ``sm`` the comfort term
(eq. 3) of the recent window, ``v_prev`` the previous indicator, ``tau_m`` the mean machine
PID torque over the last decision period, ``omega`` the estimated velocity, ``a_prev`` the
previous machine action, ``tau_h`` the human torque (human PD drive plus the estimated direct
torque ``r dp``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl import kernel as _kernel
from rl import rewards
from rl.env_config import HUMAN_OBS_NAMES, REST_ACTION, EnvConfig
from submodels.settings import Setting


class DecisionTracker:
    """Decision-rate windows, observations and the shared reward, batched over episodes.

    Shared by the simulator and the deployment runtime, so that both compute the same
    observation vectors and reward from the same signals.

    Parameters
    ----------
    n : int
        Number of episodes.
    config : EnvConfig
    setting : Setting
        Supplies the reward weights.
    window_terms : callable, optional
        ``(r_m, r_c, r_e)`` of eqs. (2)-(4) on the windows: :func:`rl.kernel.window_reward_terms`
        (default, numpy) or its compiled version :func:`rl.kernel.reward_terms` (the compiled simulator).
    """

    def __init__(self, n: int, config: EnvConfig, setting: Setting, window_terms: Any = None):
        self.config = config
        self.window_terms = window_terms or _kernel.window_reward_terms
        self.weights = setting.reward
        k = config.reward_window
        # the three windows are rows of one block, so that a push shifts them in one copy
        self._windows = np.zeros((3, n, k))
        self.position_deg, self.reference_deg, self.indicator = self._windows
        self.n = n
        self.hold_decisions = config.human_hold_decisions
        self.position_scale = config.reward_position_scale
        self.shown_action = np.full(n, REST_ACTION, dtype=np.int64)
        self.decisions_shown = np.full(n, self.hold_decisions, dtype=np.int64)
        self._terms: tuple[np.ndarray, ...] | None = None   # eqs. (2)-(4) of the current windows, once per push

    def reset_envs(self, mask: np.ndarray, position_deg: np.ndarray, reference_deg: np.ndarray) -> None:
        """Fill the windows of the masked episodes with their initial sample (no motion, rest)."""
        self.position_deg[mask] = position_deg[mask, None]
        self.reference_deg[mask] = reference_deg[mask, None]
        self.indicator[mask] = 0.0
        self.shown_action[mask] = REST_ACTION
        self.decisions_shown[mask] = self.hold_decisions
        self._terms = None

    def shown_human_action(self, requested: np.ndarray) -> np.ndarray:
        """The human action (indicator level index) that takes effect at this decision.

        The requested level, unless the level on show changed fewer than
        ``config.human_hold_decisions`` decisions ago: then it stays (the minimum hold of
        ``EnvConfig.human_min_hold_s``). Call once per decision.
        """
        requested = np.asarray(requested, dtype=np.int64)
        free = self.decisions_shown >= self.hold_decisions
        shown = np.where(free, requested, self.shown_action)
        changed = shown != self.shown_action
        self.decisions_shown = np.where(changed, 1, self.decisions_shown + 1)
        self.shown_action = shown
        return shown

    def push(self, position_deg: np.ndarray, reference_deg: np.ndarray, indicator: np.ndarray) -> None:
        """Append one decision-rate sample (newest last) to every window."""
        self._windows[:, :, :-1] = self._windows[:, :, 1:]
        self.position_deg[:, -1] = position_deg
        self.reference_deg[:, -1] = reference_deg
        self.indicator[:, -1] = indicator
        self._terms = None

    def comfort(self) -> np.ndarray:
        """``r_c`` (eq. 3) of the current position window."""
        return self._window_terms()[1]

    def _window_terms(self) -> tuple[np.ndarray, ...]:
        """Eqs. (2)-(4) of the current windows in degrees (computed once per push)."""
        if self._terms is None:
            self._terms = self.window_terms(self.position_deg, self.reference_deg, self.indicator)
        return self._terms

    def reward_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(r_m, r_c, r_e)`` of eqs. (2)-(4) on the current windows, positions in ``reward_position_unit``."""
        u = self.position_scale
        r_m, r_c, r_e = self._window_terms()
        if u != 1.0:   # r_m is a sum of squared positions, r_c a sum of absolute ones
            r_m, r_c = r_m * (u * u), r_c * u
        return r_m, r_c, r_e

    def reward(self, speed_deg_s: np.ndarray | float = 0.0) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Eq. (5) (with the SPEC's signs) and its terms."""
        r_m, r_c, r_e = self.reward_terms()
        w = self.weights
        return rewards.combined_reward(r_m, r_c, r_e, w.tracking, w.comfort, w.effort, speed_deg_s, w.speed), \
            (r_m, r_c, r_e)

    def observations(self, *, reference_deg: np.ndarray, angle_deg: np.ndarray, velocity_deg_s: np.ndarray,
                     human_torque_nm: np.ndarray, machine_torque_nm: np.ndarray, prev_indicator: np.ndarray,
                     prev_machine_action: np.ndarray, probabilities: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Build ``(obs_human (n, 5 + m), obs_machine (n, 6 + m))`` from estimated signals (see module doc).

        ``probabilities`` (n, m), the multiple-model posterior, ends both vectors where given (m = 0 without).
        """
        error = reference_deg - angle_deg
        # both vectors' entries as the rows of one array (one call), then each vector as a new C-ordered array
        entries = np.array([angle_deg, error, self.comfort(), prev_indicator, machine_torque_nm,
                            reference_deg, angle_deg, error, velocity_deg_s, prev_machine_action, human_torque_nm])
        obs_h, obs_m = entries[:len(HUMAN_OBS_NAMES)].T, entries[len(HUMAN_OBS_NAMES):].T
        if probabilities is None:
            return obs_h.copy(), obs_m.copy()
        return np.concatenate((obs_h, probabilities), axis=1), np.concatenate((obs_m, probabilities), axis=1)


__all__ = ["DecisionTracker"]
