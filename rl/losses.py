"""The PPO losses (paper eqs. 6-11), the reference functions and their hand-derived gradient.

Equations, as implemented (SPEC section 3)::

    delta_t = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1}                 GAE(lambda); eq. (6) is lambda = 1
    R_t     = A_t + V(s_t)                                                eq. (7)
    L_c     = 1/(2B) sum_n (R_n - V(s_n))^2                               eq. (8)
    L_clip  = 1/B sum_n -min(rho_n A_n, clip(rho_n, 1-eps, 1+eps) A_n)    eqs. (9)-(10), rho_n = T/T_old
    K_n     = -sum_l T(a_l | s_n) ln T(a_l | s_n)                          eq. (11)
    loss    = L_clip - alpha mean(K) + c_v L_c                             entropy *bonus*, see below

Entropy sign: eq. (9) as printed *adds* ``+alpha K`` to the actor loss, and the loss is
minimised, so that term would drive the entropy *down*, while the paper's text says the term
keeps exploration up. We implement the bonus (``- alpha K``, as CleanRL and SB3 do) and keep
the paper's printed sign out (SPEC section 3).

The reference functions (:func:`compute_gae`, :func:`clipped_surrogate_loss`, :func:`critic_loss`,
:func:`categorical_entropy`, :func:`ppo_loss`) are what the tests check against hand-computed values. The
learner does not differentiate them with autograd: :func:`ppo_loss_gradients` is their gradient with respect to
the logits and values, written out (in torch's operations, or compiled: :func:`rl.mlp_kernels.ppo_gradients`),
and ``tests/test_ppo.py`` checks it against autograd of the reference functions to 1e-9 in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rl import mlp_kernels
from rl.ppo_config import PPOConfig


@dataclass
class AgentBatch:
    """One agent's flattened rollout for the update (``B`` transitions), or a minibatch of it."""

    obs: torch.Tensor                       # (B, obs_dim) normalised
    critic_obs: torch.Tensor | None         # (B, joint_dim) for the centralised critic; None: ``obs``
    actions: torch.Tensor                   # (B,)
    logprobs: torch.Tensor                  # (B,) at collection time
    advantages: torch.Tensor                # (B,) float32
    returns: torch.Tensor                   # (B,) critic targets (normalised with PopArt)
    values: torch.Tensor                    # (B,) critic values at collection time (same units)
    raw_returns: np.ndarray | None = None   # (T, n) GAE returns in reward units (the full batch only)

    @property
    def size(self) -> int:
        return int(self.actions.shape[0])

    def take(self, index: torch.Tensor) -> "AgentBatch":
        """Rows ``index`` (one gather per field, e.g. an epoch's permutation)."""
        return AgentBatch(*(None if x is None else x.index_select(0, index) for x in self._tensors()))

    def rows(self, start: int, stop: int) -> "AgentBatch":
        """Rows ``start:stop`` as views."""
        return AgentBatch(*(None if x is None else x[start:stop] for x in self._tensors()))

    def _tensors(self) -> tuple[torch.Tensor | None, ...]:
        return (self.obs, self.critic_obs, self.actions, self.logprobs, self.advantages, self.returns, self.values)


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                terminated: np.ndarray, dones: np.ndarray, gamma: float,
                gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimate and returns, eqs. (6)-(7).

    Parameters
    ----------
    rewards : ndarray, (T, n)
        Reward ``r_t`` received after the action at step ``t``.
    values : ndarray, (T, n)
        Critic ``V(s_t)``.
    next_values : ndarray, (T, n)
        Critic ``V(s_{t+1})`` of the observation that followed step ``t``: at a truncation the
        *final* observation of the episode (not the auto-reset one); at the buffer end the
        next rollout's first observation.
    terminated : ndarray of bool, (T, n)
        The episode reached a terminal state at step ``t`` (no bootstrap).
    dones : ndarray of bool, (T, n)
        The episode ended at step ``t`` (terminated or truncated): the recursion is cut.
    gamma : float
        Discount factor.
    gae_lambda : float
        GAE lambda; 1 gives the paper's eq. (6) ``Q_t = sum_i gamma^(i-t) delta_i``.

    Returns
    -------
    advantages : ndarray, (T, n)
    returns : ndarray, (T, n)
        ``advantages + values`` (eq. 7), the critic's regression target.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    next_values = np.asarray(next_values, dtype=np.float64)
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_done = 1.0 - np.asarray(dones, dtype=np.float64)
    if not (rewards.shape == values.shape == next_values.shape == not_term.shape == not_done.shape):
        raise ValueError("rewards, values, next_values, terminated and dones must have one shape")
    # delta_t = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)
    deltas = rewards + gamma * not_term * next_values - values
    advantages = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:])
    for t in range(rewards.shape[0] - 1, -1, -1):
        # A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}
        last = deltas[t] + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


def clipped_surrogate_loss(new_logprob: torch.Tensor, old_logprob: torch.Tensor,
                           advantages: torch.Tensor, clip_coef: float) -> torch.Tensor:
    """Clipped surrogate actor loss, eqs. (9)-(10) without the entropy term.

    ``L = mean(max(-A rho, -A clip(rho, 1 - eps, 1 + eps)))`` with ``rho = exp(new - old)``,
    which equals eq. (9)'s ``-min(rho A, clip(rho) A)``.
    """
    ratio = torch.exp(new_logprob - old_logprob)
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef)
    return torch.max(pg_loss1, pg_loss2).mean()


def critic_loss(new_values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor | None = None,
                clip_coef: float | None = None) -> torch.Tensor:
    """Critic loss eq. (8): ``1/(2B) sum (R_n - V(s_n))^2``.

    With ``old_values`` and ``clip_coef`` given, CleanRL's clipped variant
    ``1/(2B) sum max((R - V)^2, (R - V_old - clip(V - V_old, -eps, eps))^2)``.
    """
    v_loss_unclipped = (new_values - returns) ** 2
    if old_values is None or clip_coef is None:
        return 0.5 * v_loss_unclipped.mean()
    v_clipped = old_values + torch.clamp(new_values - old_values, -clip_coef, clip_coef)
    v_loss_clipped = (v_clipped - returns) ** 2
    return 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy eq. (11) ``K = -sum_l T_l ln T_l`` of the softmax of ``logits``, per row [nats]."""
    logp = torch.log_softmax(logits, dim=-1)
    return -(logp.exp() * logp).sum(dim=-1)


def ppo_loss(pg_loss: torch.Tensor, v_loss: torch.Tensor, entropy: torch.Tensor, ent_coef: float,
             vf_coef: float) -> torch.Tensor:
    """Total loss one agent minimises: ``pg_loss - alpha K + c_v v_loss`` (entropy *bonus*).

    The paper's eq. (9) prints ``+ alpha K``; minimising that would lower the entropy, the
    opposite of what its text asks for, so the sign here is the bonus (SPEC section 3).
    """
    entropy_bonus = ent_coef * entropy.mean()
    return pg_loss - entropy_bonus + vf_coef * v_loss


def sample_categorical(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample from ``softmax(logits)`` per row (Gumbel-max, torch's seeded RNG); returns ``(action, log T(action))``."""
    u = torch.rand(logits.shape).clamp_(min=1e-20)
    action = torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)
    logp = torch.log_softmax(logits, dim=-1).gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return action, logp


def explained_variance(y_pred: np.ndarray, y_true: np.ndarray) -> float:
    """``1 - Var(y - y_pred) / Var(y)``; NaN when ``Var(y) = 0``."""
    var_y = float(np.var(y_true))
    return float("nan") if var_y == 0 else 1.0 - float(np.var(y_true - y_pred)) / var_y


def approx_kl(logratio: torch.Tensor) -> torch.Tensor:
    """Low-variance KL(old || new) estimate ``mean((rho - 1) - log rho)`` (Schulman's k3)."""
    return ((logratio.exp() - 1) - logratio).mean()


def ppo_loss_gradients(logits_t: torch.Tensor, values: torch.Tensor, batch: AgentBatch, config: PPOConfig,
                       with_stats: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict | None]:
    """Gradient of one agent's :func:`ppo_loss` on a minibatch w.r.t. its logits and values, by hand.

    ``ppo_loss(clipped_surrogate_loss, critic_loss, categorical_entropy)`` as the learner minimises
    it (advantages normalised per minibatch with ``config.norm_adv``), differentiated in closed form
    (``tests/test_ppo.py`` checks it against autograd on those functions, in float64)::

        dL/dz_j = [g (1[j = a] - T_j) + alpha T_j (ln T_j + K)] / B     g = -A rho where the unclipped
        dL/dV   = c_v (V - R) / B                                        term is the larger, else 0

    (with ``clip_vloss``, ``dL/dV`` is that of the larger of the two critic terms; a tie, where the two
    are equal to rounding, counts as the unclipped one).

    Parameters
    ----------
    logits_t : Tensor, (n_actions, B)
        The actor's logits, transposed (:func:`rl.networks.mlp_forward_t`).
    values : Tensor, (B,)
        The critic's (normalised) values.
    batch : AgentBatch
        The minibatch: ``actions``, ``logprobs``, ``advantages``, ``returns``, ``values``.
    config : PPOConfig
    with_stats : bool
        Also return the loss metrics (computed with the reference functions above).

    Returns
    -------
    grad_logits_t : Tensor, (n_actions, B)
    grad_values : Tensor, (B,)
    clipfrac : Tensor, ()
    stats : dict or None
    """
    n, clip = values.shape[0], config.clip_coef
    if not with_stats and mlp_kernels.compiled(logits_t, values, batch.logprobs, batch.advantages, batch.returns,
                                               batch.values):
        grad_logits, grad_values = torch.empty_like(logits_t), torch.empty_like(values)
        clipfrac = mlp_kernels.ppo_gradients(
            logits_t.numpy(), values.numpy(), batch.actions.numpy(), batch.logprobs.numpy(), batch.advantages.numpy(),
            batch.returns.numpy(), batch.values.numpy(), config.norm_adv, clip, config.ent_coef, config.vf_coef,
            config.clip_vloss, grad_logits.numpy(), grad_values.numpy())
        return grad_logits, grad_values, torch.tensor(clipfrac), None
    logp_all = torch.log_softmax(logits_t, dim=0)
    probs = logp_all.exp()
    new_logp = logp_all.gather(0, batch.actions[None]).squeeze(0)
    entropy = (probs * logp_all).sum(0).neg_()
    logratio = new_logp - batch.logprobs
    ratio = logratio.exp()
    adv = batch.advantages
    if config.norm_adv:
        std, mean = torch.std_mean(adv)
        adv = (adv - mean) / (std + 1e-8)
    unclipped = torch.where(adv >= 0.0, ratio <= 1.0 + clip, ratio >= 1.0 - clip)
    g = (adv * ratio).neg_().mul_(unclipped)
    grad_logits = probs * (logp_all + entropy).mul_(config.ent_coef).sub_(g)
    grad_logits.scatter_add_(0, batch.actions[None], g[None]).div_(n)
    diff = values - batch.returns
    grad_values = diff
    if config.clip_vloss:       # where the clipped term is the larger, its gradient (none where V is outside the clip)
        moved = values - batch.values
        clipped_diff = batch.values + moved.clamp(-clip, clip) - batch.returns
        inside = (moved >= -clip) & (moved <= clip)
        grad_values = torch.where(clipped_diff * clipped_diff > diff * diff, clipped_diff * inside, diff)
    grad_values = grad_values * (config.vf_coef / n)
    clipfrac = ((ratio - 1.0).abs() > clip).float().mean()
    if not with_stats:
        return grad_logits, grad_values, clipfrac, None
    v_loss = critic_loss(values, batch.returns, batch.values if config.clip_vloss else None,
                         clip if config.clip_vloss else None)
    stats = {"pg_loss": clipped_surrogate_loss(new_logp, batch.logprobs, adv, clip).item(), "v_loss": v_loss.item(),
             "entropy": entropy.mean().item(), "old_approx_kl": (-logratio).mean().item(),
             "approx_kl": approx_kl(logratio).item()}
    return grad_logits, grad_values, clipfrac, stats


__all__ = ["AgentBatch", "compute_gae", "clipped_surrogate_loss", "critic_loss", "categorical_entropy", "ppo_loss",
           "ppo_loss_gradients", "sample_categorical", "explained_variance", "approx_kl"]
