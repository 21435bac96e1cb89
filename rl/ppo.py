"""Dual-agent PPO (paper eqs. 6-11), read top to bottom like CleanRL's ``ppo.py``.

Each agent (``"human"``, ``"machine"``) owns an actor (3-layer MLP, softmax over its
discrete actions) and a critic (3-layer MLP, scalar value). Both learn from the one shared
reward of eq. (5): independent learners, the paper's scheme. ``centralised_critic=True``
feeds each critic the concatenation of both agents' observations (MAPPO); the actors always
see only their own agent's observation, so deployment is unchanged.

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

``V(s_{t+1})`` at a time-limit truncation is the critic's value of the *final* observation
(the environment's auto-reset puts it in the step's ``final_obs``): truncation is not a
terminal state. ``done_t = term_t or trunc_t`` only cuts the GAE recursion.

CleanRL details kept: orthogonal initialisation (gain sqrt(2), actor head 0.01, critic head
1), Adam with eps 1e-5, per-minibatch advantage normalisation, global gradient-norm clipping
(per agent, over its actor and critic), linear learning-rate annealing, several epochs of
shuffled minibatches, approximate KL ``mean((ratio - 1) - log ratio)`` and clip fraction.
Added for this task: running observation normalisation (stored normalised in the buffer,
frozen into the exported actors) and return normalisation for the critics (PopArt, van Hasselt
et al. 2016): each critic regresses ``(R - mu_R) / sigma_R``, and when ``mu_R, sigma_R`` move its
output layer is rescaled so that its values in reward units do not change. The rewards of
this task span four orders of magnitude between a random and a trained pair (returns of
-1e5 and -1e4 per episode), which a fixed scale cannot follow; every value the code reports
(:meth:`DualAgentPPO.values`, the metrics) is in reward units.

Every piece (:func:`compute_gae`, :func:`clipped_surrogate_loss`, :func:`critic_loss`,
:func:`categorical_entropy`, the networks) is importable and unit-tested; the loop
(:class:`DualAgentPPO`) only strings them together. Seeded and deterministic on CPU.

Speed (issue 14): the update does not go through autograd. The gradient of ``ppo_loss`` with
respect to the logits and values is written out (:func:`ppo_loss_gradients`) and back-propagated
through the two hidden layers by hand (:func:`mlp_forward_t`, :func:`mlp_backward_t`); a test
checks it against autograd of the functions above to 1e-9 in float64. During an update both agents'
actors and critics live as zero-padded rows of one :class:`MLPStack` (parameters, gradients and Adam's
moments), so that one norm per agent clips them and one call of torch's fused Adam kernel steps them all
(:class:`_StackedAdam`); each network still runs its own products (batching the four into one product per
layer was measured 1.7x slower: see the comment above :class:`MLPStack`). Rollouts evaluate every agent's
normaliser, actor and critic as one network (:class:`RolloutPolicies`). These round differently
from the module path (float32, 1e-7); learning is the same within seed noise (``tests/test_ppo.py``,
``benchmarks/bench_ppo.py``). The ``nn.Module`` networks remain what is saved, evaluated and exported:
the stack is copied from them and their optimisers at the start of an update and back at its end.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import nn

from rl import mlp_kernels

# the hyper-parameters live apart, without torch (reading a run back needs no torch)
from rl.ppo_config import ACTIVATIONS, PPOConfig


# --------------------------------------------------------------------------------------------
# Advantage, return and losses (pure functions, unit-tested on hand-computed cases)
# --------------------------------------------------------------------------------------------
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


def ppo_loss_gradients(logits_t: torch.Tensor, values: torch.Tensor, batch: Any, config: PPOConfig,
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
        The actor's logits, transposed (:func:`mlp_forward_t`).
    values : Tensor, (B,)
        The critic's (normalised) values.
    batch : _AgentBatch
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


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------
_ACTIVATIONS: dict[str, type[nn.Module]] = dict(zip(ACTIVATIONS, (nn.Tanh, nn.ReLU), strict=True))


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    """Orthogonal weights with gain ``std`` and constant bias (CleanRL)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp3(in_dim: int, hidden: int, out_dim: int, activation: str = "tanh", out_std: float = 1.0) -> nn.Sequential:
    """Three-layer MLP ``in -> hidden -> hidden -> out`` with orthogonal initialisation."""
    act = _ACTIVATIONS[activation]
    return nn.Sequential(layer_init(nn.Linear(in_dim, hidden)), act(),
                         layer_init(nn.Linear(hidden, hidden)), act(),
                         layer_init(nn.Linear(hidden, out_dim), std=out_std))


# The learner's own forward and backward of an :func:`mlp3` (its update and rollouts; the modules serve
# evaluation, export and checkpoints). Products run in torch (MKL); in float32 the elementwise passes around
# them (activations, their derivatives, the loss's gradient, the rollouts' networks) run compiled
# (:mod:`rl.mlp_kernels`), and in torch's operations otherwise, the reference: there torch's ``tanh`` is not
# vectorised on this project's CPUs and its sigmoid is (:func:`activate_`); ``log_softmax`` over 5 logits is 16x faster along the first axis of a (5, 1200) array than
# along the last of (1200, 5); MKL's product for the first layer's weight gradient is 5x faster as
# ``(x^T g)^T`` than as ``g^T x``, and the hidden layer's forward product 1.2x faster with the weight
# transposed into a contiguous copy than as a transposed view. The update runs each network on its own
# (1200 x 64 activations stay in the core's cache; one batched product over all four networks, tried,
# was 1.7x slower) and keeps the parameters, gradients and Adam's state of all of them in one
# :class:`MLPStack`, so that one norm clips and one fused Adam call steps them all.
MLPLayers = tuple[tuple[torch.Tensor, torch.Tensor], ...]
#: A stack of ``k`` :func:`mlp3` networks: ``(w1_t, b1, w2, b2, w3, b3)`` of shapes (k, in, hidden),
#: (k, 1, hidden), (k, hidden, hidden), (k, 1, hidden), (k, out, hidden), (k, out, 1) (first weight transposed)
StackedMLP = tuple[torch.Tensor, ...]


def mlp_layers(net: nn.Sequential) -> MLPLayers:
    """``(weight, bias)`` of each linear layer of an :func:`mlp3` (detached views of its parameters)."""
    return tuple((m.weight.detach(), m.bias.detach()) for m in net if isinstance(m, nn.Linear))


class MLPStack:
    """``k`` :func:`mlp3` networks with one hidden width, their parameters as rows of one zero-padded tensor.

    Network ``j``'s parameters are row ``j`` of :attr:`flat` (k, P), in the layout of :data:`StackedMLP`
    (first weight transposed), padded with zeros to the largest input and output size of the stack;
    :meth:`net_layers` gives a network's unpadded parts as :data:`MLPLayers` views. Gradients and optimiser
    state laid out alike (:meth:`views`) let one norm and one fused Adam call treat all the networks. Every
    row is laid out and aligned alike whatever ``k``, so a network's arithmetic does not depend on what it is
    stacked with.

    Parameters
    ----------
    nets : sequence of MLPLayers
        The networks (:func:`mlp_layers`); copied in.
    in_dim, out_dim : int, optional
        Padded sizes (default: the largest of ``nets``).
    """

    def __init__(self, nets: list[MLPLayers] | tuple[MLPLayers, ...], in_dim: int | None = None,
                 out_dim: int | None = None):
        self.in_dims = [int(layers[0][0].shape[1]) for layers in nets]
        self.out_dims = [int(layers[2][0].shape[0]) for layers in nets]
        hidden, dtype = int(nets[0][0][0].shape[0]), nets[0][0][0].dtype
        self.in_dim, self.out_dim = in_dim or max(self.in_dims), out_dim or max(self.out_dims)
        self.shapes = ((self.in_dim, hidden), (1, hidden), (hidden, hidden), (1, hidden), (self.out_dim, hidden),
                       (self.out_dim, 1))
        # each row a whole number of 64-byte lines: every row is aligned alike (vectorised kernels split an
        # unaligned row differently, which would make a network's rounding depend on its row)
        size = sum(a * b for a, b in self.shapes)
        self.flat = torch.zeros((len(nets), -(-size // 16) * 16), dtype=dtype)
        self.layers = self.views(self.flat)
        for j, layers in enumerate(nets):
            for view, p in zip(self.net_views(self.layers, j), (w for layer in layers for w in layer)):
                view.copy_(p)

    def __len__(self) -> int:
        return self.flat.shape[0]

    def views(self, flat: torch.Tensor) -> StackedMLP:
        """``flat`` (k, P) as a :data:`StackedMLP` (:attr:`flat`, or a gradient or optimiser state laid out like it)."""
        sizes = [a * b for a, b in self.shapes]
        parts = flat[:, :sum(sizes)].split(sizes, dim=1)
        return tuple(part.view(-1, *shape) for part, shape in zip(parts, self.shapes))

    def net_views(self, stacked: StackedMLP, j: int) -> list[torch.Tensor]:
        """Network ``j``'s entries of ``stacked``, unpadded, shaped like its parameters (``parameters()`` order)."""
        w1_t, b1, w2, b2, w3, b3 = stacked
        i, o = self.in_dims[j], self.out_dims[j]
        return [w1_t[j, :i].t(), b1[j, 0], w2[j], b2[j, 0], w3[j, :o], b3[j, :o, 0]]

    def net_layers(self, stacked: StackedMLP, j: int) -> MLPLayers:
        """:meth:`net_views` as :data:`MLPLayers` (the arguments of :func:`mlp_forward_t`, :func:`mlp_backward_t`)."""
        w1, b1, w2, b2, w3, b3 = self.net_views(stacked, j)
        return (w1, b1), (w2, b2), (w3, b3)


#: Factor the hidden layers' products are computed with, for :func:`activate_` (exact in binary)
PRODUCT_SCALE = {"tanh": 2.0, "relu": 1.0}


def activate_(z: torch.Tensor, activation: str) -> torch.Tensor:
    """The hidden activation, in place, of ``z = PRODUCT_SCALE[activation]`` times the pre-activation.

    ``tanh(y) = 2 sigmoid(2 y) - 1``: the same function to 2e-7, and at 1,200 x 64 2.1x faster than
    torch's ``tanh`` here.
    """
    if activation == "tanh":
        return z.sigmoid_().mul_(2.0).sub_(1.0)
    return z.clamp_min_(0.0)


def dense_activation(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor, activation: str) -> torch.Tensor:
    """``activation(x weight_t + bias)`` for a hidden layer (``weight_t``: its weight transposed, (in, out)).

    Float32 with :func:`rl.mlp_kernels.enabled`: torch's product, then the compiled activation in place;
    otherwise torch's operations (:func:`activate_`).
    """
    fast = mlp_kernels.kernels(activation, x)
    if fast is not None:
        z = torch.addmm(bias, x, weight_t)
        fast.activate_(z.numpy())
        return z
    scale = PRODUCT_SCALE[activation]
    return activate_(torch.addmm(bias, x, weight_t, beta=scale, alpha=scale), activation)


def activation_backward(grad_out: torch.Tensor, out: torch.Tensor, activation: str,
                        column_sums: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient at a hidden layer's pre-activation from the one at its output ``out`` (``grad_out`` may be overwritten).

    ``g (1 - tanh^2)``, or ``g`` where the ReLU's output is positive, else 0: float32 with
    :func:`rl.mlp_kernels.enabled`, the compiled kernel in place; otherwise torch's own derivative
    kernels (those autograd runs). ``column_sums``: where to write the result's sums over the rows
    (the layer's bias gradient), if given.
    """
    fast = mlp_kernels.kernels(activation, grad_out)
    if fast is not None:
        sums = torch.empty(grad_out.shape[1]) if column_sums is None else column_sums
        fast.activation_backward_(grad_out.numpy(), out.numpy(), sums.numpy())
        return grad_out
    if activation == "tanh":
        grad = torch.ops.aten.tanh_backward(grad_out, out)
    else:
        grad = torch.ops.aten.threshold_backward(grad_out, out, 0.0)
    if column_sums is not None:
        torch.sum(grad, 0, out=column_sums)
    return grad


def mlp_forward_t(layers: MLPLayers, x: torch.Tensor, activation: str
                  ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """An :func:`mlp3` on ``x`` (B, in): its output *transposed*, (out, B), and what :func:`mlp_backward_t` needs."""
    (w1, b1), (w2, b2), (w3, b3) = layers
    h1 = dense_activation(x, w1.t(), b1, activation)
    h2 = dense_activation(h1, w2.t().contiguous(), b2, activation)
    return torch.addmm(b3[:, None], w3, h2.t()), (x, h1, h2)


def mlp_backward_t(layers: MLPLayers, saved: tuple[torch.Tensor, ...], grad_out_t: torch.Tensor,
                   activation: str, out: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
    """Gradients of an :func:`mlp3`'s parameters (``parameters()`` order) from its output's, ``grad_out_t`` (out, B).

    ``out``: tensors of the parameters' shapes to write them into (returned; e.g. :meth:`MLPStack.net_views`
    of a gradient buffer); default new ones.
    """
    w2, w3 = layers[1][0], layers[2][0]
    x, h1, h2 = saved
    if out is None:
        out = [torch.empty_like(w) for layer in layers for w in layer]
    g2 = activation_backward(torch.mm(grad_out_t.t(), w3), h2, activation, out[3])
    g1 = activation_backward(torch.mm(g2, w2), h1, activation, out[1])
    out[0].copy_(torch.mm(x.t(), g1).t())          # (an ``out=`` of the transpose would take the slow layout)
    torch.mm(g2.t(), h1, out=out[2])
    torch.mm(grad_out_t, h2, out=out[4])
    torch.sum(grad_out_t, 1, out=out[5])
    return out


def merge_moments(mean: np.ndarray, var: np.ndarray, count: np.ndarray, x: np.ndarray) -> None:
    """Merge the rows of ``x`` (b, dim) into running ``mean``, ``var`` and ``count`` (in place; parallel formula)."""
    # x.mean(0) and x.var(0) as numpy computes them (the same sums), without its call overhead
    b_count = x.shape[0]
    b_mean = x.sum(0) / b_count
    dev = x - b_mean
    b_var = (dev * dev).sum(0) / b_count
    delta = b_mean - mean
    tot = count + b_count
    m2 = var * count + b_var * b_count + delta ** 2 * count * b_count / tot
    mean += delta * b_count / tot
    var[...] = m2 / tot
    count[...] = tot


class RunningMeanStd(nn.Module):
    """Running mean and variance of observations (parallel-update formula); float64 buffers.

    ``normalize(x) = (x - mean) / sqrt(var + eps)``, the form the exported actors apply.
    """

    eps: float = 1e-8

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor | np.ndarray) -> None:
        """Merge a batch ``x`` of shape (..., dim) into the statistics (numpy, in place on the buffers)."""
        merge_moments(self.mean.numpy(), self.var.numpy(), self.count.numpy(),
                      np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0]))

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)

    def normalize(self, x: torch.Tensor | np.ndarray) -> torch.Tensor:
        """``(x - mean) / sqrt(var + eps)`` computed in float64, returned as float32."""
        x = np.asarray(x, dtype=np.float64)
        return torch.from_numpy(((x - self.mean.numpy()) / np.sqrt(self.var.numpy() + self.eps)).astype(np.float32))


class PopArtNormalizer(nn.Module):
    """Running mean/std of a critic's return targets with PopArt's output-preserving update.

    Statistics are a debiased exponential average over updates (decay ``beta``) of the mean
    and the mean square of the targets. :meth:`update` rescales the critic's output layer
    ``(W, b)`` so that ``sigma' (W' h + b') + mu' = sigma (W h + b) + mu`` for every ``h``.
    """

    def __init__(self, beta: float = 0.9):
        super().__init__()
        self.beta = float(beta)
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean_sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("debias", torch.zeros((), dtype=torch.float64))

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(torch.clamp(self._var(), min=1e-12))

    def _var(self) -> torch.Tensor:
        if self.debias <= 0:
            return torch.ones((), dtype=torch.float64)
        m, sq = self.mean / self.debias, self.mean_sq / self.debias
        return sq - m ** 2

    @property
    def mu(self) -> torch.Tensor:
        return self.mean / self.debias if self.debias > 0 else torch.zeros((), dtype=torch.float64)

    @torch.no_grad()
    def update(self, targets: torch.Tensor | np.ndarray, head: nn.Linear) -> None:
        x = torch.as_tensor(targets, dtype=torch.float64).reshape(-1)
        old_mu, old_std = self.mu.clone(), self.std.clone()
        b = self.beta
        self.mean.copy_(b * self.mean + (1 - b) * x.mean())
        self.mean_sq.copy_(b * self.mean_sq + (1 - b) * (x ** 2).mean())
        self.debias.copy_(b * self.debias + (1 - b))
        new_mu, new_std = self.mu, self.std
        # W' = W sigma / sigma';  b' = (sigma b + mu - mu') / sigma'
        head.weight.mul_((old_std / new_std).to(head.weight.dtype))
        head.bias.copy_(((old_std * head.bias.double() + old_mu - new_mu) / new_std).to(head.bias.dtype))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.double() - self.mu) / self.std).to(torch.float32)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x.double() * self.std + self.mu).to(torch.float32)


class Actor(nn.Module):
    """Actor: normalised observation -> logits over the agent's discrete actions."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 64, activation: str = "tanh"):
        super().__init__()
        self.activation = activation
        self.net = mlp3(obs_dim, hidden, n_actions, activation, out_std=0.01)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return self.net(obs_n)


class Critic(nn.Module):
    """Critic: normalised observation (own, or both agents' for MAPPO) -> scalar value."""

    def __init__(self, in_dim: int, hidden: int = 64, activation: str = "tanh"):
        super().__init__()
        self.net = mlp3(in_dim, hidden, 1, activation, out_std=1.0)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return self.net(obs_n).squeeze(-1)


class AgentModel(nn.Module):
    """One agent: observation normaliser, actor, critic and the critic's return normaliser.

    ``critic(x)`` is in normalised units; :meth:`value` is in reward units.
    """

    def __init__(self, obs_dim: int, n_actions: int, critic_dim: int, hidden: int = 64, activation: str = "tanh",
                 value_norm: bool = True, value_norm_beta: float = 0.9):
        super().__init__()
        self.obs_dim, self.n_actions, self.critic_dim = obs_dim, n_actions, critic_dim
        self.use_value_norm = value_norm
        self.obs_rms = RunningMeanStd(obs_dim)
        self.actor = Actor(obs_dim, n_actions, hidden, activation)
        self.critic = Critic(critic_dim, hidden, activation)
        self.value_norm = PopArtNormalizer(value_norm_beta)

    @property
    def critic_head(self) -> nn.Linear:
        return self.critic.net[-1]

    def value(self, critic_obs_n: torch.Tensor) -> torch.Tensor:
        """Critic value in reward units."""
        v = self.critic(critic_obs_n)
        return self.value_norm.denormalize(v) if self.use_value_norm else v

    def value_scale(self) -> tuple[float, float]:
        """``(mu, sigma)`` that take the critic's output to reward units (``(0, 1)`` without value normalisation)."""
        return (float(self.value_norm.mu), float(self.value_norm.std)) if self.use_value_norm else (0.0, 1.0)


class RolloutPolicies:
    """Every agent's observation normaliser, actor and critic as one network, for the rollouts.

    A rollout step evaluates all of them on a few dozen rows, where torch's per-call cost, not the
    arithmetic, is the price; so the agents' observations are normalised as one joint row (the same
    per-entry arithmetic as :class:`RunningMeanStd`, written back to the agents' statistics by
    :meth:`store`) and the actors and critics run as one network: a first layer on the joint
    observation with each network's weights in its own block, then batched products
    (``baddbmm``) over the networks. Actors' logits are padded to a common width with ``-inf``.
    Built from the current parameters at the start of a rollout (they move only in updates).

    Parameters
    ----------
    models : mapping agent -> AgentModel
    config : PPOConfig
    """

    def __init__(self, models: Mapping[str, AgentModel], config: PPOConfig):
        self.agents = tuple(models)
        self.models = [models[a] for a in self.agents]
        self.activation, self.normalize_obs = config.activation, config.normalize_obs
        dims = [m.obs_dim for m in self.models]
        edges = np.cumsum([0] + dims)
        self.columns = [slice(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:])]
        inputs = self.columns + [slice(0, int(edges[-1])) if config.centralised_critic else c for c in self.columns]
        nets = [mlp_layers(m.actor.net) for m in self.models] + [mlp_layers(m.critic.net) for m in self.models]
        k, hidden, width = len(nets), config.hidden_units, max(m.n_actions for m in self.models)
        self.w1, self.b1 = torch.zeros((int(edges[-1]), k * hidden)), torch.zeros(k * hidden)
        self.w2, self.b2 = torch.zeros((k, hidden, hidden)), torch.zeros((k, 1, hidden))
        self.w3, self.b3 = torch.zeros((k, hidden, width)), torch.zeros((k, 1, width))
        self.b3[:len(self.models)] = -torch.inf
        for j, (((w1, b1), (w2, b2), (w3, b3)), rows) in enumerate(zip(nets, inputs)):
            block = slice(j * hidden, (j + 1) * hidden)
            self.w1[rows, block], self.b1[block] = w1.t(), b1
            self.w2[j], self.b2[j, 0] = w2.t(), b2
            self.w3[j, :, :w3.shape[0]], self.b3[j, 0, :w3.shape[0]] = w3.t(), b3
        widths = np.array([w3.shape[0] for _, _, (w3, _) in nets], dtype=np.int64)
        self._arrays = (*(t.numpy() for t in (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3)), widths)
        scale = np.array([m.value_scale() for m in self.models])
        self.value_mu, self.value_sigma = scale[:, :1], scale[:, 1:]
        self.mean = np.concatenate([m.obs_rms.mean.numpy() for m in self.models])
        self.var = np.concatenate([m.obs_rms.var.numpy() for m in self.models])
        self.count = np.concatenate([np.full(d, float(m.obs_rms.count)) for d, m in zip(dims, self.models)])

    def joint(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The agents' observations side by side, (n, sum of obs_dim)."""
        return np.concatenate([np.asarray(obs[a], dtype=np.float64) for a in self.agents], axis=1)

    def normalize(self, x: np.ndarray, update: bool) -> np.ndarray:
        """Joint raw observations -> normalised, float32; first merged into the statistics with ``update``."""
        if not self.normalize_obs:
            return x.astype(np.float32)
        if update:
            merge_moments(self.mean, self.var, self.count, x)
        return ((x - self.mean) / np.sqrt(self.var + RunningMeanStd.eps)).astype(np.float32)

    def __call__(self, x_n: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
        """Actors' logits (n_agents, n, width) and critics' values in reward units (n_agents, n) of ``x_n``
        (normalised joint observations, :meth:`normalize`)."""
        a = len(self.models)
        fast = mlp_kernels.kernels(self.activation)
        if fast is not None:
            out = np.empty((self.w3.shape[0], x_n.shape[0], self.w3.shape[2]), dtype=np.float32)
            fast.policy_forward(x_n, *self._arrays, out)
            return torch.from_numpy(out[:a]), out[a:, :, 0].astype(np.float64) * self.value_sigma + self.value_mu
        x = torch.from_numpy(x_n)
        n, k, hidden = x.shape[0], self.w2.shape[0], self.w2.shape[1]
        scale = PRODUCT_SCALE[self.activation]
        h = dense_activation(x, self.w1, self.b1, self.activation).view(n, k, hidden).transpose(0, 1)
        h = activate_(torch.baddbmm(self.b2, h, self.w2, beta=scale, alpha=scale), self.activation)
        out = torch.baddbmm(self.b3, h, self.w3)
        return out[:a], out[a:, :, 0].numpy().astype(np.float64) * self.value_sigma + self.value_mu

    def sample(self, logits: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """:func:`sample_categorical` of the actors' ``logits`` (:meth:`__call__`): actions and their log
        probabilities, (n_agents, n) each (one compiled call with :func:`rl.mlp_kernels.enabled`, on the same
        uniforms from torch's RNG)."""
        if not mlp_kernels.compiled(logits):
            action, logp = sample_categorical(logits)
            return action.numpy(), logp.numpy()
        u = torch.rand(logits.shape).numpy()
        actions, logprobs = np.empty(logits.shape[:2], dtype=np.int64), np.empty(logits.shape[:2], dtype=np.float32)
        mlp_kernels.sample_actions(logits.numpy(), u, actions, logprobs)
        return actions, logprobs

    def store(self) -> None:
        """Write the observation statistics back to each agent's :class:`RunningMeanStd`."""
        for m, cols in zip(self.models, self.columns):
            m.obs_rms.mean.copy_(torch.from_numpy(self.mean[cols]))
            m.obs_rms.var.copy_(torch.from_numpy(self.var[cols]))
            m.obs_rms.count.fill_(float(self.count[cols.start]))


# --------------------------------------------------------------------------------------------
# The environment interface the trainer drives
# --------------------------------------------------------------------------------------------
@dataclass
class BatchedStep:
    """One step of a batched two-agent environment (all arrays have leading size ``n``).

    Attributes
    ----------
    obs : dict of ndarray, each (n, obs_dim)
        Next observations (after auto-reset where an episode ended).
    reward : ndarray, (n,)
        Shared reward.
    terminated, truncated : ndarray of bool, (n,)
    final_obs : dict of ndarray, each (n, obs_dim)
        Last observation of each episode that ended this step (rows of the others unused).
    info : dict
    """

    obs: dict[str, np.ndarray]
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: dict[str, np.ndarray]
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


class BatchedEnv(Protocol):
    """What :class:`DualAgentPPO` needs from an environment (see :mod:`rl.train` for the adapter)."""

    num_envs: int
    obs_dims: Mapping[str, int]
    n_actions: Mapping[str, int]

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]: ...

    def step(self, actions: Mapping[str, np.ndarray]) -> BatchedStep: ...


# --------------------------------------------------------------------------------------------
# Rollout buffer and the trainer
# --------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """One rollout of ``T`` steps over ``n`` episodes, per agent where it differs."""

    obs_n: dict[str, torch.Tensor]          # (T, n, obs_dim) normalised at collection time
    actions: dict[str, torch.Tensor]        # (T, n)
    logprobs: dict[str, torch.Tensor]       # (T, n)
    values: dict[str, np.ndarray]           # (T, n), reward units
    next_values: dict[str, np.ndarray]      # (T, n)
    rewards: np.ndarray                     # (T, n), raw reward units
    terminated: np.ndarray                  # (T, n) bool
    dones: np.ndarray                       # (T, n) bool
    episode_returns: list[float]            # raw returns of episodes finished in this rollout
    episode_lengths: list[int]


@dataclass
class _AgentBatch:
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

    def take(self, index: torch.Tensor) -> "_AgentBatch":
        """Rows ``index`` (one gather per field, e.g. an epoch's permutation)."""
        return _AgentBatch(*(None if x is None else x.index_select(0, index) for x in self._tensors()))

    def rows(self, start: int, stop: int) -> "_AgentBatch":
        """Rows ``start:stop`` as views."""
        return _AgentBatch(*(None if x is None else x[start:stop] for x in self._tensors()))

    def _tensors(self) -> tuple[torch.Tensor | None, ...]:
        return (self.obs, self.critic_obs, self.actions, self.logprobs, self.advantages, self.returns, self.values)


class _StackedAdam:
    """The agents' ``torch.optim.Adam`` (fused) steps on an :class:`MLPStack` of their actors then critics.

    Holds the gradients and Adam's moments laid out like the stack's parameters (the moments and step
    counts copied in from each optimiser's state, or zero before its first step, as torch creates them).
    :meth:`clip_and_step` is ``clip_grad_norm_`` over each agent's parameters followed by its optimiser's
    ``step()``: torch's fused Adam kernel, the one ``step()`` runs, called once over all the networks' rows
    (each agent's rows with its step count). :meth:`store` writes the parameters and the state back.

    Parameters
    ----------
    stack : MLPStack
        Rows ``0 .. n-1``: the agents' actors; ``n .. 2n-1``: their critics.
    optimizers : list of torch.optim.Adam
        Each agent's (fused, plain Adam; one hyper-parameter set for all).
    parameters : list of list of nn.Parameter
        Each agent's actor then critic parameters, the optimiser's order.
    """

    def __init__(self, stack: MLPStack, optimizers: list[torch.optim.Adam], parameters: list[list[nn.Parameter]]):
        n = len(optimizers)
        self.stack, self.optimizers, self.parameters = stack, optimizers, parameters
        groups = [opt.param_groups[0] for opt in optimizers]
        hyper = {(g["lr"], *g["betas"], g["eps"], g["weight_decay"]) for g in groups}
        if len(hyper) > 1 or any(g["amsgrad"] or g["maximize"] or not g["fused"] or g["capturable"] for g in groups):
            raise ValueError("the stacked update needs one plain fused Adam configuration for every agent")
        self.group = groups[0]
        self.grad_flat = torch.zeros_like(stack.flat)
        self.grads = stack.views(self.grad_flat)
        self.moments = {key: torch.zeros_like(stack.flat) for key in ("exp_avg", "exp_avg_sq")}
        self.steps = []
        for i, opt in enumerate(optimizers):
            states = [opt.state.get(p) for p in parameters[i]]
            self.steps.append(states[0]["step"].clone() if all(states) else torch.zeros((), dtype=torch.float32))
            if all(states):
                for key, flat in self.moments.items():
                    for j in (i, n + i):
                        for view, state in zip(stack.net_views(stack.views(flat), j), states[6 * (j // n):]):
                            view.copy_(state[key])
        self.net_steps = [self.steps[j % n] for j in range(len(stack))]
        # each network's parameters and gradients as views (made once: the steps update them in place), and the rows
        self.net_layers = [stack.net_layers(stack.layers, j) for j in range(len(stack))]
        self.net_grads = [stack.net_views(self.grads, j) for j in range(len(stack))]
        self.rows = [list(flat.unbind(0)) for flat in (stack.flat, self.grad_flat, self.moments["exp_avg"],
                                                       self.moments["exp_avg_sq"])]

    def clip_and_step(self, max_grad_norm: float) -> None:
        """Clip each agent's gradient (:attr:`grads`) to global norm ``max_grad_norm``, then Adam-step the stack."""
        # nn.utils.clip_grad_norm_ per agent: each network's norm (a row each), then each agent's actor's and
        # critic's combined elementwise, so that an agent's arithmetic does not depend on the stack
        n = len(self.optimizers)
        net_norm = torch.linalg.vector_norm(self.grad_flat, dim=1)
        coef = torch.clamp(max_grad_norm / (torch.hypot(net_norm[:n], net_norm[n:]) + 1e-6), max=1.0)
        self.grad_flat.view(2, n, -1).mul_(coef[None, :, None])
        torch._foreach_add_(self.steps, 1)
        g = self.group
        torch._fused_adam_(*self.rows, [], self.net_steps, amsgrad=False, lr=g["lr"], beta1=g["betas"][0],
                           beta2=g["betas"][1], weight_decay=g["weight_decay"], eps=g["eps"], maximize=False)

    @torch.no_grad()
    def store(self) -> None:
        """Write the parameters into the modules and the moments and step counts into the optimisers' states."""
        stack, n = self.stack, len(self.optimizers)
        moments = {key: stack.views(flat) for key, flat in self.moments.items()}
        for j in range(len(stack)):
            i = j % n
            params, opt = self.parameters[i][6 * (j // n): 6 * (j // n) + 6], self.optimizers[i]
            for k, (p, w) in enumerate(zip(params, stack.net_views(stack.layers, j))):
                p.copy_(w)
                state = opt.state[p]
                if not state:                                   # the first step: the state torch's would create
                    state.update(step=torch.zeros((), dtype=torch.float32), exp_avg=torch.zeros_like(p),
                                 exp_avg_sq=torch.zeros_like(p))
                state["step"].copy_(self.steps[i])
                for key, m in moments.items():
                    state[key].copy_(stack.net_views(m, j)[k])


class DualAgentPPO:
    """Two PPO learners (human, machine) on one shared reward.

    Parameters
    ----------
    obs_dims, n_actions : mapping agent -> int
        Observation sizes and numbers of discrete actions.
    config : PPOConfig
    seed : int
        Seeds torch (initialisation, action sampling, minibatch shuffling).

    Attributes
    ----------
    models : dict agent -> AgentModel
    optimizers : dict agent -> torch.optim.Adam
    update_index : int
        Updates done so far.
    global_step : int
        Environment steps done so far (summed over parallel episodes).
    """

    def __init__(self, obs_dims: Mapping[str, int], n_actions: Mapping[str, int], config: PPOConfig,
                 seed: int = 0):
        self.agents = tuple(obs_dims)
        self.config = config
        self.seed = int(seed)
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(self.seed)
        joint = sum(obs_dims.values())
        self.models = {a: AgentModel(obs_dims[a], n_actions[a], joint if config.centralised_critic else obs_dims[a],
                                     config.hidden_units, config.activation, config.value_norm,
                                     config.value_norm_beta) for a in self.agents}
        # each agent's actor then critic parameters: the order of AgentModel.parameters() and of mlp_backward_t
        self._parameters = {a: list(self.models[a].actor.parameters()) + list(self.models[a].critic.parameters())
                            for a in self.agents}
        # every network of the update padded to one input and one output size (see _epochs)
        self._stack_dims = (max(max(m.obs_dim, m.critic_dim) for m in self.models.values()),
                            max(m.n_actions for m in self.models.values()))
        # fused: torch's one-kernel Adam (the same update as the per-tensor default, rounded differently)
        self.optimizers = {a: torch.optim.Adam(self._parameters[a], lr=config.learning_rate, eps=1e-5, fused=True)
                           for a in self.agents}
        self.update_index = 0
        self.global_step = 0
        self._next_obs: dict[str, np.ndarray] | None = None
        self._ep_return: np.ndarray | None = None
        self._ep_length: np.ndarray | None = None

    # -- observation handling -------------------------------------------------------------
    def normalize(self, agent: str, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Normalised observation as the actor sees it (identity when ``normalize_obs`` is off)."""
        if not self.config.normalize_obs:
            return torch.as_tensor(np.asarray(obs, dtype=np.float32))
        return self.models[agent].obs_rms.normalize(obs)

    def critic_input(self, obs_n: Mapping[str, torch.Tensor], agent: str) -> torch.Tensor:
        """Own normalised observation, or every agent's concatenated (centralised critic)."""
        if self.config.centralised_critic:
            return torch.cat([obs_n[a] for a in self.agents], dim=-1)
        return obs_n[agent]

    @torch.inference_mode()
    def values(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Critics' values of raw observations, in reward units."""
        obs_n = {a: self.normalize(a, obs[a]) for a in self.agents}
        return {a: self.models[a].value(self.critic_input(obs_n, a)).double().numpy() for a in self.agents}

    @torch.inference_mode()
    def act(self, obs: Mapping[str, np.ndarray], greedy: bool = False) -> dict[str, np.ndarray]:
        """Actions for raw observations: sampled, or the most probable with ``greedy``."""
        out = {}
        for a in self.agents:
            logits = self.models[a].actor(self.normalize(a, obs[a]))
            out[a] = (torch.argmax(logits, dim=-1) if greedy else sample_categorical(logits)[0]).numpy()
        return out

    # -- rollout --------------------------------------------------------------------------
    def collect(self, env: BatchedEnv, num_steps: int | None = None, reset_seed: int | None = None) -> Rollout:
        """Run the current policies for ``num_steps`` steps on ``env``.

        The environment is reset (with ``reset_seed``, else the trainer's seed) on the first
        call and whenever ``reset_seed`` is given. Episodes still running at the end of a
        rollout are bootstrapped from the critic, so a reset before the next rollout acts as a
        time-limit truncation (the default rollout is one whole episode: nothing is cut).
        The steps run under ``torch.inference_mode``; the buffers are made outside it, so the
        update can take gradients through them.
        """
        T = num_steps or self.config.num_steps
        n = env.num_envs
        if self._next_obs is None or reset_seed is not None:
            self._next_obs = env.reset(seed=self.seed if reset_seed is None else reset_seed)
            self._ep_return = np.zeros(n)
            self._ep_length = np.zeros(n, dtype=np.int64)
        policies = RolloutPolicies(self.models, self.config)
        # each buffer is one numpy array over the agents (one write per step); the rollout's fields are views of it
        k, dim = len(self.agents), sum(self.models[a].obs_dim for a in self.agents)
        obs_n, actions, logprobs = (np.zeros((T, n, dim), np.float32), np.zeros((k, T, n), np.int64),
                                    np.zeros((k, T, n), np.float32))
        values, next_values = np.zeros((k, T, n)), np.zeros((k, T, n))
        ro = Rollout({a: torch.from_numpy(obs_n[:, :, c]) for a, c in zip(self.agents, policies.columns)},
                     dict(zip(self.agents, torch.from_numpy(actions))),
                     dict(zip(self.agents, torch.from_numpy(logprobs))), dict(zip(self.agents, values)),
                     dict(zip(self.agents, next_values)), np.zeros((T, n)), np.zeros((T, n), dtype=bool),
                     np.zeros((T, n), dtype=bool), [], [])
        with torch.inference_mode():
            try:
                self._fill_rollout(env, ro, policies, (obs_n, actions, logprobs, values, next_values))
            finally:
                policies.store()
        return ro

    def _fill_rollout(self, env: BatchedEnv, ro: Rollout, policies: RolloutPolicies, buffers: tuple) -> None:
        """Step ``env`` with the current policies, writing every step into ``buffers`` (``ro``'s fields' bases)."""
        obs_buf, act_buf, logp_buf, value_buf, next_value_buf = buffers
        n = env.num_envs
        obs = self._next_obs
        x = policies.normalize(policies.joint(obs), update=True)
        logits, v_cur = policies(x)
        for t in range(ro.rewards.shape[0]):
            act_np, logp = policies.sample(logits)
            obs_buf[t], act_buf[:, t], logp_buf[:, t], value_buf[:, t] = x, act_np, logp, v_cur
            step = env.step({a: act_np[i] for i, a in enumerate(self.agents)})
            self.global_step += n
            ro.rewards[t] = step.reward
            ro.terminated[t] = step.terminated
            done = np.logical_or(step.terminated, step.truncated)
            ro.dones[t] = done
            self._ep_return += step.reward
            self._ep_length += 1
            joint = policies.joint(step.obs)
            x = policies.normalize(joint, update=True)
            logits, v_next = policies(x)
            next_value_buf[:, t] = v_next
            if done.any():
                # V(s_{t+1}) of an ended episode is the critic's value of its *final* observation
                # (zeroed in the GAE where it terminated; bootstrapped where it was truncated)
                final = np.where(done[:, None], policies.joint(step.final_obs), joint)
                next_value_buf[:, t] = np.where(done, policies(policies.normalize(final, update=False))[1], v_next)
                for i in np.flatnonzero(done):
                    ro.episode_returns.append(float(self._ep_return[i]))
                    ro.episode_lengths.append(int(self._ep_length[i]))
                self._ep_return[done] = 0.0
                self._ep_length[done] = 0
            obs, v_cur = step.obs, v_next
        self._next_obs = obs

    # -- update ---------------------------------------------------------------------------
    def update(self, ro: Rollout) -> dict[str, float]:
        """Epochs of minibatch PPO updates of both agents on one rollout; returns metrics.

        The agents step in lockstep (one backward pass over both agents' losses per minibatch;
        their parameters are disjoint, so each gradient is the one its own loss gives). Each
        agent's minibatch permutations are drawn before the epochs, in the order an
        agent-after-agent loop draws them, so the result does not depend on the lockstep. With
        ``target_kl`` an agent's epochs may stop early, which changes how many permutations it
        draws: then the agents update one after the other, each drawing as it goes.
        """
        cfg = self.config
        if cfg.anneal_lr:
            frac = 1.0 - self.update_index / cfg.num_updates
            for opt in self.optimizers.values():
                opt.param_groups[0]["lr"] = max(frac, 0.0) * cfg.learning_rate
        metrics: dict[str, float] = {"charts/learning_rate": self.optimizers[self.agents[0]].param_groups[0]["lr"]}
        batches = {a: self._agent_batch(ro, a) for a in self.agents}
        if cfg.target_kl is None:
            perms = {a: [torch.randperm(ro.rewards.size) for _ in range(cfg.update_epochs)] for a in self.agents}
            metrics.update(self._epochs(batches, perms))
        else:
            for a in self.agents:
                metrics.update(self._epochs({a: batches[a]}, None))
        for a in self.agents:
            ret = batches[a].raw_returns
            metrics[f"losses/{a}/explained_variance"] = explained_variance(ro.values[a].ravel(), ret.ravel())
            metrics[f"values/{a}/mean_value"] = float(np.mean(ro.values[a]))
            metrics[f"values/{a}/mean_return_target"] = float(np.mean(ret))
        self.update_index += 1
        return metrics

    def _agent_batch(self, ro: Rollout, a: str) -> _AgentBatch:
        """One agent's flattened rollout with GAE advantages and (PopArt-normalised) return targets."""
        cfg, m = self.config, self.models[a]
        B = ro.rewards.size
        adv, ret = compute_gae(ro.rewards, ro.values[a], ro.next_values[a], ro.terminated, ro.dones,
                               cfg.gamma, cfg.gae_lambda)
        b_ret = torch.as_tensor(ret.reshape(B), dtype=torch.float64)
        b_val = torch.as_tensor(ro.values[a].reshape(B), dtype=torch.float64)
        if cfg.value_norm:
            # PopArt: move the return statistics, keep the critic's reward-unit outputs
            m.value_norm.update(b_ret, m.critic_head)
            b_ret, b_val = m.value_norm.normalize(b_ret), m.value_norm.normalize(b_val)
        else:
            b_ret, b_val = b_ret.float(), b_val.float()
        critic_obs = (torch.cat([ro.obs_n[x].reshape(B, -1) for x in self.agents], dim=-1)
                      if cfg.centralised_critic else None)
        return _AgentBatch(ro.obs_n[a].reshape(B, -1), critic_obs, ro.actions[a].reshape(B), ro.logprobs[a].reshape(B),
                           torch.as_tensor(adv.reshape(B), dtype=torch.float32), b_ret, b_val, ret)

    def _epochs(self, batches: Mapping[str, _AgentBatch],
                perms: Mapping[str, list[torch.Tensor]] | None) -> dict[str, float]:
        """``update_epochs`` epochs of minibatch steps of the agents in ``batches``, in lockstep.

        ``perms``: each agent's permutation per epoch; None: draw them epoch by epoch (one agent,
        stopping early when its approximate KL passes ``target_kl``). Returns the loss metrics:
        those of each agent's last minibatch, and the clip fraction over all of them.

        The agents' actors and critics step as one :class:`MLPStack` (rows: the actors, then the critics),
        padded to the sizes of all of this learner's networks, so that an agent's arithmetic is the same
        whether it steps alone or with the other: the parameters and Adam's state are copied into the stack
        here and back into the modules and optimisers at the end (:class:`_StackedAdam`).
        """
        cfg = self.config
        agents = tuple(batches)
        clipfracs: dict[str, list[torch.Tensor]] = {a: [] for a in agents}
        stats: dict[str, dict[str, float]] = {}
        n_mb, size = cfg.num_minibatches, cfg.minibatch_size
        models = [self.models[a] for a in agents]
        stack = MLPStack([mlp_layers(m.actor.net) for m in models] + [mlp_layers(m.critic.net) for m in models],
                         *self._stack_dims)
        adam = _StackedAdam(stack, [self.optimizers[a] for a in agents], [self._parameters[a] for a in agents])
        try:
            for epoch in range(cfg.update_epochs):
                shuffled = {a: batches[a].take(perms[a][epoch] if perms is not None else
                                               torch.randperm(batches[a].size)) for a in agents}
                # the loss metrics: of the last minibatch of an epoch whose metrics are used (the early stop's
                # test of each epoch, else the last epoch's)
                watch = (perms is None and cfg.target_kl is not None) or epoch == cfg.update_epochs - 1
                for k in range(n_mb):
                    step = self._minibatch_step(adam, {a: shuffled[a].rows(k * size, (k + 1) * size)
                                                       for a in agents}, watch and k == n_mb - 1)
                    for a, (clipfrac, st) in step.items():
                        clipfracs[a].append(clipfrac)
                        if st is not None:
                            stats[a] = st
                if perms is None and cfg.target_kl is not None and stats[agents[0]]["approx_kl"] > cfg.target_kl:
                    break
        finally:
            adam.store()
        out: dict[str, float] = {}
        for a in agents:
            out.update({f"losses/{a}/{k}": v for k, v in stats[a].items()})
            out[f"losses/{a}/clipfrac"] = float(np.mean(torch.stack(clipfracs[a]).double().numpy()))
        return out

    @torch.no_grad()
    def _minibatch_step(self, adam: _StackedAdam, minibatches: Mapping[str, _AgentBatch], with_stats: bool
                        ) -> dict[str, tuple[torch.Tensor, dict[str, float] | None]]:
        """One gradient step of the agents of ``minibatches`` (``adam``: the stack of their actors, then their
        critics); per agent its clip fraction and (``with_stats``) the loss metrics.

        The loss of :func:`ppo_loss_gradients` through :func:`mlp_forward_t` / :func:`mlp_backward_t`
        (autograd's gradient, computed directly), then each agent's global norm clip over its actor and critic
        and its Adam step (:class:`_StackedAdam`).
        """
        cfg, act = self.config, self.config.activation
        n, result = len(minibatches), {}
        for i, (a, mb) in enumerate(minibatches.items()):
            actor, critic = adam.net_layers[i], adam.net_layers[n + i]
            logits_t, saved_actor = mlp_forward_t(actor, mb.obs, act)
            values_t, saved_critic = mlp_forward_t(critic, mb.obs if mb.critic_obs is None else mb.critic_obs, act)
            grad_logits, grad_values, clipfrac, stats = ppo_loss_gradients(logits_t, values_t[0], mb, cfg, with_stats)
            mlp_backward_t(actor, saved_actor, grad_logits, act, out=adam.net_grads[i])
            mlp_backward_t(critic, saved_critic, grad_values[None], act, out=adam.net_grads[n + i])
            result[a] = clipfrac, stats
        adam.clip_and_step(cfg.max_grad_norm)
        return result

    def train_iteration(self, env: BatchedEnv, reset_seed: int | None = None) -> dict[str, float]:
        """Collect one rollout (see :meth:`collect` for ``reset_seed``), update on it; returns metrics."""
        t0 = time.perf_counter()
        ro = self.collect(env, reset_seed=reset_seed)
        t1 = time.perf_counter()
        losses = self.update(ro)
        t2 = time.perf_counter()
        metrics: dict[str, Any] = {"update": self.update_index, "global_step": self.global_step}
        metrics.update({
            "charts/episodic_return": float(np.mean(ro.episode_returns)) if ro.episode_returns else None,
            "charts/episodes": len(ro.episode_returns),
            "charts/rollout_reward_mean": float(np.mean(ro.rewards)),
            "time/rollout_s": t1 - t0, "time/update_s": t2 - t1,
            "charts/sps": ro.rewards.size / max(t2 - t0, 1e-9),
        })
        metrics.update(losses)
        return metrics

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: networks, optimisers, counters, RNG (tensors and plain values only)."""
        return {"models": {a: self.models[a].state_dict() for a in self.agents},
                "optimizers": {a: self.optimizers[a].state_dict() for a in self.agents},
                "update_index": self.update_index, "global_step": self.global_step, "seed": self.seed,
                "torch_rng": torch.get_rng_state(), "config": self.config.to_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for a in self.agents:
            self.models[a].load_state_dict(state["models"][a])
            self.optimizers[a].load_state_dict(state["optimizers"][a])
            group = self.optimizers[a].param_groups[0]     # the fused implementation, whatever the checkpoint used
            group["fused"], group["foreach"] = True, None
        self.update_index = int(state["update_index"])
        self.global_step = int(state["global_step"])
        torch.set_rng_state(state["torch_rng"])
        self._next_obs = None  # the environment restarts at a resume (see rl.train)


def run_ppo(env: BatchedEnv, config: PPOConfig, seed: int = 0,
            callback: Callable[[DualAgentPPO, dict[str, float]], None] | None = None) -> DualAgentPPO:
    """Train from scratch for ``config.num_updates`` updates; ``callback(ppo, metrics)`` after each."""
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, config, seed=seed)
    for _ in range(config.num_updates):
        metrics = ppo.train_iteration(env)
        if callback is not None:
            callback(ppo, metrics)
    return ppo


__all__ = ["PPOConfig", "compute_gae", "clipped_surrogate_loss", "critic_loss", "categorical_entropy",
           "ppo_loss", "ppo_loss_gradients", "sample_categorical", "explained_variance", "approx_kl", "layer_init",
           "mlp3", "mlp_layers", "MLPStack", "StackedMLP", "dense_activation", "activate_", "activation_backward",
           "mlp_forward_t", "mlp_backward_t", "merge_moments", "RunningMeanStd", "Actor", "Critic", "AgentModel",
           "RolloutPolicies", "PopArtNormalizer", "BatchedStep", "BatchedEnv", "Rollout", "DualAgentPPO", "run_ppo"]
